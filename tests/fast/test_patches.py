"""FastPatchEncoder and its kernels equal the reference AgentPatchEncoder (stopnet.fast.patches)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from stopnet.batch import collate_scenes
from stopnet.fast.numba_runtime import bits_of, call_kernel
from stopnet.fast.patches import (
    FastPatchEncoder,
    LowPrecisionConvs,
    add_agent_state_fc,
    locality_order,
    sample_patches_nhwc,
)
from stopnet.grid import Grid
from stopnet.model.config import model_preset
from stopnet.model.frames import agent_pose
from stopnet.model.patches import AgentPatchEncoder, agent_state_features, patch_offsets, sample_patches
from stopnet.model.points import EXTENT_SCALE, NUM_AGENT_TYPES, VELOCITY_SCALE
from stopnet.scene import NUM_STATE


def patches_by_kernel(features, occupancy, grid, origin, heading, size, spacing):
    """[A, P, P, D + C] patches of channels-last maps [H, W, D], [H, W, C] in their dtype."""
    D, C = features.shape[-1], occupancy.shape[-1]
    offsets = patch_offsets(size, spacing, origin).numpy()
    out = torch.empty(origin.shape[0], size, size, D + C, dtype=features.dtype)
    call_kernel(
        sample_patches_nhwc,
        bits_of(features.reshape(-1)),
        bits_of(occupancy.reshape(-1)),
        origin.numpy(),
        heading.numpy(),
        locality_order(origin.numpy()),
        offsets,
        np.float32(grid.half_m),
        np.float32(grid.cell_m),
        bits_of(out.reshape(-1)),
        D,
        C,
        grid.size,
    )
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_patch_kernel_equals_grid_sample(dtype):
    g = torch.Generator().manual_seed(0)
    grid = Grid(size=50, fov_m=20.0)
    D, C, A, P, spacing = 8, 2, 40, 11, 1.0
    features = torch.randn(grid.size, grid.size, D, generator=g).to(dtype)
    occupancy = (torch.rand(grid.size, grid.size, C, generator=g) > 0.7).to(dtype)
    # Agents anywhere, including near and beyond the border (their patches are partly zero padding).
    origin = (torch.rand(A, 2, generator=g) - 0.5) * 2.6 * grid.half_m
    heading = (torch.rand(A, generator=g) - 0.5) * 2 * np.pi
    got = patches_by_kernel(features, occupancy, grid, origin, heading, P, spacing)
    maps = torch.cat([features, occupancy], -1).float().permute(2, 0, 1)[None]  # [1, D + C, H, W]
    want = sample_patches(maps, grid, origin[None], heading[None], P, spacing)[0].permute(0, 2, 3, 1)  # [A, P, P, D+C]
    if dtype == torch.bfloat16:  # computed in fp32 from the same bf16 values, rounded once
        want = want.to(torch.bfloat16)
        torch.testing.assert_close(got.float(), want.float(), atol=1e-2, rtol=8e-3)
    else:
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)  # pixel coordinates rounded differently
    assert (want.float().abs() > 0).any() and (want.float() == 0).any()  # real values and padding both seen


def test_add_agent_state_fc_equals_the_state_features_times_the_weights():
    """The kernel adds ``agent_state_features(batch) @ w_state`` (invalid agents add nothing; classes out
    of range are clamped, as the one-hot of the torch function does)."""
    g = torch.Generator().manual_seed(0)
    A, H, F_out = 57, 3, 24
    history = torch.randn(1, A, H, NUM_STATE, generator=g) * 5.0
    batch = SimpleNamespace(
        agent_history=history,
        agent_history_valid=torch.rand(1, A, H, generator=g) > 0.3,
        agent_type=torch.randint(-1, NUM_AGENT_TYPES + 2, (1, A), generator=g),
    )
    w_state = torch.randn(6 + NUM_AGENT_TYPES, F_out, generator=g)
    base = torch.randn(A, F_out, generator=g)
    want = base + agent_state_features(batch)[0] @ w_state
    got = base.clone()
    call_kernel(
        add_agent_state_fc,
        history[0, :, -1].contiguous().numpy(),
        bits_of(batch.agent_history_valid[0, :, -1].contiguous()),
        batch.agent_type[0].contiguous().numpy(),
        w_state.numpy(),
        np.float32(VELOCITY_SCALE),
        np.float32(EXTENT_SCALE),
        got.numpy(),
        NUM_AGENT_TYPES,
    )
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_locality_order_is_a_permutation_of_near_neighbours():
    xy = np.random.default_rng(0).uniform(-80, 80, (500, 2))
    order = locality_order(xy)
    assert order.dtype == np.int64 and np.array_equal(np.sort(order), np.arange(500))
    step = np.linalg.norm(np.diff(xy[order], axis=0), axis=1)  # from one agent to the next
    assert np.median(step) < 0.2 * np.median(np.linalg.norm(np.diff(xy, axis=0), axis=1))


def _encoder_and_inputs(scene_maker, with_state, with_history=False):
    cfg = model_preset("tiny").data
    torch.manual_seed(1)
    D, C = 6, cfg.num_occupancy_classes
    history = cfg.history_steps if with_history else None
    enc = AgentPatchEncoder(D + C, 16, cfg.occupancy_grid, 5, 1.5, with_state, history).eval().requires_grad_(False)
    batch = collate_scenes([scene_maker(12, cfg, seed=2), scene_maker(7, cfg, seed=3)])
    S = cfg.occupancy_size
    features = torch.randn(2, D, S, S).contiguous(memory_format=torch.channels_last)
    occ_now = (torch.rand(2, C, S, S) < 0.1).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        want = enc(torch.cat([features, occ_now.float()], 1), batch)
    return enc, features, occ_now, batch, want


@pytest.mark.parametrize("with_state, with_history", [(True, False), (False, False), (True, True), (False, True)])
def test_fast_patch_encoder_equals_reference(scene_maker, with_state, with_history):
    enc, features, occ_now, batch, want = _encoder_and_inputs(scene_maker, with_state, with_history)
    if with_history:  # the history embedding changes the features
        enc_without = AgentPatchEncoder(8, 16, enc.grid, 5, 1.5, with_state)
        assert enc.fc[0].in_features == enc_without.fc[0].in_features + 16
    with torch.no_grad():
        got = FastPatchEncoder(enc)(features, occ_now, batch, *agent_pose(batch.agent_history))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_without_kernels_the_reference_encoder_runs_also_with_bf16_convs(scene_maker, no_kernels):
    enc, features, occ_now, batch, want = _encoder_and_inputs(scene_maker, True)
    with torch.no_grad():
        assert torch.equal(FastPatchEncoder(enc)(features, occ_now, batch, *agent_pose(batch.agent_history)), want)
        enc.convs = LowPrecisionConvs(*enc.convs).to(torch.bfloat16)  # as optimize_for_inference stores them
        got = FastPatchEncoder(enc)(features.bfloat16(), occ_now, batch, *agent_pose(batch.agent_history))
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, want, atol=0.05, rtol=0.05)
