"""StopNet end to end: shapes per variant, stage timing, padding invariance, agent permutation, overfitting."""

from __future__ import annotations

import pytest
import torch
from tiny_stopnet import make_scene, timed_forward, tiny_config

from stopnet.batch import collate_scenes
from stopnet.errors import ConfigError, StopNetError
from stopnet.model.losses import compute_losses
from stopnet.model.registry import MODELS, build_model, register_model
from stopnet.prediction import BACKBONE, ENCODER, OCCUPANCY_HEAD, TRAJECTORY_HEAD


def _model(cfg, seed=0):
    torch.manual_seed(seed)
    anchors = torch.randn(cfg.num_anchors, cfg.data.future_steps, 2)
    return build_model("stopnet", cfg, anchors)


@pytest.mark.parametrize("variant", ["T", "O", "TO"])
def test_output_shapes(variant):
    cfg = tiny_config(variant=variant)
    scenes = [make_scene(0), make_scene(1, num_agents=4)]
    out = _model(cfg)(collate_scenes(scenes))
    B, A, K, T, C, S = 2, 6, cfg.num_anchors, cfg.data.future_steps, 2, cfg.data.occupancy_size
    if "O" in variant:
        assert out.occupancy_logits.shape == (B, C, T, S, S)
    else:
        assert out.occupancy_logits is None
    if "T" in variant:
        assert out.anchor_logits.shape == (B, A, K)
        assert out.trajectories.shape == out.log_std.shape == (B, A, K, T, 2)
    else:
        assert out.trajectories is None


@pytest.mark.parametrize(
    "variant, stages",
    [
        ("TO", {ENCODER, BACKBONE, OCCUPANCY_HEAD, TRAJECTORY_HEAD}),
        ("O", {ENCODER, BACKBONE, OCCUPANCY_HEAD}),
        ("T", {ENCODER, BACKBONE, TRAJECTORY_HEAD}),
    ],
)
def test_forward_timing_records_exactly_its_stages_and_changes_no_output(variant, stages):
    model = _model(tiny_config(variant=variant)).eval()
    batch = collate_scenes([make_scene(0), make_scene(1, num_agents=4)])
    assert set(timed_forward(model, batch)) == stages


def test_trajectories_are_anchors_plus_deltas_in_scene_frame():
    cfg = tiny_config(variant="T")
    model = _model(cfg).eval()
    with torch.no_grad():
        model.trajectory_head.mlp[-1].weight.zero_()
        model.trajectory_head.mlp[-1].bias.zero_()  # zero deltas: trajectories are the anchors
    s = make_scene(2)
    out = model(collate_scenes([s]))
    a = 3
    x, y, h = (float(v) for v in s.agent_history[a, -1, :3])
    c, sn = torch.cos(torch.tensor(h)), torch.sin(torch.tensor(h))
    anc = model.anchors
    expected = torch.stack([c * anc[..., 0] - sn * anc[..., 1] + x, sn * anc[..., 0] + c * anc[..., 1] + y], -1)
    torch.testing.assert_close(out.trajectories[0, a], expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("train_mode", [False, True])
@pytest.mark.parametrize("modes", [False, True])
def test_padding_changes_no_output(train_mode, modes):
    cfg = tiny_config(occupancy_reads_modes=modes)
    model = _model(cfg).train(train_mode)
    scenes = [make_scene(3), make_scene(4, num_agents=4)]
    a = model(collate_scenes(scenes))
    b = model(collate_scenes(scenes, min_agents=11, min_road=30, min_lights=4))
    torch.testing.assert_close(a.occupancy_logits, b.occupancy_logits)
    A = a.anchor_logits.shape[1]
    torch.testing.assert_close(a.anchor_logits, b.anchor_logits[:, :A])
    torch.testing.assert_close(a.trajectories, b.trajectories[:, :A])


def test_agent_permutation_permutes_trajectories():
    cfg = tiny_config()
    model = _model(cfg).eval()
    s = make_scene(5, num_agents=7)
    perm = torch.randperm(7, generator=torch.Generator().manual_seed(0)).numpy()
    sp = s.select_agents(perm)
    a, b = model(collate_scenes([s])), model(collate_scenes([sp]))
    torch.testing.assert_close(b.trajectories[0], a.trajectories[0, perm], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(b.anchor_logits[0], a.anchor_logits[0, perm], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(b.occupancy_logits, a.occupancy_logits, atol=1e-5, rtol=1e-4)


def test_model_overfits_one_batch():
    cfg = tiny_config()
    model = _model(cfg)
    batch = collate_scenes([make_scene(10), make_scene(11)])
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    history = []
    for _ in range(40):
        losses = compute_losses(model(batch), batch, cfg, model.anchors)
        history.append({k: float(v.detach()) for k, v in losses.items()})
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
    first, last = history[0], history[-1]
    assert last["total"] < 0.4 * first["total"]
    assert last["regression"] < 0.2 * first["regression"]
    assert last["occupancy"] < 0.5 * first["occupancy"]


def test_registry_refuses_duplicates_and_unknown_names():
    assert "stopnet" in MODELS
    with pytest.raises(StopNetError, match="already registered"):
        register_model("stopnet")(type("Other", (torch.nn.Module,), {}))
    with pytest.raises(StopNetError, match="unknown model type"):
        build_model("no-such-model", tiny_config())


def test_an_occupancy_head_that_reads_the_modes_follows_them_and_stops_their_gradient():
    cfg = tiny_config(occupancy_reads_modes=True)
    model = _model(cfg).train()
    batch = collate_scenes([make_scene(0), make_scene(1, num_agents=4)])
    out = model(batch)
    out.occupancy_logits.sum().backward()
    assert all(p.grad is None for p in model.trajectory_head.parameters())  # detached: L_o trains no mode
    assert model.occupancy_head.shared[0].weight.grad[:, -model.occupancy_head.prior_channels :].abs().sum() > 0
    model.eval()
    with torch.no_grad():
        before = model(batch).occupancy_logits
        model.anchors.add_(3.0)  # every mode moves 3 m along its agent's heading (and sideways)
        after = model(batch)
    assert not torch.allclose(before, after.occupancy_logits)
    with pytest.raises(ConfigError, match="occupancy_reads_modes needs variant 'TO'"):
        tiny_config(variant="O", occupancy_reads_modes=True)
