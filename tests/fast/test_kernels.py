"""The numba kernels of the inference fast path equal the torch code they replace."""

from __future__ import annotations

import multiprocessing as mp
import os

import numba
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from stopnet.batch import collate_scenes
from stopnet.fast.inference import FastPillarEncoder, optimize_for_inference
from stopnet.fast.kernels import (
    _argument_key,
    _exp_f32,
    _log_f32,
    add_agent_state_fc,
    add_occupancy_relu,
    bits_of,
    call_kernel,
    decode_multipath,
    locality_order,
    render_boxes_hard,
    sample_patches_nhwc,
)
from stopnet.grid import Grid
from stopnet.model.config import model_preset
from stopnet.model.patches import agent_state_features, patch_offsets, sample_patches
from stopnet.model.points import build_points
from stopnet.model.registry import build_model
from stopnet.model.render import RENDER_EPS_M, current_occupancy, render_boxes
from stopnet.model.trajectory_head import LOG_STD_MAX, LOG_STD_MIN, MultiPathHead, decode_to_scene
from stopnet.scene import HEADING, NUM_STATE


def _encoder_model(preset: str, seed: int) -> nn.Module:
    torch.manual_seed(seed)
    cfg = model_preset(preset)
    m = build_model("stopnet", cfg, anchors=torch.randn(cfg.num_anchors, cfg.data.future_steps, 2))
    norm = m.encoder.norm
    norm.running_mean.uniform_(-0.5, 0.5)
    norm.running_var.uniform_(0.5, 2.0)
    return m.eval()


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("seed,fov_scale,preset", [(0, 1.0, "small"), (1, 1.4, "small"), (2, 1.0, "paper")])
def test_pillar_kernel_equals_torch_path_and_reference(scene_maker, seed, fov_scale, preset, threads):
    model = _encoder_model(preset, seed)
    cfg = model.cfg
    scenes = [scene_maker(60, cfg.data, seed=seed + k) for k in range(2)]
    if fov_scale != 1.0:  # some boxes straddle or leave the FOV
        scenes = [s.replace(agent_history=s.agent_history * fov_scale) for s in scenes]
    batch = collate_scenes(scenes)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)  # the kernel splits the box-steps into one chunk per thread
    try:
        kernel = FastPillarEncoder(model.encoder, cfg, kernels=True)(batch)
        half = FastPillarEncoder(model.encoder, cfg, kernels=True, dtype=torch.bfloat16)(batch)
    finally:
        torch.set_num_threads(before)
    torch_ops = FastPillarEncoder(model.encoder, cfg, kernels=False)(batch)
    with torch.no_grad():
        ref = model.encoder(build_points(batch, cfg))
    torch.testing.assert_close(kernel, torch_ops, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(kernel, ref, atol=1e-4, rtol=1e-4)
    assert (ref > 0).float().mean() > 0.001  # some pillars are occupied
    # written in bf16 (the dense part's dtype): the same numbers, rounded like torch rounds them
    assert half.dtype == torch.bfloat16 and torch.equal(half, kernel.to(torch.bfloat16))


def _patches_by_kernel(features, occupancy, grid, origin, heading, size, spacing):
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
    got = _patches_by_kernel(features, occupancy, grid, origin, heading, P, spacing)
    maps = torch.cat([features, occupancy], -1).float().permute(2, 0, 1)[None]  # [1, D + C, H, W]
    want = sample_patches(maps, grid, origin[None], heading[None], P, spacing)[0].permute(0, 2, 3, 1)  # [A, P, P, D+C]
    if dtype == torch.bfloat16:  # computed in fp32 from the same bf16 values, rounded once
        want = want.to(torch.bfloat16)
        torch.testing.assert_close(got.float(), want.float(), atol=1e-2, rtol=8e-3)
    else:
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)  # pixel coordinates rounded differently
    assert (want.float().abs() > 0).any() and (want.float() == 0).any()  # real values and padding both seen


def _sample_ones() -> float:
    features, occupancy = torch.ones(20, 20, 4), torch.zeros(20, 20, 1)
    out = _patches_by_kernel(features, occupancy, Grid(size=20, fov_m=20.0), torch.zeros(3, 2), torch.zeros(3), 5, 1.0)
    return float(out[..., :4].mean())


def _sample_in_child(conn) -> None:
    conn.send(_sample_ones())


def test_parallel_kernels_run_on_tbb_where_installed():
    """The tbb wheel (a dependency on x86_64) is found off the loader path and numba runs on it: its
    workqueue layer hardly runs two threads at once (module docstring of stopnet.fast.kernels)."""
    from stopnet.fast import kernels

    if os.environ.get("NUMBA_THREADING_LAYER") or not kernels._load_tbb():
        pytest.skip("threading layer chosen by the environment, or no tbb installed")
    assert _sample_ones() == pytest.approx(1.0)  # a parallel kernel has run
    assert numba.threading_layer() == "tbb"


def test_parallel_kernels_survive_fork():
    """The closed-loop harness forks workers: a process that ran a parallel kernel must fork safely
    (numba's OpenMP layer would abort the child)."""
    assert _sample_ones() == pytest.approx(1.0)  # run the parallel kernel here first
    parent, child = mp.get_context("fork").Pipe()
    proc = mp.get_context("fork").Process(target=_sample_in_child, args=(child,))
    proc.start()
    proc.join(60)
    assert proc.exitcode == 0
    assert parent.recv() == pytest.approx(1.0)


def test_box_kernel_equals_torch_renderer():
    g = torch.Generator().manual_seed(1)
    grid = Grid(size=80, fov_m=32.0)
    B, N, L = 2, 300, 3
    xy = (torch.rand(B, N, 2, generator=g) - 0.5) * 40.0  # some boxes partly or wholly outside
    heading = (torch.rand(B, N, 1, generator=g) - 0.5) * 2 * np.pi
    size = torch.rand(B, N, 2, generator=g) * torch.tensor([5.0, 2.0]) + 0.05  # pedestrians to trucks
    boxes = torch.cat([xy, heading, size], -1)
    layer = torch.randint(-1, L, (B, N), generator=g)
    want = render_boxes(boxes, layer, L, grid)
    got = torch.zeros(B, grid.size, grid.size, L, dtype=torch.bool)  # channels last
    render_boxes_hard(
        boxes.numpy(),
        layer.numpy(),
        np.float32(grid.half_m),
        np.float32(grid.cell_m),
        np.float32(RENDER_EPS_M),
        got.numpy(),
    )
    assert torch.equal(got.permute(0, 3, 1, 2), want) and want.any()


def test_fast_model_current_occupancy_kernel(scene_maker):
    model = _encoder_model("small", 3)
    fast = optimize_for_inference(model, dtype=None)
    batch = collate_scenes([scene_maker(80, model.cfg.data, seed=s) for s in (4, 5)])
    got = fast._current_occupancy(batch)
    assert torch.equal(got, current_occupancy(batch, model.cfg.data)) and got.any()


@numba.njit
def _exp_log_f32(x, exp_out, log_out):
    for i in range(x.shape[0]):
        exp_out[i], log_out[i] = _exp_f32(x[i]), _log_f32(np.float32(np.exp(x[i])))


def test_kernel_exp_and_log_match_float64():
    x = np.linspace(-80.0, 80.0, 400_001).astype(np.float32)
    exp_out, log_out = np.empty_like(x), np.empty_like(x)
    _exp_log_f32(x, exp_out, log_out)
    want_exp = np.exp(x.astype(np.float64))
    assert np.max(np.abs(exp_out - want_exp) / want_exp) < 2e-7
    want_log = np.log(np.exp(x).astype(np.float64))  # the float32 argument, exactly
    assert np.max(np.abs(log_out - want_log)) < 2e-6


def test_decode_kernel_equals_head_and_decode_to_scene():
    g = torch.Generator().manual_seed(3)
    N, K, T = 37, 5, 7
    head = MultiPathHead(8, K, T).eval()
    raw = torch.randn(N, K * (1 + 4 * T), generator=g) * 4.0  # log stds well beyond the clamp
    anchors = torch.randn(K, T, 2, generator=g) * 10.0
    origin = torch.randn(1, N, 2, generator=g) * 50.0
    heading = (torch.rand(1, N, generator=g) - 0.5) * 2 * np.pi
    heading[0, :4] = torch.tensor([0.0, np.pi / 2, -np.pi, np.pi / 4])  # axis-aligned: one variance term vanishes
    head.mlp = nn.Identity()  # the kernel starts after the MLP: feed raw outputs straight through
    want_logits, deltas, log_std = head(raw[None], anchors)
    want_traj, want_log_std = decode_to_scene(anchors, deltas, log_std, origin, heading)
    logits, traj, log_std = torch.empty(N, K), torch.empty(N, K, T, 2), torch.empty(N, K, T, 2)
    lo, hi = np.float32(LOG_STD_MIN), np.float32(LOG_STD_MAX)
    args = (raw.numpy(), anchors.numpy(), origin[0].numpy(), heading[0].numpy(), lo, hi)
    for chunks in (1, 3):  # agents split into chunks (one per thread)
        call_kernel(decode_multipath, *args, logits.numpy(), traj.numpy(), log_std.numpy(), K, T, chunks)
        assert torch.equal(logits, want_logits[0])
        torch.testing.assert_close(traj, want_traj[0], atol=2e-5, rtol=1e-6)
        torch.testing.assert_close(log_std, want_log_std[0], atol=2e-6, rtol=1e-6)
    assert (want_log_std.abs() - LOG_STD_MAX).abs().min() < 1e-3  # clamped values were seen


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_occupancy_stamp_kernel_equals_conv(dtype):
    """h + conv3x3(occupancy) then ReLU, in place, equals the dense conv (cells on the border included)."""
    g = torch.Generator().manual_seed(3)
    B, S, C, K = 2, 17, 2, 12
    occupied = torch.rand(B, S, S, C, generator=g) < 0.03  # channels last
    occupied[0, 0, 0, 0] = occupied[1, S - 1, 5, 1] = occupied[1, 8, S - 1, 0] = True
    weight = torch.randn(K, C, 3, 3, generator=g)
    h = torch.randn(B, S, S, K, generator=g).to(dtype)
    want = torch.relu(h.float() + F.conv2d(occupied.permute(0, 3, 1, 2).float(), weight, padding=1).permute(0, 2, 3, 1))
    got = h.clone()
    stamps = weight.permute(2, 3, 1, 0).contiguous()  # [3, 3, C, K]
    call_kernel(
        add_occupancy_relu,
        bits_of(got.view(-1)),
        bits_of(occupied.view(-1)),
        stamps.numpy(),
        B,
        S,
        C,
        K,
    )
    tol = 1e-6 if dtype == torch.float32 else 2e-2  # bf16: the pre-activations, and the result, rounded
    torch.testing.assert_close(got.float(), want, atol=tol, rtol=tol)
    assert (want == 0).any() and (got.float() != torch.relu(h.float())).any()  # ReLU applied, stamps added


def test_state_feature_folding_follows_agent_state_source(monkeypatch):
    """The pillar kernel's folded state weights reproduce agent_state_source @ W, and a state feature
    the fold cannot express (not affine in the state, sine and cosine) is refused, not mis-folded."""
    from stopnet.fast import inference
    from stopnet.model.points import agent_state_source

    w = torch.randn(10, 7)
    folded, constant = inference._fold_state_features(w)
    states = torch.randn(50, NUM_STATE) * 5.0
    heading = states[:, HEADING]
    got = states @ folded[:9] + torch.sin(heading)[:, None] * folded[9] + torch.cos(heading)[:, None] * folded[10]
    torch.testing.assert_close(got + constant, agent_state_source(states) @ w, atol=1e-4, rtol=1e-4)
    monkeypatch.setattr(inference, "agent_state_source", lambda s: agent_state_source(s) ** 2)
    with pytest.raises(ValueError, match="not affine"):
        inference._fold_state_features(w)


def test_call_kernel_argument_key_tells_apart_what_numba_types_tell_apart():
    """``call_kernel`` reuses a compiled entry point per argument key: arguments that share a key must
    get the same numba type (dtype, dimensions, layout, writability; ints: their literal value)."""
    base = np.zeros((4, 6), np.float32)
    readonly = base.copy()
    readonly.flags.writeable = False
    unaligned = np.frombuffer(bytes(4 * 24 + 1), np.uint8)[1:].view(np.float32).reshape(4, 6)
    args = [base, base.copy(), base.T, base[:, ::2], base[0], base.astype(np.float64), base.astype(np.uint16),
            base.reshape(2, 2, 6), readonly, unaligned, np.float32(1.0), 1.0, 3, 4]  # fmt: skip
    types_of = [numba.types.literal(a) if isinstance(a, int) else numba.typeof(a) for a in args]
    for a, type_a in zip(args, types_of):
        for b, type_b in zip(args, types_of):
            if _argument_key(a) == _argument_key(b):
                assert type_a == type_b, (a, b)
    assert len({_argument_key(a) for a in args}) >= len(set(types_of))


def test_add_agent_state_fc_equals_the_state_features_times_the_weights():
    """The kernel adds ``agent_state_features(batch) @ w_state`` (invalid agents add nothing; classes out
    of range are clamped, as the one-hot of the torch function does)."""
    from types import SimpleNamespace

    from stopnet.model.points import EXTENT_SCALE, NUM_AGENT_TYPES, VELOCITY_SCALE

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
