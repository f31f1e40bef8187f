"""Checkpoints: round trip, and clear errors for truncated, foreign and mismatched files."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import make_scene, tiny_config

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


def test_foreign_files(saved, tmp_path):
    path = saved[0]
    path.with_suffix(".json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(CheckpointError, match="not a stopnet-checkpoint-v1"):
        load_checkpoint(path)
    path.with_suffix(".json").write_bytes(b"\x00\x01garbage")
    with pytest.raises(CheckpointError):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.safetensors")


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
