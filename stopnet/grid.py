"""The one place where positions become grid cells, for every grid in the project.

Convention (used by pillars, occupancy, rendering and plots alike):

* A grid is square, ``size x size`` cells, centred on the scene origin, covering
  ``[-fov/2, fov/2)`` in x and in y.
* Cell ``(i, j)`` is **row i along +y** and **column j along +x**:
  ``j = floor((x + fov/2) / cell)``, ``i = floor((y + fov/2) / cell)``.
  Row 0 is the bottom (most negative y), so an image of a grid is drawn with
  ``imshow(grid, origin="lower", extent=grid_spec.extent)``.
* The flat index of cell ``(i, j)`` is ``i * size + j`` (row-major ``[H, W]``).
* Positions outside the FOV have no cell: the functions return a mask, never a clamped index.

Functions accept numpy arrays or torch tensors and return the same kind.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from stopnet.errors import ConfigError


def _floor(a: Any) -> Any:
    return a.floor() if hasattr(a, "floor") and not isinstance(a, np.ndarray) else np.floor(a)


@dataclass(frozen=True)
class Grid:
    """A square grid of ``size x size`` cells over a ``fov_m``-wide field of view centred on 0."""

    size: int
    fov_m: float  # [m]

    def __post_init__(self) -> None:
        if self.size < 1 or not self.fov_m > 0:
            raise ConfigError(f"Grid needs size >= 1 and fov_m > 0, got size={self.size}, fov_m={self.fov_m}")

    @property
    def cell_m(self) -> float:
        """Side of one cell [m]."""
        return self.fov_m / self.size

    @property
    def half_m(self) -> float:
        return self.fov_m / 2.0

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) = (rows along y, columns along x)."""
        return (self.size, self.size)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) for matplotlib's imshow(origin='lower')."""
        return (-self.half_m, self.half_m, -self.half_m, self.half_m)

    def contains(self, xy: Any) -> Any:
        """[..., 2] positions -> [...] bool, True inside the FOV."""
        x, y = xy[..., 0], xy[..., 1]
        h = self.half_m
        return (x >= -h) & (x < h) & (y >= -h) & (y < h)

    def continuous_cell(self, xy: Any) -> Any:
        """[..., 2] (x, y) -> [..., 2] fractional (col, row) coordinates; cell centres at k + 0.5."""
        return (xy + self.half_m) / self.cell_m

    def axis_index(self, v: Any) -> Any:
        """[...] x (or y) [m] -> [...] column (or row) index ``floor((v + fov/2) / cell)``, as floats, not clipped.

        For spans that may reach past the grid (a box's first and last cell); ``cell_of`` masks instead.
        """
        return _floor((v + self.half_m) / self.cell_m)

    def axis_center(self, k: Any) -> Any:
        """[...] column (or row) index -> [...] x (or y) [m] of the cell centres ``(k + 0.5) * cell - fov/2``."""
        return (k + 0.5) * self.cell_m - self.half_m

    def normalized(self, xy: Any) -> Any:
        """[..., 2] (x, y) -> [..., 2] coordinates in [-1, 1) over the FOV: torch's ``grid_sample`` with
        ``align_corners=False`` on an [H, W] grid of this layout (x -> columns, y -> rows, row 0 at -1)."""
        return xy / self.half_m

    def cell_of(self, xy: Any) -> tuple[Any, Any, Any]:
        """[..., 2] positions -> (row i [...], col j [...], inside [...]); i, j are 0 where outside."""
        inside = self.contains(xy)
        cj = _floor((xy[..., 0] + self.half_m) / self.cell_m)
        ci = _floor((xy[..., 1] + self.half_m) / self.cell_m)
        if isinstance(xy, np.ndarray):
            i = np.where(inside, ci, 0).astype(np.int64)
            j = np.where(inside, cj, 0).astype(np.int64)
        else:
            import torch

            i = torch.where(inside, ci, torch.zeros_like(ci)).long()
            j = torch.where(inside, cj, torch.zeros_like(cj)).long()
        # Guard the float edge case x = fov/2 - eps rounding up to `size`.
        i = i.clip(0, self.size - 1)
        j = j.clip(0, self.size - 1)
        return i, j, inside

    def flat_index(self, xy: Any) -> tuple[Any, Any]:
        """[..., 2] positions -> (flat index i * size + j [...], inside [...])."""
        i, j, inside = self.cell_of(xy)
        return i * self.size + j, inside

    def cell_centers(self) -> np.ndarray:
        """[H, W, 2] float32 (x, y) of every cell centre."""
        c = (np.arange(self.size, dtype=np.float64) + 0.5) * self.cell_m - self.half_m
        xx, yy = np.meshgrid(c, c, indexing="xy")  # xx varies along columns, yy along rows
        return np.stack([xx, yy], axis=-1).astype(np.float32)

    def center_of(self, i: Any, j: Any) -> Any:
        """Row/col indices -> [..., 2] (x, y) of the cell centres (numpy)."""
        x = (np.asarray(j) + 0.5) * self.cell_m - self.half_m
        y = (np.asarray(i) + 0.5) * self.cell_m - self.half_m
        return np.stack([x, y], axis=-1)
