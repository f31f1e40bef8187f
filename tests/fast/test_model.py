"""InferenceStopNet equals the reference model: up to rounding in float32, within the stated tolerance in
bf16, with the kernels and with the reference fallback (stopnet.fast.model)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from stopnet.batch import collate_scenes
from stopnet.fast import (
    OCCUPANCY_TOLERANCE,
    PROBABILITY_TOLERANCE,
    TRAJECTORY_TOLERANCE_M,
    fold_batchnorm,
    numba_runtime,
    optimize_for_inference,
    tune_malloc,
)
from stopnet.prediction import BACKBONE, ENCODER, NETWORK_STAGES, TRAJECTORY_HEAD

STRICT = (1e-5, 1e-3, 1e-5)  # float32: occupancy probabilities, trajectories [m], mode probabilities
STATED = (OCCUPANCY_TOLERANCE, TRAJECTORY_TOLERANCE_M, PROBABILITY_TOLERANCE)  # bf16


def _batch(scene_maker, cfg, agents, seed):
    return collate_scenes([scene_maker(agents, cfg.data, seed=seed)], min_agents=agents + 3)


def _compare(out, ref, batch, tolerances):
    occ_tol, traj_tol, prob_tol = tolerances
    valid = batch.agent_history_valid[..., -1] & batch.agent_mask
    if ref.occupancy_logits is not None:
        assert out.occupancy_logits.dtype == torch.float32
        d = (torch.sigmoid(out.occupancy_logits) - torch.sigmoid(ref.occupancy_logits)).abs().max().item()
        assert d <= occ_tol, f"occupancy probabilities differ by {d}"
    if ref.trajectories is not None:
        d = (out.trajectories - ref.trajectories).norm(dim=-1)[valid].max().item()
        assert d <= traj_tol, f"trajectories differ by {d} m"
        d = (out.anchor_logits.softmax(-1) - ref.anchor_logits.softmax(-1))[valid].abs().max().item()
        assert d <= prob_tol, f"mode probabilities differ by {d}"


def test_fold_batchnorm_keeps_function():
    torch.manual_seed(0)
    net = nn.Sequential(
        nn.Conv2d(3, 8, 3, padding=1, bias=False), nn.BatchNorm2d(8), nn.ReLU(), nn.Conv2d(8, 4, 1), nn.BatchNorm2d(4)
    )
    for m in net:
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
    net.eval()
    x = torch.randn(2, 3, 9, 9)
    want = net(x)
    fold_batchnorm(net)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in net.modules())
    torch.testing.assert_close(net(x), want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "name,preset", [("stopnet", "paper"), ("stopnet", "small"), ("stopnet", "tiny"), ("raster", "tiny")]
)
def test_fast_model_fp32_equals_reference(scene_maker, model_maker, name, preset):
    model = model_maker(name, preset, 7)
    batch = _batch(scene_maker, model.cfg, 30, 8)
    with torch.no_grad():
        ref = model(batch)
    _compare(optimize_for_inference(model, dtype=None)(batch), ref, batch, STRICT)


@pytest.mark.parametrize("name,preset", [("stopnet", "paper"), ("stopnet", "small"), ("raster", "tiny")])
def test_fast_model_bf16_within_tolerance(scene_maker, model_maker, name, preset):
    model = model_maker(name, preset, 9)
    batch = _batch(scene_maker, model.cfg, 30, 10)
    with torch.no_grad():
        ref = model(batch)
    out = optimize_for_inference(model, dtype=torch.bfloat16, channels_last=True)(batch)
    _compare(out, ref, batch, STATED)
    assert not torch.equal(out.occupancy_logits, ref.occupancy_logits)  # bf16 really changes the numbers


@pytest.mark.parametrize("dtype,tolerances", [(None, STRICT), (torch.bfloat16, STATED)])
@pytest.mark.parametrize("kernels", [True, False])
def test_an_occupancy_head_that_reads_the_modes(scene_maker, model_maker, monkeypatch, dtype, tolerances, kernels):
    """The head's prior conv (random weights here) on the fast path, with the kernels and without."""
    if not kernels:
        monkeypatch.setattr(numba_runtime, "_KERNELS", False)
    model = model_maker("stopnet", "tiny", 17, occupancy_reads_modes=True)
    assert model.occupancy_head.shared[0].weight[:, -model.occupancy_head.prior_channels :].abs().sum() > 0
    batch = _batch(scene_maker, model.cfg, 30, 18)
    with torch.no_grad():
        ref = model(batch)
    _compare(optimize_for_inference(model, dtype=dtype)(batch), ref, batch, tolerances)


@pytest.mark.parametrize("name", ["stopnet", "raster"])
@pytest.mark.parametrize("dtype,tolerances", [(None, STRICT), (torch.bfloat16, STATED)])
def test_reference_fallback_equals_reference(scene_maker, model_maker, no_kernels, name, dtype, tolerances):
    """Where the kernels cannot run, every stage runs the reference code on the folded (bf16) weights."""
    model = model_maker(name, "tiny", 13)
    batch = _batch(scene_maker, model.cfg, 20, 14)
    with torch.no_grad():
        ref = model(batch)
    _compare(optimize_for_inference(model, dtype=dtype)(batch), ref, batch, tolerances)


def test_without_channels_last_the_backbone_and_occupancy_head_run_the_reference(scene_maker, model_maker):
    model = model_maker("stopnet", "tiny", 15)
    batch = _batch(scene_maker, model.cfg, 20, 16)
    with torch.no_grad():
        ref = model(batch)
    fast = optimize_for_inference(model, dtype=None, channels_last=False)
    assert fast.backbone.reference_only and fast.occupancy_head.reference_only
    _compare(fast(batch), ref, batch, STRICT)


def test_forward_records_the_network_stages(scene_maker, model_maker):
    model = model_maker("stopnet", "tiny", 17)
    batch = _batch(scene_maker, model.cfg, 10, 18)
    timing: dict[str, float] = {}
    optimize_for_inference(model)(batch, timing=timing)
    assert set(timing) == set(NETWORK_STAGES) and all(v > 0 for v in timing.values())
    trajectories_only = model_maker("stopnet", "tiny", 17, variant="T")
    timing = {}
    optimize_for_inference(trajectories_only)(batch, timing)
    assert set(timing) == {ENCODER, BACKBONE, TRAJECTORY_HEAD}


def test_original_model_untouched_and_malloc(model_maker):
    model = model_maker("stopnet", "tiny", 11)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    optimize_for_inference(model)
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    assert tune_malloc() in (True, False)


def test_fast_path_padding_invariant(scene_maker, model_maker):
    model = model_maker("stopnet", "tiny", 12)
    fast = optimize_for_inference(model)
    scene = scene_maker(8, model.cfg.data, seed=13)
    a = fast(collate_scenes([scene]))
    b = fast(collate_scenes([scene], min_agents=15, min_road=scene.road_points.shape[0] + 4, min_lights=4))
    np.testing.assert_allclose(b.occupancy_logits.numpy(), a.occupancy_logits.numpy(), atol=1e-5)
    np.testing.assert_allclose(b.trajectories[:, :8].numpy(), a.trajectories.numpy(), atol=1e-4)


@pytest.mark.slow
def test_compiled_backbone_and_occupancy_head_equal_eager(scene_maker, model_maker):
    """compile=True traces the backbone and the occupancy head (their reference code; the numba kernels
    stay outside) and gives the same outputs up to bf16 rounding."""
    model = model_maker("stopnet", "tiny", 5)
    batch = collate_scenes([scene_maker(30, model.cfg.data, seed=5)])
    eager, compiled = optimize_for_inference(model), optimize_for_inference(model, compile=True)
    with torch.inference_mode():
        want, got = eager(batch), compiled(batch)
    torch.testing.assert_close(got.occupancy_logits, want.occupancy_logits, atol=0.05, rtol=0.02)
    torch.testing.assert_close(got.trajectories, want.trajectories, atol=TRAJECTORY_TOLERANCE_M, rtol=0)
