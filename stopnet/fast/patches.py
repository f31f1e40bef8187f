"""The fast form of ``stopnet.model.patches.AgentPatchEncoder``: per-agent patches -> per-agent features.

On the CPU a numba kernel samples the bilinear patches of the scene features and the current
occupancy straight into the channels-last input of the first conv, in the maps' dtype, and a second
adds the agent-state part of the FC (docs/fast_path.md, "Trajectory head"); the convs run in the
backbone's dtype, the FC in float32. Elsewhere the reference encoder runs.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from torch import nn

from stopnet.batch import SceneBatch
from stopnet.fast.cells import pixel_coordinate
from stopnet.fast.fused_conv import PackedWeights, conv2d_relu
from stopnet.fast.numba_runtime import (
    NJIT,
    bits_of,
    call_kernel,
    floor_int,
    kernel_threads,
    kernels_run_on,
    load,
    store,
)
from stopnet.model.patches import NUM_AGENT_STATE, AgentPatchEncoder, patch_offsets
from stopnet.model.points import EXTENT_SCALE, NUM_AGENT_TYPES, VELOCITY_SCALE
from stopnet.scene import AX, AY, HEADING, LENGTH, VX, VY, WIDTH


class LowPrecisionConvs(nn.Sequential):
    """The patch encoder's convs stored in a lower dtype (bf16): input cast to it, output back to float32,
    so that the reference ``AgentPatchEncoder.forward`` runs with them and its float32 FC."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.to(self[0].weight.dtype)).float()


class FastPatchEncoder(nn.Module):
    """``AgentPatchEncoder(cat([features, occ_now]), batch)`` -> float32 [B, A, F], with the maps kept apart.

    Args:
        encoder: the eval-mode patch encoder: (conv, ReLU) x 2, Linear, ReLU; its convs in any dtype.
        packed: where the convs keep their weights in oneDNN's layout (None: reordered by each call).
    """

    def __init__(self, encoder: AgentPatchEncoder, packed: PackedWeights | None = None) -> None:
        super().__init__()
        layers = [type(m) for m in (*encoder.convs, *encoder.fc)]
        if layers != [nn.Conv2d, nn.ReLU, nn.Conv2d, nn.ReLU, nn.Linear, nn.ReLU]:
            raise ValueError(f"FastPatchEncoder expects (conv, ReLU) x 2, Linear, ReLU, got {layers}")
        self.reference, self.packed = encoder, packed
        # The FC split into the conv-output part, its columns in channels-last (p, p, ch) order, the
        # agent-state part and the history part: no NCHW copy of the conv output and no concatenation.
        linear, ch = encoder.fc[0], encoder.convs[-2].out_channels
        n_state = NUM_AGENT_STATE if encoder.with_state else 0
        n_history = 0 if encoder.history is None else encoder.out_features
        n_patch = linear.in_features - n_state - n_history
        p = math.isqrt(n_patch // ch)
        w = linear.weight  # [F, ch * p * p (+ state) (+ history)]
        w_patch = w[:, :n_patch].reshape(-1, ch, p, p).permute(0, 2, 3, 1).reshape(-1, n_patch)
        self.register_buffer("fc_w_patch", w_patch.t().contiguous(), persistent=False)  # [p * p * ch, F]
        w_state, w_history = w[:, n_patch : n_patch + n_state], w[:, n_patch + n_state :]
        self.register_buffer("fc_w_state", w_state.t().contiguous(), persistent=False)  # [state, F]
        self.register_buffer("fc_w_history", w_history.t().contiguous(), persistent=False)  # [history, F]
        self.register_buffer("fc_bias", linear.bias.detach().clone(), persistent=False)  # [F]
        self._patches: torch.Tensor | None = None  # reused patch buffer

    def forward(
        self,
        features: torch.Tensor,
        occ_now: torch.Tensor,
        batch: SceneBatch,
        origin: torch.Tensor,
        heading: torch.Tensor,
    ) -> torch.Tensor:
        """Features [B, D, H, W], current occupancy [B, C, H, W] (bool or the features' dtype) and the
        agents' t = 0 poses (origin [B, A, 2], heading [B, A]) -> [B, A, F]."""
        enc = self.reference
        if not kernels_run_on(features):
            return enc(torch.cat([features.float(), occ_now.float()], 1), batch)  # StopNet.heads' input, fp32
        B, A = batch.agent_mask.shape
        patches = self._sample(features, occ_now, origin, heading)  # [B, A, P, P, D + C]
        first, second = enc.convs[0], enc.convs[2]  # each followed by a ReLU (checked in __init__)
        z = patches.to(first.weight.dtype).flatten(0, 1).permute(0, 3, 1, 2)  # the convs' dtype
        z = conv2d_relu(conv2d_relu(z, first, packed=self.packed), second, packed=self.packed)  # [B * A, ch, p, p]
        z = z.permute(0, 2, 3, 1).reshape(B * A, -1).float()  # [B * A, p * p * ch]: a view when channels_last
        out = torch.addmm(self.fc_bias, z, self.fc_w_patch)  # the FC, split by input (no concat)
        if enc.with_state:
            current = batch.agent_history[:, :, -1].reshape(B * A, -1).float().contiguous()
            call_kernel(
                add_agent_state_fc,
                current.numpy(),
                bits_of(batch.agent_history_valid[:, :, -1].reshape(-1).contiguous()),
                batch.agent_type.reshape(-1).contiguous().numpy(),
                self.fc_w_state.numpy(),
                np.float32(VELOCITY_SCALE),
                np.float32(EXTENT_SCALE),
                out.numpy(),
                NUM_AGENT_TYPES,
            )
        if enc.history is not None:  # a small per-agent MLP: the reference module, in float32
            out.addmm_(enc.history_features(batch).reshape(B * A, -1).float(), self.fc_w_history)
        return out.relu_().view(B, A, -1)

    def _sample(
        self, features: torch.Tensor, occ_now: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor
    ) -> torch.Tensor:
        """The patches of ``sample_patches`` on both maps ([B, *, H, W]: features in their dtype, occupancy
        in it or bool) by ``sample_patches_nhwc`` (agents in ``locality_order``), written once into
        [B, A, P, P, D + C] of the features' dtype (channels last): bf16 maps are never converted."""
        enc = self.reference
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


# ---------------------------------------------------------------------- kernels
def locality_order(xy: np.ndarray, band_m: float = 8.0) -> np.ndarray:
    """int64 [A]: an order of the agents at xy (float [A, 2], metres) in which agents near each other
    follow each other: bands of ``band_m`` along y, each crossed along x, in alternating directions
    (a serpentine)."""
    band = np.floor(xy[:, 1] / band_m)
    along = np.where(band % 2 == 0, xy[:, 0], -xy[:, 0])
    return np.lexsort((along, band))


@numba.njit(inline="always", **NJIT)
def _lerp_corners(m, channels, i00, i01, i10, i11, w00, w01, w10, w11, out, o):
    """out[o + ch] = the weighted sum of the flat channels-last map m at cells i00 .. i11, for ch < channels."""
    for ch in range(channels):
        top = w00 * load(m, i00 * channels + ch) + w01 * load(m, i01 * channels + ch)
        store(out, o + ch, top + (w10 * load(m, i10 * channels + ch) + w11 * load(m, i11 * channels + ch)))


@numba.njit(parallel=True, **NJIT)
def sample_patches_nhwc(features, occupancy, origin, heading, order, offsets, half, cell, out, D, C, size) -> None:
    """Bilinear patches of two channels-last maps around every agent, joined along channels into ``out``.

    Equals ``torch.nn.functional.grid_sample(mode="bilinear", padding_mode="zeros",
    align_corners=False)`` at the points of ``stopnet.model.patches.sample_patches``: patch row r
    runs along the agent's left, column c along its heading, ``offsets[k]`` metres from its centre.
    Agents are visited in ``order`` (``locality_order``: neighbours' patches share map cells in cache)
    and split over the threads in that order. Maps and output are float32, or uint16 holding bfloat16
    (``bits_of``), computed in float32. Per patch row, the corner cells and weights of its points are
    computed first, in a loop LLVM vectorises (``floor_int``, no libm call), and shared by both maps'
    channel loops.

    Args:
        features: [size * size * D] and occupancy: [size * size * C], flat channels-last maps of one scene
            (float32, bfloat16 bits, or bool bytes for the occupancy: ``bits_of``).
        origin: float32 [A, 2] agent positions, heading: float32 [A] agent headings (scene frame).
        order: int64 [A], a permutation of the agents: the order they are sampled in.
        offsets: float32 [P] point offsets [m].
        half, cell: float32 half width and cell size of the maps' grid [m].
        out: [A * P * P * (D + C)], the patches [A, P, P, D + C] flat.
        D, C: channels of the two maps; size: cells per side (compile-time constants).
    """
    numba.literally(D)
    numba.literally(C)
    numba.literally(size)
    P = offsets.shape[0]
    d, k, last = np.uint64(D), np.uint64(D + C), size - 1
    zero, one = np.float32(0.0), np.float32(1.0)
    for i in numba.prange(origin.shape[0]):
        a = order[i]
        cells = np.empty((4, P), np.uint64)  # corner cells (y0 x0, y0 x1, y1 x0, y1 x1) of a row's points
        weights = np.empty((4, P), np.float32)
        c, s = np.float32(math.cos(heading[a])), np.float32(math.sin(heading[a]))
        for r in range(P):
            ly = offsets[r]
            for q in range(P):
                lx = offsets[q]
                fx = pixel_coordinate(c * lx - s * ly + origin[a, 0], half, cell)  # as grid_sample reads the map
                fy = pixel_coordinate(s * lx + c * ly + origin[a, 1], half, cell)
                x0, y0 = floor_int(fx), floor_int(fy)
                wx, wy = np.float32(fx - np.float32(x0)), np.float32(fy - np.float32(y0))
                # Corners outside the map get weight 0 (padding_mode="zeros") and read a clamped cell.
                xa, xb = min(max(x0, 0), last), min(max(x0 + 1, 0), last)
                ya, yb = min(max(y0, 0), last), min(max(y0 + 1, 0), last)
                wxa = (one - wx) if 0 <= x0 < size else zero
                wxb = wx if 0 <= x0 + 1 < size else zero
                wya = (one - wy) if 0 <= y0 < size else zero
                wyb = wy if 0 <= y0 + 1 < size else zero
                weights[0, q], weights[1, q], weights[2, q], weights[3, q] = wya * wxa, wya * wxb, wyb * wxa, wyb * wxb
                cells[0, q], cells[1, q] = np.uint64(ya * size + xa), np.uint64(ya * size + xb)
                cells[2, q], cells[3, q] = np.uint64(yb * size + xa), np.uint64(yb * size + xb)
            for q in range(P):
                o = np.uint64((a * P + r) * P + q) * k
                i00, i01, i10, i11 = cells[0, q], cells[1, q], cells[2, q], cells[3, q]
                w00, w01, w10, w11 = weights[0, q], weights[1, q], weights[2, q], weights[3, q]
                _lerp_corners(features, d, i00, i01, i10, i11, w00, w01, w10, w11, out, o)
                _lerp_corners(occupancy, np.uint64(C), i00, i01, i10, i11, w00, w01, w10, w11, out, o + d)


@numba.njit(**NJIT)
def add_agent_state_fc(current, valid, agent_type, w_state, velocity_scale, extent_scale, out, num_types) -> None:
    """out[n] += agent_state_features(n) @ w_state: the agent-state part of the patch encoder's FC.

    The features (``stopnet.model.patches.agent_state_features``) are the t = 0 velocity and
    acceleration rotated into the agent's frame and divided by ``velocity_scale``, length and width
    divided by ``extent_scale``, the class one-hot, all zero for an agent not valid at t = 0. One
    serial pass per agent: 10 x F multiply-adds.

    Args:
        current: float32 [N, 9] the agents' t = 0 states; valid: uint8 [N]; agent_type: int64 [N].
        w_state: float32 [6 + num_types, F] the FC's state columns, transposed.
        velocity_scale, extent_scale: float32 feature scales.
        out: float32 [N, F] the FC's pre-activation (patch part and bias), added to in place.
        num_types: agent classes (compile-time constant).
    """
    numba.literally(num_types)
    F = w_state.shape[1]
    features = np.empty(6, np.float32)
    for n in range(current.shape[0]):
        if not valid[n]:
            continue
        c, s = np.cos(current[n, HEADING]), np.sin(current[n, HEADING])
        vx, vy = current[n, VX] / velocity_scale, current[n, VY] / velocity_scale
        ax, ay = current[n, AX] / velocity_scale, current[n, AY] / velocity_scale
        features[0], features[1] = c * vx + s * vy, c * vy - s * vx
        features[2], features[3] = c * ax + s * ay, c * ay - s * ax
        features[4], features[5] = current[n, LENGTH] / extent_scale, current[n, WIDTH] / extent_scale
        one_hot = 6 + min(max(agent_type[n], 0), num_types - 1)
        for f in range(F):
            acc = w_state[one_hot, f]
            for i in range(6):
                acc += features[i] * w_state[i, f]
            out[n, f] += acc
