import numpy as np
import pytest

from planners.geometry import box_distance, boxes_overlap, footprint_points


def test_boxes_overlap_and_distance():
    ego = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
    others = np.array(
        [
            [5.0, 0.0, 0.0, 4.0, 2.0],  # 1 m gap ahead
            [3.9, 0.0, 0.0, 4.0, 2.0],  # overlapping by 0.1 m
            [0.0, 4.0, np.pi / 2, 2.0, 2.0],  # 2 m to the left
            [4.0, 4.0, np.pi / 4, 2.0 * np.sqrt(2), 2.0 * np.sqrt(2)],  # a diamond
        ]
    )
    assert boxes_overlap(np.broadcast_to(ego, others.shape), others).tolist() == [False, True, False, False]
    d = box_distance(ego, others)
    assert d[0] == pytest.approx(1.0) and d[1] == 0.0 and d[2] == pytest.approx(2.0)
    # The box's corner (2, 1) is nearest the diamond's edge x + y = 6: 3 / sqrt(2).
    assert d[3] == pytest.approx(3.0 / np.sqrt(2.0))


def test_footprint_points_cover_the_box_at_cell_spacing():
    pts = footprint_points(5.0, 2.0, 0.8, front=1.0, side=0.4)
    assert pts[:, 0].min() == pytest.approx(-2.5) and pts[:, 0].max() == pytest.approx(3.5)
    assert pts[:, 1].min() == pytest.approx(-1.4) and pts[:, 1].max() == pytest.approx(1.4)
    xs, ys = np.unique(pts[:, 0]), np.unique(pts[:, 1])
    assert np.diff(xs).max() <= 0.8 and np.diff(ys).max() <= 0.8
