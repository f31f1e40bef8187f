"""Numba CPU kernels of the inference fast path (``stopnet.fast.inference``): its per-agent loops,
and the sparse passes over its maps.

Each per-agent loop does a few hundred operations per agent. As chains of torch ops they pay for a
full pass over memory (and an allocation) at every step; a compiled loop keeps each agent's numbers
in registers and writes each output once. The map passes use what a dense torch op cannot: the
two nonzeros per row of an interpolation matrix, the ~1% of occupied cells of a binary map.

* ``agent_pillar_max`` — the agents' share of the pillar encoder: the lattice points of every box at
  every history step, their pillar keys, the exact pruning of ``inference`` item 3, the scatter-max
  of ``u_s + M xy`` and the pillar counts and position sums; ``finish_pillars`` adds the road and
  light points and turns the maxima and sums into the pillar map.
* ``sample_patches_nhwc`` — the bilinear 11 x 11 patches of the trajectory decoder, read from and
  written in the dense part's dtype (bf16: no fp32 copy of the 400 x 400 maps) straight into the
  channels-last layout the first patch conv reads (``grid_sample`` wrote channels-first patches that
  had to be transposed and concatenated), the agents visited in ``locality_order`` (neighbours one
  after the other).
* ``add_agent_state_fc`` — the agent-state part of the trajectory decoder's FC, from the t = 0 states.
* ``decode_multipath`` — the MultiPath head after its MLP: logits, anchors + deltas rotated to the
  scene frame, clamped log stds mapped to scene-frame marginals (with float32 exp / log polynomials
  that vectorise, ``_exp_f32`` / ``_log_f32``).
* ``render_boxes_hard`` — the current-occupancy input: each box over its own bounding cells.
* ``upsample_sum_relu`` — the backbone's bilinear upsample-and-sum of its stage maps, from the two
  nonzeros per row and column of each stage's interpolation matrices.
* ``add_occupancy_relu`` — the occupancy head's first conv on that input, as the few 3 x 3 stamps of
  the occupied cells added to the conv of the features (and the ReLU), not a dense conv of a map
  that is almost all zeros.

``eval.scaling`` measures them side by side with the torch ops (its ``stopnet_no_kernels`` row;
README, "Scaling").

Kernels are compiled per shape (channels, grid size and points per side are literal arguments,
``numba.literally``, so LLVM sees constant loop bounds and vectorises the channel loops: 2x on the
patch kernel) on first use, and cached on disk (``cache=True``: beside this file, or in
``$NUMBA_CACHE_DIR``), so a later process loads them in well under a second.
Indices are unsigned where they can be: numba wraps negative indices, and the check on every
access had cost another 2x. ``tests/fast/test_kernels.py`` compares each with the torch code it replaces.
"""

from __future__ import annotations

import ctypes
import math
import os
import sys

import numba
import numpy as np
import torch
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic, overload

from stopnet.scene import AX as _AX
from stopnet.scene import AY as _AY
from stopnet.scene import HEADING as _HEADING
from stopnet.scene import LENGTH as _LENGTH
from stopnet.scene import NUM_STATE as _STATE_COLUMNS
from stopnet.scene import VX as _VX
from stopnet.scene import VY as _VY
from stopnet.scene import WIDTH as _WIDTH
from stopnet.scene import X as _X
from stopnet.scene import Y as _Y


# Numba's OpenMP threading layer aborts a process that forks after using it (the closed-loop
# harness forks its workers); "forksafe" takes TBB if it loads, else numba's own workqueue. The
# workqueue hardly runs two threads at once here (MultiPath decoding of 500 agents: 1.2 ms on one
# thread or two), TBB does (0.77 -> 0.48 ms; the whole `paper` model at 500 agents 50 -> 46 ms).
# The PyPI tbb wheel puts libtbb in the environment's lib/, off the loader's path, so it is loaded
# by path first; numba's TBB pool then finds it by its soname.
def _load_tbb() -> bool:
    for prefix in dict.fromkeys((sys.prefix, sys.base_prefix)):
        path = os.path.join(prefix, "lib", "libtbb.so.12")
        if os.path.exists(path):
            try:
                ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
                return True
            except OSError:
                return False
    return False


if "NUMBA_THREADING_LAYER" not in os.environ:
    _load_tbb()
    numba.config.THREADING_LAYER = "forksafe"

_NJIT = {"nogil": True, "error_model": "numpy", "cache": True}


def kernel_threads() -> int:
    """Threads of the parallel kernels: torch's thread count (so a worker limited to one thread stays at
    one), capped by numba's; sets numba's count for the calling thread and returns it."""
    n = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    return n


# ---------------------------------------------------------------------- bfloat16 as uint16 bits
@intrinsic
def _f32_from_bits(typingctx, bits):
    """float32 with the bit pattern of a uint32 (an LLVM bitcast; numba has no scalar view)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.uint32), codegen


@intrinsic
def _bits_from_f32(typingctx, value):
    """The uint32 bit pattern of a float32."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.uint32(types.float32), codegen


def _load(m, i):
    """m[i] as float32; a uint16 array holds bfloat16 bit patterns (``bits_of``)."""


@overload(_load)
def _load_impl(m, i):
    if m.dtype == types.uint16:
        return lambda m, i: _f32_from_bits(np.uint32(m[i]) << np.uint32(16))
    return lambda m, i: np.float32(m[i])


def _store(out, i, value):
    """out[i] = value (float32); into a uint16 array as bfloat16, rounded to nearest even like torch."""


@overload(_store)
def _store_impl(out, i, value):
    if out.dtype == types.uint16:

        def store_bf16(out, i, value):
            b = _bits_from_f32(value)
            out[i] = np.uint16((b + np.uint32(0x7FFF) + ((b >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16))

        return store_bf16

    def store_f32(out, i, value):
        out[i] = value

    return store_f32


# ---------------------------------------------------------------------- float32 exp and log
# LLVM cannot vectorise calls to libm's expf / logf (numba's llvmlite has no vector math library);
# these polynomials (Cephes' expf and logf) inline and vectorise in a contiguous, branch-free loop.
_LN2_HI, _LN2_LO = np.float32(0.693359375), np.float32(-2.12194440e-4)  # ln 2 = HI + LO


@numba.njit(inline="always", **_NJIT)
def _floor_int(x):
    """floor(x) as an int for finite x: a truncation and a compare, which LLVM vectorises (``math.floor``
    is a libm call per element)."""
    i = int(x)
    return i - 1 if x < i else i


@numba.njit(inline="always", **_NJIT)
def _exp_f32(y):
    """e^y in float32 for -87 < y < 88, within 1e-7 relative (Cephes expf: y = n ln 2 + r, |r| <= ln 2 / 2)."""
    n = np.float32(_floor_int(y * np.float32(1.44269504088896341) + np.float32(0.5)))
    r = y - n * _LN2_HI - n * _LN2_LO
    p = np.float32(1.9875691500e-4)
    p = p * r + np.float32(1.3981999507e-3)
    p = p * r + np.float32(8.3334519073e-3)
    p = p * r + np.float32(4.1665795894e-2)
    p = p * r + np.float32(1.6666665459e-1)
    p = p * r + np.float32(5.0000001201e-1)
    p = p * r * r + r + np.float32(1.0)
    return p * _f32_from_bits(np.uint32(np.int32(n) + 127) << np.uint32(23))


@numba.njit(inline="always", **_NJIT)
def _log_f32(x):
    """ln x in float32 for normal x > 0, within 1e-6 absolute (Cephes logf: x = 2^e m, m in [sqrt(1/2), sqrt(2)))."""
    bits = _bits_from_f32(x)
    e = np.float32(np.int32(bits >> np.uint32(23)) - 126)
    m = _f32_from_bits((bits & np.uint32(0x7FFFFF)) | np.uint32(0x3F000000))  # in [0.5, 1)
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


_ENTRY_POINTS: dict[tuple, object] = {}


def _argument_key(a) -> object:
    """What numba's type of a kernel argument depends on, read without ``numba.typeof`` (~15 us per
    array: 116 us for the 8 arguments of a kernel call, ~0.8 ms per forward of the `paper` model):
    an array's dtype, dimensions, layout, writability and alignment; an int's value (a literal); else
    the argument's class (numpy scalars, floats)."""
    if isinstance(a, np.ndarray):
        f = a.flags
        return a.dtype, a.ndim, f.c_contiguous, f.f_contiguous, f.writeable, f.aligned
    if isinstance(a, int):
        return int, a
    return type(a)


def call_kernel(kernel, *args) -> None:
    """``kernel(*args)`` through the compiled code for these argument types and literal ints.

    Numba's dispatcher re-resolves ``numba.literally`` arguments on every call (18.6 ms per call
    measured here, vs 4.6 us through the compiled entry point), so the entry point is looked up
    once per (kernel, argument types, literal values) and reused."""
    args = tuple(int(a) if isinstance(a, np.integer) else a for a in args)
    key = (kernel, tuple(_argument_key(a) for a in args))
    entry = _ENTRY_POINTS.get(key)
    if entry is None:
        sig = tuple(types.literal(a) if isinstance(a, int) else numba.typeof(a) for a in args)
        kernel(*args)  # compiles, or loads from the disk cache, and runs
        _ENTRY_POINTS[key] = kernel.overloads[sig].entry_point
        return
    entry(*args)


def bits_of(t: torch.Tensor) -> np.ndarray:
    """A tensor's memory as the numpy array the kernels read: uint16 bit patterns for bfloat16, bytes
    (0 or 1) for bool (LLVM vectorises uint8 loads, not numba's bool), else itself."""
    if t.dtype == torch.bfloat16:
        return t.view(torch.int16).numpy().view(np.uint16)
    return t.view(torch.uint8).numpy() if t.dtype == torch.bool else t.numpy()


# ---------------------------------------------------------------------- pillar encoder
@numba.njit(inline="always", **_NJIT)
def _pillar_key(x, y, scene, half, inv_cell, size):
    """Flat key (scene * size + i) * size + j of the pillar holding (x, y); -1 outside the FOV."""
    fj = (x + half) * inv_cell
    fi = (y + half) * inv_cell
    if fj < 0.0 or fj >= size or fi < 0.0 or fi >= size:
        return -1
    return (scene * size + int(fi)) * size + int(fj)


@numba.njit(**_NJIT)
def _max_into(zmax, k, u, v, x, y, m_xy, channels):
    """zmax[k] = max(zmax[k], u[v] + x * m_xy[0] + y * m_xy[1]) over ``channels`` (a literal)."""
    numba.literally(channels)
    k, v = np.uint64(k), np.uint64(v)
    for ch in range(np.uint64(channels)):
        zmax[k, ch] = max(zmax[k, ch], u[v, ch] + x * m_xy[0, ch] + y * m_xy[1, ch])


@numba.njit(**_NJIT)
def _scatter_box_steps(
    state, cos_sin, valid, agent_class, table, w_state, offsets, m_xy, half, cell, zmax, count, sum_x, sum_y,
    start, stop, n, channels, size, steps, scene_steps,
):  # fmt: skip
    """``agent_pillar_max`` for agent steps start .. stop - 1 into one chunk's buffers."""
    numba.literally(n)
    numba.literally(size)
    numba.literally(channels)
    numba.literally(steps)
    numba.literally(scene_steps)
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
            acc = table[row, ch] + s * w_state[_STATE_COLUMNS, ch] + c * w_state[_STATE_COLUMNS + 1, ch]
            for i in range(_STATE_COLUMNS):
                acc += state[v, i] * w_state[i, ch]
            u[0, ch] = acc
        cx, cy = state[v, _X], state[v, _Y]
        ax, ay = c * state[v, _LENGTH], s * state[v, _LENGTH]
        bx, by = -s * state[v, _WIDTH], c * state[v, _WIDTH]
        sv = v // scene_steps
        k = _pillar_key(cx + lo * ax + lo * bx, cy + lo * ay + lo * by, sv, half, inv_cell, size)
        if (
            k >= 0
            and k == _pillar_key(cx + lo * ax + hi * bx, cy + lo * ay + hi * by, sv, half, inv_cell, size)
            and k == _pillar_key(cx + hi * ax + lo * bx, cy + hi * ay + lo * by, sv, half, inv_cell, size)
            and k == _pillar_key(cx + hi * ax + hi * bx, cy + hi * ay + hi * by, sv, half, inv_cell, size)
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
                k = _pillar_key(x, y, sv, half, inv_cell, size)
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


@numba.njit(parallel=True, **_NJIT)
def agent_pillar_max(
    state, cos_sin, valid, agent_class, table, w_state, offsets, m_xy, half, cell, zmax, sums, n, channels, size,
    steps, scene_steps,
) -> None:  # fmt: skip
    """Scatter the agents' pillar candidates into ``zmax`` and their points into ``sums``, in place.

    Agent step v (of A agents x H steps per scene, flat) is a box-step if ``valid[v]``. Its part of the
    folded FC is ``u = table[class * H + step] + w_state[:9] @ state[v] + sin w_state[9] + cos w_state[10]``
    (``stopnet.fast.inference`` item 2: the state features are affine in the state columns and the
    heading's sine and cosine, with their scales folded into ``w_state``). Its lattice point (r, c)
    lies at ``centre + offsets[r] * along + offsets[c] * across`` (along = length x heading, across =
    width x its left normal); its candidate is ``u + x * m_xy[0] + y * m_xy[1]``. A point enters the
    maximum only if it is not strictly between two neighbours in its pillar along either lattice axis
    (the pruning of item 3); a box-step whose 4 corners share a pillar has all its points there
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
        n, channels, size, steps, scene_steps: points per side, C, pillars per side, H and A * H
            (compile-time constants).
    """
    numba.literally(n)
    numba.literally(channels)
    numba.literally(size)
    numba.literally(steps)
    numba.literally(scene_steps)
    J, V = zmax.shape[0], state.shape[0]
    for j in numba.prange(J):
        zmax[j].fill(-np.inf)  # each thread clears its own chunk's buffers
        sums[j].fill(0.0)
        first, last = j * V // J, (j + 1) * V // J
        _scatter_box_steps(
            state, cos_sin, valid, agent_class, table, w_state, offsets, m_xy, half, cell, zmax[j], sums[j, 0],
            sums[j, 1], sums[j, 2], first, last, n, channels, size, steps, scene_steps,
        )  # fmt: skip


@numba.njit(**_NJIT)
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
            k = _pillar_key(x, y, b, half, inv_cell, size)
            if k < 0:
                continue
            count[k] += 1.0
            sum_x[k] += x
            sum_y[k] += y
            _max_into(zmax, k, table, row, x, y, m_xy, channels)


@numba.njit(parallel=True, **_NJIT)
def finish_pillars(
    road_xy, road_rows, light_xy, light_rows, table, m_xy, w_mean, v_centre, half, cell, part_max, part_sums, out,
    channels, size, J,
) -> None:  # fmt: skip
    """The pillar map from the agents' chunks (``agent_pillar_max``), with the road and light points.

    Road and light points have one point per source, whose share of the folded FC is a table row
    (road type; light step and state). They enter the first chunk's maxima and sums (serially, in
    point order); then, per pillar q (split over the threads), ``out[q] = ReLU(max_j part_max[j, q]
    - v_q)`` with ``v_q = mean_q @ w_mean + v_centre[q]`` and the mean position ``mean_q`` of all its
    points: 0 in an empty pillar (its maximum is -inf). Replaces ~20 torch ops (the road and light
    features, keys, GEMMs, scatters, the reduction of the chunks, the mean and the final ReLU and cast).

    Args:
        road_xy: float32 [B, R, 2], road_rows: int64 [B, R] row of ``table`` (< 0: no point).
        light_xy: float32 [B, L, 2], light_rows: int64 [B, L] (every light at every step).
        table: float32 [T, C] the points' share of the folded FC by row; m_xy: float32 [2, C].
        w_mean: float32 [2, C] the pillar-mean part; v_centre: float32 [size^2, C] the pillar-centre part.
        half, cell: float32 half width and cell size of the pillar grid [m].
        part_max: float32 [J, B * size^2, C], part_sums: float32 [J, 3, B * size^2] the agents' chunks.
        out: [B * size^2 * C] the pillar map, channels last: float32, or uint16 holding bfloat16 (``bits_of``).
        channels, size, J: C, pillars per side, chunks (compile-time constants: with J a runtime
            bound, the loop over the chunks inside the channel loop kept LLVM from vectorising it;
            paper preset, 200 agents, standalone, interleaved: 1.62 -> 0.40 ms p50).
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
            _store(out, o + ch, max(z - v, zero))


# ---------------------------------------------------------------------- trajectory-decoder patches
def locality_order(xy: np.ndarray, band_m: float = 8.0) -> np.ndarray:
    """int64 [A]: an order of the agents at xy (float [A, 2], metres) in which agents near each other
    follow each other: bands of ``band_m`` along y, each crossed along x, in alternating directions
    (a serpentine; Morton order on 2 or 4 m cells and bands of 16 or 24 m measured the same)."""
    band = np.floor(xy[:, 1] / band_m)
    along = np.where(band % 2 == 0, xy[:, 0], -xy[:, 0])
    return np.lexsort((along, band))


@numba.njit(inline="always", **_NJIT)
def _lerp_corners(m, channels, i00, i01, i10, i11, w00, w01, w10, w11, out, o):
    """out[o + ch] = the weighted sum of the flat channels-last map m at cells i00 .. i11, for ch < channels."""
    for ch in range(channels):
        top = w00 * _load(m, i00 * channels + ch) + w01 * _load(m, i01 * channels + ch)
        _store(out, o + ch, top + (w10 * _load(m, i10 * channels + ch) + w11 * _load(m, i11 * channels + ch)))


@numba.njit(parallel=True, **_NJIT)
def sample_patches_nhwc(features, occupancy, origin, heading, order, offsets, half, cell, out, D, C, size) -> None:
    """Bilinear patches of two channels-last maps around every agent, joined along channels into ``out``.

    Equals ``torch.nn.functional.grid_sample(mode="bilinear", padding_mode="zeros",
    align_corners=False)`` at the points of ``stopnet.model.patches.sample_patches``: patch row r
    runs along the agent's left, column c along its heading, ``offsets[k]`` metres from its centre.
    Agents are visited in ``order`` (``locality_order``: agents near each other one after the other, so
    the map cells their patches share are read from L2 once; in the model, 500 agents, 2 threads,
    interleaved: 2.8 -> 2.5 ms p50 against the scene's own agent order) and split over the threads in
    that order. Maps and output are float32, or uint16 holding bfloat16
    (``bits_of``), computed in float32. Per patch row, the corner cells and weights of its points are
    computed first, in a loop LLVM vectorises (``_floor_int``, no libm call), and shared by
    both maps' channel loops: 1.8x faster than one scalar setup per point and map (500 agents, 2 threads).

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
    half_pixel, zero, one = np.float32(0.5), np.float32(0.0), np.float32(1.0)
    for i in numba.prange(origin.shape[0]):
        a = order[i]
        cells = np.empty((4, P), np.uint64)  # corner cells (y0 x0, y0 x1, y1 x0, y1 x1) of a row's points
        weights = np.empty((4, P), np.float32)
        c, s = np.float32(math.cos(heading[a])), np.float32(math.sin(heading[a]))
        for r in range(P):
            ly = offsets[r]
            for q in range(P):
                lx = offsets[q]
                fx = (c * lx - s * ly + origin[a, 0] + half) / cell - half_pixel  # pixels, align_corners=False
                fy = (s * lx + c * ly + origin[a, 1] + half) / cell - half_pixel
                x0, y0 = _floor_int(fx), _floor_int(fy)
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


# ---------------------------------------------------------------------- backbone upsampling
@numba.njit(parallel=True, **_NJIT)
def upsample_sum_relu(x, row_starts, row_stages, cols, col_weights, rows, row_weights, out, B, S, D, K) -> None:
    """out[b, y, x] = ReLU(sum_k (U_yk X_k U_xk^T)[y, x]): the backbone's bilinear upsample-and-sum.

    ``stopnet.fast.inference``, item 6, from the nonzeros of the separable interpolation matrices
    (bilinear: two per row): first every stage row is interpolated along x (2 taps per output cell)
    into a float32 [B, R, S, D] buffer (R = sum_k h_k stage rows), then every output cell sums its
    2K rows' values in one loop over the row (K literal: the taps unroll; interleaved against the
    earlier chunked sum of one stage at a time, paper preset, 2 threads: 1.70 -> 1.43 ms p50) and
    applies the ReLU, rounded once to out's dtype. The dense GEMMs of the torch path do ~30x the
    multiply-adds of the first pass and need a broadcast copy and a concatenation. Stage rows, then
    output rows, are split over the threads.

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
                along[o + ch] = w0 * _load(x, s0 + ch) + w1 * _load(x, s1 + ch)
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
            _store(out, o + i, max(acc, zero))


# ---------------------------------------------------------------------- MultiPath decoding
@numba.njit(inline="always", **_NJIT)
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


@numba.njit(parallel=True, **_NJIT)
def decode_multipath(raw, anchors, origin, heading, log_std_min, log_std_max, logits, trajectories, log_std, K, T, J):
    """``MultiPathHead``'s reshape and clamp and ``decode_to_scene`` in one pass over each agent's outputs.

    Mode k of agent n is ``raw[n, k * (1 + 4T):]``: its logit, then (dx, dy, log_s_along, log_s_across)
    per waypoint in the agent frame. Trajectories are ``anchors + deltas`` rotated by the heading and
    shifted to the origin. Log stds are clamped to [log_std_min, log_std_max] and mapped to the
    scene-frame marginals, ``0.5 log(c^2 e^{2a} + s^2 e^{2b})`` (x; y with c and s swapped), written as
    ``m + 0.5 log(c^2 e^{2(a - m)} + s^2 e^{2(b - m)})``, m = max(a, b): one exp, shared by x and y, and
    two logs per waypoint, in a contiguous loop over the agent's K * T waypoints that LLVM vectorises
    with ``_exp_f32`` / ``_log_f32`` (their arguments stay in range: the exp's in [2 (log_std_min -
    log_std_max), 0], the logs' at least max(c^2, s^2) e^{...} > 0; libm calls there were 2x slower).
    Agents are split into one contiguous chunk per thread (per-agent scratch allocations had made 2
    threads only 1.2x faster than 1).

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


# ---------------------------------------------------------------------- trajectory decoder's agent state
@numba.njit(**_NJIT)
def add_agent_state_fc(current, valid, agent_type, w_state, velocity_scale, extent_scale, out, num_types) -> None:
    """out[n] += agent_state_features(n) @ w_state: the agent-state part of the patch encoder's FC.

    The features (``stopnet.model.patches.agent_state_features``) are the t = 0 velocity and
    acceleration rotated into the agent's frame and divided by ``velocity_scale``, length and width
    divided by ``extent_scale``, the class one-hot, all zero for an agent not valid at t = 0. One pass
    per agent (the torch ops: ~15 small ops, 0.45 ms at 200 agents); serial: 10 x F multiply-adds per
    agent.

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
        c, s = np.cos(current[n, _HEADING]), np.sin(current[n, _HEADING])
        vx, vy = current[n, _VX] / velocity_scale, current[n, _VY] / velocity_scale
        ax, ay = current[n, _AX] / velocity_scale, current[n, _AY] / velocity_scale
        features[0], features[1] = c * vx + s * vy, c * vy - s * vx
        features[2], features[3] = c * ax + s * ay, c * ay - s * ax
        features[4], features[5] = current[n, _LENGTH] / extent_scale, current[n, _WIDTH] / extent_scale
        one_hot = 6 + min(max(agent_type[n], 0), num_types - 1)
        for f in range(F):
            acc = w_state[one_hot, f]
            for i in range(6):
                acc += features[i] * w_state[i, f]
            out[n, f] += acc


# ---------------------------------------------------------------------- current occupancy
@numba.njit(**_NJIT)
def render_boxes_hard(boxes, layer, half, cell, eps, out) -> None:
    """Rasterise oriented boxes into bool grids in place: ``stopnet.model.render.render_boxes`` (hard mode)
    with the same float32 separating-axis test, one box at a time over its own bounding cells only
    (the torch version tests every box on the window of the largest box).

    Args:
        boxes: float32 [B, N, 5] (x, y, heading, length, width) [m, rad].
        layer: int64 [B, N] target layer, < 0 skips the box.
        half, cell, eps: float32 grid half width, cell size and the touching tolerance [m].
        out: bool [B, S, S, L] (channels last), set where a box overlaps a cell with positive area.
    """
    S = out.shape[1]
    hc = cell / np.float32(2.0)
    for b in range(boxes.shape[0]):
        for n in range(boxes.shape[1]):
            k = layer[b, n]
            if k < 0:
                continue
            x, y, h, hl, hw = boxes[b, n, 0], boxes[b, n, 1], boxes[b, n, 2], boxes[b, n, 3] / 2, boxes[b, n, 4] / 2
            c, s = np.float32(math.cos(h)), np.float32(math.sin(h))
            ex, ey = abs(c) * hl + abs(s) * hw, abs(s) * hl + abs(c) * hw
            proj = hc * (abs(c) + abs(s))
            j0, j1 = (
                max(int(math.floor((x - ex + half) / cell)), 0),
                min(int(math.floor((x + ex + half) / cell)), S - 1),
            )
            i0, i1 = (
                max(int(math.floor((y - ey + half) / cell)), 0),
                min(int(math.floor((y + ey + half) / cell)), S - 1),
            )
            for i in range(i0, i1 + 1):
                dy = np.float32(i + 0.5) * cell - half - y
                for j in range(j0, j1 + 1):
                    dx = np.float32(j + 0.5) * cell - half - x
                    u, v = dx * c + dy * s, -dx * s + dy * c
                    if (
                        hc + ex - abs(dx) > eps
                        and hc + ey - abs(dy) > eps
                        and hl + proj - abs(u) > eps
                        and hw + proj - abs(v) > eps
                    ):
                        out[b, i, j, k] = True


# ---------------------------------------------------------------------- occupancy-head input conv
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


@numba.njit(parallel=True, **_NJIT)
def add_occupancy_relu(h, occupied, weights, B, S, C, K) -> None:
    """h = ReLU(h + conv3x3(occupied, weights)), in place: a 3 x 3 conv (padding 1, no bias) of a binary map.

    The occupancy head's first conv reads the scene features and the current occupancy; its occupancy
    part is a sum, over the occupied cells, of their 3 x 3 stamps of ``weights``, here added only at
    the cells next to one (a few percent of the map), where a dense conv reads every cell of an almost
    empty map (paper preset: 2 -> 400 x 400 x 32 bf16). The runs of other cells only get the ReLU (on
    the bits, for bf16). Rows are split over the threads; sums in float32, one rounding to h's dtype.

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
                acc[k] = _load(h, o + np.uint64(k))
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
                _store(h, o + np.uint64(k), max(acc[k], zero))
