"""FastMultiPathHead and its decoding kernel equal MultiPathHead + decode_to_scene (stopnet.fast.trajectory_head)."""

from __future__ import annotations

import numba
import numpy as np
import torch
from torch import nn

from stopnet.fast.numba_runtime import call_kernel
from stopnet.fast.trajectory_head import FastMultiPathHead, _exp_f32, _log_f32, decode_multipath
from stopnet.model.trajectory_head import LOG_STD_MAX, LOG_STD_MIN, MultiPathHead, decode_to_scene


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


def _head_and_inputs():
    g = torch.Generator().manual_seed(4)
    torch.manual_seed(4)
    B, A, F, K, T = 2, 9, 12, 4, 6
    head = MultiPathHead(F, K, T, hidden=16).eval().requires_grad_(False)
    anchors = torch.randn(K, T, 2, generator=g) * 5.0
    features = torch.randn(B, A, F, generator=g)
    origin, heading = torch.randn(B, A, 2, generator=g) * 20.0, (torch.rand(B, A, generator=g) - 0.5) * 6.0
    with torch.no_grad():
        logits, deltas, log_std = head(features, anchors)
        want = (logits, *decode_to_scene(anchors, deltas, log_std, origin, heading))
    return FastMultiPathHead(head, anchors), (features, origin, heading), want


def test_fast_head_equals_reference():
    fast, inputs, want = _head_and_inputs()
    with torch.no_grad():
        got = fast(*inputs)
    for a, b, tol in zip(got, want, (0.0, 2e-5, 2e-6)):
        torch.testing.assert_close(a, b, atol=tol, rtol=1e-6)


def test_without_kernels_the_reference_head_runs(no_kernels):
    fast, inputs, want = _head_and_inputs()
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(fast(*inputs), want))
