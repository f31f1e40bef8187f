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


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Boxes [..., 5] -> corners [..., 4, 2] (counter-clockwise from front-left)."""
    c, s = np.cos(boxes[..., 2])[..., None], np.sin(boxes[..., 2])[..., None]
    lx = np.array([0.5, -0.5, -0.5, 0.5]) * boxes[..., 3:4]
    ly = np.array([0.5, 0.5, -0.5, -0.5]) * boxes[..., 4:5]
    return np.stack([boxes[..., 0:1] + c * lx - s * ly, boxes[..., 1:2] + s * lx + c * ly], -1)


def box_distance(box: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Distance [A] between one box [5] and A boxes [A, 5]; 0 where they overlap.

    Exact: the closest points of two separated convex polygons include a vertex of one of them,
    so the minimum over both boxes' corners against the other box is the distance.
    """
    others = np.asarray(others, np.float64).reshape(-1, 5)
    d1 = point_box_distance(box_corners(others), box).min(-1)  # others' corners to the box [A]
    corners = box_corners(np.asarray(box, np.float64))  # [4, 2]
    c, s = np.cos(others[:, 2])[:, None], np.sin(others[:, 2])[:, None]
    rel = corners[None] - others[:, None, :2]  # [A, 4, 2]
    lx = np.abs(c * rel[..., 0] + s * rel[..., 1]) - others[:, None, 3] / 2
    ly = np.abs(-s * rel[..., 0] + c * rel[..., 1]) - others[:, None, 4] / 2
    d2 = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0)).min(-1)
    return np.where(boxes_overlap(np.broadcast_to(box, others.shape), others), 0.0, np.minimum(d1, d2))
