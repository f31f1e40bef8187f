"""The kernels' cell arithmetic agrees with stopnet.grid.Grid (stopnet.fast.cells)."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from stopnet.fast.cells import axis_center, axis_index, cell_key, pixel_coordinate
from stopnet.grid import Grid

GRIDS = [Grid(size=80, fov_m=160.0), Grid(size=400, fov_m=160.0), Grid(size=50, fov_m=20.0)]


@numba.njit
def _apply(xy, scene, half, cell, size):
    """Every helper at every point: keys, column and row indices, pixel coordinates, row centres."""
    n = xy.shape[0]
    keys, index, pixel = np.empty(n, np.int64), np.empty((n, 2), np.int64), np.empty((n, 2), np.float32)
    for p in range(n):
        keys[p] = cell_key(xy[p, 0], xy[p, 1], scene, half, np.float32(1.0) / cell, size)
        for a in range(2):
            index[p, a] = axis_index(xy[p, a], half, cell)
            pixel[p, a] = pixel_coordinate(xy[p, a], half, cell)
    centres = np.empty(size, np.float32)
    for k in range(size):
        centres[k] = axis_center(k, half, cell)
    return keys, index, pixel, centres


def _points(grid: Grid) -> np.ndarray:
    """float32 [P, 2]: positions over and beyond the FOV, and positions on and next to the cell edges."""
    rng = np.random.default_rng(grid.size)
    spread = rng.uniform(-0.6 * grid.fov_m, 0.6 * grid.fov_m, (100_000, 2)).astype(np.float32)
    edges = (np.arange(grid.size + 1) * grid.cell_m - grid.half_m).astype(np.float32)
    edges = np.concatenate([edges, np.nextafter(edges, -np.inf), np.nextafter(edges, np.inf)])
    return np.concatenate([spread, np.stack([edges, rng.permutation(edges)], -1)])


@pytest.mark.parametrize("grid", GRIDS, ids=str)
def test_kernel_cells_agree_with_grid(grid):
    xy = _points(grid)
    scene = 3
    keys, index, pixel, centres = _apply(xy, scene, np.float32(grid.half_m), np.float32(grid.cell_m), grid.size)
    # axis_index and pixel_coordinate: Grid's float32 arithmetic exactly
    assert np.array_equal(index[:, 0], grid.axis_index(xy[:, 0])) and np.array_equal(
        index[:, 1], grid.axis_index(xy[:, 1])
    )
    assert np.array_equal(pixel, grid.continuous_cell(xy) - np.float32(0.5))
    np.testing.assert_allclose(centres, grid.axis_center(np.arange(grid.size)), atol=1e-5)
    # cell_key: Grid.flat_index (offset by the scene), -1 outside; it multiplies by 1 / cell where Grid
    # divides, so the two may put a position within a float32 rounding of a cell edge on either side.
    flat, inside = grid.flat_index(xy)
    want = np.where(inside, scene * grid.size**2 + flat, -1)
    differ = keys != want
    to_edge = np.abs((xy.astype(np.float64) + grid.half_m) / grid.cell_m)
    to_edge = np.abs(to_edge - np.round(to_edge)).min(-1) * grid.cell_m  # [m] to the nearest cell edge
    assert np.all(to_edge[differ] < 2e-5), to_edge[differ].max()
    assert differ[:100_000].mean() < 1e-4 and (want >= 0).any() and (want < 0).any()
