"""The fast form of ``stopnet.model.trajectory_head``: ``MultiPathHead`` and ``decode_to_scene`` in one kernel.

After the head's MLP, one numba pass per agent splits the output into logits, deltas and log stds,
clamps, adds the anchors, rotates to the scene frame and maps the log stds to scene-frame marginals
(docs/fast_path.md, "Trajectory head"). Elsewhere the reference head and ``decode_to_scene`` run.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from torch import nn

from stopnet.fast.numba_runtime import (
    NJIT,
    bits_from_f32,
    call_kernel,
    f32_from_bits,
    floor_int,
    kernel_threads,
    kernels_run_on,
)
from stopnet.model.trajectory_head import LOG_STD_MAX, LOG_STD_MIN, MultiPathHead, decode_to_scene


class FastMultiPathHead(nn.Module):
    """``MultiPathHead`` + ``decode_to_scene``: agent features [B, A, F] -> (logits [B, A, K], trajectories
    [B, A, K, T, 2], log_std [B, A, K, T, 2]), float32, scene frame.

    Args:
        head: the eval-mode head.
        anchors: float32 [K, T, 2] its anchors (agent frame).
    """

    def __init__(self, head: MultiPathHead, anchors: torch.Tensor) -> None:
        super().__init__()
        self.reference = head
        self.register_buffer("anchors", anchors, persistent=False)

    def forward(
        self, agent_features: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Agent features [B, A, F] and the agents' t = 0 poses (origin [B, A, 2], heading [B, A])."""
        head, anchors = self.reference, self.anchors
        if not kernels_run_on(agent_features):
            logits, deltas, log_std = head(agent_features, anchors)
            return (logits, *decode_to_scene(anchors, deltas, log_std, origin, heading))
        B, A, _ = agent_features.shape
        K, T = head.num_anchors, head.future_steps
        raw = head.mlp(agent_features).reshape(B * A, -1)  # [B * A, K * (1 + 4T)]
        logits = torch.empty(B, A, K)
        trajectories, log_std = torch.empty(B, A, K, T, 2), torch.empty(B, A, K, T, 2)
        chunks = kernel_threads()
        call_kernel(
            decode_multipath,
            raw.numpy(),
            anchors.float().contiguous().numpy(),
            origin.reshape(B * A, 2).float().contiguous().numpy(),
            heading.reshape(B * A).float().contiguous().numpy(),
            np.float32(LOG_STD_MIN),
            np.float32(LOG_STD_MAX),
            logits.view(B * A, K).numpy(),
            trajectories.view(B * A, K, T, 2).numpy(),
            log_std.view(B * A, K, T, 2).numpy(),
            K,
            T,
            chunks,
        )
        return logits, trajectories, log_std


# ---------------------------------------------------------------------- float32 exp and log
# LLVM cannot vectorise calls to libm's expf / logf (numba's llvmlite has no vector math library);
# these polynomials (Cephes' expf and logf) inline and vectorise in a contiguous, branch-free loop.
_LN2_HI, _LN2_LO = np.float32(0.693359375), np.float32(-2.12194440e-4)  # ln 2 = HI + LO


@numba.njit(inline="always", **NJIT)
def _exp_f32(y):
    """e^y in float32 for -87 < y < 88, within 1e-7 relative (Cephes expf: y = n ln 2 + r, |r| <= ln 2 / 2)."""
    n = np.float32(floor_int(y * np.float32(1.44269504088896341) + np.float32(0.5)))
    r = y - n * _LN2_HI - n * _LN2_LO
    p = np.float32(1.9875691500e-4)
    p = p * r + np.float32(1.3981999507e-3)
    p = p * r + np.float32(8.3334519073e-3)
    p = p * r + np.float32(4.1665795894e-2)
    p = p * r + np.float32(1.6666665459e-1)
    p = p * r + np.float32(5.0000001201e-1)
    p = p * r * r + r + np.float32(1.0)
    return p * f32_from_bits(np.uint32(np.int32(n) + 127) << np.uint32(23))


@numba.njit(inline="always", **NJIT)
def _log_f32(x):
    """ln x in float32 for normal x > 0, within 1e-6 absolute (Cephes logf: x = 2^e m, m in [sqrt(1/2), sqrt(2)))."""
    bits = bits_from_f32(x)
    e = np.float32(np.int32(bits >> np.uint32(23)) - 126)
    m = f32_from_bits((bits & np.uint32(0x7FFFFF)) | np.uint32(0x3F000000))  # in [0.5, 1)
    small = m < np.float32(0.707106781186547524)
    e = e - np.float32(1.0) if small else e
    f = (m + m if small else m) - np.float32(1.0)
    z = f * f
    p = np.float32(7.0376836292e-2)
    p = p * f - np.float32(1.1514610310e-1)
    p = p * f + np.float32(1.1676998740e-1)
    p = p * f - np.float32(1.2420140846e-1)
    p = p * f + np.float32(1.4249322787e-1)
    p = p * f - np.float32(1.6668057665e-1)
    p = p * f + np.float32(2.0000714765e-1)
    p = p * f - np.float32(2.4999993993e-1)
    p = p * f + np.float32(3.3333331174e-1)
    return f + (p * f * z + e * _LN2_LO - np.float32(0.5) * z) + e * _LN2_HI


@numba.njit(inline="always", **NJIT)
def _decode_agent(
    raw, anchors, origin, heading, log_std_min, log_std_max, logits, trajectories, log_std, along, across, log_x,
    log_y, n, K, T,
):  # fmt: skip
    """``decode_multipath`` for agent n, with scratch buffers along, across, log_x, log_y [K * T]."""
    width = 1 + 4 * T
    half, one, two = np.float32(0.5), np.float32(1.0), np.float32(2.0)
    c, s = np.float32(math.cos(heading[n])), np.float32(math.sin(heading[n]))
    cc, ss = c * c, s * s
    ox, oy = origin[n, 0], origin[n, 1]
    for k in range(K):
        logits[n, k] = raw[n, k * width]
        for t in range(T):
            j = k * width + 1 + 4 * t
            x, y = anchors[k, t, 0] + raw[n, j], anchors[k, t, 1] + raw[n, j + 1]
            trajectories[n, k, t, 0] = c * x - s * y + ox
            trajectories[n, k, t, 1] = s * x + c * y + oy
            along[k * T + t], across[k * T + t] = raw[n, j + 2], raw[n, j + 3]
    for i in range(K * T):  # contiguous and branch-free
        a = min(max(along[i], log_std_min), log_std_max)
        b = min(max(across[i], log_std_min), log_std_max)
        m = max(a, b)
        e = _exp_f32(two * (min(a, b) - m))
        ea = one if a >= b else e
        eb = e if a >= b else one
        log_x[i] = m + half * _log_f32(cc * ea + ss * eb)
        log_y[i] = m + half * _log_f32(ss * ea + cc * eb)
    for k in range(K):
        for t in range(T):
            log_std[n, k, t, 0], log_std[n, k, t, 1] = log_x[k * T + t], log_y[k * T + t]


@numba.njit(parallel=True, **NJIT)
def decode_multipath(raw, anchors, origin, heading, log_std_min, log_std_max, logits, trajectories, log_std, K, T, J):
    """``MultiPathHead``'s reshape and clamp and ``decode_to_scene`` in one pass over each agent's outputs.

    Mode k of agent n is ``raw[n, k * (1 + 4T):]``: its logit, then (dx, dy, log_s_along, log_s_across)
    per waypoint in the agent frame. Trajectories are ``anchors + deltas`` rotated by the heading and
    shifted to the origin. Log stds are clamped to [log_std_min, log_std_max] and mapped to the
    scene-frame marginals, ``0.5 log(c^2 e^{2a} + s^2 e^{2b})`` (x; y with c and s swapped), written as
    ``m + 0.5 log(c^2 e^{2(a - m)} + s^2 e^{2(b - m)})``, m = max(a, b): one exp, shared by x and y, and
    two logs per waypoint, in a contiguous loop over the agent's K * T waypoints that LLVM vectorises
    with ``_exp_f32`` / ``_log_f32`` (their arguments stay in range: the exp's in [2 (log_std_min -
    log_std_max), 0], the logs' at least max(c^2, s^2) e^{...} > 0). Agents are split into one
    contiguous chunk per thread, its scratch buffers allocated once.

    Args:
        raw: float32 [N, K * (1 + 4T)] MLP outputs; anchors: float32 [K, T, 2] (agent frame).
        origin: float32 [N, 2] and heading: float32 [N], the agents' t = 0 poses.
        log_std_min, log_std_max: float32 clamp of the log stds.
        logits: float32 [N, K]; trajectories, log_std: float32 [N, K, T, 2] (outputs, scene frame).
        K, T, J: modes, waypoints and chunks of agents (``kernel_threads()``; compile-time constants;
            ``numba.get_num_threads()`` in here would stop the disk cache).
    """
    numba.literally(K)
    numba.literally(T)
    numba.literally(J)
    N = origin.shape[0]
    for chunk in numba.prange(J):  # contiguous agents per thread, with their buffers allocated once
        along, across = np.empty(K * T, np.float32), np.empty(K * T, np.float32)  # log stds, agent frame
        log_x, log_y = np.empty(K * T, np.float32), np.empty(K * T, np.float32)
        for n in range(chunk * N // J, (chunk + 1) * N // J):
            _decode_agent(raw, anchors, origin, heading, log_std_min, log_std_max, logits, trajectories, log_std,
                          along, across, log_x, log_y, n, K, T)  # fmt: skip
