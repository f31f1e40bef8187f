"""eval.train_sb3: a 64-step PPO run writes a safe policy that SB3Policy loads and the closed-loop harness drives."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from envs.scenarios import SUITES
from eval import closed_loop, train_sb3
from planners.sb3_policy import ObservationPolicy, SB3Policy
from planners.scoring import ScoringConfig
from stopnet.errors import CheckpointError, ConfigError


def test_train_64_steps_then_drive_it_in_the_harness(tmp_path):
    run = tmp_path / "sb3"
    args = ["--agents", "10", "--timesteps", "64", "--n-steps", "32", "--batch-size", "16", "--n-epochs", "1"]
    args += ["--eval-episodes", "2", "--duration", "2"]
    assert (
        train_sb3.main(args + ["--cnn-channels", "8,8,8,8", "--features-dim", "32", "--out", str(run), "--no-progress"])
        == 0
    )
    # The final evaluation: the harness's first 2 hard-suite episodes, the policy and no_prediction on each.
    final = json.loads((run / "train.json").read_text())["final_evaluation"]
    assert [(r["planner"], r["family"], r["seed"]) for r in final["rows"]] == [
        (f"sb3:{run}", "jaywalker", 0),
        ("no_prediction", "jaywalker", 0),
        (f"sb3:{run}", "ped_group", 0),
        ("no_prediction", "ped_group", 0),
    ]
    assert all(r["status"] == "ok" for r in final["rows"])
    by = {r["planner"]: r for r in final["runs"]}
    assert by["no_prediction"]["episodes"] == 2 and by["no_prediction"]["progress_m"] > 0
    assert by[f"sb3:{run}"]["collision_rate"] in (0.0, 0.5, 1.0) and "collision_rate_ci95" in by["no_prediction"]
    header = json.loads((run / "policy.json").read_text())
    cfg = header["train"]
    assert header["format"] == "stopnet-sb3-policy-v1" and header["algo"] == "ppo"
    assert cfg["predictor"] == "constant_velocity" and cfg["observation"] == "predicted_occupancy"
    # It trained on the harness's suite, on seeds the harness never evaluates (it runs 0, 1, ...).
    assert cfg["suite"] == "hard" and cfg["episodes"]["seed_start"] == 10**6
    assert cfg["episodes"]["families"] == list(SUITES["hard"]) and cfg["crowd"]["jaywalker_share"] == 0.3
    names = ["checkpoint.json", "checkpoint.safetensors", "learning_curve.png", "policy.json", "policy.safetensors"]
    assert sorted(p.name for p in run.iterdir()) == [*names, "tb", "train.json"]  # no pickle
    assert any((run / "tb").rglob("events.out.tfevents.*"))
    policy = SB3Policy.load(run)
    assert isinstance(policy, ObservationPolicy)
    obs = np.zeros((23, 100, 100), np.uint8)
    a = policy.predict(obs)
    assert a.shape == (2,) and (np.abs(a) <= 1).all()
    out = tmp_path / "cl"
    closed_loop.main(
        [
            "--suite",
            "none",
            "--agents",
            "10",
            "--episodes",
            "1",
            "--max-steps",
            "5",
            "--no-benchmark",
            "--workers",
            "1",
            "--configs",
            f"sb3:{run}",
            "--out",
            str(out),
            "--rerun",
            str(tmp_path / "sb3.rrd"),
        ]
    )
    doc = json.loads((out / "results.json").read_text())
    (r,) = doc["runs"]
    assert r["planner"] == f"sb3:{run}" and r["predictor"] == "constant_velocity" and r["episodes"] == 1
    assert r["predictor_latency_ms"]["p50"] > 0 and r["planner_latency_ms"]["p50"] > 0
    # Its recording holds the occupancy the policy sees (23 channels, one image each) and its action.
    from rrd_contents import read_rrd

    rrd = read_rrd(tmp_path / "sb3.rrd")
    channels = [p for p in rrd.components if p.startswith("/policy/observation/")]
    assert len(channels) == 23 and "/policy/observation/predicted/vehicle/t=0.6s" in channels
    assert all(rrd.rows[p] == 5 and "Image:buffer" in rrd.components[p] for p in channels)
    assert rrd.rows["/policy/action/accel"] == 5 and rrd.rows["/latency/predictor_ms"] == 5
    assert "/world/scene/ego" in rrd.components and rrd.views["drivable"] == "/policy/observation/drivable"
    assert "/policy/observation/predicted/pedestrian/t=3.0s" in channels  # named like the occupancy entities
    # ... and the predicted occupancy it saw in the scene frame, where the ego view shows a predictor's.
    assert (
        rrd.rows["/world/scene/occupancy/vehicle/t=0.6s"] == 5
        and rrd.rows["/world/scene/occupancy/pedestrian/t=6.0s"] == 5
    )
    with pytest.raises(CheckpointError, match=r"policy\.safetensors does not exist; train one"):
        SB3Policy.load(tmp_path)


@pytest.mark.parametrize(
    ("algo", "action", "names"),
    [
        ("dqn", "meta", ["meta"]),
        ("ppo", "residual", ["residual_accel", "residual_steer"]),
        ("dqn", "pick", ["pick"]),
        ("ppo", "pick", ["pick"]),
    ],
)
def test_other_action_modes_train_and_drive(tmp_path, algo, action, names):
    """DQN on the discrete meta-actions and picks, PPO on the residual and picks: 16 steps each, then 3 harness
    steps, recorded."""
    run = tmp_path / "sb3"
    args = ["--algo", algo, "--action", action, "--agents", "5", "--timesteps", "16", "--n-steps", "8"]
    args += ["--batch-size", "4", "--n-epochs", "1", "--cnn-channels", "8,8,8,8", "--features-dim", "16"]
    args += ["--eval-episodes", "0"]
    assert train_sb3.main(args + ["--out", str(run), "--no-progress"]) == 0
    policy = SB3Policy.load(run)
    assert policy.action == action and policy.config["timesteps_done"] >= 16
    a = policy.predict(np.zeros((23, 100, 100), np.uint8))
    assert a.shape == (() if action in ("meta", "pick") else (2,))
    rrd_path = tmp_path / "run.rrd"
    cl = ["--suite", "none", "--agents", "5", "--episodes", "1", "--max-steps", "3", "--no-benchmark"]
    cl += ["--workers", "1", "--configs", f"sb3:{run}", "--out", str(tmp_path / "cl"), "--rerun", str(rrd_path)]
    closed_loop.main(cl)
    (r,) = json.loads((tmp_path / "cl" / "results.json").read_text())["runs"]
    assert r["episodes"] == 1 and not json.loads((tmp_path / "cl" / "results.json").read_text())["errors"]
    from rrd_contents import read_rrd

    rrd = read_rrd(rrd_path)
    assert [
        p.removeprefix("/policy/action/") for p in sorted(rrd.components) if p.startswith("/policy/action/")
    ] == names
    assert all(rrd.rows[f"/policy/action/{n}"] == 3 for n in names)


def test_action_modes_refuse_algorithms_that_cannot_act_in_them(tmp_path):
    for algo, action in (("dqn", "continuous"), ("dqn", "residual"), ("sac", "meta"), ("td3", "pick")):
        with pytest.raises(ConfigError, match=f"--algo {algo} with --action {action}"):
            train_sb3.main([*SMALL, "--algo", algo, "--action", action, "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()


# A run that finishes in seconds if a bad value slips through.
SMALL = ["--agents", "5", "--timesteps", "8", "--n-steps", "4", "--batch-size", "4", "--n-epochs", "1"]
SMALL += ["--cnn-channels", "8,8,8,8", "--features-dim", "8", "--no-progress", "--eval-episodes", "0"]


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--timesteps", "-5"),
        ("--timesteps", "0"),
        ("--agents", "0"),
        ("--learning-rate", "nan"),
        ("--learning-rate", "-1e-3"),
        ("--n-steps", "1"),
        ("--batch-size", "0"),
        ("--n-epochs", "0"),
        ("--features-dim", "-8"),
        ("--policy-frequency", "0"),
        ("--duration", "inf"),
        ("--goal-m", "-100"),
        ("--map-grid", "0"),
        ("--seed", "-1"),
        ("--cnn-channels", "8,0,8,8"),
        ("--cnn-channels", "8,x"),
        ("--env-seed-start", "3"),
        ("--difficulty", "1.5"),
    ],
)
def test_bad_arguments_are_refused_naming_the_option(tmp_path, capsys, flag, value):
    with pytest.raises(SystemExit) as e:
        train_sb3.main([*SMALL, "--out", str(tmp_path / "sb3"), f"{flag}={value}"])
    assert e.value.code == 2
    assert f"argument {flag}: " in capsys.readouterr().err
    assert not (tmp_path / "sb3").exists()


def test_batched_vec_envs_and_pooled_observations_train_and_drive(tmp_path):
    """--n-envs 2 --vec dummy --obs-pool 4: the policy sees 23 x 25 x 25; SB3Policy pools the env's full image."""
    run = tmp_path / "sb3"
    args = [*SMALL, "--n-envs", "2", "--vec", "dummy", "--obs-pool", "4", "--timesteps", "16"]
    assert train_sb3.main([*args, "--out", str(run)]) == 0
    policy = SB3Policy.load(run)
    cfg = policy.config
    assert cfg["n_envs"] == 2 and cfg["vec"] == "dummy" and cfg["obs_pool"] == 4 and cfg["timesteps_done"] >= 16
    assert cfg["env_steps_per_s"] > 0
    assert policy.policy.observation_space.shape == (23, 25, 25)
    assert policy.predict(np.zeros((23, 100, 100), np.uint8)).shape == (2,)


@pytest.mark.parametrize("vec", ["dummy", "workers"])
def test_residual_trains_on_batched_envs(tmp_path, vec):
    """--action residual --n-envs 2: it plans on the batch observation (eval.sb3_actions.BatchedResidual),
    in this process or, with --vec workers, in each of 2 workers on its own envs."""
    run = tmp_path / "sb3"
    assert train_sb3.main([*SMALL, "--action", "residual", "--n-envs", "2", "--vec", vec, "--out", str(run)]) == 0
    policy = SB3Policy.load(run)
    cfg = policy.config
    assert cfg["action"] == "residual" and cfg["n_envs"] == 2 and cfg["timesteps_done"] >= 8
    assert cfg["vec"] == vec and cfg["workers"] is None
    # The planner it adjusts is recorded, so the harness rebuilds that one whatever the defaults become.
    assert cfg["planner_scoring"] == ScoringConfig().scalars() and policy.planner_scoring == ScoringConfig()


def test_a_policy_that_records_no_planner_scoring_gets_the_one_it_was_trained_on():
    legacy = SB3Policy(None, {"action": "residual"}).planner_scoring
    assert (legacy.occupancy_floor, legacy.occupancy_full) == (0.5, 0.9)
    recorded = SB3Policy(None, {"planner_scoring": {**ScoringConfig().scalars(), "occupancy_floor": 0.1}})
    assert recorded.planner_scoring == replace(ScoringConfig(), occupancy_floor=0.1)


def test_vec_and_pool_options_are_checked(tmp_path, capsys):
    for flag, value in (("--n-envs", "0"), ("--vec", "ray"), ("--obs-pool", "0")):
        with pytest.raises(SystemExit):
            train_sb3.main([*SMALL, "--out", str(tmp_path / "x"), f"{flag}={value}"])
        assert f"argument {flag}: " in capsys.readouterr().err


# 16-step episodes (3.2 s at 5 Hz) and 16-step rollouts: every save falls on an episode boundary.
RUN = ["--agents", "5", "--n-steps", "16", "--batch-size", "8", "--n-epochs", "2", "--duration", "3.2"]
RUN += ["--policy-frequency", "5"]
RUN += ["--cnn-channels", "8,8,8,8", "--features-dim", "8", "--save-every", "16", "--no-progress"]


def test_a_resumed_run_ends_exactly_where_an_uninterrupted_one_does(tmp_path):
    from stopnet.checkpoint import load_tensors

    a, b = tmp_path / "a", tmp_path / "b"
    assert train_sb3.main([*RUN, "--timesteps", "64", "--eval-episodes", "0", "--out", str(a)]) == 0
    assert train_sb3.main([*RUN, "--timesteps", "32", "--eval-episodes", "0", "--out", str(b)]) == 0
    assert train_sb3.main(["--out", str(b), "--resume", "--timesteps", "64", "--eval-episodes", "0"]) == 0
    wa, _ = load_tensors(a / "policy.safetensors", "stopnet-sb3-policy-v1")
    wb, header = load_tensors(b / "policy.safetensors", "stopnet-sb3-policy-v1")
    assert header["train"]["timesteps_done"] == 64 and sorted(wa) == sorted(wb)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)  # the same weights, bit for bit
    ca, _ = load_tensors(a / "checkpoint.safetensors", "stopnet-sb3-run-v1")
    cb, run = load_tensors(b / "checkpoint.safetensors", "stopnet-sb3-run-v1")
    assert all(torch.equal(ca[k], cb[k]) for k in ca if k.startswith("optim/"))  # and the same Adam state
    assert run["counters"]["num_timesteps"] == 64 and run["env_episodes"] == [4]
    assert run["args"]["planner_scoring"] == ScoringConfig().scalars()  # a resume plans as the run began
    doc = json.loads((b / "train.json").read_text())
    assert [(s["timesteps_from"], s["timesteps_to"]) for s in doc["sessions"]] == [(0, 32), (32, 64)]
    assert doc["sessions"][1]["command"].endswith("--resume --timesteps 64 --eval-episodes 0")
    assert doc["training_episodes"] == 4 and doc["timesteps"] == 64 and doc["env_steps_per_s"] > 0
    assert doc["suite"] == "hard" and doc["action"] == "continuous" and doc["observation"] == "predicted_occupancy"
    ep = cb["monitor/episodes"].numpy()
    assert ep.shape == (4, 5) and (ep[:, 2] == 16).all() and (ep[:, 0] == [16, 32, 48, 64]).all()
    assert (b / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    assert not list(b.glob("*.zip")) and not list(b.glob("*.pkl"))  # no pickle anywhere


def test_a_run_folder_is_never_replaced_silently(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="already holds files; --resume continues"):
        train_sb3.main([*SMALL, "--out", str(run)])
    with pytest.raises(CheckpointError, match="holds no resumable run"):
        train_sb3.main([*SMALL, "--out", str(run), "--resume"])
    with pytest.raises(ConfigError, match="--resume .* or --overwrite .*, not both"):
        train_sb3.main([*SMALL, "--out", str(run), "--resume", "--overwrite"])
    assert train_sb3.main([*SMALL, "--out", str(run), "--overwrite", "--eval-episodes", "0"]) == 0
    assert (run / "notes.txt").read_text() == "mine"  # --overwrite removes only the run's own files
    with pytest.raises(ConfigError, match=r"trained with --agents 5 \(given 7\)"):
        train_sb3.main(["--out", str(run), "--resume", "--agents", "7"])
    assert train_sb3.main(["--out", str(run), "--resume", "--agents", "5", "--eval-episodes", "0"]) == 0  # same: fine


def test_sigterm_mid_run_with_subprocess_envs_saves_a_resumable_run(tmp_path):
    """SIGTERM once stops after the env step in flight and saves; it once crashed the save (TypeError:
    SubprocVecEnv replies left in the pipes were read as the envs' episode counters)."""
    import signal
    import subprocess
    import sys
    import time

    from stopnet.checkpoint import load_tensors

    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "eval.train_sb3", *RUN, "--agents", "100", "--n-envs", "2", "--vec", "subproc"]
    cmd += ["--timesteps", "100000"]  # 100 agents: the main process spends most of its time waiting on env steps
    proc = subprocess.Popen([*cmd, "--eval-episodes", "0", "--out", str(run)], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not (run / "checkpoint.json").exists():  # the first periodic save: training is under way
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else "slow"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "stopping after this env step" in err and "Traceback" not in err
    _, header = load_tensors(run / "checkpoint.safetensors", "stopnet-sb3-run-v1")
    done = header["counters"]["num_timesteps"]
    assert done >= 32 and done % 32 == 0  # rewound to the start of the rollout it stopped in (16 steps x 2 envs)
    assert header["sessions"][-1]["interrupted"] is True and len(header["env_episodes"]) == 2
    assert json.loads((run / "policy.json").read_text())["train"]["timesteps_done"] == done
