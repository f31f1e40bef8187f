"""Checkpoints: round trip, an interrupted save, and clear errors for truncated, foreign and mismatched files."""

from __future__ import annotations

import copy
import hashlib
import json
import shutil

import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from tiny_stopnet import make_scene, tiny_config

from stopnet import checkpoint
from stopnet.batch import collate_scenes
from stopnet.checkpoint import load_checkpoint, load_model, read_header, save_checkpoint
from stopnet.errors import CheckpointError
from stopnet.model.registry import build_model
from stopnet.predictors.stopnet_model import MODELS_DIR


@pytest.fixture
def saved(tmp_path):
    cfg = tiny_config()
    torch.manual_seed(0)
    model = build_model("stopnet", cfg, torch.randn(cfg.num_anchors, cfg.data.future_steps, 2)).eval()
    path = tmp_path / "m.safetensors"
    opt = torch.optim.Adam(model.parameters())
    batch = collate_scenes([make_scene(0)])
    from stopnet.model.losses import compute_losses

    model.train()
    compute_losses(model(batch), batch, cfg, model.anchors)["total"].backward()
    opt.step()
    model.eval()
    save_checkpoint(path, model, cfg, model.anchors, {"note": "test"}, optimizer=opt, train_state={"step": 1})
    return path, model, cfg, opt


def test_round_trip(saved):
    path, model, cfg, opt = saved
    loaded, ckpt = load_model(path)
    assert ckpt.config == cfg and ckpt.meta["note"] == "test" and ckpt.train_state["step"] == 1
    torch.testing.assert_close(ckpt.anchors, model.anchors)
    batch = collate_scenes([make_scene(1)])
    a, b = model(batch), loaded(batch)
    torch.testing.assert_close(a.trajectories, b.trajectories)
    torch.testing.assert_close(a.occupancy_logits, b.occupancy_logits)
    opt2 = torch.optim.Adam(loaded.parameters())
    opt2.load_state_dict(ckpt.optimizer_state)
    s1, s2 = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert s1.keys() == s2.keys()
    for k in s1:
        for name in ("exp_avg", "exp_avg_sq", "step"):
            torch.testing.assert_close(s1[k][name], s2[k][name])


def test_truncated_weights(saved):
    path = saved[0]
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(path)


def test_foreign_files(tmp_path):
    foreign = tmp_path / "foreign.safetensors"
    foreign.write_bytes(st_save({"w": torch.zeros(2)}, metadata={"stopnet": json.dumps({"format": "other"})}))
    with pytest.raises(CheckpointError, match="not a stopnet-checkpoint-v1"):
        load_checkpoint(foreign)
    foreign.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00garbage!")
    with pytest.raises(CheckpointError, match="cannot read safetensors weights"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.safetensors")


def test_weights_file_is_the_commit_point(saved, monkeypatch, caplog):
    """A kill after the weights' rename but before the JSON copy's leaves a loadable new checkpoint."""
    path, model, cfg, opt = saved
    with torch.no_grad():
        next(model.parameters()).add_(1.0)

    def killed(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "atomic_write_text", killed)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, model, cfg, model.anchors, {"note": "second"}, optimizer=opt, train_state={"step": 2})
    with caplog.at_level("WARNING"):
        ckpt = load_checkpoint(path)
    assert ckpt.meta["note"] == "second" and ckpt.train_state["step"] == 2 and "stale" in caplog.text
    key = next(iter(model.state_dict()))
    torch.testing.assert_close(ckpt.state_dict[key], model.state_dict()[key])
    path.with_suffix(".json").write_bytes(b"\x00\x01garbage")  # the copy is only a copy
    assert load_checkpoint(path).meta["note"] == "second"


def _legacy(path):
    """Turn the checkpoint at ``path`` into one saved before headers were embedded (JSON + SHA-256 only)."""
    blob = st_save(st_load(path.read_bytes()))  # the same tensors, no metadata
    path.write_bytes(blob)
    header = json.loads(path.with_suffix(".json").read_text())
    header["weights_sha256"] = hashlib.sha256(blob).hexdigest()
    path.with_suffix(".json").write_text(json.dumps(header))
    return blob


def test_checkpoint_without_embedded_header(saved):
    """Checkpoints saved before the header was embedded load from the JSON, checked by SHA-256."""
    path = saved[0]
    blob = _legacy(path)
    assert load_checkpoint(path).meta["note"] == "test"
    path.write_bytes(st_save({**st_load(blob), "extra": torch.zeros(1)}))
    with pytest.raises(CheckpointError, match="weights do not match"):
        load_checkpoint(path)
    path.with_suffix(".json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(CheckpointError, match="not a stopnet-checkpoint-v1"):
        load_checkpoint(path)


def test_mismatched_config(saved):
    path, _, cfg, _ = saved
    with pytest.raises(CheckpointError, match="different config"):
        load_checkpoint(path, expected_config=cfg.replace(pillar_channels=16))


def test_weights_of_another_config(saved, tmp_path):
    path, model, cfg, _ = saved
    other = tmp_path / "other.safetensors"
    # Claim a wider encoder than the stored weights have: caught when the weights are loaded.
    save_checkpoint(other, model, cfg.replace(pillar_channels=16), model.anchors, {})
    with pytest.raises(CheckpointError, match="do not fit"):
        load_model(other)


def _edit_json(path, edit):
    doc = json.loads(path.with_suffix(".json").read_text())
    edit(doc)
    path.with_suffix(".json").write_text(json.dumps(doc, indent=1))


def test_an_edited_json_copy_is_an_error_naming_the_file_and_field(saved, caplog):
    path = saved[0]
    _edit_json(path, lambda d: d["config"]["data"].update(occupancy_size=40))
    with pytest.raises(
        CheckpointError,
        match=r"m\.json: differs from the header embedded in m\.safetensors .*config\.data\.occupancy_size: 20 \(weights\) vs 40 \(json\)",
    ):
        load_checkpoint(path)
    _edit_json(path, lambda d: d["config"]["data"].update(occupancy_size=20))
    _edit_json(path, lambda d: d["anchors"][0][0].__setitem__(0, 9.0))
    with pytest.raises(CheckpointError, match=r"anchors\[0\]\[0\]\[0\]"):
        read_header(path)
    path.with_suffix(".json").unlink()  # the copy is only a copy: without it, the embedded header
    with caplog.at_level("WARNING"):
        assert load_checkpoint(path).config == saved[2]
    assert caplog.text == ""  # a weights file copied alone is a whole checkpoint
    path.with_suffix(".json").write_text('{"format": "stopnet-checkpoint-v1"}')  # a stale copy (kill mid-save)
    with caplog.at_level("WARNING"):
        assert load_checkpoint(path).config == saved[2]
    assert "m.json is stale" in caplog.text


def test_bundled_models_cover_their_config(tmp_path, caplog):
    """An edited occupancy_size in a copy of the bundled crowd model once loaded and silently dropped
    pedestrian AUC 0.38 -> 0.14: the weights file now carries the header, so the edit is an error."""
    for name in ("crowd", "eth_ucy"):
        src = MODELS_DIR / f"{name}.safetensors"
        dst = tmp_path / f"{name}.safetensors"
        shutil.copy(src, dst)
        shutil.copy(src.with_suffix(".json"), dst.with_suffix(".json"))
        caplog.clear()
        with caplog.at_level("WARNING"):
            cfg = load_checkpoint(dst).config
        assert caplog.text == ""  # neither legacy nor stale
        size = cfg.data.occupancy_size
        _edit_json(dst, lambda d, size=size: d["config"]["data"].update(occupancy_size=2 * size))
        with pytest.raises(
            CheckpointError, match=rf"{name}\.json: differs .*occupancy_size: {size} \(weights\) vs {2 * size}"
        ):
            load_checkpoint(dst)
        dst.with_suffix(".json").unlink()
        assert load_checkpoint(dst).config == cfg


def test_legacy_checkpoints_warn_and_migrate_with_their_tensors_unchanged(saved, caplog, capsys):
    path, model, cfg, _ = saved
    blob = _legacy(path)
    with caplog.at_level("WARNING"):
        before = load_checkpoint(path)
    assert "saved before checkpoints embedded their header" in caplog.text
    assert f"python -m stopnet.checkpoint migrate {path}" in caplog.text
    assert checkpoint.main(["migrate", str(path)]) == 0
    assert "migrated" in capsys.readouterr().out
    assert checkpoint._tensor_bytes(path.read_bytes()) == checkpoint._tensor_bytes(blob)
    caplog.clear()
    with caplog.at_level("WARNING"):
        after = load_checkpoint(path)
    assert caplog.text == "" and after.config == before.config == cfg and after.meta == before.meta
    for k, v in before.state_dict.items():
        assert torch.equal(v, after.state_dict[k])
    assert checkpoint.migrate_checkpoint(path) is False  # already current
    _edit_json(path, lambda d: d["config"].update(num_anchors=8))
    with pytest.raises(CheckpointError, match="num_anchors: 4 \\(weights\\) vs 8"):
        load_checkpoint(path)


def _with_header(path, edit, original=None):
    """Re-save ``path`` with its embedded header (or ``original``) edited by ``edit(header) -> header``; no JSON copy."""
    tensors = st_load(path.read_bytes())
    header = copy.deepcopy(original or read_header(path))
    path.write_bytes(st_save(tensors, metadata={"stopnet": json.dumps(edit(header))}))
    path.with_suffix(".json").unlink(missing_ok=True)


DEEP = '{"a":' * 200_000 + "1" + "}" * 200_000


def test_deeply_nested_headers_are_checkpoint_errors(saved, caplog):
    path = saved[0]
    _legacy(path)
    path.with_suffix(".json").write_text(DEEP)  # a RecursionError before
    with pytest.raises(CheckpointError, match="m.json: checkpoint header JSON nested too deeply"):
        load_checkpoint(path)
    path.with_suffix(".json").write_text("[" * 100 + "]" * 100)  # parses, but deeper than any header
    with pytest.raises(CheckpointError, match="nested deeper than 64 levels"):
        load_checkpoint(path)
    path.write_bytes(st_save({"w": torch.zeros(1)}, metadata={"stopnet": DEEP}))
    with pytest.raises(CheckpointError, match="m.safetensors: checkpoint header JSON nested too deeply"):
        load_checkpoint(path)


@pytest.mark.parametrize(
    "where, key, value, message",
    [
        (
            "data",
            "occupancy_size",
            1e9,
            r"DataConfig\.occupancy_size must be an integer in \[1, 4096\], got 1000000000\.0",
        ),
        ("data", "occupancy_size", 10**9, "DataConfig.occupancy_size must be an integer"),
        ("data", "num_pillars", True, "DataConfig.num_pillars must be an integer"),
        ("data", "fov_m", float("nan"), "DataConfig.fov_m must be a finite number"),
        ("data", "future_times", list(range(1, 5000)), "DataConfig.future_times must be a tuple of 1 to 1000"),
        ("data", "occupancy_classes", [[0, 7]], "not a tuple of AgentType ids"),
        ("data", "history_steps", "11", "DataConfig.history_steps must be an integer"),
        ("model", "pillar_channels", 10**7, "ModelConfig.pillar_channels must be an integer in \\[1, 8192\\]"),
        ("model", "backbone_channels", "ab", "ModelConfig.backbone_channels must be an integer"),
        ("model", "backbone_blocks", [1, 10**6], "ModelConfig.backbone_blocks must be an integer"),
        ("model", "num_anchors", 0, "ModelConfig.num_anchors must be an integer"),
        ("model", "lambda_o", -1.0, "ModelConfig.lambda_o must be a finite number in \\[0, 1e\\+06\\]"),
        ("model", "data", [1, 2], "needs a dict with a 'data' dict"),
    ],
)
def test_configs_out_of_range_are_checkpoint_errors(saved, where, key, value, message):
    path = saved[0]

    def edit(header):
        (header["config"]["data"] if where == "data" else header["config"])[key] = value
        return header

    _with_header(path, edit)
    with pytest.raises(CheckpointError, match=rf"m\.safetensors: invalid model config \(.*{message}"):
        load_checkpoint(path)


def test_malformed_headers_are_checkpoint_errors(saved):
    path = saved[0]
    original = read_header(path)
    for edit, message in [
        (lambda h: {**h, "anchors": "xyz"}, "malformed checkpoint header"),
        (lambda h: {**h, "anchors": [[[float("nan")] * 2] * 3] * 4}, "anchors hold NaN"),
        (lambda h: {**h, "meta": [1]}, "meta and train_state must be JSON objects"),
        (lambda h: {**h, "config": None}, "invalid model config"),
    ]:
        _with_header(path, edit, original)
        with pytest.raises(CheckpointError, match=message):
            load_checkpoint(path)
