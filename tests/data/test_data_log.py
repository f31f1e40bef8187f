"""Log.scene_at frame/stride logic and build_states on hand-built logs with exact values."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stopnet.config import DataConfig
from stopnet.data.log import DEFAULT_EXTENTS, Log, build_states, heading_from_motion
from stopnet.errors import ConfigError, DataFormatError, SceneError
from stopnet.scene import HEADING, LENGTH, VX, WIDTH, X, Y
from stopnet.types import AgentType, LightState


def make_log(valid: np.ndarray | None = None, ego: int | None = 0) -> Log:
    """A = 3 tracks, S = 10 steps at dt = 0.1 s; track a is at x = step + 100 a, y = a."""
    A, S, dt = 3, 10, 0.1
    valid = np.ones((A, S), bool) if valid is None else valid
    xy = np.stack(
        np.broadcast_arrays(np.arange(S)[None, :] + 100.0 * np.arange(A)[:, None], np.arange(A)[:, None] * 1.0), -1
    )
    heading = np.full((A, S), 3 * np.pi / 2)  # wraps to -pi/2
    types = np.array([AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST], np.int8)
    light_state = np.tile(np.arange(S) % 4, (1, 1)).astype(np.int8)
    return Log(
        times=np.arange(S) * dt,
        states=build_states(xy, valid, types, dt, heading=heading),
        valid=valid,
        agent_type=types,
        agent_id=np.array([7, 8, 9], np.int64),
        ego_index=ego,
        road_points=np.array([[0, 0], [1, 0]], np.float32),
        road_type=np.zeros(2, np.int8),
        road_polyline_id=np.zeros(2, np.int32),
        light_points=np.array([[5.0, 6.0]], np.float32),
        light_state=light_state,
        light_valid=np.ones((1, S), bool),
        source="handmade",
        scene_id="log",
        current_index=5,
        dt=dt,
    ).validate()


CFG = DataConfig(history_steps=3, history_dt=0.2, future_times=(0.1, 0.3, 0.6))


def test_scene_at_strides_and_validity():
    s = make_log().scene_at(5, CFG)
    # History steps 1, 3, 5; future steps 6, 8, 11 (outside the 10-step log: invalid).
    np.testing.assert_array_equal(s.agent_history[0, :, X], [1, 3, 5])
    np.testing.assert_array_equal(s.agent_history[2, :, X], [201, 203, 205])
    np.testing.assert_array_equal(s.agent_history[:, :, Y][:, 0], [0, 1, 2])
    np.testing.assert_array_equal(s.agent_future[0, :, 0], [6, 8, 0])
    np.testing.assert_array_equal(s.agent_future_valid, [[True, True, False]] * 3)
    np.testing.assert_allclose(s.agent_history[..., HEADING], -np.pi / 2)
    np.testing.assert_allclose(s.agent_future[:, :2, 2], -np.pi / 2)
    # Velocities come from the 0.1 s source steps (1 m per step = 10 m/s), not the 0.2 s stride.
    np.testing.assert_allclose(s.agent_history[..., VX], 10.0, rtol=1e-6)
    assert s.agent_is_ego.tolist() == [True, False, False]
    assert s.meta.scene_id == "log@5" and s.meta.frame == "world" and s.meta.history_dt == 0.2
    assert s.meta.future_times == (0.1, 0.3, 0.6)
    np.testing.assert_array_equal(s.light_state[0], [1, 3, 1])  # states at steps 1, 3, 5 (step % 4)
    assert s.light_points.shape == (1, 3, 2) and (s.light_points[0] == [5, 6]).all()
    assert int(s.light_state[0, 1]) == LightState.RED


def test_steps_before_the_log_are_invalid():
    s = make_log().scene_at(1, CFG)  # history steps -3, -1, 1
    np.testing.assert_array_equal(s.agent_history_valid[0], [False, False, True])
    assert (s.agent_history[0, :2] == 0).all()
    assert not s.light_valid[0, :2].any() and (s.light_state[0, :2] == 0).all()


def test_agent_selection():
    valid = np.ones((3, 10), bool)
    valid[1] = False
    valid[1, 8] = True  # only in the future (step 8)
    valid[2] = False
    valid[2, 0] = True  # outside the window of t = 5
    s = make_log(valid).scene_at(5, CFG)
    assert s.agent_id.tolist() == [7, 8]
    assert not s.agent_history_valid[1].any() and s.agent_future_valid[1].tolist() == [False, True, False]
    s = make_log().scene_at(5, CFG, agents=np.array([2, 0]))
    assert s.agent_id.tolist() == [9, 7] and s.agent_is_ego.tolist() == [False, True]


def test_bad_strides_and_indices():
    log = make_log()
    with pytest.raises(ConfigError, match="history_dt = 0.15 s is not a whole multiple"):
        log.scene_at(5, DataConfig(history_steps=2, history_dt=0.15, future_times=(0.1,)))
    with pytest.raises(ConfigError, match="future time = 0.25 s"):
        log.scene_at(5, DataConfig(history_steps=2, history_dt=0.1, future_times=(0.25,)))
    with pytest.raises(ConfigError, match="current_index 10 is outside the 10 steps"):
        log.scene_at(10, CFG)
    valid = np.ones((3, 10), bool)
    valid[0, 5] = False
    with pytest.raises(SceneError, match="ego"):
        make_log(valid).scene_at(5, CFG)


def test_no_ego_log():
    s = make_log(ego=None).scene_at(5, CFG)
    assert not s.meta.has_ego and not s.agent_is_ego.any()


def test_build_states_derivations():
    valid = np.array([[True, True, True, False, True]])
    xy = np.array([[[0, 0], [1, 0], [1, 2], [9, 9], [5, 5]]], float)
    st = build_states(xy, valid, np.array([AgentType.PEDESTRIAN]), dt=0.5)
    # Finite differences: forward at the first step, backward after; step 4 has no valid neighbour.
    np.testing.assert_allclose(st[0, :, VX], [2, 2, 0, 0, 0])
    np.testing.assert_allclose(st[0, :, VX + 1], [0, 0, 4, 0, 0])
    np.testing.assert_allclose(st[0, :3, HEADING], [0, 0, np.pi / 2], atol=1e-6)
    assert (st[0, 3] == 0).all()  # invalid entries are zero
    np.testing.assert_allclose(
        st[0, [0, 1, 2, 4]][:, [LENGTH, WIDTH]], [DEFAULT_EXTENTS[AgentType.PEDESTRIAN]] * 4, rtol=1e-6
    )
    ext = np.array([[[4.0, 1.0], [0.0, 1.0], [np.nan, 1.0], [1, 1], [2.0, 3.0]]])
    st = build_states(xy, valid, np.array([AgentType.VEHICLE]), 0.5, extent=ext)
    np.testing.assert_allclose(st[0, :, LENGTH], [4.0, 4.5, 4.5, 0, 2.0])


def test_heading_from_motion_keeps_heading_while_standing():
    disp = np.array([[[0, 0], [0, 0], [0, 1], [0, 0], [-1, 0], [0, 0]]], float)
    valid = np.ones((1, 6), bool)
    np.testing.assert_allclose(heading_from_motion(disp, valid)[0], [0, 0, np.pi / 2, np.pi / 2, np.pi, np.pi])


def test_validate_rejects_nan_and_bad_indices():
    log = make_log()
    states = log.states.copy()
    states[1, 4, X] = np.nan
    with pytest.raises(DataFormatError, match="NaN/inf in the state of track 8 at step 4"):
        Log(**{**log.__dict__, "states": states}).validate()
    with pytest.raises(DataFormatError, match="ego index 5"):
        Log(**{**log.__dict__, "ego_index": 5}).validate()
    with pytest.raises(DataFormatError, match="field valid must be bool"):
        Log(**{**log.__dict__, "valid": log.valid.astype(np.int8)}).validate()


def test_pseudo_ego_prefers_a_vehicle_seen_throughout_and_leaves_the_targets():
    from stopnet.data.log import with_pseudo_ego
    from stopnet.occupancy import future_occupancy
    from stopnet.scene import to_scene_frame

    cfg = DataConfig(history_steps=3, history_dt=0.2, future_times=(0.1, 0.3), occupancy_classes=((0, 2), (1,)))
    s = make_log(ego=None).scene_at(5, cfg)
    assert not s.meta.has_ego
    p = with_pseudo_ego(s)
    assert p.meta.has_ego and p.agent_is_ego.tolist() == [True, False, False]  # the one vehicle
    assert p.meta.extra["pseudo_ego_id"] == 7
    assert with_pseudo_ego(s).agent_is_ego.tolist() == p.agent_is_ego.tolist()  # a pure function of the scene
    framed = to_scene_frame(p)  # centred on it: its centre at the origin, the cyclist 200 m along -y
    np.testing.assert_allclose(framed.agent_history[0, -1, [X, Y]], 0.0, atol=1e-5)
    occ = future_occupancy(framed, cfg)
    assert not occ[0, :, occ.shape[2] // 2, occ.shape[3] // 2].any()  # its own box is not a target
    with_ego = future_occupancy(framed, dataclasses.replace(cfg, ego_in_occupancy=True))
    assert with_ego[0, 0, occ.shape[2] // 2, occ.shape[3] // 2]  # it is there at 0.1 s, left out as the ego
    assert with_pseudo_ego(p) is p  # a scene with an ego keeps it
    # No vehicle seen at every step: any agent seen at every step; the vehicle seen only late is not one.
    valid = np.ones((3, 10), bool)
    valid[0, :4] = False
    q = with_pseudo_ego(make_log(valid, ego=None).scene_at(5, cfg))
    assert q.agent_is_ego.tolist()[0] is False and q.agent_is_ego.sum() == 1
