"""planners.sb3_policy: policies load from safetensors + JSON without unpickling; SB3 zips only when trusted."""

import base64
import json
import pickle
import zipfile

import numpy as np
import pytest
import torch
from gymnasium import spaces
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from eval import closed_loop
from planners import sb3_policy
from planners.features import OccupancyExtractor
from planners.sb3_policy import SB3Policy, algorithms, load_policy, save_policy
from stopnet.checkpoint import save_tensors
from stopnet.config import data_preset
from stopnet.errors import CheckpointError, ConfigError

OBS = spaces.Box(0, 255, (3, 24, 24), np.uint8)
KWARGS = dict(
    features_extractor_class=OccupancyExtractor, features_extractor_kwargs=dict(features_dim=16, channels=(4, 8))
)
TRAIN = {
    "predictor": "constant_velocity",
    "observation": "predicted_occupancy",
    "data_config": data_preset("small").to_dict(),
}


def _policy(algo: str, action_space: spaces.Space, seed: int = 0):
    torch.manual_seed(seed)
    return algorithms()[algo].policy_aliases["CnnPolicy"](OBS, action_space, lambda _: 3e-4, **KWARGS)


def _observations(n: int = 8) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (n, *OBS.shape), dtype=np.uint8)


class _Probe:
    """Unpickling this creates ``path``: what a crafted model.zip can do to whoever loads it."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _crafted_zip(folder, marker):
    """A legacy policy folder whose model.zip runs code (creates ``marker``) when SB3 loads it."""
    folder.mkdir(parents=True, exist_ok=True)
    payload = base64.b64encode(pickle.dumps(_Probe(marker))).decode()
    data = {"policy_class": {":type:": "<class 'type'>", ":serialized:": payload}}
    with zipfile.ZipFile(folder / "model.zip", "w") as z:
        z.writestr("data", json.dumps(data))
    (folder / "config.json").write_text(json.dumps({"algo": "ppo", **TRAIN}))
    return folder


def test_a_crafted_model_zip_runs_no_code_unless_trusted(tmp_path):
    run, marker = _crafted_zip(tmp_path / "run", tmp_path / "pwned"), tmp_path / "pwned"
    with pytest.raises(CheckpointError, match=r"model\.zip, SB3's pickle format, which can run arbitrary code"):
        SB3Policy.load(run)
    cl = ["--suite", "none", "--agents", "5", "--episodes", "1", "--max-steps", "2", "--no-benchmark"]
    with pytest.raises(CheckpointError, match="--trust-pickle"):
        closed_loop.main(cl + ["--workers", "1", "--configs", f"sb3:{run}", "--out", str(tmp_path / "cl")])
    with pytest.raises(CheckpointError, match="--trust-pickle"):
        sb3_policy.main(["convert", str(run)])
    assert not marker.exists()
    # A safe policy beside the zip: loading reads policy.safetensors and never opens the zip.
    save_policy(run, "ppo", _policy("ppo", spaces.Box(-1, 1, (2,), np.float32)), TRAIN)
    assert SB3Policy.load(run).predictor == "constant_velocity" and not marker.exists()
    # The probe is live: SB3's own loader (what --trust-pickle allows) runs it.
    (run / "policy.safetensors").unlink()
    with pytest.raises(Exception):  # noqa: B017  (the crafted zip is no model; the harm is done first)
        SB3Policy.load(run, trust_pickle=True)
    assert marker.exists()
    assert "arbitrary code" in closed_loop.build_parser().format_help().replace("\n", " ").replace("  ", " ")


@pytest.mark.parametrize(
    ("algo", "action_space"),
    [
        ("ppo", spaces.Box(-1, 1, (2,), np.float32)),
        ("ppo", spaces.Discrete(5)),
        ("dqn", spaces.Discrete(5)),
        ("sac", spaces.Box(-1, 1, (2,), np.float32)),
    ],
)
def test_safe_round_trip_gives_identical_actions(tmp_path, algo, action_space):
    policy = _policy(algo, action_space)
    policy.set_training_mode(False)
    path = save_policy(tmp_path / "run", algo, policy, TRAIN)
    assert path.name == "policy.safetensors" and (tmp_path / "run" / "policy.json").is_file()
    header = json.loads((tmp_path / "run" / "policy.json").read_text())
    assert header["format"] == "stopnet-sb3-policy-v1" and header["algo"] == algo and header["policy"] == "CnnPolicy"
    assert header["policy_kwargs"]["features_extractor_class"] == {"class": "OccupancyExtractor"}
    assert header["observation_space"] == {"type": "Box", "shape": [3, 24, 24], "dtype": "uint8", "low": 0, "high": 255}
    loaded = SB3Policy.load(tmp_path / "run")
    assert type(loaded.policy) is type(policy) and loaded.config == json.loads(json.dumps(TRAIN))
    for k, v in policy.state_dict().items():
        assert torch.equal(v, loaded.policy.state_dict()[k]), k
    for obs in _observations():
        expected, _ = policy.predict(obs, deterministic=True)
        got = loaded.predict(obs)
        np.testing.assert_array_equal(got, expected)
        assert got.dtype == (np.int64 if isinstance(action_space, spaces.Discrete) else np.float32)
    other = SB3Policy.load(save_policy(tmp_path / "other", algo, _policy(algo, action_space, seed=1), TRAIN))
    assert any(not np.array_equal(other.predict(o), loaded.predict(o)) for o in _observations())  # the test can fail


@pytest.fixture
def saved(tmp_path):
    save_policy(tmp_path / "run", "ppo", _policy("ppo", spaces.Box(-1, 1, (2,), np.float32)), TRAIN)
    return tmp_path / "run"


def _resave(run, edit):
    """Re-save ``run``'s tensors under an edited header (through the project's own writer)."""
    tensors = st_load((run / "policy.safetensors").read_bytes())
    header = {k: v for k, v in json.loads((run / "policy.json").read_text()).items() if k != "weights_sha256"}
    edit(header)
    save_tensors(run / "policy.safetensors", tensors, header)


def test_malformed_files_are_checkpoint_errors_naming_the_file(saved):
    weights, copy = saved / "policy.safetensors", saved / "policy.json"
    blob = weights.read_bytes()
    weights.write_bytes(blob[:-100])
    with pytest.raises(CheckpointError, match=r"policy\.safetensors: cannot read safetensors weights"):
        SB3Policy.load(saved)
    weights.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00garbage!")
    with pytest.raises(CheckpointError, match=r"policy\.safetensors: cannot read safetensors"):
        SB3Policy.load(saved)
    weights.write_bytes(blob)
    doc = json.loads(copy.read_text())
    copy.write_text(json.dumps({**doc, "algo": "sac"}))  # an edited copy is never silently used or ignored
    with pytest.raises(CheckpointError, match=r"policy\.json: differs from the header embedded .*algo"):
        SB3Policy.load(saved)
    # Plain safetensors without the embedded header: the JSON copy is all there is, and it is not JSON.
    weights.write_bytes(st_save(st_load(blob)))
    copy.write_text('{"format": "stopnet-sb3-policy-v1", "algo": ')
    with pytest.raises(CheckpointError, match=r"policy\.json: not a checkpoint header \(invalid JSON"):
        SB3Policy.load(saved)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda h: h.update(format="stopnet-checkpoint-v1"), "not a stopnet-sb3-policy-v1"),
        (lambda h: h.update(algo="evil"), "malformed SB3 policy header"),
        (lambda h: h.update(policy="NoSuchPolicy"), "malformed SB3 policy header"),
        (lambda h: h["policy_kwargs"].update(net_arch="wide"), "cannot build ppo CnnPolicy"),
        (lambda h: h["policy_kwargs"].update(activation_fn={"class": "os.system"}), "not one a policy may name"),
        (lambda h: h["policy_kwargs"]["features_extractor_kwargs"].update(features_dim=32), "weights do not fit"),
        (lambda h: h.update(observation_space={"type": "Dict"}), "unsupported space"),
        (lambda h: h.update(action_space={"type": "Discrete"}), "malformed space"),
        (lambda h: h.pop("train"), "malformed SB3 policy header"),
    ],
)
def test_a_header_that_does_not_describe_its_weights_is_refused(saved, edit, message):
    _resave(saved, edit)
    with pytest.raises(CheckpointError, match=message) as e:
        load_policy(saved)
    assert "policy.safetensors" in str(e.value)


def test_bundled_names_and_user_paths(saved, tmp_path, monkeypatch):
    bundled = tmp_path / "policies"
    monkeypatch.setattr(sb3_policy, "POLICIES_DIR", bundled)
    with pytest.raises(ConfigError, match=r"no bundled policy .*crowd \(bundled: none\)"):
        SB3Policy.load("crowd")
    (bundled / "crowd").mkdir(parents=True)
    for f in ("policy.safetensors", "policy.json"):
        (bundled / "crowd" / f).write_bytes((saved / f).read_bytes())
    assert sb3_policy.resolve_policy_dir("crowd") == bundled / "crowd"
    assert SB3Policy.load("crowd").predictor == "constant_velocity"
    assert sb3_policy.resolve_policy_dir(saved / "policy.safetensors") == saved
    with pytest.raises(ConfigError, match="does not exist"):
        SB3Policy.load(tmp_path / "nowhere")


def test_convert_a_legacy_zip_once_then_load_it_safely(tmp_path):
    """An SB3 model.zip of one's own converts (with --trust-pickle) to the safe pair, actions unchanged."""
    import gymnasium as gym

    class Tiny(gym.Env):
        observation_space, action_space = OBS, spaces.Box(-1, 1, (2,), np.float32)

    model = algorithms()["ppo"]("CnnPolicy", Tiny(), n_steps=8, batch_size=8, policy_kwargs=KWARGS, seed=0)
    run = tmp_path / "legacy"
    model.save(run / "model.zip")
    (run / "config.json").write_text(json.dumps({"algo": "ppo", **TRAIN}))
    with pytest.raises(CheckpointError, match="pickle format"):
        SB3Policy.load(run)
    assert sb3_policy.main(["convert", str(run), "--trust-pickle"]) == 0
    loaded = SB3Policy.load(run)
    assert loaded.config["algo"] == "ppo"
    for obs in _observations(4):
        np.testing.assert_array_equal(loaded.predict(obs), model.predict(obs, deterministic=True)[0])


def test_a_bundled_policy_round_trips_through_sb3_name(tmp_path, monkeypatch):
    """eval.train_sb3 --export NAME and planners.sb3_policy bundle DIR NAME write POLICIES_DIR/NAME, which sb3:NAME loads."""
    from eval import train_sb3

    policies = tmp_path / "policies"
    monkeypatch.setattr(sb3_policy, "POLICIES_DIR", policies)  # not the real planners/policies/
    run = tmp_path / "run"
    small = ["--agents", "5", "--timesteps", "8", "--n-steps", "4", "--batch-size", "4", "--n-epochs", "1"]
    small += ["--cnn-channels", "8,8,8,8", "--features-dim", "8", "--no-progress", "--eval-episodes", "0"]
    assert train_sb3.main([*small, "--out", str(run), "--export", "tiny"]) == 0
    bundled = SB3Policy.load("tiny")
    assert sb3_policy.resolve_policy_dir("tiny") == policies / "tiny"
    assert sorted(p.name for p in (policies / "tiny").iterdir()) == ["policy.json", "policy.safetensors", "train.json"]
    obs = np.random.default_rng(0).integers(0, 256, (23, 100, 100), dtype=np.uint8)
    np.testing.assert_array_equal(bundled.predict(obs), SB3Policy.load(run).predict(obs))
    assert bundled.config == SB3Policy.load(run).config
    with pytest.raises(ConfigError, match="bundled policy 'tiny' exists"):
        sb3_policy.main(["bundle", str(run), "tiny"])
    assert sb3_policy.main(["bundle", str(run), "tiny", "--overwrite"]) == 0
    with pytest.raises(ConfigError, match="letters, digits"):
        sb3_policy.main(["bundle", str(run), "../up"])
    with pytest.raises(ConfigError, match="bundled policy 'tiny' exists"):  # before any training
        train_sb3.main([*small, "--out", str(tmp_path / "run2"), "--export", "tiny"])
    assert not (tmp_path / "run2").exists()
    out = tmp_path / "cl"
    cl = ["--suite", "none", "--agents", "5", "--episodes", "1", "--max-steps", "2", "--no-benchmark", "--workers", "1"]
    assert closed_loop.main([*cl, "--configs", "sb3:tiny,no_prediction", "--out", str(out)]) == 0
    runs = json.loads((out / "results.json").read_text())["runs"]
    assert [r["planner"] for r in runs] == ["sb3:tiny", "no_prediction"] and all(r["episodes"] == 1 for r in runs)


def test_the_harness_refuses_a_policy_trained_at_another_action_rate(tmp_path):
    """A policy trained acting at 5 Hz would have its actions held for another time at 10 Hz."""
    run = tmp_path / "run"
    save_policy(run, "ppo", _policy("ppo", spaces.Box(-1, 1, (2,), np.float32)), {**TRAIN, "policy_frequency": 5})
    parse = closed_loop.build_parser().parse_args
    with pytest.raises(ConfigError, match="trained acting at 5 Hz.*--policy-frequency 5"):
        closed_loop.parse_configs(parse(["--configs", f"sb3:{run}", "--out", str(tmp_path / "cl")]))
    args = parse(["--configs", f"sb3:{run}", "--policy-frequency", "5", "--out", str(tmp_path / "cl")])
    assert closed_loop.parse_configs(args) == [(f"sb3:{run}", "constant_velocity")]
