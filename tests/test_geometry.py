"""stopnet.geometry on hand-built boxes: the one overlap rule, corners, distances, footprint points."""

from __future__ import annotations

import numpy as np
import pytest

from stopnet.geometry import (
    OVERLAP_EPS,
    box_corners,
    box_distance,
    boxes_overlap,
    footprint_points,
    place_points,
    point_box_distance,
)


def box(x, y, h=0.0, length=4.0, width=2.0):
    return np.array([x, y, h, length, width])


# --- boxes_overlap: one rule, touching is not colliding ---


def test_separate_touching_and_overlapping_axis_aligned():
    a = box(0, 0)
    assert not boxes_overlap(a, box(10, 0))
    assert not boxes_overlap(a, box(4.0, 0))  # edges touch exactly: no overlap
    assert boxes_overlap(a, box(3.9, 0))
    assert not boxes_overlap(a, box(0, 2.0))  # side by side, touching
    assert boxes_overlap(a, box(0, 1.9))
    assert not boxes_overlap(a, box(4.0, 2.0))  # corner to corner


def test_overlap_depth_below_eps_does_not_collide():
    a = box(0, 0)
    assert not boxes_overlap(a, box(4.0 - OVERLAP_EPS / 2, 0))  # 0.5 um deep
    assert boxes_overlap(a, box(4.0 - 2 * OVERLAP_EPS, 0))  # 2 um deep
    # eps is the rule's one parameter: with eps < 0, touching boxes collide.
    assert boxes_overlap(a, box(4.0, 0), eps=-1e-9)


def test_rotated_boxes_use_all_four_axes():
    a = box(0, 0)
    # A 45-degree square whose corner points at a's front edge: touching at 2 + d, overlapping closer.
    d = np.sqrt(2) / 2  # half diagonal of a 1 x 1 square
    assert not boxes_overlap(a, box(2.0 + d, 0, np.pi / 4, 1, 1))  # corner on the edge (depth ~1e-16)
    assert not boxes_overlap(a, box(2.0 + d + 0.01, 0, np.pi / 4, 1, 1))
    assert boxes_overlap(a, box(2.0 + d - 0.05, 0, np.pi / 4, 1, 1))
    # Axis-aligned bounding boxes overlap, oriented boxes do not (only a's and b's own axes separate them).
    long_a = box(0, 0, np.pi / 4, 10, 0.5)
    assert not boxes_overlap(long_a, box(2.5, -2.5, np.pi / 4, 10, 0.5))
    assert boxes_overlap(long_a, box(0.3, -0.3, -np.pi / 4, 10, 0.5))
    # A box turned by a half turn is the same box.
    assert boxes_overlap(a, box(0, 0, np.pi))
    assert not boxes_overlap(box(0, 0, np.pi), box(4.0, 0))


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


# --- box_corners: front-left, rear-left, rear-right, front-right ---


def test_box_corners_order_unrotated():
    c = box_corners(box(1.0, 2.0))
    assert c.shape == (4, 2) and c.dtype == np.float64
    np.testing.assert_array_equal(c, [[3.0, 3.0], [-1.0, 3.0], [-1.0, 1.0], [3.0, 1.0]])


def test_box_corners_of_a_rotated_box():
    c = box_corners(np.array([[1.0, 2.0, np.pi / 2, 4.0, 2.0]]))[0]
    # Length along +y after a 90 degree turn: front-left corner at (1 - 1, 2 + 2).
    np.testing.assert_allclose(c, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)


def test_box_corners_are_counter_clockwise_and_keep_leading_dims():
    rng = np.random.default_rng(1)
    boxes = np.concatenate([rng.uniform(-5, 5, (3, 2, 3)), rng.uniform(0.5, 5, (3, 2, 2))], -1)  # [3, 2, 5]
    c = box_corners(boxes.astype(np.float32))
    assert c.shape == (3, 2, 4, 2) and c.dtype == np.float64
    x, y = c[..., 0], c[..., 1]
    area = 0.5 * (x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y).sum(-1)  # shoelace, > 0 counter-clockwise
    np.testing.assert_allclose(area, boxes[..., 3] * boxes[..., 4], rtol=1e-5)
    assert box_corners(np.zeros((0, 5))).shape == (0, 4, 2)


# --- distances ---


def test_point_box_distance_inside_edge_and_outside():
    b = box(0, 0)  # x in [-2, 2], y in [-1, 1]
    pts = np.array([[0.0, 0.0], [2.0, 0.5], [2.0, 1.0], [5.0, 0.0], [5.0, 5.0], [0.0, -4.0]])
    np.testing.assert_array_equal(point_box_distance(pts, b), [0.0, 0.0, 0.0, 3.0, 5.0, 3.0])
    # Broadcasting over boxes: one point against two boxes.
    two = np.stack([box(0, 0), box(10, 0)])
    np.testing.assert_array_equal(point_box_distance(np.array([5.0, 0.0]), two), [3.0, 3.0])


def test_box_distance_exact_for_separated_boxes_and_zero_on_overlap():
    ego = box(0, 0)
    others = np.array(
        [
            [5.0, 0.0, 0.0, 4.0, 2.0],  # 1 m gap ahead
            [3.9, 0.0, 0.0, 4.0, 2.0],  # overlapping by 0.1 m
            [0.0, 4.0, np.pi / 2, 2.0, 2.0],  # 2 m to the left
            [4.0, 4.0, np.pi / 4, 2.0 * np.sqrt(2), 2.0 * np.sqrt(2)],  # a diamond
            [7.0, 5.0, 0.0, 2.0, 2.0],  # corner to corner: (2, 1) -> (6, 4)
            [4.0, 0.0, 0.0, 4.0, 2.0],  # touching end to end
            [0.0, 0.0, 0.3, 1.0, 1.0],  # inside, no corner of the ego in it
        ]
    )
    overlap = boxes_overlap(np.broadcast_to(ego, others.shape), others)
    assert overlap.tolist() == [False, True, False, False, False, False, True]
    d = box_distance(ego, others)
    assert d.shape == (7,)
    assert d[0] == 1.0 and d[1] == 0.0 and d[4] == 5.0 and d[5] == 0.0 and d[6] == 0.0
    assert d[2] == pytest.approx(2.0, abs=1e-12)
    # The box's corner (2, 1) is nearest the diamond's edge x + y = 6: 3 / sqrt(2).
    assert d[3] == pytest.approx(3.0 / np.sqrt(2.0), abs=1e-12)
    np.testing.assert_array_equal(box_distance(ego, others[0]), [1.0])  # one box [5] as others


def test_box_distance_matches_dense_boundary_sampling():
    rng = np.random.default_rng(2)
    a = box(0, 0, 0.4, 4.5, 1.8)
    others = np.column_stack([rng.uniform(-10, 10, (50, 2)), rng.uniform(-3, 3, 50), rng.uniform(0.5, 5, (50, 2))])
    d = box_distance(a, others)
    t = np.linspace(0, 1, 2001)[:, None]

    def boundary(b):
        c = box_corners(b)
        return np.concatenate([c[k] + t * (c[(k + 1) % 4] - c[k]) for k in range(4)])

    pa = boundary(a)
    for o, dist in zip(others, d):
        if boxes_overlap(a, o):
            assert dist == 0.0
            continue
        po = boundary(o)
        ref = np.sqrt(((pa[:, None] - po[None]) ** 2).sum(-1)).min()
        assert dist <= ref + 1e-12 and dist >= ref - 0.01  # samples are at most 5 mm apart


# --- footprint points ---


def test_footprint_points_cover_the_box_at_cell_spacing():
    pts = footprint_points(5.0, 2.0, 0.8, front=1.0, side=0.4)
    assert pts[:, 0].min() == pytest.approx(-2.5) and pts[:, 0].max() == pytest.approx(3.5)
    assert pts[:, 1].min() == pytest.approx(-1.4) and pts[:, 1].max() == pytest.approx(1.4)
    xs, ys = np.unique(pts[:, 0]), np.unique(pts[:, 1])
    assert np.diff(xs).max() <= 0.8 and np.diff(ys).max() <= 0.8


def test_place_points_rotates_then_translates():
    pts = np.array([[1.0, 0.0], [0.0, 2.0]])
    poses = np.array([[[10.0, 20.0, 0.0], [0.0, 0.0, np.pi / 2]]])  # [1, 2, 3]
    xy = place_points(pts, poses)
    assert xy.shape == (1, 2, 2, 2)
    np.testing.assert_array_equal(xy[0, 0], [[11.0, 20.0], [10.0, 22.0]])
    np.testing.assert_allclose(xy[0, 1], [[0.0, 1.0], [-2.0, 0.0]], atol=1e-12)
