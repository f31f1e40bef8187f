"""The kernel forms of ``stopnet.grid.Grid``'s position <-> cell mappings, for code numba compiles.

Grid cannot be called inside a numba kernel, so each formula the kernels use is one small function
here, in float32 on the grid's ``half`` (fov / 2) and ``cell`` sizes [m]; ``tests/fast/test_cells.py``
checks each against Grid. Rows i run along +y, columns j along +x (``stopnet.grid``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from stopnet.fast.numba_runtime import NJIT


@numba.njit(inline="always", **NJIT)
def cell_key(x, y, scene, half, inv_cell, size):
    """``Grid.flat_index`` offset by scene: (scene * size + i) * size + j of the cell holding (x, y), -1
    outside the FOV. Multiplies by ``inv_cell`` = 1 / cell (float32) where Grid divides by cell."""
    fj = (x + half) * inv_cell
    fi = (y + half) * inv_cell
    if fj < 0.0 or fj >= size or fi < 0.0 or fi >= size:
        return -1
    return (scene * size + int(fi)) * size + int(fj)


@numba.njit(inline="always", **NJIT)
def axis_index(v, half, cell):
    """``Grid.axis_index``: the column (or row) floor((v + half) / cell) of x (or y) = v, not clipped."""
    return int(math.floor((v + half) / cell))


@numba.njit(inline="always", **NJIT)
def axis_center(k, half, cell):
    """``Grid.axis_center``: x (or y) of the centre of column (or row) k, (k + 0.5) * cell - half."""
    return np.float32(k + 0.5) * cell - half


@numba.njit(inline="always", **NJIT)
def pixel_coordinate(v, half, cell):
    """``Grid.continuous_cell`` - 0.5: the fractional column (or row) of x (or y) = v with cell centres at
    integers, as ``grid_sample(align_corners=False)`` reads a map."""
    return (v + half) / cell - np.float32(0.5)
