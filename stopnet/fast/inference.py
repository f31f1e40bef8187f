"""StopNet's inference fast path: the same function as the trained model, computed with less work.

``optimize_for_inference(model)`` returns an ``InferenceStopNet`` that wraps a copy of an eval-mode
``StopNet`` (or the raster subclass' heads) and changes only how the numbers are computed:

1. **BatchNorm folding.** Every BatchNorm that follows a Conv2d / Linear is folded into it
   (``W' = k W``, ``b' = beta - k mu``, ``k = gamma / sqrt(var + eps)``).
2. **Per-agent-step decomposition of the pillar FC.** The FC is linear, so for a point p of agent
   step s in pillar q (augmentation ``[(xy - mean_q), (xy - centre_q)] / cell``)::

       FC(p) = u_s + M xy_p - v_q,   u_s = W_src src_s + b',   M = W_xy / scale + (W_a1 + W_a2) / cell,
                                      v_q = (W_a1 mean_q + W_a2 centre_q) / cell

   ``u_s`` is computed once per agent and history step (``src_s`` is the scaled state plus one-hots of
   kind, class and step, so ``u_s`` is a table row per class and step plus ``W_state state_s``: no
   source vectors are built; the CPU kernel folds the scales into ``W_state`` and computes ``u_s`` and
   the box itself), ``v_q`` once per pillar, and only ``M xy_p`` per point. Since ReLU is
   monotone, ``max_p ReLU(FC(p)) = ReLU(max_p (u_s + M xy_p) - v_q)``.
3. **Lattice pruning (exact).** The 8 x 8 points of one box at one step form an affine lattice, so
   ``u_s + M xy`` is affine along each lattice axis: a point whose two neighbours along one axis lie
   in the same pillar never holds a strict maximum (the larger neighbour is at least as large), and
   following larger neighbours always ends at a kept point. Only the kept points (4 for a box inside
   one pillar) enter the scatter-max; every point still counts for the pillar means. A box-step
   whose 4 lattice corners lie in one pillar has all its points there (pillars are convex): it adds
   n^2 points at its centre to that pillar's mean and its corners' maximum, with no per-point work
   (about half the box-steps of a pedestrian crowd). The result equals the reference up to
   floating-point rounding. On the CPU this whole item, with the pillar sums of item 2, is one numba
   kernel (``stopnet.fast.kernels.agent_pillar_max``; ``eval.scaling``, paper preset, 500 agents: the
   encoder 21.9 -> 11.1 ms); elsewhere it is torch ops (``FastPillarEncoder._agent_pillars``). The
   road and light points are one-hots plus a position, so their part of the FC is a table row too;
   a second kernel scatters them and turns the maxima and sums into the map, in the dense part's
   dtype (``finish_pillars``; ~20 torch ops before: 200 agents, interleaved, encoder 7.9 -> 5.8 ms p50).
4. **Buffer reuse** for the scatter-max output, and ``mallopt`` thresholds so that glibc keeps large
   freed blocks instead of returning them to the OS and page-faulting them in again on every call.
5. **bf16 weights and activations + channels_last** for the backbone and the occupancy head (the dense,
   GEMM-bound part; weights are converted once, unlike autocast which re-casts them on every call), and
   for the trajectory decoder's two patch convs (item 7); its FC and MLP stay fp32 (waypoints need
   metres of range at centimetre precision). The ReLUs and residual adds after the convs run as
   oneDNN post-ops of the convs on the CPU (``stopnet.fast.fused_conv``: no extra pass over each
   output), and the convs' weights are kept in oneDNN's blocked layout (``PackedWeights``; oneDNN
   reordered every weight on every call: paper preset, 200 agents, interleaved, dense part 42.0 ->
   37.8 ms p50, outputs bit-identical). ``tests/fast/test_inference.py`` checks the tolerance below.
6. **Upsample-and-sum as two GEMMs.** The backbone upsamples every stage's lateral map bilinearly to
   W x H and sums them. Bilinear interpolation is linear and separable (``U_y X U_x^T`` per channel),
   so the sum over stages is ``[U_y1 U_y2 U_y3] @ vstack(X_k U_xk^T)``: one GEMM over the stacked rows
   that writes the channels_last output once (paper preset, bf16, 2 threads: 4.3 ms instead of 21 ms
   for three ``F.interpolate`` calls and two full-resolution adds). On the CPU both passes run from
   the two nonzeros per row and column of each U (``stopnet.fast.kernels.upsample_sum_relu``; 30x
   fewer multiply-adds in the column pass, no broadcast copy or concatenation; interleaved, 4.4 ->
   3.6 ms min). The occupancy head's per-step 1 x 1 conv runs channels-last too, and its logits are
   returned as a view of that output ([B, H, W, T, C] in memory), with no transposing copy.
7. **Patches by a numba kernel** (CPU): the trajectory decoder's bilinear patches are sampled from the
   bf16 maps straight into the channels-last bf16 input of its first conv
   (``stopnet.fast.kernels.sample_patches_nhwc``), and its two convs run in bf16; ``grid_sample``
   needed fp32 copies of both 400 x 400 maps and a transposing concatenation. The kernel visits the
   agents in a spatial order (``locality_order``), so neighbours' patches share map cells in L2. The
   agent-state part of its FC is one kernel pass too (``add_agent_state_fc``).
8. **MultiPath decoding by a numba kernel** (CPU): after the head's MLP, the split into logits, deltas
   and log stds, the clamp, the anchors, the rotation to the scene frame and the marginal log stds in
   one pass per agent (``stopnet.fast.kernels.decode_multipath``; the torch ops made ~10 passes).
9. **The occupancy input as stamps** (CPU): the occupancy head's first conv reads the scene features
   and the current occupancy, a binary map with ~1% of its cells set; its occupancy part is added as
   the 3 x 3 stamps of the occupied cells, with the ReLU (``stopnet.fast.kernels.add_occupancy_relu``),
   instead of a dense conv of that map and a residual add (paper preset, 200 agents, interleaved:
   8.2 -> 6.5 ms p50 for the first conv). The map is rendered channels-last and stays bool; the
   patch sampler reads it as it is.
10. Optional ``torch.compile`` of the dense part (``compile=True``; a cold compile takes tens of seconds).

Stated tolerance of the bf16 path against fp32 (checked by the tests on random-weight models):
occupancy probabilities within ``OCCUPANCY_TOLERANCE`` absolute, trajectories within
``TRAJECTORY_TOLERANCE_M`` metres, mode probabilities within ``PROBABILITY_TOLERANCE``.
"""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import logging
import math
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from stopnet.batch import SceneBatch
from stopnet.fast.fused_conv import PackedWeights, conv2d_relu
from stopnet.fast.kernels import (
    add_agent_state_fc,
    add_occupancy_relu,
    agent_pillar_max,
    bits_of,
    call_kernel,
    decode_multipath,
    finish_pillars,
    kernel_threads,
    locality_order,
    render_boxes_hard,
    sample_patches_nhwc,
    upsample_sum_relu,
)
from stopnet.model.backbone import BasicBlock, ResNetBackbone
from stopnet.model.config import ModelConfig
from stopnet.model.frames import agent_pose
from stopnet.model.output import ModelOutput
from stopnet.model.patches import NUM_AGENT_STATE, agent_state_features, patch_offsets, sample_patches
from stopnet.model.pillars import NUM_AUGMENT, PillarEncoder
from stopnet.model.points import (
    EXTENT_SCALE,
    KIND_AGENT,
    KIND_LIGHT,
    KIND_ROAD,
    NUM_AGENT_TYPES,
    POSITION_SCALE,
    VELOCITY_SCALE,
    agent_state_source,
    densify_roads,
    feature_layout,
    lattice_offsets,
    light_source_features,
    road_source_features,
)
from stopnet.model.render import RENDER_EPS_M, current_boxes_and_layers, current_occupancy
from stopnet.model.trajectory_head import LOG_STD_MAX, LOG_STD_MIN, decode_to_scene
from stopnet.scene import HEADING, LENGTH, NUM_STATE, WIDTH, X, Y
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES

log = logging.getLogger(__name__)

OCCUPANCY_TOLERANCE = 0.02  # absolute, on probabilities
TRAJECTORY_TOLERANCE_M = 0.1  # [m]
PROBABILITY_TOLERANCE = 0.02  # absolute, on mode probabilities

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters
_MALLOC_TUNED = False


def tune_malloc(threshold_bytes: int = 1 << 30) -> bool:
    """Make glibc serve large blocks from the heap and keep freed memory (no mmap/munmap per call).

    Without this, every tensor over the default 128 KiB-32 MiB mmap threshold is mmapped fresh and
    page-faulted on first touch in every forward pass. Returns True when both settings were applied
    (False off glibc). Idempotent; call it once at process start.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return True
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(_M_MMAP_THRESHOLD, threshold_bytes) == 1
        ok &= libc.mallopt(_M_TRIM_THRESHOLD, 2 * threshold_bytes) == 1
    except (OSError, AttributeError):
        return False
    _MALLOC_TUNED = bool(ok)
    log.debug("mallopt thresholds set: %s", ok)
    return _MALLOC_TUNED


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold, in place, every eval-mode BatchNorm that directly follows a Conv2d or Linear sibling.

    "Follows" means the next child in registration order (``conv1, bn1``, ``Sequential(conv, bn)``),
    the convention of every StopNet module; the BatchNorm becomes ``nn.Identity``.
    """
    for child in module.children():
        fold_batchnorm(child)
    names = [n for n, _ in module.named_children()]
    for prev, cur in zip(names[:-1], names[1:]):
        a, b = getattr(module, prev), getattr(module, cur)
        if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
            setattr(module, prev, fuse_conv_bn_eval(a, b))
        elif isinstance(a, nn.Linear) and isinstance(b, nn.BatchNorm1d):
            setattr(module, prev, fuse_linear_bn_eval(a, b))
        else:
            continue
        setattr(module, cur, nn.Identity())
    return module


class FastPillarEncoder(nn.Module):
    """Batch -> pillar map [B, C, M, N] equal to ``PillarEncoder(build_points(batch))`` (see module docstring).

    Args:
        encoder: the trained (eval-mode) PillarEncoder.
        cfg: the model config (point layout, points per side, grid).
        kernels: on the CPU, compute the pillar map with the numba kernels ``agent_pillar_max`` and
            ``finish_pillars`` (False: the torch ops of ``_agent_pillars`` and ``forward``, which every
            device runs).
        dtype: dtype of the map the kernels write (the dense part's: no cast after); the torch ops
            return float32.
    """

    def __init__(
        self, encoder: PillarEncoder, cfg: ModelConfig, kernels: bool = True, dtype: torch.dtype = torch.float32
    ) -> None:
        super().__init__()
        self.cfg, self.grid, self.kernels, self.dtype = cfg, encoder.grid, kernels, dtype
        fused = encoder.linear
        if isinstance(encoder.norm, nn.BatchNorm1d):
            fused = fuse_linear_bn_eval(encoder.linear, encoder.norm)  # W' [C, F + 4], b' [C]
        w = fused.weight.detach()
        bias = fused.bias.detach() if fused.bias is not None else torch.zeros(w.shape[0])
        g = self.grid
        w_xy, w_src, w_aug = w[:, :2], w[:, 2:-NUM_AUGMENT], w[:, -NUM_AUGMENT:]
        self.register_buffer("w_src", w_src.t().contiguous())  # [F - 2, C]
        self.register_buffer("bias", bias.clone())  # [C]
        # An agent step's source vector is its scaled state plus one-hots (kind, class, step), so its
        # part of the FC is a table row per (class, step) plus W_state @ state (item 2).
        lay = {k: slice(v.start - 2, v.stop - 2) for k, v in feature_layout(cfg).items()}  # rows of w_src
        rows = self.w_src[lay["agent_class"]][:, None] + self.w_src[lay["time"]][None]  # [classes, H, C]
        self.register_buffer(
            "agent_table", (rows + self.bias + self.w_src[lay["kind"].start + KIND_AGENT]).flatten(0, 1)
        )
        self.register_buffer("w_state", self.w_src[lay["state"]].contiguous())  # [10, C]
        folded, constant = _fold_state_features(self.w_state)
        self.register_buffer("w_state_folded", folded)  # [NUM_STATE + 2, C] for the kernel
        self.register_buffer("agent_table_folded", self.agent_table + constant)
        # Road and light points: one-hots only, so their part of the FC is a table row: road type, or
        # light step and state (``static_rows``).
        roads = self.bias + self.w_src[lay["kind"].start + KIND_ROAD] + self.w_src[lay["road_type"]]  # [types, C]
        lights = self.w_src[lay["time"]][:, None] + self.w_src[lay["light_state"]][None]  # [H, states, C]
        lights = lights + self.bias + self.w_src[lay["kind"].start + KIND_LIGHT]
        self.register_buffer("static_table", torch.cat([roads, lights.flatten(0, 1)]).contiguous())
        self.register_buffer(
            "m_xy", (w_xy / POSITION_SCALE + (w_aug[:, :2] + w_aug[:, 2:]) / g.cell_m).t().contiguous()
        )  # [2, C]
        self.register_buffer("w_mean", (w_aug[:, :2] / g.cell_m).t().contiguous())  # [2, C]
        self.register_buffer("w_centre", (w_aug[:, 2:] / g.cell_m).t().contiguous())  # [2, C]
        self.register_buffer("lattice", lattice_offsets(cfg.points_per_side, w))  # [n] box-unit offsets
        centres = torch.from_numpy(g.cell_centers()).reshape(-1, 2)  # [M*N, 2] (flat = i * N + j)
        self.register_buffer("v_centre", centres @ self.w_centre)  # [M*N, C]
        self._zmax: torch.Tensor | None = None  # reused scatter-max buffer [B*M*N, C]
        self._part_max: torch.Tensor | None = None  # reused per-thread buffers of the kernel [J, B*M*N, C]

    def _keys(self, x: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | bool, scene: torch.Tensor) -> torch.Tensor:
        """Flat pillar keys b * M * N + i * N + j (as float, exact) of positions (x, y) [...] in scene
        ``scene`` (broadcast to [...]); -1 where invalid or outside the FOV. Same cells as ``Grid.cell_of``."""
        g = self.grid
        j = ((x + g.half_m) / g.cell_m).floor_()  # column, along +x
        i = ((y + g.half_m) / g.cell_m).floor_()  # row, along +y
        ok = (j >= 0) & (j < g.size) & (i >= 0) & (i < g.size) & valid
        key = i.mul_(g.size).add_(j).add_(scene * (g.size * g.size))
        return key.masked_fill_(~ok, -1.0)

    def _box_steps(self, batch: SceneBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Every valid box-step's part of the FC, ``u`` [V, C], and its box: scene, centre cx, cy, box
        length axis (ax, ay) and width axis (bx, by) [m], each [V]."""
        hist = batch.agent_history  # [B, A, H, 9]
        B, A, H, D = hist.shape
        steps = (batch.agent_history_valid & batch.agent_mask[..., None]).view(-1).nonzero().squeeze(1)  # [V] box-steps
        state = hist.reshape(-1, D).index_select(0, steps)  # [V, 9]
        agent_class = batch.agent_type.clamp(0, NUM_AGENT_TYPES - 1).view(-1).index_select(0, steps // H)  # [V]
        row = agent_class * H + steps % H  # (class, step) row of agent_table
        u = self.agent_table.index_select(0, row).addmm_(agent_state_source(state), self.w_state)  # [V, C]
        c, s = torch.cos(state[:, HEADING]), torch.sin(state[:, HEADING])
        box = {"scene": (steps // (A * H)).to(hist.dtype), "cx": state[:, X], "cy": state[:, Y]}
        box.update(ax=c * state[:, LENGTH], ay=s * state[:, LENGTH], bx=-s * state[:, WIDTH], by=c * state[:, WIDTH])
        return u, box

    def _static_rows(self, batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows of ``static_table`` of the road points [B, R] and of the light points at every step
        [B, L * H]; -1 where there is no point."""
        roads = batch.road_type.clamp(0, NUM_ROAD_TYPES - 1).masked_fill(~batch.road_mask, -1)
        H = batch.light_points.shape[2]
        step = torch.arange(H, device=roads.device) * NUM_LIGHT_STATES
        lights = NUM_ROAD_TYPES + step + batch.light_state.clamp(0, NUM_LIGHT_STATES - 1)  # [B, L, H]
        return roads, lights.masked_fill(~batch.light_valid, -1).flatten(1)

    def _pillars_kernel(self, batch: SceneBatch) -> torch.Tensor:
        """The pillar map [B, M, N, C] in ``dtype`` by the numba kernels: the agents (``agent_pillar_max``,
        one chunk of agent steps per thread, module docstring items 2 and 3), then the roads, lights and
        the map (``finish_pillars``)."""
        B, g = batch.batch_size, self.grid
        C, Q = self.bias.shape[0], g.size * g.size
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
        cos_sin = torch.stack([torch.cos(heading), torch.sin(heading)], 1)  # [B * A * H, 2], torch's like _box_steps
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
            np.float32(g.half_m),  # float32 like the torch keys (``_keys``)
            np.float32(g.cell_m),
            part_max.numpy(),
            part_sums.numpy(),
            self.cfg.points_per_side,
            part_max.shape[2],
            g.size,
            H,
            A * H,
        )

    def _agent_pillars(self, batch: SceneBatch) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], list[tuple]]:
        """The agents' part of the pillar maxima and means (module docstring, items 2 and 3) as torch ops
        (any device; ``_agent_pillars_kernel`` is the CPU version).

        Positions are kept as separate x and y planes (no [..., 2] tensors at the lattice size).

        Returns:
            maxima: (keys [K] int64, values [K, C]) pairs: candidates ``u_s + M xy`` for the scatter-max.
            sums: (keys [P] int64, weight, x [P], y [P]) tuples: every point's share of the pillar counts
                and position sums (key B * M * N: a point outside the FOV, counted in a discarded slot).
        """
        n = self.cfg.points_per_side
        B = batch.batch_size
        u, box = self._box_steps(batch)
        g = self.lattice

        def lattice(rows: torch.Tensor, cols: torch.Tensor, part: dict) -> tuple[torch.Tensor, ...]:
            """x, y [V', r, c] of the points of ``agent_box_points``, (centre + g_a along) + g_b across, and their keys."""
            p = {k: v[:, None, None] for k, v in part.items()}  # [V', 1, 1]
            x = (p["cx"] + rows[:, None] * p["ax"]) + cols * p["bx"]
            y = (p["cy"] + rows[:, None] * p["ay"]) + cols * p["by"]
            return x, y, self._keys(x, y, True, p["scene"])

        # A box-step whose 4 lattice corners share one pillar has all n x n points in it (pillars are
        # convex): it adds n^2 to the count, n^2 x centre to the sum, and its maximum is at a corner.
        ends = g[[0, -1]]
        corner_x, corner_y, corner_key = (t.reshape(-1, 4) for t in lattice(ends, ends, box))  # [V, 4]
        single = (corner_key[:, 0] >= 0) & (corner_key == corner_key[:, :1]).all(1)
        one, many = single.nonzero().squeeze(1), (~single).nonzero().squeeze(1)  # [V1], [V2]
        one_key = corner_key[:, 0].index_select(0, one).long()
        corners = torch.stack([corner_x.index_select(0, one), corner_y.index_select(0, one)], -1)  # [V1, 4, 2]
        maxima = [(one_key, torch.matmul(corners, self.m_xy).amax(1) + u.index_select(0, one))]
        area = float(n * n)
        sums = [(one_key, area, area * box["cx"].index_select(0, one), area * box["cy"].index_select(0, one))]
        # The others: every lattice point, pruned for the maximum (item 3).
        x, y, lat = lattice(g, g, {k: v.index_select(0, many) for k, v in box.items()})  # [V2, n, n]
        keep = lat >= 0
        if n >= 3:
            mid_u = lat[:, 1:-1, :]
            keep[:, 1:-1, :] &= (mid_u != lat[:, :-2, :]) | (mid_u != lat[:, 2:, :])
            mid_v = lat[:, :, 1:-1]
            keep[:, :, 1:-1] &= (mid_v != lat[:, :, :-2]) | (mid_v != lat[:, :, 2:])
        # NB: the two prunings read `lat`, not `keep`, so each uses the full lattice (as the proof needs).
        x, y, lat = x.view(-1), y.view(-1), lat.view(-1)
        idx = keep.view(-1).nonzero().squeeze(1)  # kept points, flat over [V2, n, n]
        kept_xy = torch.stack([x.index_select(0, idx), y.index_select(0, idx)], -1)  # [K, 2]
        z = u.index_select(0, many.index_select(0, idx // (n * n))).addmm_(kept_xy, self.m_xy)  # [K, C], in place
        maxima.append((lat.index_select(0, idx).long(), z))
        outside = B * self.grid.size * self.grid.size  # the discarded slot after the last pillar (see forward)
        sums.append((lat.masked_fill(lat < 0, outside).long(), 1.0, x, y))
        return maxima, sums

    @torch.inference_mode()
    def forward(self, batch: SceneBatch) -> torch.Tensor:
        cfg, g = self.cfg, self.grid
        batch = densify_roads(batch, cfg.road_point_spacing_m)
        B = batch.batch_size
        if self.kernels and self.bias.device.type == "cpu":
            return self._pillars_kernel(batch).permute(0, 3, 1, 2)  # [B, C, M, N], channels_last in memory
        C, Q = self.bias.shape[0], g.size * g.size
        if self._zmax is None or self._zmax.shape != (B * Q, C) or self._zmax.device != self.bias.device:
            self._zmax = torch.empty(B * Q, C, device=self.bias.device)
        zmax = self._zmax.fill_(float("-inf"))  # the scatter-max buffer, reused
        sums = torch.zeros(3, B * Q + 1, device=self.bias.device)  # counts, x and y sums; the last slot is discarded
        maxima, point_sums = self._agent_pillars(batch)
        # Road and light points: one point per source.
        scenes = torch.arange(B, device=batch.road_points.device, dtype=batch.road_points.dtype)
        road = (batch.road_points, batch.road_mask, scenes[:, None], road_source_features(batch, cfg))  # [B, R, ...]
        lights = (batch.light_points, batch.light_valid, scenes[:, None, None], light_source_features(batch, cfg))
        for xy, valid, scene, source in (road, lights):  # lights: [B, L, H, ...]
            key = self._keys(xy[..., 0], xy[..., 1], valid, scene)
            sel = key >= 0
            k, p = key[sel].long(), xy[sel]
            maxima.append((k, torch.addmm(self.bias, source[sel], self.w_src).addmm_(p, self.m_xy)))
            point_sums.append((k, 1.0, p[:, 0], p[:, 1]))
        # Pillar counts and means over every point (points outside the FOV land in the last, discarded slot).
        count, total_x, total_y = sums
        for key, weight, x, y in point_sums:
            count.index_add_(0, key, count.new_full(key.shape, weight))
            total_x.index_add_(0, key, x)
            total_y.index_add_(0, key, y)
        count = count[:-1]
        mean = torch.stack([total_x[:-1], total_y[:-1]], -1) / count.clamp(min=1)[:, None]  # [B*Q, 2]
        v = torch.mm(mean, self.w_mean).view(B, Q, C).add_(self.v_centre).view(B * Q, C)  # [B*Q, C]
        # Scatter-max of u + M xy, then ReLU(max - v) (0 in empty pillars, whose max is -inf).
        for keys, z in maxima:
            zmax.scatter_reduce_(0, keys[:, None].expand(-1, C), z, reduce="amax", include_self=True)  # no concat copy
        out = torch.sub(zmax, v).relu_()
        return out.view(B, g.size, g.size, C).permute(0, 3, 1, 2)  # [B, C, M, N], channels_last in memory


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


def interpolation_matrix(n_in: int, n_out: int) -> torch.Tensor:
    """[n_out, n_in] weights of ``F.interpolate(mode="linear", align_corners=False)`` from n_in to n_out
    samples (taken from F.interpolate itself, so they equal its weights exactly)."""
    eye = torch.eye(n_in)[None]  # [1, n_in (as channels), n_in]
    return F.interpolate(eye, size=n_out, mode="linear", align_corners=False)[0].t().contiguous()


class FastBackbone(nn.Module):
    """``ResNetBackbone.forward`` with the lateral upsample-and-sum as two GEMMs (module docstring, item 6).

    Output [B, D, H, W] in channels_last memory (a permuted view of [B, H, W, D]). With ``kernels`` on
    the CPU, for channels-last maps, the upsample-and-sum is the numba kernel ``upsample_sum_relu``
    instead, from the two nonzeros per row and column of each stage's interpolation matrices
    (paper preset, bf16, interleaved with the GEMM and row-kernel path it replaced: 4.4 -> 3.6 ms min).
    """

    def __init__(self, backbone: ResNetBackbone, kernels: bool = False, packed: PackedWeights | None = None) -> None:
        super().__init__()
        self.stages, self.laterals, self.out_size = backbone.stages, backbone.laterals, backbone.out_size
        self.kernels, self.packed = kernels, packed
        self._weights: dict[tuple, tuple] = {}  # per stage shapes and dtype

    def _interpolation(self, shapes: list, like: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Column matrices [W, w_k] per stage and the stacked row matrix [H, sum h_k] (cached)."""
        key = (tuple(shapes), like.dtype, like.device)
        if key not in self._weights:
            S = self.out_size
            cols = [interpolation_matrix(w, S).to(like) for _, w in shapes]
            rows = torch.cat([interpolation_matrix(h, S) for h, _ in shapes], 1).to(like)
            self._weights[key] = (cols, rows)
        return self._weights[key]

    def _taps(self, shapes: list, D: int) -> tuple[np.ndarray, ...]:
        """The interpolation as the arguments of ``upsample_sum_relu`` (cached): where each stage row
        starts in the flat stage maps [sum_k h_k w_k D] and its stage [R]; each stage's two input
        columns per output column and their weights [K, S, 2]; each stage's two rows (numbered over
        all R stage rows) per output row and their weights [K, S, 2]."""
        key = ("taps", tuple(shapes), D)
        if key not in self._weights:
            starts = np.cumsum([0] + [h * w * D for h, w in shapes[:-1]])
            row_starts = np.concatenate([s + w * D * np.arange(h) for s, (h, w) in zip(starts, shapes)])
            row_stages = np.concatenate([np.full(h, k) for k, (h, _) in enumerate(shapes)])
            first_rows = np.cumsum([0] + [h for h, _ in shapes[:-1]])

            def taps(sizes: list[int], offsets: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
                """[K, S, 2] inputs (+ offsets[k]) and weights of each output: bilinear has two."""
                nonzeros = [interpolation_matrix(n, self.out_size).topk(2, dim=1) for n in sizes]
                index = torch.stack([t.indices + o for t, o in zip(nonzeros, offsets)])
                return index, torch.stack([t.values for t in nonzeros])

            cols, col_weights = taps([w for _, w in shapes], [0] * len(shapes))
            rows, row_weights = taps([h for h, _ in shapes], first_rows.tolist())
            arrays = (row_starts, row_stages, cols, col_weights, rows, row_weights)
            self._weights[key] = tuple(np.ascontiguousarray(np.asarray(a)) for a in arrays)
        return self._weights[key]

    def _upsample_sum_kernel(self, lateral_maps: list[torch.Tensor]) -> torch.Tensor:
        """``upsample_sum_relu`` on the stage maps [B, h_k, w_k, D] -> [B, S, S, D]."""
        B, D, S = lateral_maps[0].shape[0], lateral_maps[0].shape[-1], self.out_size
        taps = self._taps([tuple(m.shape[1:3]) for m in lateral_maps], D)
        x = torch.cat([m.reshape(B, -1) for m in lateral_maps], 1)  # [B, sum_k h_k w_k D] (small)
        out = torch.empty(B, S, S, D, dtype=x.dtype)
        kernel_threads()
        call_kernel(upsample_sum_relu, bits_of(x.view(-1)), *taps, bits_of(out.view(-1)), B, S, D, len(lateral_maps))
        return out

    def _conv(self, x: torch.Tensor, layer: nn.Module) -> torch.Tensor:
        """A lateral or downsample layer, (conv, folded BatchNorm), as ``conv2d_relu`` without the ReLU."""
        if not (isinstance(layer[0], nn.Conv2d) and isinstance(layer[1], nn.Identity)):
            return layer(x)
        return conv2d_relu(x, layer[0], relu=False, packed=self.packed)

    def _block(self, block: BasicBlock, x: torch.Tensor) -> torch.Tensor:
        """``BasicBlock.forward`` (BatchNorm folded) with the ReLUs and the residual add fused into the convs."""
        if not (isinstance(block.bn1, nn.Identity) and isinstance(block.bn2, nn.Identity)):
            return block(x)  # BatchNorms not folded (``fold_batchnorm``): nothing to fuse into
        identity = x if block.downsample is None else self._conv(x, block.downsample)
        h = conv2d_relu(x, block.conv1, packed=self.packed)
        return conv2d_relu(h, block.conv2, residual=identity, packed=self.packed)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lateral_maps = []
        for stage, lateral in zip(self.stages, self.laterals):
            for block in stage:
                x = self._block(block, x)
            stage_map = self._conv(x, lateral)  # [B, D, h_k, w_k]
            lateral_maps.append(stage_map.permute(0, 2, 3, 1))  # [B, h_k, w_k, D] (a view when channels_last)
        B, D, S = x.shape[0], lateral_maps[0].shape[-1], self.out_size
        if self.kernels and x.device.type == "cpu" and all(m.is_contiguous() for m in lateral_maps):
            return self._upsample_sum_kernel(lateral_maps).permute(0, 3, 1, 2)  # [B, D, H, W], channels_last
        cols, rows = self._interpolation([m.shape[1:3] for m in lateral_maps], lateral_maps[0])
        along_x = torch.cat([torch.matmul(c, m) for c, m in zip(cols, lateral_maps)], 1)  # [B, sum h_k, W, D]
        out = torch.matmul(rows, along_x.reshape(B, -1, S * D)).relu_()  # [B, H, W * D]
        return out.view(B, S, S, D).permute(0, 3, 1, 2)  # [B, D, H, W], channels_last


class InferenceStopNet(nn.Module):
    """An eval-only StopNet with the fast path; ``forward(batch) -> ModelOutput`` like the original (fp32 outputs)."""

    def __init__(
        self, model: nn.Module, dtype: torch.dtype | None, channels_last: bool, compile: bool, kernels: bool = True
    ) -> None:
        super().__init__()
        self.model, self.kernels = model, kernels
        self.cfg: ModelConfig = model.cfg
        self.dtype = dtype
        self.channels_last = channels_last
        self.fast_encoder = (
            FastPillarEncoder(model.encoder, model.cfg, kernels, dtype or torch.float32)
            if isinstance(model.encoder, PillarEncoder)
            else None
        )
        # The dense part's kernels (a numba call stops tracing, so none under compile; channels-last maps).
        self.dense_kernels = kernels and not compile and channels_last
        self.packed = None if compile else PackedWeights()  # the convs' weights in oneDNN's layout
        self.backbone = FastBackbone(model.backbone, self.dense_kernels, self.packed)
        if model.occupancy_head is not None:
            head = model.occupancy_head
            layers = [type(m) for m in head.shared]
            if layers != [nn.Conv2d, nn.Identity, nn.ReLU] * 2:
                raise ValueError(
                    f"InferenceStopNet expects the occupancy head's conv, BatchNorm (folded), ReLU x 2, got {layers}"
                )
            self._occupancy_convs = (head.shared[0], head.shared[3])
            D = model.backbone.laterals[0][0].out_channels  # scene feature channels; the rest is current occupancy
            w = head.shared[0].weight  # the first conv split by input channel (``_occupancy``)
            for name, part in (("occupancy_w_features", w[:, :D]), ("occupancy_w_now", w[:, D:])):
                self.register_buffer(name, part.contiguous(memory_format=torch.channels_last), persistent=False)
            stamps = w[:, D:].float().permute(2, 3, 1, 0).contiguous()  # [3, 3, C, hidden] for add_occupancy_relu
            self.register_buffer("occupancy_stamps", stamps, persistent=False)
        self._patches: torch.Tensor | None = None  # reused patch buffer of the kernel path
        if model.patch_encoder is not None:
            self._split_patch_fc(model.patch_encoder)
        self._dense = torch.compile(self._dense_impl, dynamic=False) if compile else self._dense_impl

    def _split_patch_fc(self, enc: nn.Module) -> None:
        """The patch encoder's FC weights split into the conv-output part, its columns in channels-last
        (p, p, ch) order, and the agent-state part (``_agent_features`` skips the NCHW copy and the concat;
        its convs' ReLUs run fused, ``conv2d_relu``)."""
        layers = [type(m) for m in (*enc.convs, *enc.fc)]
        if layers != [nn.Conv2d, nn.ReLU, nn.Conv2d, nn.ReLU, nn.Linear, nn.ReLU]:
            raise ValueError(
                f"InferenceStopNet expects the patch encoder as (conv, ReLU) x 2, Linear, ReLU, got {layers}"
            )
        linear, ch = enc.fc[0], enc.convs[-2].out_channels
        n_patch = linear.in_features - (NUM_AGENT_STATE if enc.with_state else 0)
        p = math.isqrt(n_patch // ch)
        w = linear.weight  # [F, ch * p * p (+ state)]
        w_patch = w[:, :n_patch].reshape(-1, ch, p, p).permute(0, 2, 3, 1).reshape(-1, n_patch)
        self.register_buffer("patch_fc_w_patch", w_patch.t().contiguous(), persistent=False)  # [p * p * ch, F]
        self.register_buffer("patch_fc_w_state", w[:, n_patch:].t().contiguous(), persistent=False)  # [state, F]
        self.register_buffer("patch_fc_bias", linear.bias.detach().clone(), persistent=False)  # [F]

    def encode_input(self, batch: SceneBatch) -> torch.Tensor:
        """The input of the dense part: the pillar map [B, C, M, N] (channels_last, in the dense part's dtype
        when the kernels write it, else fp32), or the raster model's rendered image (fp32)."""
        if self.fast_encoder is not None:
            return self.fast_encoder(batch)
        return self.model.render(batch)

    def _dense_impl(
        self, x: torch.Tensor, occ_now: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(Raster stem,) backbone, occupancy head in ``dtype`` on x and the current occupancy (bool
        [B, C, H, W], ``_current_occupancy``) -> (features [B, D, H, W] in ``dtype`` and the current
        occupancy, channels_last; occupancy logits fp32 [B, C, T, H, W] | None). The occupancy stays
        bool where the dense kernels run (``_dense_kernels_on``: they read it as is), else it is
        converted to ``dtype``.
        Under ``compile=True`` no numba kernel runs in here, so it can be traced.

        ``StopNet.decode_features`` concatenates features and current occupancy; here they stay apart
        (no full-resolution copy): the occupancy head's first conv is split by input channel, and the
        patch sampler reads both maps.
        """
        model = self.model
        dtype = self.dtype or torch.float32
        x = x.to(dtype)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if self.fast_encoder is None:
            x = model.encoder(x)  # raster stem
        features = self.backbone(x)  # [B, D, H, W]
        if not self._dense_kernels_on(features):
            occ_now = occ_now.to(dtype)  # [B, C, H, W]
            if self.channels_last:
                occ_now = occ_now.contiguous(memory_format=torch.channels_last)
        logits = None if model.occupancy_head is None else self._occupancy(features, occ_now)
        return features, occ_now, logits

    def _kernels_on(self, t: torch.Tensor) -> bool:
        """Whether the per-agent numba kernels run on t (``kernels``, and t on the CPU)."""
        return self.kernels and t.device.type == "cpu"

    def _dense_kernels_on(self, t: torch.Tensor) -> bool:
        """Whether the dense part's numba kernels run on t (``dense_kernels``, and t on the CPU)."""
        return self.dense_kernels and t.device.type == "cpu"

    def _current_occupancy(self, batch: SceneBatch) -> torch.Tensor:
        """``current_occupancy`` (bool [B, C, H, W]); on the CPU by the numba kernel ``render_boxes_hard``
        (500 agents: each box over its own cells, not the largest box's window), channels_last."""
        data = self.cfg.data
        if not self._kernels_on(batch.agent_history):
            return current_occupancy(batch, data)
        boxes, layer = current_boxes_and_layers(batch, data)
        g = data.occupancy_grid
        out = torch.zeros(batch.batch_size, g.size, g.size, data.num_occupancy_classes, dtype=torch.bool)
        args = (np.float32(g.half_m), np.float32(g.cell_m), np.float32(RENDER_EPS_M), out.numpy())
        call_kernel(render_boxes_hard, boxes.float().contiguous().numpy(), layer.contiguous().numpy(), *args)
        return out.permute(0, 3, 1, 2)  # [B, C, H, W], channels_last

    def _occupancy(self, features: torch.Tensor, occ_now: torch.Tensor) -> torch.Tensor:
        """``OccupancyHead`` on ``cat([features, occ_now])`` with its first conv split by input channel
        (no concatenated full-resolution copy) -> fp32 [B, C, T, H, W], a view of the per-step 1 x 1
        conv's output in the convs' memory format (channels_last: [B, H, W, T, C] in memory; no
        transposing copy: paper preset, the 1 x 1 conv and widening 2.3-2.6 -> 1.7 ms p50 against
        the [T * C, H * W] GEMM it replaced, 2 threads, interleaved, bit-identical logits).

        The occupancy part of the first conv: with the dense kernels the stamps of the occupied cells
        (``add_occupancy_relu``, which also applies the ReLU; 2 input channels at 400 x 400: the dense
        conv and the residual add took 4.4 ms of 10); else a conv whose output is added, and the ReLU
        applied, inside the feature conv (``conv2d_relu``)."""
        head = self.model.occupancy_head
        first, second = self._occupancy_convs
        if self._dense_kernels_on(features):
            h = conv2d_relu(features, first, self.occupancy_w_features, first.bias, relu=False, packed=self.packed)
            B, hidden, H, W = h.shape
            kernel_threads()
            call_kernel(
                add_occupancy_relu,
                bits_of(h.permute(0, 2, 3, 1).view(-1)),  # channels_last: a view
                bits_of(occ_now.permute(0, 2, 3, 1).contiguous().view(-1)),
                self.occupancy_stamps.numpy(),
                B,
                H,
                occ_now.shape[1],
                hidden,
            )
        else:
            h = conv2d_relu(occ_now, first, self.occupancy_w_now, first.bias, relu=False, packed=self.packed)
            h = conv2d_relu(features, first, self.occupancy_w_features, None, residual=h, packed=self.packed)
        h = conv2d_relu(h, second, packed=self.packed)  # [B, hidden, H, W]
        logits = conv2d_relu(h, head.per_step, relu=False, packed=self.packed).float()  # [B, T * C, H, W]
        B, _, H, W = logits.shape
        return logits.view(B, head.future_steps, head.num_classes, H, W).transpose(1, 2)  # a view

    def _agent_features(
        self,
        features: torch.Tensor,
        occ_now: torch.Tensor,
        batch: SceneBatch,
        origin: torch.Tensor,
        heading: torch.Tensor,
    ) -> torch.Tensor:
        """``AgentPatchEncoder`` on ``cat([features, occ_now])`` -> [B, A, F]: patches of both maps joined along
        channels in the channels-last layout the first conv is fastest in, its two convs in the dense part's
        dtype (bf16: 1.9 -> 1.2 ms at 500 agents), its FC in fp32; with the kernels on the CPU the FC's
        agent-state part is ``add_agent_state_fc`` (one pass; the torch ops of ``agent_state_features``
        were ~15 small ops)."""
        enc = self.model.patch_encoder
        B, A = batch.agent_mask.shape
        kernels = self._kernels_on(features)
        if kernels:
            patches = self._patches_kernel(features, occ_now, origin, heading)
        else:  # grid_sample per map (fp32 channels_last, where it is fastest), joined channels-last
            patches = torch.cat(
                [
                    sample_patches(m.float(), enc.grid, origin, heading, enc.size, enc.spacing_m).permute(0, 1, 3, 4, 2)
                    for m in (features, occ_now)
                ],
                -1,
            )  # [B, A, P, P, D + C]
        first, second = enc.convs[0], enc.convs[2]  # each followed by a ReLU (checked in _split_patch_fc)
        z = patches.to(first.weight.dtype).flatten(0, 1).permute(0, 3, 1, 2)  # the dense part's dtype
        z = conv2d_relu(conv2d_relu(z, first, packed=self.packed), second, packed=self.packed)  # [B * A, ch, p, p]
        z = z.permute(0, 2, 3, 1).reshape(B * A, -1).float()  # [B * A, p * p * ch]: a view when channels_last
        out = torch.addmm(self.patch_fc_bias, z, self.patch_fc_w_patch)  # the FC, split by input (no concat)
        if enc.with_state and kernels:
            current = batch.agent_history[:, :, -1].reshape(B * A, -1).float().contiguous()
            call_kernel(
                add_agent_state_fc,
                current.numpy(),
                bits_of(batch.agent_history_valid[:, :, -1].reshape(-1).contiguous()),
                batch.agent_type.reshape(-1).contiguous().numpy(),
                self.patch_fc_w_state.numpy(),
                np.float32(VELOCITY_SCALE),
                np.float32(EXTENT_SCALE),
                out.numpy(),
                NUM_AGENT_TYPES,
            )
        elif enc.with_state:
            out.addmm_(agent_state_features(batch).reshape(B * A, -1), self.patch_fc_w_state)
        return out.relu_().view(B, A, -1)

    def _patches_kernel(
        self, features: torch.Tensor, occ_now: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor
    ) -> torch.Tensor:
        """The patches of ``sample_patches`` on both maps (channels-last [B, *, H, W]: features in the dense
        part's dtype, occupancy in it or bool), by the numba kernel ``sample_patches_nhwc`` (agents in
        ``locality_order``), written once into [B, A, P, P, D + C] of that dtype (channels last): bf16
        maps are read and written as bf16, never converted."""
        enc = self.model.patch_encoder
        dtype = features.dtype
        maps = [m.permute(0, 2, 3, 1).contiguous() for m in (features, occ_now)]  # [B, H, W, D_m], no copy
        B, A = origin.shape[:2]
        P, g = enc.size, enc.grid
        offsets = patch_offsets(P, enc.spacing_m, origin.float()).numpy()
        D, C = (m.shape[-1] for m in maps)
        shape = (B, A, P, P, D + C)
        if self._patches is None or self._patches.shape != shape or self._patches.dtype != dtype:
            self._patches = torch.empty(shape, dtype=dtype)  # reused: the convs consume it within the call
        out = self._patches
        origin, heading = origin.float().contiguous(), heading.float().contiguous()
        kernel_threads()
        for b in range(B):
            call_kernel(
                sample_patches_nhwc,
                bits_of(maps[0][b].reshape(-1)),
                bits_of(maps[1][b].reshape(-1)),
                origin[b].numpy(),
                heading[b].numpy(),
                locality_order(origin[b].numpy()),
                offsets,
                np.float32(g.half_m),
                np.float32(g.cell_m),
                bits_of(out[b].reshape(-1)),
                D,
                C,
                g.size,
            )
        return out

    @torch.inference_mode()
    def forward(self, batch: SceneBatch, timing: dict[str, float] | None = None) -> ModelOutput:
        """Batch -> ModelOutput; ``timing``, when given, receives the wall time [s] of each stage:
        "encoder" (pillars, or the raster render), "dense" (backbone, current occupancy, occupancy head)
        and "agents" (patches and trajectory decoder)."""
        clock = _StageClock(timing, batch.agent_history.device)
        x = self.encode_input(batch)
        clock("encoder")
        features, occ_now, logits = self._dense(x, self._current_occupancy(batch))
        clock("dense")
        model = self.model
        out = ModelOutput(occupancy_logits=logits)
        if model.trajectory_head is not None:  # per-agent part in fp32, as in StopNet.heads
            origin, heading = agent_pose(batch.agent_history)  # [B, A, 2], [B, A]
            agent_features = self._agent_features(features, occ_now, batch, origin, heading)  # [B, A, F]
            if self._kernels_on(agent_features):
                out.anchor_logits, out.trajectories, out.log_std = self._decode_kernel(agent_features, origin, heading)
            else:
                logits, deltas, log_std = model.trajectory_head(agent_features, model.anchors)
                out.anchor_logits = logits
                out.trajectories, out.log_std = decode_to_scene(model.anchors, deltas, log_std, origin, heading)
        clock("agents")
        return out

    def _decode_kernel(
        self, agent_features: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``MultiPathHead`` + ``decode_to_scene`` with the post-MLP part as the numba kernel ``decode_multipath``
        -> (logits [B, A, K], trajectories [B, A, K, T, 2], log_std [B, A, K, T, 2]), scene frame."""
        head, anchors = self.model.trajectory_head, self.model.anchors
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


class _StageClock:
    """Records the wall time since the previous call under a stage name (no-op without a dict)."""

    def __init__(self, timing: dict[str, float] | None, device: torch.device) -> None:
        self.timing, self.cuda = timing, device.type == "cuda"
        self.last = time.perf_counter()

    def __call__(self, stage: str) -> None:
        if self.timing is None:
            return
        if self.cuda:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.timing[stage] = now - self.last
        self.last = now


def optimize_for_inference(
    model: nn.Module,
    dtype: torch.dtype | None = torch.bfloat16,
    channels_last: bool = True,
    compile: bool = False,
    kernels: bool = True,
) -> InferenceStopNet:
    """A fast, eval-only copy of a StopNet (or raster) model; the original is left untouched.

    Args:
        model: a ``StopNet`` (``stopnet.model.stopnet``) or subclass.
        dtype: dtype of the backbone and occupancy head (None keeps fp32: only the exact
            rewrites — BN folding, decomposed pillar FC, pruning, buffers — are applied).
        channels_last: run the convolutions in NHWC memory format.
        compile: ``torch.compile`` the dense part (slow first call).
        kernels: on the CPU, run the per-agent loops as numba kernels (``stopnet.fast.kernels``;
            False: the torch ops that every device runs).
    """
    tune_malloc()
    fast = copy.deepcopy(model).eval()
    for p in fast.parameters():
        p.requires_grad_(False)
    fold_batchnorm(fast)
    if dtype is not None:  # weights stored in dtype once (autocast would re-cast them on every call)
        for part in (
            fast.backbone,
            fast.occupancy_head,
            None if isinstance(fast.encoder, PillarEncoder) else fast.encoder,
            None if fast.patch_encoder is None else fast.patch_encoder.convs,
        ):
            if part is not None:
                part.to(dtype)
    if channels_last:
        fast = fast.to(memory_format=torch.channels_last)
    return InferenceStopNet(fast, dtype, channels_last, compile, kernels).eval()
