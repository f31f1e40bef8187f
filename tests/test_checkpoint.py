"""Checkpoints: round trip, an interrupted save, and clear errors for truncated, foreign and mismatched files."""

from __future__ import annotations

import hashlib
import json

import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from tiny_stopnet import make_scene, tiny_config

from stopnet import checkpoint
from stopnet.batch import collate_scenes
from stopnet.checkpoint import load_checkpoint, load_model, save_checkpoint
from stopnet.errors import CheckpointError
from stopnet.model.registry import build_model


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


def test_checkpoint_without_embedded_header(saved):
    """Checkpoints saved before the header was embedded load from the JSON, checked by SHA-256."""
    path = saved[0]
    blob = st_save(st_load(path.read_bytes()))  # the same tensors, no metadata
    path.write_bytes(blob)
    header = json.loads(path.with_suffix(".json").read_text())
    header["weights_sha256"] = hashlib.sha256(blob).hexdigest()
    path.with_suffix(".json").write_text(json.dumps(header))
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
