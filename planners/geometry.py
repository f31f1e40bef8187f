"""Oriented-box geometry shared by the planners and the closed-loop metrics.

Box layout: ``[..., 5]`` = (x, y, heading, length, width) [m, rad], as in stopnet.occupancy.
"""

from __future__ import annotations

import numpy as np


def footprint_points(
    length: float, width: float, spacing: float, front: float = 0.0, rear: float = 0.0, side: float = 0.0
) -> np.ndarray:
    """float64 [P, 2] points covering an ego box (ego frame: +x forward), edges included.

    The box is grown by ``front``/``rear``/``side`` margins [m]; points are at most ``spacing``
    apart along each axis (use the grid cell size so no cell under the box is skipped).
    """
    lo_x, hi_x = -length / 2 - rear, length / 2 + front
    hw = width / 2 + side
    nx = int(np.ceil((hi_x - lo_x) / spacing)) + 1
    ny = int(np.ceil(2 * hw / spacing)) + 1
    gx, gy = np.meshgrid(np.linspace(lo_x, hi_x, nx), np.linspace(-hw, hw, ny), indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1)


def place_points(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Ego-frame points [P, 2] at poses [..., 3] -> scene-frame points [..., P, 2]."""
    c, s = np.cos(poses[..., 2])[..., None], np.sin(poses[..., 2])[..., None]
    x = poses[..., None, 0] + c * points[:, 0] - s * points[:, 1]
    y = poses[..., None, 1] + s * points[:, 0] + c * points[:, 1]
    return np.stack([x, y], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """bool [...]: oriented boxes a [..., 5] and b [..., 5] overlap (separating-axis theorem)."""
    d = b[..., :2] - a[..., :2]
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    cb, sb = np.cos(b[..., 2]), np.sin(b[..., 2])
    ha = (a[..., 3] / 2, a[..., 4] / 2)
    hb = (b[..., 3] / 2, b[..., 4] / 2)
    axes = ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb))
    ok = np.ones(d.shape[:-1], bool)
    for ux, uy in axes:
        # Projection radius of each box on the axis, and of the centre offset.
        ra = ha[0] * np.abs(ux * ca + uy * sa) + ha[1] * np.abs(-ux * sa + uy * ca)
        rb = hb[0] * np.abs(ux * cb + uy * sb) + hb[1] * np.abs(-ux * sb + uy * cb)
        ok &= np.abs(d[..., 0] * ux + d[..., 1] * uy) < ra + rb
    return ok


def point_box_distance(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Distance [...] from points [..., 2] to one oriented box [5] (0 inside)."""
    c, s = np.cos(box[2]), np.sin(box[2])
    rel = points - box[:2]
    lx = np.abs(c * rel[..., 0] + s * rel[..., 1]) - box[3] / 2
    ly = np.abs(-s * rel[..., 0] + c * rel[..., 1]) - box[4] / 2
    return np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
