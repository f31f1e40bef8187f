"""The inference fast path equals the fp32 reference: exactly (up to rounding) without bf16, within the
stated tolerance with bf16 autocast + channels_last."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from stopnet.batch import collate_scenes
from stopnet.fast.inference import (
    OCCUPANCY_TOLERANCE,
    PROBABILITY_TOLERANCE,
    TRAJECTORY_TOLERANCE_M,
    FastBackbone,
    fold_batchnorm,
    interpolation_matrix,
    optimize_for_inference,
    tune_malloc,
)
from stopnet.model.backbone import ResNetBackbone
from stopnet.model.config import model_preset
from stopnet.model.points import build_points
from stopnet.model.registry import build_model


def _trained_like(name: str, preset: str, seed: int = 0, **overrides) -> nn.Module:
    """A random-weight model whose BatchNorms have non-trivial statistics, like a trained one."""
    torch.manual_seed(seed)
    cfg = model_preset(preset, **overrides)
    m = build_model(name, cfg, anchors=torch.randn(cfg.num_anchors, cfg.data.future_steps, 2) * 5)
    for mod in m.modules():
        if isinstance(mod, nn.BatchNorm1d | nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
    return m.eval()


def _scene_batch(scene_maker, cfg, agents, seed, fov_scale=1.0):
    scene = scene_maker(agents, cfg.data, seed=seed)
    if fov_scale != 1.0:  # push some agents (and road points) outside the FOV
        scene = scene.replace(agent_history=scene.agent_history * fov_scale, road_points=scene.road_points * fov_scale)
    return collate_scenes([scene], min_agents=agents + 3)


@pytest.mark.parametrize(
    "seed,fov_scale,preset", [(0, 1.0, "small"), (1, 1.3, "small"), (2, 0.2, "small"), (3, 1.0, "paper")]
)
def test_fast_pillars_equal_reference(scene_maker, seed, fov_scale, preset):
    model = _trained_like("stopnet", preset, seed)
    fast = optimize_for_inference(model, dtype=None)
    batch = _scene_batch(scene_maker, model.cfg, 40, seed, fov_scale)
    with torch.no_grad():
        ref = model.encoder(build_points(batch, model.cfg))
    got = fast.fast_encoder(batch)
    torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)
    assert (ref > 0).any()


def test_fast_pillars_with_densified_roads(scene_maker):
    model = _trained_like("stopnet", "small", 6, road_point_spacing_m=0.5)
    fast = optimize_for_inference(model, dtype=None)
    batch = _scene_batch(scene_maker, model.cfg, 20, 6, 1.3)
    with torch.no_grad():
        ref = model.encoder(build_points(batch, model.cfg))
    torch.testing.assert_close(fast.fast_encoder(batch), ref, atol=1e-4, rtol=1e-4)
    plain = optimize_for_inference(_trained_like("stopnet", "small", 6), dtype=None)
    assert not torch.allclose(plain.fast_encoder(batch), ref)  # the densified road points do change the input


def test_fast_pillars_batch_of_two(scene_maker):
    model = _trained_like("stopnet", "tiny", 3)
    fast = optimize_for_inference(model, dtype=None)
    batch = collate_scenes([scene_maker(9, model.cfg.data, seed=4), scene_maker(13, model.cfg.data, seed=5)])
    with torch.no_grad():
        ref = model.encoder(build_points(batch, model.cfg))
    torch.testing.assert_close(fast.fast_encoder(batch), ref, atol=1e-4, rtol=1e-4)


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


def _compare(out, ref, batch, occ_tol, traj_tol, prob_tol):
    valid = batch.agent_history_valid[..., -1] & batch.agent_mask
    if ref.occupancy_logits is not None:
        d = (torch.sigmoid(out.occupancy_logits) - torch.sigmoid(ref.occupancy_logits)).abs().max().item()
        assert d <= occ_tol, f"occupancy probabilities differ by {d}"
    if ref.trajectories is not None:
        d = (out.trajectories - ref.trajectories).norm(dim=-1)[valid].max().item()
        assert d <= traj_tol, f"trajectories differ by {d} m"
        d = (out.anchor_logits.softmax(-1) - ref.anchor_logits.softmax(-1))[valid].abs().max().item()
        assert d <= prob_tol, f"mode probabilities differ by {d}"


@pytest.mark.parametrize(
    "name,preset", [("stopnet", "paper"), ("stopnet", "small"), ("stopnet", "tiny"), ("raster", "tiny")]
)
def test_fast_model_fp32_equals_reference(scene_maker, name, preset):
    model = _trained_like(name, preset, 7)
    batch = _scene_batch(scene_maker, model.cfg, 30, 8)
    with torch.no_grad():
        ref = model(batch)
    _compare(optimize_for_inference(model, dtype=None)(batch), ref, batch, 1e-5, 1e-3, 1e-5)


@pytest.mark.parametrize("name,preset", [("stopnet", "paper"), ("stopnet", "small"), ("raster", "tiny")])
def test_fast_model_bf16_within_tolerance(scene_maker, name, preset):
    model = _trained_like(name, preset, 9)
    batch = _scene_batch(scene_maker, model.cfg, 30, 10)
    with torch.no_grad():
        ref = model(batch)
    fast = optimize_for_inference(model, dtype=torch.bfloat16, channels_last=True)
    out = fast(batch)
    assert out.occupancy_logits.dtype == torch.float32
    _compare(out, ref, batch, OCCUPANCY_TOLERANCE, TRAJECTORY_TOLERANCE_M, PROBABILITY_TOLERANCE)
    # The tolerance is not vacuous: bf16 really changes the numbers.
    assert not torch.equal(out.occupancy_logits, ref.occupancy_logits)


def test_fast_backbone_equals_interpolating_backbone():
    """The two-GEMM upsample-and-sum equals F.interpolate + sum, also for non-square stage maps."""
    torch.manual_seed(0)
    backbone = ResNetBackbone(8, (8, 16, 16), (1, 1, 1), (1, 2, 2), out_channels=6, out_size=37).eval()
    x = torch.randn(2, 8, 12, 9)
    with torch.no_grad():
        want = backbone(x)
        torch.testing.assert_close(FastBackbone(backbone)(x), want, atol=1e-5, rtol=1e-5)
        # BatchNorms folded: the blocks' ReLUs and residual adds run fused into the convs (conv2d_relu)
        folded = fold_batchnorm(copy.deepcopy(backbone))
        torch.testing.assert_close(FastBackbone(folded)(x), want, atol=1e-5, rtol=1e-5)
        # The upsample-and-sum as the sparse numba kernel (channels-last maps), fp32 and bf16 (against
        # the bf16 GEMMs: both round once at the end, the GEMMs also after the column pass).
        last = copy.deepcopy(folded).to(memory_format=torch.channels_last)
        xl = x.contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(FastBackbone(last, kernels=True)(xl), want, atol=1e-5, rtol=1e-5)
        half = last.to(torch.bfloat16)
        xb = xl.to(torch.bfloat16)
        got, gemm = FastBackbone(half, kernels=True)(xb), FastBackbone(half)(xb)
        assert got.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(got.float(), gemm.float(), atol=2e-2, rtol=1e-2)
        assert (gemm > 0).any() and (gemm == 0).any()
    weights = interpolation_matrix(5, 13)
    assert weights.shape == (13, 5)
    torch.testing.assert_close(weights.sum(1), torch.ones(13))  # rows are convex combinations


def test_original_model_untouched_and_malloc(scene_maker):
    model = _trained_like("stopnet", "tiny", 11)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    optimize_for_inference(model)
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    assert tune_malloc() in (True, False)


def test_fast_path_padding_invariant(scene_maker):
    model = _trained_like("stopnet", "tiny", 12)
    fast = optimize_for_inference(model)
    scene = scene_maker(8, model.cfg.data, seed=13)
    a = fast(collate_scenes([scene]))
    b = fast(collate_scenes([scene], min_agents=15, min_road=scene.road_points.shape[0] + 4, min_lights=4))
    np.testing.assert_allclose(b.occupancy_logits.numpy(), a.occupancy_logits.numpy(), atol=1e-5)
    np.testing.assert_allclose(b.trajectories[:, :8].numpy(), a.trajectories.numpy(), atol=1e-4)


@pytest.mark.slow
def test_compiled_dense_part_equals_eager(scene_maker):
    """compile=True traces the dense part (the numba kernels stay outside it) and gives the same outputs."""
    model = _trained_like("stopnet", "tiny", 5)
    batch = collate_scenes([scene_maker(30, model.cfg.data, seed=5)])
    eager, compiled = optimize_for_inference(model), optimize_for_inference(model, compile=True)
    with torch.inference_mode():
        want, got = eager(batch), compiled(batch)
    torch.testing.assert_close(got.occupancy_logits, want.occupancy_logits, atol=0.05, rtol=0.02)
    torch.testing.assert_close(got.trajectories, want.trajectories, atol=TRAJECTORY_TOLERANCE_M, rtol=0)
