"""The fast form of ``stopnet.model.backbone.ResNetBackbone``: fused convs and a sparse upsample-and-sum.

On the CPU each BasicBlock's ReLUs and residual add run as oneDNN post-ops of its convs (``fused_conv``)
and the lateral maps' bilinear upsample-and-sum is one numba kernel over the two nonzeros per row and
column of each interpolation matrix (docs/fast_path.md, "Backbone"); elsewhere, or under
``torch.compile``, the reference backbone runs.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stopnet.fast.fused_conv import PackedWeights, conv2d_relu
from stopnet.fast.numba_runtime import NJIT, bits_of, call_kernel, kernel_threads, kernels_run_on, load, store
from stopnet.model.backbone import BasicBlock, ResNetBackbone


def interpolation_matrix(n_in: int, n_out: int) -> torch.Tensor:
    """[n_out, n_in] weights of ``F.interpolate(mode="linear", align_corners=False)`` from n_in to n_out
    samples (taken from F.interpolate itself, so they equal its weights exactly)."""
    eye = torch.eye(n_in)[None]  # [1, n_in (as channels), n_in]
    return F.interpolate(eye, size=n_out, mode="linear", align_corners=False)[0].t().contiguous()


class FastBackbone(nn.Module):
    """``ResNetBackbone.forward``: [B, C_in, M, N] -> [B, D, H, W] scene features (channels_last in memory).

    Args:
        backbone: the eval-mode backbone (BatchNorms folded: ``fold_batchnorm``; else its blocks run unfused).
        packed: where the convs keep their weights in oneDNN's layout (None: reordered by each call).
        reference_only: always run the reference backbone (under ``torch.compile``, or without channels_last).
    """

    def __init__(
        self, backbone: ResNetBackbone, packed: PackedWeights | None = None, reference_only: bool = False
    ) -> None:
        super().__init__()
        self.reference, self.out_size = backbone, backbone.out_size
        self.packed, self.reference_only = packed, reference_only
        self._taps_cache: dict[tuple, tuple] = {}  # per stage shapes and channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.reference_only or not kernels_run_on(x):
            return self.reference(x)
        lateral_maps = []
        for stage, lateral in zip(self.reference.stages, self.reference.laterals):
            for block in stage:
                x = self._block(block, x)
            stage_map = self._conv(x, lateral)  # [B, D, h_k, w_k]
            lateral_maps.append(stage_map.permute(0, 2, 3, 1))  # [B, h_k, w_k, D] (a view when channels_last)
        return self._upsample_sum(lateral_maps).permute(0, 3, 1, 2)  # [B, D, H, W], channels_last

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

    def _taps(self, shapes: list, D: int) -> tuple[np.ndarray, ...]:
        """The interpolation as the arguments of ``upsample_sum_relu`` (cached): where each stage row
        starts in the flat stage maps [sum_k h_k w_k D] and its stage [R]; each stage's two input
        columns per output column and their weights [K, S, 2]; each stage's two rows (numbered over
        all R stage rows) per output row and their weights [K, S, 2]."""
        key = (tuple(shapes), D)
        if key not in self._taps_cache:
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
            self._taps_cache[key] = tuple(np.ascontiguousarray(np.asarray(a)) for a in arrays)
        return self._taps_cache[key]

    def _upsample_sum(self, lateral_maps: list[torch.Tensor]) -> torch.Tensor:
        """ReLU of the sum of the stage maps [B, h_k, w_k, D], each upsampled bilinearly, -> [B, S, S, D]
        (``upsample_sum_relu``)."""
        B, D, S = lateral_maps[0].shape[0], lateral_maps[0].shape[-1], self.out_size
        taps = self._taps([tuple(m.shape[1:3]) for m in lateral_maps], D)
        x = torch.cat([m.reshape(B, -1) for m in lateral_maps], 1)  # [B, sum_k h_k w_k D] (small)
        out = torch.empty(B, S, S, D, dtype=x.dtype)
        kernel_threads()
        call_kernel(upsample_sum_relu, bits_of(x.view(-1)), *taps, bits_of(out.view(-1)), B, S, D, len(lateral_maps))
        return out


@numba.njit(parallel=True, **NJIT)
def upsample_sum_relu(x, row_starts, row_stages, cols, col_weights, rows, row_weights, out, B, S, D, K) -> None:
    """out[b, y, x] = ReLU(sum_k (U_yk X_k U_xk^T)[y, x]): the backbone's bilinear upsample-and-sum.

    From the two nonzeros per row of each separable interpolation matrix: every stage row is
    interpolated along x (2 taps per output cell) into a float32 [B, R, S, D] buffer (R = sum_k h_k
    stage rows), then every output cell sums its 2K rows' values (K literal: the taps unroll), with
    the ReLU, rounded once to out's dtype. Stage rows, then output rows, are split over the threads.

    Args:
        x: [B * L] the stage maps, channels last: stage k of scene b is [h_k, w_k, D] (L = sum_k h_k
            w_k D). float32, or uint16 holding bfloat16 (``bits_of``).
        row_starts, row_stages: int64 [R] where each stage row starts within a scene, and its stage.
        cols, col_weights: int64 and float32 [K, S, 2], each stage's two input columns per output column.
        rows, row_weights: int64 and float32 [K, S, 2], each stage's two stage rows (of R) per output row.
        out: [B * S * S * D] flat channels-last output, x's dtype.
        B, S, D, K: batch, output size, channels, stages (compile-time constants).
    """
    numba.literally(B)
    numba.literally(S)
    numba.literally(D)
    numba.literally(K)
    R = row_starts.shape[0]
    d, L, line = np.uint64(D), np.uint64(x.shape[0] // B), np.uint64(S * D)
    along = np.empty(B * R * S * D, np.float32)  # every stage row interpolated along x
    for t in numba.prange(B * R):
        b, r = t // R, t % R
        k, src = row_stages[r], np.uint64(b) * L + np.uint64(row_starts[r])
        for c in range(S):
            o = np.uint64(t) * line + np.uint64(c) * d
            s0, s1 = src + np.uint64(cols[k, c, 0]) * d, src + np.uint64(cols[k, c, 1]) * d
            w0, w1 = col_weights[k, c, 0], col_weights[k, c, 1]
            for ch in range(d):
                along[o + ch] = w0 * load(x, s0 + ch) + w1 * load(x, s1 + ch)
    zero = np.float32(0.0)
    for t in numba.prange(B * S):
        b, y = t // S, t % S
        base, o = np.uint64(b * R), np.uint64(t) * line
        weights, starts = np.empty(2 * K, np.float32), np.empty(2 * K, np.uint64)  # the 2K rows of output row y
        for k in range(K):
            for tap in range(2):
                weights[2 * k + tap] = row_weights[k, y, tap]
                starts[2 * k + tap] = (base + np.uint64(rows[k, y, tap])) * line
        for i in range(line):
            acc = zero
            for j in range(2 * K):
                acc += weights[j] * along[starts[j] + i]
            store(out, o + i, max(acc, zero))
