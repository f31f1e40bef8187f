"""Oriented-box overlap by the separating-axis theorem, vectorised over pairs of boxes.

Box layout: ``[..., 5]`` = (x, y, heading, length, width) [m, rad]. Boxes that only touch
(overlap depth below ``eps``) do not collide.
"""

from __future__ import annotations

import numpy as np


def _corners(boxes: np.ndarray) -> np.ndarray:
    """[..., 4, 2] corners of boxes [..., 5]."""
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    hl, hw = boxes[..., 3] / 2, boxes[..., 4] / 2
    u = np.stack([c, s], -1)  # [..., 2] length axis
    v = np.stack([-s, c], -1)  # [..., 2] width axis
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], np.float64)
    return (
        boxes[..., None, :2]
        + signs[:, 0, None] * (hl[..., None, None] * u[..., None, :])
        + signs[:, 1, None] * (hw[..., None, None] * v[..., None, :])
    )


def boxes_overlap(a: np.ndarray, b: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """bool [...]: box a[...] overlaps box b[...] (broadcasting over the leading dims).

    Args:
        a: float [..., 5] boxes.
        b: float [..., 5] boxes, broadcastable against ``a``.
        eps: minimum overlap depth [m] that counts as a collision.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a, b = np.broadcast_arrays(a, b)
    ca, cb = _corners(a), _corners(b)  # [..., 4, 2]
    ha, hb = a[..., 2], b[..., 2]
    axes = np.stack(
        [
            np.stack([np.cos(ha), np.sin(ha)], -1),
            np.stack([-np.sin(ha), np.cos(ha)], -1),
            np.stack([np.cos(hb), np.sin(hb)], -1),
            np.stack([-np.sin(hb), np.cos(hb)], -1),
        ],
        axis=-2,
    )  # [..., 4 axes, 2]
    pa = np.einsum("...kd,...cd->...kc", axes, ca)  # [..., 4 axes, 4 corners]
    pb = np.einsum("...kd,...cd->...kc", axes, cb)
    depth = np.minimum(pa.max(-1), pb.max(-1)) - np.maximum(pa.min(-1), pb.min(-1))  # [..., 4]
    return (depth > eps).all(-1)
