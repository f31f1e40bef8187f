"""StopNet's inference fast path: the same function as the trained model, computed with less work.

``optimize_for_inference(model)`` returns an ``InferenceStopNet`` that wraps a copy of an eval-mode
``StopNet`` (or the raster subclass' heads) and changes only how the numbers are computed:

1. **BatchNorm folding.** Every BatchNorm that follows a Conv2d / Linear is folded into it
   (``W' = k W``, ``b' = beta - k mu``, ``k = gamma / sqrt(var + eps)``).
2. **Per-agent-step decomposition of the pillar FC.** The FC is linear, so for a point p of agent
   step s in pillar q (augmentation ``[(xy - mean_q), (xy - centre_q)] / cell``)::

       FC(p) = u_s + M xy_p - v_q,   u_s = W_src src_s + b',   M = W_xy / scale + (W_a1 + W_a2) / cell,
                                      v_q = (W_a1 mean_q + W_a2 centre_q) / cell

   ``u_s`` is computed once per agent and history step, ``v_q`` once per pillar, and only ``M xy_p``
   per point. Since ReLU is monotone, ``max_p ReLU(FC(p)) = ReLU(max_p (u_s + M xy_p) - v_q)``.
3. **Lattice pruning (exact).** The 8 x 8 points of one box at one step form an affine lattice, so
   ``u_s + M xy`` is affine along each lattice axis: a point whose two neighbours along one axis lie
   in the same pillar never holds a strict maximum (the larger neighbour is at least as large), and
   following larger neighbours always ends at a kept point. Only the kept points (4 for a box inside
   one pillar) enter the scatter-max; every point still counts for the pillar means. The result
   equals the reference up to floating-point rounding.
4. **Buffer reuse** for the scatter-max output, and ``mallopt`` thresholds so that glibc keeps large
   freed blocks instead of returning them to the OS and page-faulting them in again on every call.
5. **bf16 weights and activations + channels_last** for the backbone and the occupancy head (the dense,
   GEMM-bound part; weights are converted once, unlike autocast which re-casts them on every call); the per-agent trajectory decoder stays fp32 (it is cheap, and waypoints need metres of
   range at centimetre precision). ``tests/model/test_inference.py`` checks the tolerance below.
6. Optional ``torch.compile`` of the dense part (``compile=True``; a cold compile takes tens of seconds).

Stated tolerance of the bf16 path against fp32 (checked by the tests on random-weight models):
occupancy probabilities within ``OCCUPANCY_TOLERANCE`` absolute, trajectories within
``TRAJECTORY_TOLERANCE_M`` metres, mode probabilities within ``PROBABILITY_TOLERANCE``.
"""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import logging

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from stopnet.batch import SceneBatch
from stopnet.model.config import ModelConfig
from stopnet.model.frames import agent_pose
from stopnet.model.output import ModelOutput
from stopnet.model.patches import agent_state_features, sample_patches
from stopnet.model.pillars import NUM_AUGMENT, PillarEncoder
from stopnet.model.points import (
    POSITION_SCALE,
    agent_source_features,
    light_source_features,
    road_source_features,
)
from stopnet.model.render import current_occupancy
from stopnet.model.trajectory_head import decode_to_scene
from stopnet.scene import HEADING, LENGTH, WIDTH, X, Y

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
    """

    def __init__(self, encoder: PillarEncoder, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg, self.grid = cfg, encoder.grid
        fused = encoder.linear
        if isinstance(encoder.norm, nn.BatchNorm1d):
            fused = fuse_linear_bn_eval(encoder.linear, encoder.norm)  # W' [C, F + 4], b' [C]
        w = fused.weight.detach()
        bias = fused.bias.detach() if fused.bias is not None else torch.zeros(w.shape[0])
        g = self.grid
        w_xy, w_src, w_aug = w[:, :2], w[:, 2:-NUM_AUGMENT], w[:, -NUM_AUGMENT:]
        self.register_buffer("w_src", w_src.t().contiguous())  # [F - 2, C]
        self.register_buffer("bias", bias.clone())  # [C]
        self.register_buffer(
            "m_xy", (w_xy / POSITION_SCALE + (w_aug[:, :2] + w_aug[:, 2:]) / g.cell_m).t().contiguous()
        )  # [2, C]
        self.register_buffer("w_mean", (w_aug[:, :2] / g.cell_m).t().contiguous())  # [2, C]
        self.register_buffer("w_centre", (w_aug[:, 2:] / g.cell_m).t().contiguous())  # [2, C]
        centres = torch.from_numpy(g.cell_centers()).reshape(-1, 2)  # [M*N, 2] (flat = i * N + j)
        self.register_buffer("v_centre", centres @ self.w_centre)  # [M*N, C]
        self._zmax: torch.Tensor | None = None  # reused scatter-max buffer [B*M*N, C]

    def _keys(self, xy: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Flat pillar keys b * M * N + i * N + j (as float, exact) of positions [B, ..., 2]; -1 where
        invalid or outside the FOV. Same cells as ``Grid.cell_of``."""
        g = self.grid
        cell = ((xy + g.half_m) / g.cell_m).floor_()  # [..., 2] (col j, row i)
        ok = valid & ((cell >= 0) & (cell < g.size)).all(-1)
        b = torch.arange(xy.shape[0], device=xy.device, dtype=xy.dtype).view(-1, *([1] * (xy.dim() - 2)))
        key = (cell[..., 1] * g.size + cell[..., 0]).add_(b * (g.size * g.size))
        return key.masked_fill_(~ok, -1.0)

    def _lattice(self, batch: SceneBatch) -> torch.Tensor:
        """[B, A, H, n, n, 2] the points of ``stopnet.model.points.agent_box_points`` (length axis, width axis)."""
        n = self.cfg.points_per_side
        hist = batch.agent_history  # [B, A, H, 9]
        c, s = torch.cos(hist[..., HEADING]), torch.sin(hist[..., HEADING])
        along = torch.stack([c, s], -1) * hist[..., LENGTH, None]  # [B, A, H, 2]
        across = torch.stack([-s, c], -1) * hist[..., WIDTH, None]
        g = (torch.arange(n, device=hist.device, dtype=hist.dtype) + 0.5) / n - 0.5  # [n]
        u = g[:, None, None] * along[..., None, None, :]  # [B, A, H, n, 1, 2]
        v = g[None, :, None] * across[..., None, None, :]  # [B, A, H, 1, n, 2]
        return (hist[..., None, None, [X, Y]] + u) + v  # [B, A, H, n, n, 2]

    @torch.inference_mode()
    def forward(self, batch: SceneBatch) -> torch.Tensor:
        cfg, g = self.cfg, self.grid
        B = batch.batch_size
        n, C, Q = cfg.points_per_side, self.bias.shape[0], g.size * g.size
        dump = B * Q  # count/sum slot of points without a pillar
        # Agents: every lattice point counts for the pillar means; only unpruned ones enter the max.
        axy = self._lattice(batch)  # [B, A, H, n, n, 2]
        valid = (batch.agent_history_valid & batch.agent_mask[..., None])[..., None, None]
        lat = self._keys(axy, valid)  # [B, A, H, n, n] float keys, -1 = none
        keep = lat >= 0
        if n >= 3:
            mid_u = lat[..., 1:-1, :]
            keep[..., 1:-1, :] &= (mid_u != lat[..., :-2, :]) | (mid_u != lat[..., 2:, :])
            mid_v = lat[..., :, 1:-1]
            keep[..., :, 1:-1] &= (mid_v != lat[..., :, :-2]) | (mid_v != lat[..., :, 2:])
        # NB: the two prunings read `lat`, not `keep`, so each uses the full lattice (as the proof needs).
        idx = keep.view(-1).nonzero().squeeze(1)  # kept points, flat over [B, A, H, n, n]
        step = idx // (n * n)  # their agent step (flat over [B, A, H])
        kxy = axy.view(-1, 2).index_select(0, idx)  # [P', 2]
        u_agent = torch.addmm(self.bias, agent_source_features(batch, cfg).flatten(0, 2), self.w_src)  # [B*A*H, C]
        z_agent = torch.addmm(u_agent.index_select(0, step), kxy, self.m_xy)  # [P', C]
        key_agent = lat.view(-1).index_select(0, idx).long()
        # Road and light points: one point per source.
        rkey = self._keys(batch.road_points, batch.road_mask)  # [B, R]
        lkey = self._keys(batch.light_points, batch.light_valid)  # [B, L, H]
        rsel, lsel = rkey >= 0, lkey >= 0
        u_road = torch.addmm(self.bias, road_source_features(batch, cfg)[rsel], self.w_src)
        u_light = torch.addmm(self.bias, light_source_features(batch, cfg)[lsel], self.w_src)
        z_road = torch.addmm(u_road, batch.road_points[rsel], self.m_xy)
        z_light = torch.addmm(u_light, batch.light_points[lsel], self.m_xy)
        # Pillar counts and means over every point (points without a pillar go to the `dump` slot).
        count = torch.zeros(dump + 1, device=axy.device)
        total = torch.zeros(dump + 1, 2, device=axy.device)
        for k, xy in ((lat, axy), (rkey, batch.road_points), (lkey, batch.light_points)):
            k = k.reshape(-1).masked_fill(k.reshape(-1) < 0, dump).long()
            count += torch.bincount(k, minlength=dump + 1)
            total.index_add_(0, k, xy.reshape(-1, 2))
        mean = total[:dump] / count[:dump].clamp(min=1)[:, None]  # [B*Q, 2]
        count = count[:dump]
        v = torch.addmm(self.v_centre.repeat(B, 1), mean, self.w_mean)  # [B*Q, C]
        # Scatter-max of u + M xy into a reused buffer, then ReLU(max - v) where a pillar has points.
        if self._zmax is None or self._zmax.shape != (B * Q, C) or self._zmax.device != v.device:
            self._zmax = torch.empty(B * Q, C, device=v.device)
        zmax = self._zmax.fill_(float("-inf"))
        for keys, z in ((key_agent, z_agent), (rkey[rsel].long(), z_road), (lkey[lsel].long(), z_light)):
            zmax.scatter_reduce_(0, keys[:, None].expand(-1, C), z, reduce="amax", include_self=True)  # no concat copy
        out = torch.where(count[:, None] > 0, torch.relu(zmax - v), torch.zeros((), device=v.device))
        return out.view(B, g.size, g.size, C).permute(0, 3, 1, 2)  # [B, C, M, N], channels_last in memory


class InferenceStopNet(nn.Module):
    """An eval-only StopNet with the fast path; ``forward(batch) -> ModelOutput`` like the original (fp32 outputs)."""

    def __init__(self, model: nn.Module, dtype: torch.dtype | None, channels_last: bool, compile: bool) -> None:
        super().__init__()
        self.model = model
        self.cfg: ModelConfig = model.cfg
        self.dtype = dtype
        self.channels_last = channels_last
        self.fast_encoder = (
            FastPillarEncoder(model.encoder, model.cfg) if isinstance(model.encoder, PillarEncoder) else None
        )
        self._dense = torch.compile(self._dense_impl, dynamic=False) if compile else self._dense_impl

    def encode_input(self, batch: SceneBatch) -> torch.Tensor:
        """The fp32 input of the dense part: the pillar map [B, C, M, N], or the raster model's rendered image."""
        if self.fast_encoder is not None:
            return self.fast_encoder(batch)
        return self.model.render(batch)

    def _dense_impl(self, x: torch.Tensor, batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(Raster stem,) backbone, occupancy head in ``dtype`` -> (features [B, D, H, W] and current
        occupancy [B, C, H, W] in ``dtype``, channels_last; occupancy logits fp32 [B, C, T, H, W] | None).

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
        features = model.backbone(x)  # [B, D, H, W]
        occ_now = current_occupancy(batch, self.cfg.data).to(dtype)  # [B, C, H, W]
        if self.channels_last:
            occ_now = occ_now.contiguous(memory_format=torch.channels_last)
        logits = None if model.occupancy_head is None else self._occupancy(features, occ_now)
        return features, occ_now, logits

    def _occupancy(self, features: torch.Tensor, occ_now: torch.Tensor) -> torch.Tensor:
        """``OccupancyHead`` on ``cat([features, occ_now])`` with its first conv split by input channel
        (no concatenated full-resolution copy) -> fp32 [B, C, T, H, W]."""
        head = self.model.occupancy_head
        first = head.shared[0]  # Conv2d, BatchNorm folded into it
        D = features.shape[1]
        pad = first.padding
        h = F.conv2d(features, first.weight[:, :D], first.bias, first.stride, pad)
        h = h + F.conv2d(occ_now, first.weight[:, D:], None, first.stride, pad)
        logits = head.per_step(head.shared[1:](h))  # [B, T * C, H, W]
        B, _, H, W = logits.shape
        return logits.float().contiguous().view(B, head.future_steps, head.num_classes, H, W).transpose(1, 2)

    def _agent_features(self, features: torch.Tensor, occ_now: torch.Tensor, batch: SceneBatch) -> torch.Tensor:
        """``AgentPatchEncoder`` on ``cat([features, occ_now])``: patches sampled from each map separately
        (fp32 channels_last, where ``grid_sample`` is fastest on CPU), then its convs and FC in fp32 -> [B, A, F]."""
        enc = self.model.patch_encoder
        B, A = batch.agent_mask.shape
        origin, heading = agent_pose(batch.agent_history)  # [B, A, 2], [B, A]
        patches = torch.cat(
            [
                sample_patches(m.float(), enc.grid, origin, heading, enc.size, enc.spacing_m)
                for m in (features, occ_now)
            ],
            2,
        )  # [B, A, D + C, P, P]
        z = enc.convs(patches.flatten(0, 1)).reshape(B, A, -1)  # [B, A, ch * p * p]
        if enc.with_state:
            z = torch.cat([z, agent_state_features(batch)], -1)
        return enc.fc(z)

    @torch.inference_mode()
    def forward(self, batch: SceneBatch) -> ModelOutput:
        features, occ_now, logits = self._dense(self.encode_input(batch), batch)
        model = self.model
        out = ModelOutput(occupancy_logits=logits)
        if model.trajectory_head is not None:  # per-agent part in fp32, as in StopNet.heads
            agent_features = self._agent_features(features, occ_now, batch)  # [B, A, F]
            logits, deltas, log_std = model.trajectory_head(agent_features, model.anchors)
            origin, heading = agent_pose(batch.agent_history)
            out.anchor_logits = logits
            out.trajectories, out.log_std = decode_to_scene(model.anchors, deltas, log_std, origin, heading)
        return out


def optimize_for_inference(
    model: nn.Module, dtype: torch.dtype | None = torch.bfloat16, channels_last: bool = True, compile: bool = False
) -> InferenceStopNet:
    """A fast, eval-only copy of a StopNet (or raster) model; the original is left untouched.

    Args:
        model: a ``StopNet`` (``stopnet.model.stopnet``) or subclass.
        dtype: dtype of the backbone and occupancy head (None keeps fp32: only the exact
            rewrites — BN folding, decomposed pillar FC, pruning, buffers — are applied).
        channels_last: run the convolutions in NHWC memory format.
        compile: ``torch.compile`` the dense part (slow first call).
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
        ):
            if part is not None:
                part.to(dtype)
    if channels_last:
        fast = fast.to(memory_format=torch.channels_last)
    return InferenceStopNet(fast, dtype, channels_last, compile).eval()
