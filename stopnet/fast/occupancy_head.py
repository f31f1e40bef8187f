"""The fast form of ``stopnet.model.occupancy_head.OccupancyHead``, on the scene features and current occupancy.

The head's input is ``cat([features, current occupancy])``; here the two stay apart and its first conv
is split by input channel: the features' part a oneDNN conv, the occupancy's part the 3 x 3 stamps of
the occupied cells (a numba kernel, with the ReLU) instead of a dense conv of an almost empty map
(docs/fast_path.md, "Occupancy head"). Elsewhere, or under ``torch.compile``, the reference head runs.
A head that reads the modes' density (``prior_channels``) adds its part of the first conv, a dense
oneDNN conv of that map, before the stamps.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba.core import types
from numba.extending import overload
from torch import nn

from stopnet.fast.fused_conv import PackedWeights, conv2d_relu
from stopnet.fast.numba_runtime import NJIT, bits_of, call_kernel, kernel_threads, kernels_run_on, load, store
from stopnet.model.occupancy_head import OccupancyHead


class FastOccupancyHead(nn.Module):
    """``OccupancyHead(cat([features, occ_now]), prior)`` -> float32 logits [B, C, T, H, W].

    On the CPU the logits are a view of [B, T, C, H, W] memory: the per-step 1 x 1 conv is a matmul
    that writes whole planes (``_per_step``).

    Args:
        head: the eval-mode head, BatchNorms folded (``fold_batchnorm``).
        feature_channels: D, the scene feature channels of its input (the rest is the current occupancy).
        packed: where the convs keep their weights in oneDNN's layout (None: reordered by each call).
        reference_only: always run the reference head (under ``torch.compile``, or without channels_last).
    """

    def __init__(
        self,
        head: OccupancyHead,
        feature_channels: int,
        packed: PackedWeights | None = None,
        reference_only: bool = False,
    ) -> None:
        super().__init__()
        layers = [type(m) for m in head.shared]
        if layers != [nn.Conv2d, nn.Identity, nn.ReLU] * 2:
            raise ValueError(f"FastOccupancyHead expects the conv, BatchNorm (folded), ReLU x 2, got {layers}")
        self.reference, self.packed, self.reference_only = head, packed, reference_only
        self.first, self.second = head.shared[0], head.shared[3]
        # The first conv split by input channel: features [:D], current occupancy [D:E], prior [E:].
        D, P, w = feature_channels, head.prior_channels, head.shared[0].weight
        E = w.shape[1] - P
        self.register_buffer("w_features", w[:, :D].contiguous(memory_format=torch.channels_last), persistent=False)
        stamps = w[:, D:E].float().permute(2, 3, 1, 0).contiguous()  # [3, 3, C, hidden] for add_occupancy_relu
        self.register_buffer("stamps", stamps, persistent=False)
        self.register_buffer("w_prior", w[:, E:].contiguous(memory_format=torch.channels_last), persistent=False)

    def forward(self, features: torch.Tensor, occ_now: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        """Features [B, D, H, W], the current occupancy (bool [B, C, H, W]) and, for a head that reads one,
        the prior [B, P, H, W] -> logits [B, C, T, H, W]."""
        if self.reference_only or not kernels_run_on(features):
            return self.reference(torch.cat([features, occ_now.to(features.dtype)], 1), prior).float()
        if (prior is None) != (self.reference.prior_channels == 0):
            raise ValueError(f"FastOccupancyHead: built for {self.reference.prior_channels} prior channels")
        first, prior_part = self.first, None
        if prior is not None:  # added to the features' part as the oneDNN conv's residual
            x = prior.to(features.dtype).contiguous(memory_format=torch.channels_last)
            prior_part = conv2d_relu(x, first, self.w_prior, None, relu=False, packed=self.packed)
        h = conv2d_relu(
            features, first, self.w_features, first.bias, residual=prior_part, relu=False, packed=self.packed
        )
        B, hidden, H, W = h.shape
        kernel_threads()
        call_kernel(
            add_occupancy_relu,
            bits_of(h.permute(0, 2, 3, 1).view(-1)),  # channels_last: a view
            bits_of(occ_now.permute(0, 2, 3, 1).contiguous().view(-1)),
            self.stamps.numpy(),
            B,
            H,
            occ_now.shape[1],
            hidden,
        )
        h = conv2d_relu(h, self.second, packed=self.packed)  # [B, hidden, H, W]
        return self._per_step(h)

    def _per_step(self, h: torch.Tensor) -> torch.Tensor:
        """The per-step 1 x 1 conv as one matmul per scene that writes channels-first: h [B, hidden, H, W]
        -> float32 logits [B, C, T, H, W], a view of [B, T, C, H, W] memory (whole H x W planes).

        A conv would write channels_last, and the sigmoid and copy after it would then stride over the
        T * C channels: conv, sigmoid and copy of 8 scenes at 100 x 100 took 16 ms, the matmul and the
        same sigmoid and copy 6 ms (bf16; 10 ms in fp32; AMD EPYC with AVX512-BF16, one thread)."""
        head = self.reference
        B, hidden, H, W = h.shape
        x = h.permute(0, 2, 3, 1).reshape(B, H * W, hidden)  # channels_last: a view
        weight = head.per_step.weight.view(-1, hidden)  # [T * C, hidden]
        logits = torch.matmul(weight, x.transpose(1, 2)).float().add_(head.per_step.bias.float()[:, None])
        return logits.view(B, head.future_steps, head.num_classes, H, W).transpose(1, 2)


# ---------------------------------------------------------------------- kernel
def _relu_at(h, i):
    """h[i] = max(h[i], 0) in place; on bfloat16 bits (uint16) without converting: a set sign bit gives +0."""


@overload(_relu_at)
def _relu_at_impl(h, i):
    if h.dtype == types.uint16:

        def relu_bits(h, i):
            v = h[i]
            h[i] = np.uint16(0) if v >= np.uint16(0x8000) else v

        return relu_bits

    def relu_float(h, i):
        h[i] = max(h[i], h.dtype.type(0))

    return relu_float


@numba.njit(parallel=True, **NJIT)
def add_occupancy_relu(h, occupied, weights, B, S, C, K) -> None:
    """h = ReLU(h + conv3x3(occupied, weights)), in place: a 3 x 3 conv (padding 1, no bias) of a binary map.

    The occupancy part of the head's first conv is a sum, over the occupied cells, of their 3 x 3
    stamps of ``weights``, added only at the cells next to one; the runs of other cells only get the
    ReLU (on the bits, for bf16). Rows are split over the threads; sums in float32, one rounding to h's dtype.

    Args:
        h: [B * S * S * K] flat channels-last pre-activations: float32, or uint16 holding bfloat16 (``bits_of``).
        occupied: uint8 [B * S * S * C] flat channels-last occupancy (0 or 1: a bool tensor's bytes).
        weights: float32 [3, 3, C, K] (dy, dx, class, channel): the conv weight [K, C, 3, 3] permuted.
        B, S, C, K: batch, cells per side, classes, channels (compile-time constants).
    """
    numba.literally(B)
    numba.literally(S)
    numba.literally(C)
    numba.literally(K)
    zero = np.float32(0.0)
    width = np.uint64(K)
    for t in numba.prange(B * S):
        b, y = t // S, t % S
        column = np.zeros(S + 2, np.uint8)  # column[x + 1]: any class occupied at column x in rows y - 1 .. y + 1
        for yy in range(max(y - 1, 0), min(y + 2, S)):
            cells = np.uint64((b * S + yy) * S * C)
            for x in range(np.uint64(S)):
                for c in range(np.uint64(C)):
                    column[x + 1] |= occupied[cells + x * np.uint64(C) + c]
        acc = np.empty(K, np.float32)
        row = np.uint64(t * S) * width
        run = 0  # first cell of the current run of cells with no stamp
        for x in range(S + 1):
            if x < S and not (column[x] | column[x + 1] | column[x + 2]):
                continue
            for i in range(row + np.uint64(run) * width, row + np.uint64(x) * width):  # the run: ReLU only
                _relu_at(h, i)
            run = x + 1
            if x == S:
                break
            o = row + np.uint64(x) * width
            for k in range(K):
                acc[k] = load(h, o + np.uint64(k))
            for dy in range(3):
                yy = y + dy - 1
                if yy < 0 or yy >= S:
                    continue
                for dx in range(3):
                    xx = x + dx - 1
                    if xx < 0 or xx >= S:
                        continue
                    cell = np.uint64(((b * S + yy) * S + xx) * C)
                    for c in range(C):
                        if occupied[cell + np.uint64(c)]:
                            for k in range(K):
                                acc[k] += weights[dy, dx, c, k]
            for k in range(K):
                store(h, o + np.uint64(k), max(acc[k], zero))
