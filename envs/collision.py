"""Oriented-box overlap by the separating-axis theorem, vectorised over pairs of boxes.

Box layout: ``[..., 5]`` = (x, y, heading, length, width) [m, rad]. For two rectangles the only
candidate separating axes are their own four edge normals; along each, the boxes overlap when the
centre distance projected on the axis is below the sum of the projected half extents. Boxes that
only touch (overlap depth below ``eps``) do not collide.
"""

from __future__ import annotations

import numpy as np


def boxes_overlap(a: np.ndarray, b: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """bool [...]: box a[...] overlaps box b[...] (broadcasting over the leading dims).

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
