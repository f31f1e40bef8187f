"""The fast form of ``stopnet.model.pillars.PillarEncoder`` (with ``build_points``): batch -> pillar map.

The FC is decomposed per agent step and the box lattices are pruned (docs/fast_path.md, "Pillar
encoder"); on the CPU two numba kernels compute the map, elsewhere the reference encoder does.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_linear_bn_eval

from stopnet.batch import SceneBatch
from stopnet.fast.cells import cell_key
from stopnet.fast.numba_runtime import NJIT, RuntimeInt, bits_of, call_kernel, kernel_threads, kernels_run_on, store
from stopnet.model.config import ModelConfig
from stopnet.model.pillars import NUM_AUGMENT, PillarEncoder
from stopnet.model.points import (
    KIND_AGENT,
    KIND_LIGHT,
    KIND_ROAD,
    NUM_AGENT_TYPES,
    POSITION_SCALE,
    agent_state_source,
    build_points,
    densify_roads,
    feature_layout,
    lattice_offsets,
)
from stopnet.scene import HEADING, LENGTH, NUM_STATE, WIDTH, X, Y
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES


class FastPillarEncoder(nn.Module):
    """Batch -> pillar map [B, C, M, N] equal to ``PillarEncoder(build_points(batch))`` up to rounding.

    On the CPU the map is written by ``agent_pillar_max`` and ``finish_pillars`` in ``dtype`` (the
    backbone's: no cast after), channels_last; elsewhere the reference encoder computes it (float32).

    Args:
        encoder: the trained (eval-mode) PillarEncoder, its BatchNorm folded or not.
        cfg: the model config (point layout, points per side, grid).
        dtype: dtype of the map the kernels write.
    """

    def __init__(self, encoder: PillarEncoder, cfg: ModelConfig, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        self.reference, self.cfg, self.grid, self.dtype = encoder, cfg, encoder.grid, dtype
        fused = encoder.linear
        if isinstance(encoder.norm, nn.BatchNorm1d):
            fused = fuse_linear_bn_eval(encoder.linear, encoder.norm)  # W' [C, F + 4], b' [C]
        w = fused.weight.detach()
        bias = fused.bias.detach() if fused.bias is not None else torch.zeros(w.shape[0])
        g = self.grid
        w_xy, w_src, w_aug = w[:, :2], w[:, 2:-NUM_AUGMENT].t().contiguous(), w[:, -NUM_AUGMENT:]  # w_src [F - 2, C]
        # An agent step's source vector is its scaled state plus one-hots (kind, class, step), so its
        # part of the FC is a table row per (class, step) plus W_state @ state.
        lay = {k: slice(v.start - 2, v.stop - 2) for k, v in feature_layout(cfg).items()}  # rows of w_src
        rows = w_src[lay["agent_class"]][:, None] + w_src[lay["time"]][None]  # [classes, H, C]
        agent_table = (rows + bias + w_src[lay["kind"].start + KIND_AGENT]).flatten(0, 1)
        folded, constant = _fold_state_features(w_src[lay["state"]].contiguous())
        self.register_buffer("w_state_folded", folded)  # [NUM_STATE + 2, C]
        self.register_buffer("agent_table_folded", agent_table + constant)  # [classes * H, C]
        # Road and light points: one-hots only, so their part of the FC is a table row: road type, or
        # light step and state (``static_rows``).
        roads = bias + w_src[lay["kind"].start + KIND_ROAD] + w_src[lay["road_type"]]  # [types, C]
        lights = w_src[lay["time"]][:, None] + w_src[lay["light_state"]][None]  # [H, states, C]
        lights = lights + bias + w_src[lay["kind"].start + KIND_LIGHT]
        self.register_buffer("static_table", torch.cat([roads, lights.flatten(0, 1)]).contiguous())
        self.register_buffer(
            "m_xy", (w_xy / POSITION_SCALE + (w_aug[:, :2] + w_aug[:, 2:]) / g.cell_m).t().contiguous()
        )  # [2, C]
        self.register_buffer("w_mean", (w_aug[:, :2] / g.cell_m).t().contiguous())  # [2, C]
        w_centre = (w_aug[:, 2:] / g.cell_m).t().contiguous()  # [2, C]
        self.register_buffer("lattice", lattice_offsets(cfg.points_per_side, w))  # [n] box-unit offsets
        centres = torch.from_numpy(g.cell_centers()).reshape(-1, 2)  # [M*N, 2] (flat = i * N + j)
        self.register_buffer("v_centre", centres @ w_centre)  # [M*N, C]
        self._part_max: torch.Tensor | None = None  # reused per-thread buffers of the kernel [J, B*M*N, C]

    @torch.inference_mode()
    def forward(self, batch: SceneBatch) -> torch.Tensor:
        """Batch -> pillar map [B, C, M, N] (channels_last in ``dtype`` on the CPU, else float32)."""
        if not kernels_run_on(self.m_xy):
            return self.reference(build_points(batch, self.cfg))
        batch = densify_roads(batch, self.cfg.road_point_spacing_m)
        return self._pillars_kernel(batch).permute(0, 3, 1, 2)  # [B, C, M, N], channels_last in memory

    def _static_rows(self, batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows of ``static_table`` of the road points [B, R] and of the light points at every step
        [B, L * H]; -1 where there is no point."""
        roads = batch.road_type.clamp(0, NUM_ROAD_TYPES - 1).masked_fill(~batch.road_mask, -1)
        H = batch.light_points.shape[2]
        step = torch.arange(H, device=roads.device) * NUM_LIGHT_STATES
        lights = NUM_ROAD_TYPES + step + batch.light_state.clamp(0, NUM_LIGHT_STATES - 1)  # [B, L, H]
        return roads, lights.masked_fill(~batch.light_valid, -1).flatten(1)

    def _pillars_kernel(self, batch: SceneBatch) -> torch.Tensor:
        """The pillar map [B, M, N, C] in ``dtype``: the agents (``agent_pillar_max``, one chunk of agent
        steps per thread), then the roads, lights and the map (``finish_pillars``)."""
        B, g = batch.batch_size, self.grid
        C, Q = self.m_xy.shape[1], g.size * g.size
        chunks = kernel_threads()
        if self._part_max is None or self._part_max.shape != (chunks, B * Q, C):  # reused across calls
            self._part_max = torch.empty(chunks, B * Q, C)
        part_max, part_sums = self._part_max, torch.empty(chunks, 3, B * Q)  # the kernel clears them
        self._agent_pillars_kernel(batch, part_max, part_sums)
        road_rows, light_rows = self._static_rows(batch)
        out = torch.empty(B, g.size, g.size, C, dtype=self.dtype)
        call_kernel(
            finish_pillars,
            batch.road_points.float().contiguous().numpy(),
            road_rows.contiguous().numpy(),
            batch.light_points.float().reshape(B, -1, 2).contiguous().numpy(),
            light_rows.contiguous().numpy(),
            self.static_table.numpy(),
            self.m_xy.numpy(),
            self.w_mean.numpy(),
            self.v_centre.numpy(),
            np.float32(g.half_m),
            np.float32(g.cell_m),
            part_max.numpy(),
            part_sums.numpy(),
            bits_of(out.view(-1)),
            C,
            g.size,
            chunks,
        )
        return out

    def _agent_pillars_kernel(self, batch: SceneBatch, part_max: torch.Tensor, part_sums: torch.Tensor) -> None:
        """The agents' part of the pillar maxima and sums by ``agent_pillar_max`` (every agent step; its
        part of the FC and its box computed in the kernel), one chunk of agent steps per thread, into
        part_max [J, B * M * N, C] and part_sums [J, 3, B * M * N] (count, x, y) in place."""
        hist = batch.agent_history.float()  # [B, A, H, 9]
        B, A, H, _ = hist.shape
        heading = hist[..., HEADING].reshape(-1)
        cos_sin = torch.stack([torch.cos(heading), torch.sin(heading)], 1)  # [B * A * H, 2], torch's like the reference
        valid = batch.agent_history_valid & batch.agent_mask[..., None]  # [B, A, H]
        g = self.grid
        call_kernel(
            agent_pillar_max,
            hist.reshape(-1, hist.shape[-1]).contiguous().numpy(),
            cos_sin.numpy(),
            bits_of(valid.reshape(-1)),
            batch.agent_type.clamp(0, NUM_AGENT_TYPES - 1).reshape(-1).contiguous().numpy(),
            self.agent_table_folded.numpy(),
            self.w_state_folded.numpy(),
            self.lattice.numpy(),
            self.m_xy.numpy(),
            np.float32(g.half_m),
            np.float32(g.cell_m),
            part_max.numpy(),
            part_sums.numpy(),
            self.cfg.points_per_side,
            part_max.shape[2],
            g.size,
            H,
            RuntimeInt(A * H),
        )


def _fold_state_features(w_state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``agent_state_source(state) @ w_state`` as ``state @ W[:9] + sin(heading) W[9] + cos(heading) W[10]
    + constant`` -> (W float32 [NUM_STATE + 2, C], constant float32 [C]), for ``agent_pillar_max``.

    ``agent_state_source`` scales the state columns and takes the heading's sine and cosine; the
    weights of that affine map are read off it at probe states (in float64) and checked at random
    states, so the kernel follows any change to the features or their scales (or refuses it)."""
    n = NUM_STATE
    probe = torch.zeros(n + 4, n, dtype=torch.float64)
    probe[torch.arange(n), torch.arange(n)] = 1.0
    probe[HEADING, HEADING] = 0.0  # the heading enters through its sine and cosine only
    probe[n:, HEADING] = torch.tensor([0.0, math.pi, math.pi / 2, -math.pi / 2], dtype=torch.float64)
    src = agent_state_source(probe)  # [n + 4, 10]
    cos_row, sin_row = (src[n] - src[n + 1]) / 2, (src[n + 2] - src[n + 3]) / 2
    constant = (src[n] + src[n + 1]) / 2
    linear = src[:n] - src[n]  # unit state column minus the zero state (heading 0)
    linear[HEADING] = 0.0
    rows = torch.cat([linear, sin_row[None], cos_row[None]])  # [n + 2, 10]
    states = torch.randn(64, n, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 10.0
    trig = torch.stack([torch.sin(states[:, HEADING]), torch.cos(states[:, HEADING])], 1)
    if not torch.allclose(torch.cat([states, trig], 1) @ rows + constant, agent_state_source(states), atol=1e-9):
        raise ValueError("agent_state_source is not affine in the state and the heading's sine and cosine")
    w = w_state.double()
    return (rows @ w).float().contiguous(), (constant @ w).float()


# ---------------------------------------------------------------------- kernels
@numba.njit(**NJIT)
def _max_into(zmax, k, u, v, x, y, m_xy, channels):
    """zmax[k] = max(zmax[k], u[v] + x * m_xy[0] + y * m_xy[1]) over ``channels`` (a literal)."""
    numba.literally(channels)
    k, v = np.uint64(k), np.uint64(v)
    for ch in range(np.uint64(channels)):
        zmax[k, ch] = max(zmax[k, ch], u[v, ch] + x * m_xy[0, ch] + y * m_xy[1, ch])


@numba.njit(**NJIT)
def _scatter_box_steps(
    state, cos_sin, valid, agent_class, table, w_state, offsets, m_xy, half, cell, zmax, count, sum_x, sum_y,
    start, stop, n, channels, size, steps, scene_steps,
):  # fmt: skip
    """``agent_pillar_max`` for agent steps start .. stop - 1 into one chunk's buffers."""
    numba.literally(n)
    numba.literally(size)
    numba.literally(channels)
    numba.literally(steps)
    inv_cell = np.float32(1.0) / cell
    area = np.float32(n * n)
    keys = np.empty((n, n), np.int64)
    xs = np.empty((n, n), np.float32)
    ys = np.empty((n, n), np.float32)
    u = np.empty((1, channels), np.float32)  # this box-step's part of the folded FC
    lo, hi = offsets[0], offsets[n - 1]
    for v in range(start, stop):
        if not valid[v]:
            continue
        c, s = cos_sin[v, 0], cos_sin[v, 1]
        row = agent_class[v // steps] * steps + v % steps  # (class, step) row of the table
        for ch in range(channels):
            acc = table[row, ch] + s * w_state[NUM_STATE, ch] + c * w_state[NUM_STATE + 1, ch]
            for i in range(NUM_STATE):
                acc += state[v, i] * w_state[i, ch]
            u[0, ch] = acc
        cx, cy = state[v, X], state[v, Y]
        ax, ay = c * state[v, LENGTH], s * state[v, LENGTH]
        bx, by = -s * state[v, WIDTH], c * state[v, WIDTH]
        sv = v // scene_steps
        k = cell_key(cx + lo * ax + lo * bx, cy + lo * ay + lo * by, sv, half, inv_cell, size)
        if (
            k >= 0
            and k == cell_key(cx + lo * ax + hi * bx, cy + lo * ay + hi * by, sv, half, inv_cell, size)
            and k == cell_key(cx + hi * ax + lo * bx, cy + hi * ay + lo * by, sv, half, inv_cell, size)
            and k == cell_key(cx + hi * ax + hi * bx, cy + hi * ay + hi * by, sv, half, inv_cell, size)
        ):  # one pillar: n^2 points at the centre on average, the maximum at a corner
            count[k] += area
            sum_x[k] += area * cx
            sum_y[k] += area * cy
            for ga in (lo, hi):
                for gb in (lo, hi):
                    _max_into(zmax, k, u, 0, cx + ga * ax + gb * bx, cy + ga * ay + gb * by, m_xy, channels)
            continue
        for r in range(n):
            px, py = cx + offsets[r] * ax, cy + offsets[r] * ay
            for c_ in range(n):
                x = px + offsets[c_] * bx
                y = py + offsets[c_] * by
                k = cell_key(x, y, sv, half, inv_cell, size)
                keys[r, c_], xs[r, c_], ys[r, c_] = k, x, y
                if k >= 0:
                    count[k] += 1.0
                    sum_x[k] += x
                    sum_y[k] += y
        for r in range(n):
            for c_ in range(n):
                k = keys[r, c_]
                if k < 0:
                    continue
                if 0 < r < n - 1 and keys[r - 1, c_] == k and keys[r + 1, c_] == k:
                    continue
                if 0 < c_ < n - 1 and keys[r, c_ - 1] == k and keys[r, c_ + 1] == k:
                    continue
                _max_into(zmax, k, u, 0, xs[r, c_], ys[r, c_], m_xy, channels)


@numba.njit(parallel=True, **NJIT)
def agent_pillar_max(
    state, cos_sin, valid, agent_class, table, w_state, offsets, m_xy, half, cell, zmax, sums, n, channels, size,
    steps, scene_steps,
) -> None:  # fmt: skip
    """Scatter the agents' pillar candidates into ``zmax`` and their points into ``sums``, in place.

    Agent step v (of A agents x H steps per scene, flat) is a box-step if ``valid[v]``. Its part of the
    folded FC is ``u = table[class * H + step] + w_state[:9] @ state[v] + sin w_state[9] + cos w_state[10]``
    (the state features are affine in the state columns and the heading's sine and cosine, with their
    scales folded into ``w_state``: ``_fold_state_features``). Its lattice point (r, c)
    lies at ``centre + offsets[r] * along + offsets[c] * across`` (along = length x heading, across =
    width x its left normal); its candidate is ``u + x * m_xy[0] + y * m_xy[1]``. A point enters the
    maximum only if it is not strictly between two neighbours in its pillar along either lattice axis
    (the lattice pruning); a box-step whose 4 corners share a pillar has all its points there
    (pillars are convex) and enters with its corners only. Every point inside the FOV enters the
    counts and sums. The agent steps are split into J contiguous chunks, one per thread, each with
    its own buffers, cleared here (``finish_pillars`` reduces them).

    Args:
        state: float32 [B * A * H, 9] agent states (``stopnet.scene`` columns).
        cos_sin: float32 [B * A * H, 2] cosine and sine of their headings (torch's, like the reference).
        valid: uint8 [B * A * H] box-step observed (and a real agent).
        agent_class: int64 [B * A] agent class (clamped); table: float32 [classes * H, C]; w_state: float32 [11, C].
        offsets: float32 [n] lattice offsets in box units, (k + 0.5) / n - 0.5.
        m_xy: float32 [2, C] the position part of the folded FC.
        half, cell: float32 half width and cell size of the pillar grid [m].
        zmax: float32 [J, B * size^2, C] running maxima per chunk (output: any contents on entry).
        sums: float32 [J, 3, B * size^2] point counts, x sums and y sums per chunk (output).
        n, channels, size, steps: points per side, C, pillars per side, H (compile-time constants).
        scene_steps: A * H, a runtime int (the agent count changes every call of a closed loop).
    """
    numba.literally(n)
    numba.literally(channels)
    numba.literally(size)
    numba.literally(steps)
    J, V = zmax.shape[0], state.shape[0]
    for j in numba.prange(J):
        zmax[j].fill(-np.inf)  # each thread clears its own chunk's buffers
        sums[j].fill(0.0)
        first, last = j * V // J, (j + 1) * V // J
        _scatter_box_steps(
            state, cos_sin, valid, agent_class, table, w_state, offsets, m_xy, half, cell, zmax[j], sums[j, 0],
            sums[j, 1], sums[j, 2], first, last, n, channels, size, steps, scene_steps,
        )  # fmt: skip


@numba.njit(**NJIT)
def _scatter_points(xy, rows, table, m_xy, half, inv_cell, zmax, count, sum_x, sum_y, channels, size):
    """One point per source (roads or lights: xy [B, P, 2], table rows [B, P], < 0 skips) into one
    chunk's maxima and sums (the first chunk's: serial)."""
    numba.literally(channels)
    numba.literally(size)
    for b in range(xy.shape[0]):
        for p in range(xy.shape[1]):
            row = rows[b, p]
            if row < 0:
                continue
            x, y = xy[b, p, 0], xy[b, p, 1]
            k = cell_key(x, y, b, half, inv_cell, size)
            if k < 0:
                continue
            count[k] += 1.0
            sum_x[k] += x
            sum_y[k] += y
            _max_into(zmax, k, table, row, x, y, m_xy, channels)


@numba.njit(parallel=True, **NJIT)
def finish_pillars(
    road_xy, road_rows, light_xy, light_rows, table, m_xy, w_mean, v_centre, half, cell, part_max, part_sums, out,
    channels, size, J,
) -> None:  # fmt: skip
    """The pillar map from the agents' chunks (``agent_pillar_max``), with the road and light points.

    Road and light points have one point per source, whose share of the folded FC is a table row
    (road type; light step and state). They enter the first chunk's maxima and sums (serially, in
    point order); then, per pillar q (split over the threads), ``out[q] = ReLU(max_j part_max[j, q]
    - v_q)`` with ``v_q = mean_q @ w_mean + v_centre[q]`` and the mean position ``mean_q`` of all its
    points: 0 in an empty pillar (its maximum is -inf), written in out's dtype.

    Args:
        road_xy: float32 [B, R, 2], road_rows: int64 [B, R] row of ``table`` (< 0: no point).
        light_xy: float32 [B, L, 2], light_rows: int64 [B, L] (every light at every step).
        table: float32 [T, C] the points' share of the folded FC by row; m_xy: float32 [2, C].
        w_mean: float32 [2, C] the pillar-mean part; v_centre: float32 [size^2, C] the pillar-centre part.
        half, cell: float32 half width and cell size of the pillar grid [m].
        part_max: float32 [J, B * size^2, C], part_sums: float32 [J, 3, B * size^2] the agents' chunks.
        out: [B * size^2 * C] the pillar map, channels last: float32, or uint16 holding bfloat16 (``bits_of``).
        channels, size, J: C, pillars per side, chunks (compile-time constants: with J a runtime
            bound LLVM does not vectorise the channel loop around the loop over the chunks).
    """
    numba.literally(channels)
    numba.literally(size)
    numba.literally(J)
    if part_max.shape[0] != J or part_sums.shape[0] != J:
        raise ValueError("finish_pillars: J must be the number of chunks of part_max and part_sums")
    inv_cell = np.float32(1.0) / cell
    zmax, count, sum_x, sum_y = part_max[0], part_sums[0, 0], part_sums[0, 1], part_sums[0, 2]
    for xy, rows in ((road_xy, road_rows), (light_xy, light_rows)):
        _scatter_points(xy, rows, table, m_xy, half, inv_cell, zmax, count, sum_x, sum_y, channels, size)
    Q, C = size * size, np.uint64(channels)
    zero, one = np.float32(0.0), np.float32(1.0)
    for q in numba.prange(part_max.shape[1]):
        n, sx, sy = zero, zero, zero
        for j in range(J):
            n += part_sums[j, 0, q]
            sx += part_sums[j, 1, q]
            sy += part_sums[j, 2, q]
        n = max(n, one)
        mx, my = sx / n, sy / n
        o, cq = np.uint64(q) * C, q % Q
        for ch in range(C):
            z = part_max[0, q, ch]
            for j in range(1, J):
                z = max(z, part_max[j, q, ch])
            v = mx * w_mean[0, ch] + my * w_mean[1, ch] + v_centre[cq, ch]
            store(out, o + ch, max(z - v, zero))
