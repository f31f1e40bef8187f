import dataclasses

import numpy as np
import pytest
from tiny_stopnet import make_scene as tiny_scene

from stopnet.errors import SceneError
from stopnet.scene import HEADING, VX, VY, X, Y, finite_differences, to_scene_frame, transform_scene, wrap_angle


def test_valid_scene_passes(scene_factory):
    s = scene_factory([[0, 0], [10, 5]])
    assert s.validate() is s
    assert s.num_agents == 2 and s.ego_index == 0


@pytest.mark.parametrize(
    "field,mutate,message",
    [
        ("agent_history", lambda a: a.astype(np.float64), "dtype"),
        ("agent_history", lambda a: a[:, :, :5], "shape"),
        ("agent_type", lambda a: a[:1], "shape"),
        ("agent_history", lambda a: _set(a, (1, 0, X), np.nan), "NaN"),
        ("agent_future", lambda a: _set(a, (1, 0, 0), np.inf), "NaN"),
        ("agent_history", lambda a: _set(a, (1, 2, HEADING), 4.0), "heading"),
        ("agent_history", lambda a: _set(a, (1, 2, 3), 0.0), "length"),
        ("agent_is_ego", lambda a: np.zeros_like(a), "exactly one ego"),
        ("agent_is_ego", lambda a: np.ones_like(a), "exactly one ego"),
        ("agent_id", lambda a: np.zeros_like(a), "duplicate"),
        ("agent_type", lambda a: np.full_like(a, 9), "agent_type"),
        ("agent_history", lambda a: [1, 2], "numpy array"),
    ],
)
def test_validate_names_field_and_problem(scene_factory, field, mutate, message):
    s = scene_factory([[0, 0], [10, 5]])
    bad = s.replace(**{field: mutate(getattr(s, field).copy())})
    with pytest.raises(SceneError) as e:
        bad.validate()
    assert message in str(e.value)
    assert "scene 'test'" in str(e.value)


def _set(a, idx, v):
    a[idx] = v
    return a


def test_nan_in_invalid_entry_is_allowed(scene_factory):
    s = scene_factory([[0, 0], [10, 5]])
    hist, valid = s.agent_history.copy(), s.agent_history_valid.copy()
    hist[1, 0] = np.nan
    valid[1, 0] = False
    s.replace(agent_history=hist, agent_history_valid=valid).validate()


def test_empty_scene_is_an_error(scene_factory):
    s = scene_factory([[0, 0]])
    empty = s.select_agents(np.zeros(0, np.int64))
    with pytest.raises(SceneError, match="no agents"):
        empty.validate()


def test_egoless_scene(scene_factory):
    s = scene_factory([[0, 0], [2, 0]], has_ego=False)
    s.validate()
    with pytest.raises(SceneError, match="has_ego is False"):
        s.replace(agent_is_ego=np.array([True, False])).validate()


def test_wrap_angle_range():
    a = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi + 1e-3, 0.0])
    w = wrap_angle(a)
    assert (w > -np.pi).all() and (w <= np.pi).all()
    assert np.isclose(w[0], np.pi) and np.isclose(w[1], np.pi)


def test_to_scene_frame_puts_ego_at_origin_heading_x(scene_factory):
    s = scene_factory(
        [[100.0, 50.0], [100.0, 60.0]],
        headings=[np.pi / 2, np.pi / 2],
        velocities=[[0.0, 3.0], [0.0, 1.0]],
    )
    out = to_scene_frame(s).validate()
    ego = out.agent_history[0, -1]
    assert np.allclose(ego[[X, Y, HEADING]], 0.0, atol=1e-5)
    assert np.allclose(ego[[VX, VY]], [3.0, 0.0], atol=1e-5)
    # The other agent is 10 m ahead along the ego heading (+x), moving along +x.
    assert np.allclose(out.agent_history[1, -1, [X, Y]], [10.0, 0.0], atol=1e-4)
    assert np.allclose(out.agent_future[1, :, 0], 10.0 + np.array([1.0, 2.0]), atol=1e-4)
    assert out.meta.frame == "scene"
    assert np.allclose(out.meta.origin_xy, [100.0, 50.0]) and np.isclose(out.meta.origin_heading, np.pi / 2)


def test_transforms_compose_and_invert(scene_factory):
    s = scene_factory([[3.0, -2.0], [1.0, 7.0]], headings=[0.3, -2.0], velocities=[[1, 2], [-1, 0.5]])
    a = transform_scene(s, (5.0, 1.0), 0.7)
    b = transform_scene(a, (-2.0, 3.0), -1.1)
    direct = transform_scene(s, b.meta.origin_xy, b.meta.origin_heading)
    assert np.allclose(b.agent_history, direct.agent_history, atol=1e-4)
    assert np.allclose(b.agent_future, direct.agent_future, atol=1e-4)


def test_egoless_frame_centres_on_agents(scene_factory):
    s = scene_factory([[10.0, 0.0], [20.0, 0.0]], headings=[0.5, 0.5], has_ego=False)
    out = to_scene_frame(s)
    assert np.allclose(out.agent_history[:, -1, [X, Y]], [[-5, 0], [5, 0]], atol=1e-5)
    assert np.allclose(out.agent_history[:, -1, HEADING], 0.5)


def test_finite_differences_constant_acceleration():
    t = np.arange(6) * 0.5
    xy = np.stack([0.5 * 2.0 * t**2, 3.0 * t], -1)[None]
    valid = np.ones((1, 6), bool)
    vel, acc = finite_differences(xy, valid, 0.5)
    assert np.allclose(vel[0, 1:, 1], 3.0)
    assert np.allclose(acc[0, 2:, 0], 2.0)
    valid[0, 3] = False
    vel, _ = finite_differences(xy, valid, 0.5)
    assert vel[0, 3].tolist() == [0.0, 0.0]
    assert np.isclose(vel[0, 4, 1], 3.0)  # forward difference at the first step after a gap


def test_meta_is_frozen(scene_factory):
    s = scene_factory([[0, 0]])
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.meta.scene_id = "x"


def test_select_agents_keeps_order_and_map(scene_factory):
    s = scene_factory([[0, 0], [5, 0], [9, 9]])
    sub = s.select_agents(np.array([2, 0]))
    assert sub.agent_id.tolist() == [102, 100] and sub.agent_is_ego.tolist() == [False, True]
    assert np.array_equal(sub.agent_history[0], s.agent_history[2]) and sub.road_points is s.road_points


def test_validate_checks_only_valid_entries_and_every_id_field(scene_factory):
    """validate's quick whole-array passes (it runs on every predict) keep its per-entry rules."""
    s = scene_factory([[0, 0], [10, 5]])
    hist, valid = s.agent_history.copy(), s.agent_history_valid.copy()
    hist[1, 0, HEADING], hist[1, 0, 3] = 9.0, 0.0  # out of range, but not observed
    valid[1, 0] = False
    s.replace(agent_history=hist, agent_history_valid=valid).validate()
    mapped = tiny_scene(0)  # with road points and traffic lights
    assert mapped.road_type.size and mapped.light_state.size
    for field, value in (("road_type", 99), ("light_state", -1), ("agent_type", 7)):
        arr = getattr(mapped, field).copy()
        arr.flat[-1] = value
        with pytest.raises(SceneError, match=f"field {field} has ids outside"):
            mapped.replace(**{field: arr}).validate()
    fut = s.agent_future.copy()
    fut[1, 0, 2] = -4.0
    with pytest.raises(SceneError, match="agent_future heading -4.0000 rad at agent 1, step 0"):
        s.replace(agent_future=fut).validate()
