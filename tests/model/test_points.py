"""The sparse whole-scene input: counts, FOV dropping, features, padding."""

from __future__ import annotations

import numpy as np
import torch
from tiny_stopnet import TINY_DATA, make_scene, tiny_config

from stopnet.batch import collate_scenes
from stopnet.model.points import POSITION_SCALE, build_points, feature_layout, num_point_features


def test_point_counts_and_shapes():
    cfg = tiny_config()
    s = make_scene(0, num_agents=5)
    pts = build_points(collate_scenes([s]), cfg)
    S = cfg.points_per_side**2
    expected = S * int(s.agent_history_valid.sum()) + s.road_points.shape[0] + int(s.light_valid.sum())
    assert pts.xy.shape == (expected, 2)
    assert pts.features.shape == (expected, num_point_features(cfg))
    assert int(pts.num_dropped[0]) == 0
    lay = feature_layout(cfg)
    kinds = pts.features[:, lay["kind"]].sum(0)
    assert kinds.tolist() == [S * int(s.agent_history_valid.sum()), s.road_points.shape[0], int(s.light_valid.sum())]
    np.testing.assert_allclose(pts.features[:, lay["xy"]].numpy(), pts.xy.numpy() / POSITION_SCALE, rtol=1e-6)


def test_box_points_are_inside_the_box_and_centred():
    cfg = tiny_config(points_per_side=8)
    s = make_scene(1, num_agents=2)
    pts = build_points(collate_scenes([s]), cfg)
    agent0 = pts.xy[: 64 * s.history_steps].reshape(s.history_steps, 64, 2)  # ego first, all steps valid
    np.testing.assert_allclose(agent0.mean(1).numpy(), s.agent_history[0, :, :2], atol=1e-5)
    # At heading 0 the ego's points span (1 - 1/8) of its length along x.
    span = agent0[-1, :, 0].max() - agent0[-1, :, 0].min()
    assert abs(float(span) - 4.5 * 7 / 8) < 1e-5


def test_points_outside_fov_are_dropped_and_counted():
    cfg = tiny_config()
    s = make_scene(2, num_agents=3, num_road=0, num_lights=0)
    hist = s.agent_history.copy()
    hist[1, :, 0] = TINY_DATA.fov_m / 2 + 5.0  # agent 1 fully outside (x beyond the border)
    s = s.replace(agent_history=hist)
    pts = build_points(collate_scenes([s]), cfg)
    S = cfg.points_per_side**2
    assert int(pts.num_dropped[0]) == S * int(s.agent_history_valid[1].sum())
    assert pts.xy.shape[0] == S * int(s.agent_history_valid[[0, 2]].sum())
    assert bool(TINY_DATA.pillar_grid.contains(pts.xy).all())


def test_padding_changes_no_point():
    cfg = tiny_config()
    scenes = [make_scene(3), make_scene(4, num_agents=3)]
    a = build_points(collate_scenes(scenes), cfg)
    b = build_points(collate_scenes(scenes, min_agents=20, min_road=40, min_lights=5), cfg)
    for name in ("xy", "features", "batch_index", "num_dropped"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_densify_roads_resamples_each_polyline():
    """Two scenes: a 10 m polyline becomes points 1 m apart (both ends kept, type and id carried);
    a lone point stays one point; the result is re-padded with road_mask False."""
    from stopnet.model.points import densify_roads

    a = make_scene(0, num_agents=2).replace(
        road_points=np.array([[0, 0], [10, 0], [5, 5]], np.float32),
        road_type=np.array([1, 1, 2], np.int8),
        road_polyline_id=np.array([0, 0, 1], np.int32),
    )
    b = make_scene(1, num_agents=2).replace(
        road_points=np.array([[0, 3]], np.float32),
        road_type=np.array([3], np.int8),
        road_polyline_id=np.array([0], np.int32),
    )
    batch = densify_roads(collate_scenes([a, b]), 1.0)
    mask = batch.road_mask
    assert mask.sum(1).tolist() == [12, 1] and batch.road_points.shape[1] == 12
    line = batch.road_points[0, :11]
    np.testing.assert_allclose(line[:, 0].numpy(), np.arange(11.0), atol=1e-5)
    assert batch.road_polyline_id[0, :11].tolist() == [0] * 11 and batch.road_type[0, 11] == 2
    assert batch.road_points[1, 0].tolist() == [0.0, 3.0] and not mask[1, 1:].any()
    assert densify_roads(collate_scenes([a]), None).road_points.shape[1] == 3  # None: unchanged
    pts = build_points(collate_scenes([a]), tiny_config(road_point_spacing_m=1.0))
    kinds = pts.features[:, feature_layout(tiny_config())["kind"]].sum(0)
    assert int(kinds[1]) == 12  # the model's input carries the densified road
