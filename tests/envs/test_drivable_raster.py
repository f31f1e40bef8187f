"""envs.observations.DrivableRaster: sampling the world raster in an ego frame, against the formula written out."""

import numpy as np

from envs.observations import DrivableRaster
from stopnet.grid import Grid


def _reference_sample(raster: DrivableRaster, origin, heading, grid: Grid) -> np.ndarray:
    """Rotate every cell centre into the world and look it up with Grid.cell_of (outside: not drivable)."""
    cc = grid.cell_centers().astype(np.float64)
    c, s = np.cos(heading), np.sin(heading)
    world = np.stack([c * cc[..., 0] - s * cc[..., 1], s * cc[..., 0] + c * cc[..., 1]], -1) + origin - raster.centre
    i, j, inside = raster.grid.cell_of(world)
    return raster.raster[i, j] & inside


def test_sample_equals_the_rotated_lookup_cell_for_cell():
    rng = np.random.default_rng(0)
    boxes = np.stack(
        [rng.uniform(-150, 150, 120), rng.uniform(-150, 150, 120), rng.uniform(-3, 3, 120)]
        + [rng.uniform(5, 60, 120), rng.uniform(3, 10, 120)],
        axis=1,
    )
    raster = DrivableRaster(boxes)
    for grid in (Grid(100, 80.0), Grid(37, 23.0)):
        for k in range(60):
            origin = rng.uniform(-220, 220, 2)  # the view often reaches past the raster
            heading = float(rng.choice([0.0, np.pi / 2, -np.pi])) if k % 5 == 0 else float(rng.uniform(-7, 7))
            got = raster.sample(origin, heading, grid)
            assert got.shape == grid.shape and got.dtype == bool
            np.testing.assert_array_equal(got, _reference_sample(raster, origin, heading, grid))
    # A view wholly outside the raster is not drivable anywhere.
    assert not raster.sample(np.array([5000.0, 0.0]), 0.0, Grid(100, 80.0)).any()
