import numpy as np
import pytest

from planners.base import EgoState
from planners.candidates import CandidateConfig, RoutePath, generate_candidates, speed_profiles
from stopnet.errors import ConfigError, SceneError


def _state(speed=8.0, accel=0.0):
    return EgoState(xy=np.zeros(2), heading=0.0, speed=speed, accel=accel, length=5.0, width=2.0)


def test_shapes_and_limits():
    cfg = CandidateConfig()
    c = generate_candidates(_state(), RoutePath(np.array([[-10.0, 0.0], [200.0, 0.0]])), cfg)
    M = len(cfg.lateral_offsets) * (len(cfg.speed_fractions) + 1)
    assert c.poses.shape == (M, 60, 3) and c.speeds.shape == (M, 60) and c.times.shape == (60,)
    assert np.allclose(c.times[[0, -1]], [0.1, 6.0])
    assert (c.speeds >= 0).all() and (c.speeds <= cfg.max_speed + 1e-9).all()
    assert (c.accels <= cfg.max_accel + 1e-9).all() and (c.accels >= -cfg.hard_brake - 1e-9).all()
    comfy = c.speed_target >= 0
    assert (np.abs(c.jerks[comfy]) <= cfg.max_jerk + 1e-6).all()
    assert (np.diff(c.progress, axis=1) >= -1e-12).all()
    # On a straight route every candidate is within the steering / lateral-acceleration limits.
    assert c.feasible.all()
    # Candidates that travel the lane-change distance (3 s x 8 m/s) end at their lateral target.
    far = c.progress[:, -1] >= 24.0
    assert far.sum() >= 14
    assert np.allclose(c.offsets[far, -1], c.lateral_target[far], atol=1e-6)
    assert np.allclose(c.poses[far, -1, 1], c.lateral_target[far], atol=1e-6)
    reach = comfy & (np.abs(c.speed_target - 8.0) <= 6.0)
    assert np.allclose(c.speeds[reach, -1], c.speed_target[reach], atol=0.1)
    # The hard stop stops: 8 m/s at 6 m/s^2 takes 1.33 s, ~5.3 m.
    hard = ~comfy
    assert np.allclose(c.speeds[hard, -1], 0.0) and np.allclose(c.progress[hard, -1], 8.0**2 / 12, atol=0.5)


def test_tight_turn_is_infeasible_at_speed():
    # A 90 degree corner 40 m ahead: stopping before it is fine, taking it at 10 m/s is not.
    route = RoutePath(np.array([[-10.0, 0.0], [40.0, 0.0], [40.0, 80.0]]))
    c = generate_candidates(_state(speed=10.0), route, CandidateConfig())
    fast = (c.speed_target == 10.0) & (c.lateral_target == 0)
    slow = (c.speed_target == 0.0) & (c.lateral_target == 0)
    assert not c.feasible[fast].any() and c.feasible[slow].all()


def test_route_projection_and_errors():
    r = RoutePath(np.array([[0.0, 0.0], [10.0, 0.0]]), smoothing=0)
    s, d = r.project(np.array([[5.0, 2.0], [-3.0, -1.0], [14.0, 0.5]]))
    assert np.allclose(s, [5.0, -3.0, 14.0]) and np.allclose(d, [2.0, -1.0, 0.5])
    xy, h = r.pose_at(np.array([12.0]))
    assert np.allclose(xy, [[12.0, 0.0]]) and np.allclose(h, 0.0)
    with pytest.raises(SceneError, match="route"):
        RoutePath(np.zeros((1, 2)))
    with pytest.raises(SceneError, match="NaN"):
        RoutePath(np.array([[0.0, 0.0], [np.nan, 1.0]]))
    with pytest.raises(ConfigError):
        CandidateConfig(dt=0.0)


def test_speed_profile_starts_from_current_accel():
    cfg = CandidateConfig()
    v, a = speed_profiles(5.0, -3.0, np.array([10.0]), cfg)
    # The jerk limit (6 m/s^3, 0.6 m/s^2 per step) keeps the first step braking.
    assert a[0, 0] == pytest.approx(-2.4) and v[0, 0] == pytest.approx(5.0 - 0.24)


def test_stop_profile_halts_before_the_line():
    from planners.candidates import stop_profile

    cfg = CandidateConfig()
    v, a = stop_profile(8.0, 30.0, cfg)
    travelled = np.cumsum(0.5 * (np.r_[8.0, v[:-1]] + v) * cfg.dt)
    assert v[-1] < 1.0 and (v >= 0).all() and travelled[-1] < 30.0 - 0.5  # IDM creeps up to the line
    assert a.min() >= -cfg.hard_brake - 1e-9 and a.max() <= cfg.max_accel + 1e-9
    # Candidates gain one stop-at-line profile per lateral offset.
    c = generate_candidates(_state(), RoutePath(np.array([[-10.0, 0.0], [200.0, 0.0]])), cfg, stop_gap=30.0)
    assert c.num == len(cfg.lateral_offsets) * (len(cfg.speed_fractions) + 2) and (c.speed_target == -2.0).sum() == 7
