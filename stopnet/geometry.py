"""Oriented boxes: overlap, corners, point and box distances, footprint points.

Box layout everywhere: ``[..., 5]`` = (x, y, heading, length, width) [m, rad], heading counter-clockwise
from +x, length along the heading. Corners are ordered counter-clockwise from the front-left one:
front-left, rear-left, rear-right, front-right.

Overlap rule (the one the env's collisions, the harness's TTC and the distances share): the
separating-axis theorem on the four edge normals of the two boxes; boxes whose overlap depth along
some axis is below ``eps`` (default 1e-6 m), boxes that only touch included, do not collide.
"""

from __future__ import annotations

import numpy as np

OVERLAP_EPS = 1e-6  # [m] minimum overlap depth that counts as a collision
# (length, width) signs of the corners: front-left, rear-left, rear-right, front-right.
_CORNER_SIGNS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)


def boxes_overlap(a: np.ndarray, b: np.ndarray, eps: float = OVERLAP_EPS) -> np.ndarray:
    """bool [...]: box a[...] overlaps box b[...] by at least ``eps`` (broadcasting over the leading dims).

    Along each of the four edge normals the boxes overlap when the centre offset projected on the
    axis is below the sum of the projected half extents by more than ``eps``.

    Args:
        a: float [..., 5] boxes.
        b: float [..., 5] boxes, broadcastable against ``a``.
        eps: minimum overlap depth [m] that counts as a collision.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    tx, ty = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    cb, sb = np.cos(b[..., 2]), np.sin(b[..., 2])
    la, wa = a[..., 3] / 2, a[..., 4] / 2
    lb, wb = b[..., 3] / 2, b[..., 4] / 2
    d = b[..., 2] - a[..., 2]
    cd, sd = np.abs(np.cos(d)), np.abs(np.sin(d))
    # Centre offset projected on each box's length (u) and width (v) axes.
    ua, va = np.abs(tx * ca + ty * sa), np.abs(-tx * sa + ty * ca)
    ub, vb = np.abs(tx * cb + ty * sb), np.abs(-tx * sb + ty * cb)
    ok = la + lb * cd + wb * sd - ua > eps
    ok &= wa + lb * sd + wb * cd - va > eps
    ok &= lb + la * cd + wa * sd - ub > eps
    ok &= wb + la * sd + wa * cd - vb > eps
    return ok


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """float64 [..., 4, 2] corners of boxes [..., 5]: front-left, rear-left, rear-right, front-right."""
    boxes = np.asarray(boxes, np.float64)
    c, s = np.cos(boxes[..., 2])[..., None], np.sin(boxes[..., 2])[..., None]  # [..., 1]
    lx = _CORNER_SIGNS[:, 0] * (boxes[..., 3:4] / 2)  # [..., 4] along the length
    ly = _CORNER_SIGNS[:, 1] * (boxes[..., 4:5] / 2)  # [..., 4] along the width
    x = boxes[..., 0:1] + c * lx - s * ly
    y = boxes[..., 1:2] + s * lx + c * ly
    return np.stack([x, y], -1)


def point_box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """float64 [...]: distance from points [..., 2] to boxes [..., 5] (broadcasting; 0 inside or on the edge).

    One box [5] against many points is the common case.
    """
    boxes = np.asarray(boxes, np.float64)
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    rel = points - boxes[..., :2]
    lx = np.abs(c * rel[..., 0] + s * rel[..., 1]) - boxes[..., 3] / 2
    ly = np.abs(-s * rel[..., 0] + c * rel[..., 1]) - boxes[..., 4] / 2
    return np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))


def box_distance(box: np.ndarray, others: np.ndarray) -> np.ndarray:
    """float64 [A]: distance between one box [5] and A boxes [A, 5]; 0 where they overlap (``boxes_overlap``).

    Exact for separated boxes: the closest points of two disjoint convex polygons include a vertex
    of one of them, so the minimum over both boxes' corners against the other box is the distance.
    """
    box = np.asarray(box, np.float64)
    others = np.asarray(others, np.float64).reshape(-1, 5)
    d1 = point_box_distance(box_corners(others), box).min(-1)  # others' corners to the box [A]
    d2 = point_box_distance(box_corners(box)[None], others[:, None]).min(-1)  # the box's corners to the others [A]
    return np.where(boxes_overlap(np.broadcast_to(box, others.shape), others), 0.0, np.minimum(d1, d2))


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
    """Ego-frame points [P, 2] at poses [..., 3] (x, y, heading) -> scene-frame points [..., P, 2]."""
    c, s = np.cos(poses[..., 2])[..., None], np.sin(poses[..., 2])[..., None]
    x = poses[..., None, 0] + c * points[:, 0] - s * points[:, 1]
    y = poses[..., None, 1] + s * points[:, 0] + c * points[:, 1]
    return np.stack([x, y], -1)
