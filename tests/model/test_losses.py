"""Losses: exact values on hand-built outputs."""

from __future__ import annotations

import math

import pytest
import torch
from tiny_stopnet import make_scene, tiny_config

from stopnet.batch import collate_scenes
from stopnet.errors import ConfigError
from stopnet.model.frames import agent_pose, from_agent_frame
from stopnet.model.losses import compute_losses, occupancy_loss, occupancy_losses, trajectory_agents
from stopnet.model.output import ModelOutput


def _perfect_output(batch, K, winner=1):
    """Every mode equals the ground truth; mode ``winner`` has a large logit."""
    B, A, T, _ = batch.agent_future.shape
    traj = batch.agent_future[..., :2][:, :, None].expand(B, A, K, T, 2).clone()
    logits = torch.full((B, A, K), -30.0)
    logits[..., winner] = 30.0
    return ModelOutput(anchor_logits=logits, trajectories=traj, log_std=torch.zeros(B, A, K, T, 2))


def test_perfect_prediction_has_zero_regression_and_anchor_loss():
    cfg = tiny_config(variant="T")
    scenes = [make_scene(0), make_scene(1)]
    batch = collate_scenes(scenes, min_agents=9)
    K, T = cfg.num_anchors, cfg.data.future_steps
    # Anchors: the first agent's future (agent frame) in slot 1, far-away lines elsewhere.
    origin, heading = agent_pose(batch.agent_history)
    anchors = torch.stack([torch.full((T, 2), 100.0 * (k + 1)) for k in range(K)])
    out = _perfect_output(batch, K, winner=1)
    # Make slot 1 the closest anchor of every agent: anchors[1] = a zero-length trajectory ... assign via gt
    anchors[1] = 0.0
    losses = compute_losses(out, batch, cfg, anchors)
    assert float(losses["regression"]) == 0.0
    assert float(losses["ade"]) == 0.0
    assert float(losses["anchor"]) < 1e-12
    assert set(losses) == {"anchor", "regression", "ade", "total"}
    assert from_agent_frame(anchors[None, None].expand(2, 9, K, T, 2), origin, heading).shape == (2, 9, K, T, 2)


def test_regression_loss_value_and_agent_selection():
    cfg = tiny_config(variant="T")
    batch = collate_scenes([make_scene(2, num_agents=5)], min_agents=8)
    K, T = cfg.num_anchors, cfg.data.future_steps
    out = _perfect_output(batch, K, winner=0)
    out.trajectories = out.trajectories + torch.tensor([0.3, 0.4])  # 0.5 m off at every step
    anchors = torch.zeros(K, T, 2)
    anchors[1:] = 1000.0  # anchor 0 is the assigned one for everybody
    losses = compute_losses(out, batch, cfg, anchors)
    assert trajectory_agents(batch, cfg).sum() == 5  # padding excluded
    assert float(losses["regression"]) == pytest.approx(T * 0.25, rel=1e-5)
    assert float(losses["ade"]) == pytest.approx(0.5, rel=1e-5)
    assert float(losses["total"]) == pytest.approx(
        cfg.lambda_s * float(losses["anchor"]) + cfg.lambda_r * T * 0.25, rel=1e-5
    )


def test_nll_option():
    cfg = tiny_config(variant="T", regression_loss="nll")
    batch = collate_scenes([make_scene(3, num_agents=4)])
    K, T = cfg.num_anchors, cfg.data.future_steps
    out = _perfect_output(batch, K, winner=0)
    losses = compute_losses(out, batch, cfg, torch.zeros(K, T, 2))
    assert float(losses["regression"]) == pytest.approx(T * math.log(2 * math.pi), rel=1e-5)  # log std 0, zero error


def test_occupancy_loss_sums_classes_and_steps():
    logits = torch.zeros(2, 3, 4, 5, 5)
    target = torch.zeros(2, 3, 4, 5, 5)
    assert float(occupancy_loss(logits, target)) == pytest.approx(3 * 4 * math.log(2))


def test_to_variant_has_all_terms_and_consistency_reacts_to_trajectories():
    cfg = tiny_config(variant="TO")
    batch = collate_scenes([make_scene(4)])
    K, T, S = cfg.num_anchors, cfg.data.future_steps, cfg.data.occupancy_size
    out = _perfect_output(batch, K)
    out.occupancy_logits = torch.randn(1, 2, T, S, S, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    out.trajectories.requires_grad_(True)
    losses = compute_losses(out, batch, cfg, torch.zeros(K, T, 2))
    assert set(losses) == {"occupancy", "anchor", "regression", "ade", "consistency", "total"}
    losses["consistency"].backward()
    assert out.trajectories.grad.abs().sum() > 0
    assert out.occupancy_logits.grad.abs().sum() > 0


def test_occupancy_losses_match_torch_bce_and_weight_each_class():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 2, 3, 6, 6, generator=g) * 4
    a = (torch.rand(2, 2, 3, 6, 6, generator=g) < 0.2).float()
    b = torch.rand(2, 2, 3, 6, 6, generator=g)  # a soft target (the consistency rendering)
    ref = [torch.nn.functional.binary_cross_entropy_with_logits(logits, t, reduction="none") for t in (a, b)]
    got = occupancy_losses(logits, [a, b])
    for r, v in zip(ref, got):
        torch.testing.assert_close(v, r.sum(dim=(1, 2)).mean(), rtol=1e-5, atol=1e-6)
    # Class weights scale each class's share: weight (1, 0) keeps class 0 only, (1, 3) triples class 1's.
    per_class = [r.sum(dim=(2,)).mean(dim=(0, 2, 3)) for r in ref[:1]][0]  # [C], mean over B and cells
    torch.testing.assert_close(occupancy_loss(logits, a, (1.0, 0.0)), per_class[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(
        occupancy_loss(logits, a, (1.0, 3.0)), per_class[0] + 3 * per_class[1], rtol=1e-5, atol=1e-6
    )


def test_occupancy_class_weights_are_checked_against_the_classes():
    with pytest.raises(ConfigError, match="one weight per occupancy class"):
        tiny_config(occupancy_class_weights=(1.0, 2.0, 3.0))
    with pytest.raises(ConfigError, match="occupancy_class_weights"):
        tiny_config(occupancy_class_weights=(1.0, -2.0))
    cfg = tiny_config(occupancy_class_weights=(1.0, 4.0))
    assert type(cfg).from_dict(cfg.to_dict()) == cfg  # lists in JSON come back as the tuple
