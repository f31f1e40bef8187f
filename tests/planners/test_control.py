import numpy as np
import pytest

from planners.base import EgoState
from planners.control import ControllerConfig, TrackingController, bicycle_step, steer_for_curvature


def test_steer_for_curvature_inverts_the_bicycle():
    # Constant steering for the curvature of a 20 m circle: a quarter turn covers 20 * pi / 2 m.
    L, v, dt = 5.0, 5.0, 0.001
    steer = float(steer_for_curvature(1 / 20.0, L))
    state = np.array([0.0, 0.0, 0.0, v])
    for _ in range(int(round(20 * np.pi / 2 / v / dt))):
        state = bicycle_step(state, 0.0, steer, dt, L)
    assert state[2] == pytest.approx(np.pi / 2, abs=2e-3)
    # The centre moves at the slip angle beta to the heading, on a circle of radius 20 m.
    beta = np.arctan(0.5 * np.tan(steer))
    centre = 20.0 * np.array([-np.sin(beta), np.cos(beta)])
    assert np.hypot(*(state[:2] - centre)) == pytest.approx(20.0, abs=0.05)
    assert steer_for_curvature(10.0, L) == pytest.approx(np.pi / 4)


def test_tracks_a_straight_line_from_an_offset():
    ctrl = TrackingController(ControllerConfig())
    state = np.array([0.0, 1.5, 0.2, 4.0])  # 1.5 m left of the line, heading away from it
    times = 0.1 * np.arange(1, 61)
    dt = 0.1
    for _ in range(200):
        x = state[0]
        traj = np.stack([x + 7.0 * times, np.zeros_like(times), np.zeros_like(times)], -1)
        ego = EgoState(
            xy=state[:2].copy(), heading=float(state[2]), speed=float(state[3]), accel=0.0, length=5.0, width=2.0
        )
        accel, steer = ctrl.control(ego, traj, np.full(60, 7.0), times)
        assert abs(steer) <= np.pi / 4 and -5.0 <= accel <= 3.0
        state = bicycle_step(state, accel, steer, dt, 5.0)
    assert abs(state[1]) < 0.05 and abs(state[2]) < 0.01
    assert state[3] == pytest.approx(7.0, abs=0.05)


def test_stops_and_holds_still():
    ctrl = TrackingController()
    ego = EgoState(xy=np.zeros(2), heading=0.0, speed=0.0, accel=0.0, length=5.0, width=2.0)
    times = 0.1 * np.arange(1, 61)
    accel, steer = ctrl.control(ego, np.zeros((60, 3)), np.zeros(60), times)
    assert accel == 0.0 and steer == 0.0
    moving = EgoState(xy=np.zeros(2), heading=0.0, speed=6.0, accel=0.0, length=5.0, width=2.0)
    accel, _ = ctrl.control(moving, np.zeros((60, 3)), np.zeros(60), times)
    assert accel == -5.0  # the brake limit
