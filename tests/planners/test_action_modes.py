"""planners.action_modes: meta-actions step their targets, picks track a candidate; the residual adds to the planner."""

import numpy as np
import pytest
from gymnasium import spaces
from planner_scenes import CFG, grid_prediction, make_scene, occupancy_block

from planners.action_modes import (
    META_ACTIONS,
    MetaActionConfig,
    MetaActionDriver,
    PickDriver,
    ResidualConfig,
    ResidualDriver,
    action_names,
    action_space,
    observed_occupancy,
    pick_candidate_names,
)
from planners.base import ego_state
from planners.candidates import RoutePath, generate_candidates, local_route
from planners.occupancy_planner import OccupancyPlanner
from stopnet.errors import ConfigError

ROUTE = np.stack([np.linspace(-10, 150, 161), np.zeros(161)], 1)  # straight ahead along +x
A = {name: i for i, name in enumerate(META_ACTIONS)}


def test_spaces_and_names():
    assert action_space("meta") == spaces.Discrete(5) and META_ACTIONS[1] == "keep"
    assert action_space("residual").shape == action_space("continuous").shape == (2,)
    assert action_names("meta") == ("meta",) and action_names("continuous") == ("accel", "steer")
    with pytest.raises(ConfigError, match="unknown action mode"):
        action_space("teleport")


def test_meta_actions_step_the_targets_and_the_controller_tracks_them():
    d = MetaActionDriver()
    accel, steer = d.control(A["keep"], make_scene(ego_speed=5.0), ROUTE)
    assert d.targets == (5.0, 0.0) and abs(accel) < 1e-6 and abs(steer) < 1e-6  # starts at the nearest target speed
    accel, _ = d.control(A["faster"], make_scene(ego_speed=5.0), ROUTE)
    assert d.targets == (7.5, 0.0) and accel > 0.5
    for _ in range(3):
        d.control(A["slower"], make_scene(ego_speed=5.0), ROUTE)
    accel, _ = d.control(A["slower"], make_scene(ego_speed=5.0), ROUTE)  # at 0 m/s it stays there
    assert d.targets == (0.0, 0.0) and accel < -0.5
    d.control(A["faster"], make_scene(ego_speed=5.0), ROUTE)
    _, steer = d.control(A["lane_left"], make_scene(ego_speed=5.0), ROUTE)
    assert d.targets == (2.5, 0.75) and steer > 0.01  # +y: to the left
    for _ in range(4):
        _, steer = d.control(A["lane_right"], make_scene(ego_speed=5.0), ROUTE)
    assert d.targets == (2.5, -1.75) and steer < -0.01  # clipped at the last offset
    d.reset()
    d.control(A["keep"], make_scene(ego_speed=9.0), ROUTE)
    assert d.targets == (10.0, 0.0)
    with pytest.raises(ConfigError, match="not an index"):
        d.control(5, make_scene(), ROUTE)
    with pytest.raises(ConfigError, match="contain 0"):
        MetaActionConfig(lateral_offsets=(-1.0, 1.0))
    with pytest.raises(ConfigError, match="increasing"):
        MetaActionConfig(target_speeds=(5.0, 2.0))


def _observation(occ: np.ndarray) -> np.ndarray:
    """A predicted_occupancy observation uint8 [C * T + C + 1, H, W] holding ``occ`` [C, T, H, W]."""
    C, T, H, W = occ.shape
    return np.concatenate([np.round(occ.reshape(C * T, H, W) * 255), np.zeros((C + 1, H, W))]).astype(np.uint8)


def test_residual_zero_is_the_occupancy_planner_on_the_observed_grid():
    occ = occupancy_block(12.0, 16.0, -2.0, 2.0)  # a blocked lane ahead
    scene, obs = make_scene(ego_speed=8.0), _observation(occ)
    np.testing.assert_array_equal(observed_occupancy(obs, CFG), occ)
    expected = OccupancyPlanner(CFG).plan(scene, grid_prediction(occ), ROUTE).control
    d = ResidualDriver(CFG)
    assert d.control(np.zeros(2), scene, ROUTE, obs) == pytest.approx(expected)
    assert expected[0] < -1.0  # the planner brakes for the block: the test sees a real plan
    d.reset()
    accel, steer = d.control(np.array([1.0, -0.5]), scene, ROUTE, obs)
    assert (accel, steer) == pytest.approx((expected[0] + 2.0, expected[1] - 0.075))
    with pytest.raises(ConfigError, match="channels"):
        d.control(np.zeros(2), scene, ROUTE, obs[:-1])
    with pytest.raises(ConfigError, match="2 finite numbers"):
        d.control(np.array([np.nan, 0.0]), scene, ROUTE, obs)
    with pytest.raises(ConfigError, match="accel > 0"):
        ResidualConfig(accel=0.0)


def test_pick_tracks_the_chosen_candidate_of_the_planners_set():
    d = PickDriver()
    names = pick_candidate_names()
    assert action_space("pick") == spaces.Discrete(49) and len(names) == 49 and action_names("pick") == ("pick",)
    k = {n: i for i, n in enumerate(names)}
    scene = make_scene(ego_speed=5.0)
    accel, steer = d.control(k["d=+0.00m,v=10.0m/s"], scene, ROUTE)
    assert accel > 1.0 and abs(steer) < 1e-6  # full speed straight on
    accel, _ = d.control(k["d=+0.00m,v=stop"], scene, ROUTE)
    hold, _ = d.control(k["d=+0.00m,v=0.0m/s"], scene, ROUTE)
    assert accel < hold < -0.5  # the hard stop brakes harder than the comfortable stop
    _, left = d.control(k["d=+1.75m,v=6.0m/s"], scene, ROUTE)
    _, right = d.control(k["d=-3.50m,v=6.0m/s"], scene, ROUTE)
    assert left > 0.01 and right < -0.01
    # The same control as the occupancy planner's controller tracking that candidate.
    planner = OccupancyPlanner(CFG)
    path = RoutePath(local_route(ROUTE, np.zeros(2)))
    cands = generate_candidates(ego_state(scene), path, planner.candidates)
    c = k["d=-0.75m,v=4.0m/s"]
    expected = planner.controller.control(ego_state(scene), cands.poses[c], cands.speeds[c], cands.times)
    assert d.control(c, scene, ROUTE) == expected and cands.num == 49
    with pytest.raises(ConfigError, match=r"not a candidate index in \[0, 49\)"):
        d.control(49, scene, ROUTE)
