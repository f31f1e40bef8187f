"""Oriented-box overlap on hand-built boxes."""

from __future__ import annotations

import numpy as np

from envs.collision import boxes_overlap


def box(x, y, h=0.0, length=4.0, width=2.0):
    return np.array([x, y, h, length, width])


def test_separate_touching_and_overlapping_axis_aligned():
    a = box(0, 0)
    assert not boxes_overlap(a, box(10, 0))
    assert not boxes_overlap(a, box(4.0, 0))  # edges touch exactly: no overlap
    assert boxes_overlap(a, box(3.9, 0))
    assert not boxes_overlap(a, box(0, 2.0))  # side by side, touching
    assert boxes_overlap(a, box(0, 1.9))


def test_rotated_boxes_use_all_four_axes():
    a = box(0, 0)
    # A 45-degree square whose corner points at a's right end: centre distance decides.
    d = np.sqrt(2) / 2  # half diagonal of a 1 x 1 square
    assert not boxes_overlap(a, box(2.0 + d + 0.01, 0, np.pi / 4, 1, 1))
    assert boxes_overlap(a, box(2.0 + d - 0.05, 0, np.pi / 4, 1, 1))
    # Axis-aligned bounding boxes overlap, oriented boxes do not (only a's and b's own axes separate them).
    long_a = box(0, 0, np.pi / 4, 10, 0.5)
    assert not boxes_overlap(long_a, box(2.5, -2.5, np.pi / 4, 10, 0.5))
    assert boxes_overlap(long_a, box(0.3, -0.3, -np.pi / 4, 10, 0.5))


def test_vectorised_broadcast_over_many_boxes():
    ego = box(0, 0)
    others = np.stack([box(10, 0), box(1, 1), box(0, 2.0), box(-2.5, 0, np.pi / 2)])
    np.testing.assert_array_equal(boxes_overlap(ego[None], others), [False, True, False, True])
    pair = boxes_overlap(others[:, None], others[None])
    assert pair.shape == (4, 4) and pair.diagonal().all()
    np.testing.assert_array_equal(pair, pair.T)


def test_agrees_with_point_sampling_on_random_boxes():
    rng = np.random.default_rng(0)

    def inside(p, b):
        c, s = np.cos(b[2]), np.sin(b[2])
        d = p - b[:2]
        return (np.abs(d @ [c, s]) < b[3] / 2) & (np.abs(d @ [-s, c]) < b[4] / 2)

    a = np.column_stack([rng.uniform(-3, 3, (200, 2)), rng.uniform(-3, 3, 200), rng.uniform(0.5, 5, (200, 2))])
    b = np.column_stack([rng.uniform(-3, 3, (200, 2)), rng.uniform(-3, 3, 200), rng.uniform(0.5, 5, (200, 2))])
    got = boxes_overlap(a, b)
    pts = rng.uniform(-8, 8, (20000, 2))
    ref = np.array([(inside(pts, p) & inside(pts, q)).any() for p, q in zip(a, b)])
    assert not (ref & ~got).any()  # sampling found a shared point: SAT must say overlap
    assert (got & ~ref).sum() <= 4  # the rest are slivers too thin for 20,000 samples
    assert 40 < got.sum() < 160  # both outcomes occur
