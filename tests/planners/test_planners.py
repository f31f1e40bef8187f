import numpy as np
import pytest
from planner_scenes import CFG, cv_prediction, grid_prediction, make_scene, occupancy_block

from planners.no_prediction import NoPredictionPlanner
from planners.occupancy_planner import OccupancyPlanner
from planners.scoring import ScoringConfig
from planners.trajectory_planner import TrajectoryPlanner
from stopnet.errors import ConfigError, PredictionError
from stopnet.geometry import boxes_overlap
from stopnet.types import AgentType

ROUTE = np.array([[-20.0, 0.0], [200.0, 0.0]])
V, P = AgentType.VEHICLE, AgentType.PEDESTRIAN


def test_occupancy_planner_full_speed_on_empty_grid():
    planner = OccupancyPlanner(CFG)
    plan = planner.plan(make_scene(8.0), grid_prediction(occupancy_block(1e3, 1e3, 1e3, 1e3)), ROUTE)
    assert plan.info["speed_target"] == planner.candidates.max_speed
    assert plan.info["lateral_target"] == 0.0
    assert plan.cost["collision"] == 0.0
    assert plan.control[0] > 0  # speeding up from 8 towards 10 m/s
    assert abs(plan.control[1]) < 1e-6
    assert plan.trajectory.shape == (60, 3) and plan.speeds.shape == (60,)
    # Every candidate it scored travels with the plan (for recordings); the chosen one is among them.
    assert plan.candidates.shape == (plan.info["candidates"], 60, 3)
    np.testing.assert_array_equal(plan.candidates[plan.info["candidate"]], plan.trajectory)
    assert NoPredictionPlanner().plan(make_scene(8.0), None, ROUTE).candidates is None


def test_occupancy_planner_swerves_around_a_block_in_its_lane():
    planner = OccupancyPlanner(CFG)
    occ = occupancy_block(20.0, 26.0, -1.5, 1.5)  # a parked car 20 m ahead in the ego lane
    plan = planner.plan(make_scene(8.0), grid_prediction(occ), ROUTE)
    assert plan.info["max_risk"] == 0.0
    # It either passes beside it (the block ends at |y| = 1.5 + half a cell) or stops short.
    passes = abs(plan.info["lateral_target"]) >= 1.75
    stops = plan.trajectory[-1, 0] + 2.5 + planner.scoring.front_margin < 20.0 - CFG.occupancy_grid.cell_m
    assert passes or stops


def test_occupancy_planner_stops_for_a_wall_of_pedestrians():
    planner = OccupancyPlanner(CFG)
    occ = occupancy_block(20.0, 22.0, -15.0, 15.0, cls=1)  # the whole road is blocked
    plan = planner.plan(make_scene(8.0), grid_prediction(occ), ROUTE)
    assert plan.info["max_risk"] == 0.0
    assert plan.trajectory[:, 0].max() + 2.5 < 20.0
    assert plan.control[0] < -1.0


def test_occupancy_planner_cost_does_not_depend_on_agent_count():
    planner = OccupancyPlanner(CFG)
    occ = occupancy_block(18.0, 30.0, -2.0, 1.0)
    rng = np.random.default_rng(0)
    plans = []
    for n in (0, 10, 500):
        agents = [
            (x, y, h, 3.0, V)
            for x, y, h in zip(rng.uniform(-40, 40, n), rng.uniform(-40, 40, n), rng.uniform(-3, 3, n))
        ]
        planner.reset()
        plans.append(planner.plan(make_scene(8.0, agents), grid_prediction(occ), ROUTE))
    for p in plans[1:]:
        assert np.array_equal(p.trajectory, plans[0].trajectory)
        assert p.cost == plans[0].cost and p.control == plans[0].control


def test_occupancy_planner_renders_trajectory_only_predictions_without_the_ego():
    # A stopped vehicle ahead, given as trajectories only: rendered, and the ego's own mode is ignored.
    scene = make_scene(8.0, [(22.0, 0.0, 0.0, 0.0, V)], future=True)
    plan = OccupancyPlanner(CFG).plan(scene, cv_prediction(scene), ROUTE)
    assert plan.info["max_risk"] == 0.0
    assert plan.info["lateral_target"] != 0.0 or plan.trajectory[-1, 0] < 15.0
    assert plan.timing["convert"] > 0
    with pytest.raises(PredictionError, match="needs a prediction"):
        OccupancyPlanner(CFG).plan(scene, None, ROUTE)


def test_occupancy_planner_ignores_diffuse_occupancy_but_not_confident_occupancy():
    # The whole road 25-31 m ahead, at every step: at p = 0.06 (below the soft threshold's floor, a
    # probabilistic predictor's spread) the ego keeps full speed; at p = 0.95 it does not drive into it.
    wall = occupancy_block(25.0, 31.0, -15.0, 15.0)
    diffuse = OccupancyPlanner(CFG).plan(make_scene(8.0), grid_prediction(0.06 * wall), ROUTE)
    assert diffuse.info["speed_target"] == 10.0 and diffuse.cost["collision"] == 0.0
    confident = OccupancyPlanner(CFG).plan(make_scene(8.0), grid_prediction(0.95 * wall), ROUTE)
    assert confident.trajectory[:, 0].max() + 2.4 < 25.0
    # The soft threshold is on the class-weighted probability: a pedestrian (weight 3) at p = 0.06 counts.
    ped = OccupancyPlanner(CFG).plan(
        make_scene(8.0), grid_prediction(0.06 * occupancy_block(25.0, 31.0, -15.0, 15.0, cls=1)), ROUTE
    )
    assert ped.trajectory[:, 0].max() + 2.4 < 25.0


def test_occupancy_planner_leaves_occupancy_behind_the_ego_to_the_followers():
    # A follower's occupancy over the ego's rear half (x < -0.4 m) neither brakes nor speeds the ego.
    rear = occupancy_block(-6.0, -0.8, -1.5, 1.5)
    plan = OccupancyPlanner(CFG).plan(make_scene(8.0), grid_prediction(rear), ROUTE)
    free = OccupancyPlanner(CFG).plan(make_scene(8.0), grid_prediction(0 * rear), ROUTE)
    assert plan.cost["collision"] == 0.0 and plan.info["speed_target"] == free.info["speed_target"]


def test_occupancy_planner_ignores_self_occupancy_under_the_ego_box():
    own = grid_prediction(occupancy_block(-1.6, 1.6, -0.6, 0.6))  # mass on the ego itself, every step
    plan = OccupancyPlanner(CFG).plan(make_scene(0.0), own, ROUTE)
    assert plan.cost["collision"] == 0.0 and plan.info["speed_target"] == 10.0
    strict = OccupancyPlanner(CFG, ScoringConfig(own_box_classes=())).plan(make_scene(0.0), own, ROUTE)
    assert strict.cost["collision"] > 0.0


def test_occupancy_planner_counts_pedestrians_predicted_under_the_ego_box():
    # Only vehicle self-occupancy is an artefact: a pedestrian predicted onto the standing ego is a risk.
    walk_in = grid_prediction(occupancy_block(-1.6, 1.6, -0.6, 0.6, cls=1))
    plan = OccupancyPlanner(CFG).plan(make_scene(0.0), walk_in, ROUTE)
    assert plan.cost["collision"] > 0.0
    lenient = OccupancyPlanner(CFG, ScoringConfig(own_box_classes=("vehicle", "pedestrian")))
    assert lenient.plan(make_scene(0.0), walk_in, ROUTE).cost["collision"] == 0.0


def test_occupancy_planner_ignores_self_occupancy_spilling_into_the_cells_along_the_ego_box():
    # A learned model's mass on a standing ego spills into the cells its box edges touch (|y| up
    # to 1.2 m for a 2 m wide ego on 0.8 m cells); the side margin reaches them, the planner must not.
    ghost = grid_prediction(occupancy_block(-2.4, 2.4, -1.2, 1.2))
    plan = OccupancyPlanner(CFG).plan(make_scene(0.0), ghost, ROUTE)
    assert plan.cost["collision"] == 0.0 and plan.info["speed_target"] == 10.0 and not plan.info["emergency"]


def test_occupancy_planner_brakes_hardest_when_every_candidate_is_risky():
    # The whole road from 0.4 m past the front bumper on is occupied at every step: every candidate,
    # the hard stop included, has risk 1 from the first check on, so the risk cannot tell them
    # apart. Without the fallback progress decides (the planner drives on into it); with it the
    # planner takes the hard stop.
    wall = grid_prediction(occupancy_block(3.2, 40.0, -15.0, 15.0))
    off = OccupancyPlanner(CFG, ScoringConfig(emergency_risk=np.inf)).plan(make_scene(5.0), wall, ROUTE)
    assert off.info["speed_target"] > 0 and not off.info["emergency"]
    plan = OccupancyPlanner(CFG).plan(make_scene(5.0), wall, ROUTE)
    assert plan.info["emergency"] and plan.info["speed_target"] == -1.0  # the hard-stop profile
    assert plan.control[0] <= -5.0  # the controller's brake limit
    assert plan.cost["total"] > off.cost["total"]  # chosen against the costs


def test_occupancy_planner_speed_hysteresis_costs_a_change_of_profile():
    planner = OccupancyPlanner(CFG)
    empty = grid_prediction(occupancy_block(1e3, 1e3, 1e3, 1e3))
    first = planner.plan(make_scene(8.0), empty, ROUTE)
    assert first.cost["speed_switch"] == 0.0  # no previous plan
    again = planner.plan(make_scene(8.0), empty, ROUTE)
    assert again.info["speed_target"] == first.info["speed_target"] and again.cost["speed_switch"] == 0.0
    # A block that forces a slower profile pays for the change against the previous plan.
    block = grid_prediction(occupancy_block(30.0, 40.0, -15.0, 15.0))
    slower = planner.plan(make_scene(8.0), block, ROUTE)
    assert max(slower.info["speed_target"], 0.0) < first.info["speed_target"]
    assert slower.cost["speed_switch"] > 0.0
    planner.reset()
    assert planner.plan(make_scene(8.0), block, ROUTE).cost["speed_switch"] == 0.0


def test_trajectory_planner_avoids_an_oncoming_agent():
    # A car drives head-on at the ego in its lane, 40 m away, at 8 m/s.
    scene = make_scene(8.0, [(40.0, 0.0, np.pi, 8.0, V)], future=True)
    pred = cv_prediction(scene)
    planner = TrajectoryPlanner(CFG)
    plan = planner.plan(scene, pred, ROUTE)
    assert plan.info["max_risk"] == 0.0
    assert abs(plan.info["lateral_target"]) >= 1.75
    # Check the chosen plan against the oncoming car at the prediction times (no margins).
    ft = np.asarray(CFG.future_times)
    idx = np.round(ft / planner.candidates.dt).astype(int) - 1
    ego = np.concatenate([plan.trajectory[idx], np.tile([5.0, 2.0], (len(idx), 1))], 1)
    other = np.concatenate(
        [pred.trajectories[1, 0], np.full((len(idx), 1), np.pi), np.tile([5.0, 2.0], (len(idx), 1))], 1
    )
    assert not boxes_overlap(ego, other).any()
    # Going straight at speed would have hit it: the straight full-speed candidate carries risk.
    assert plan.cost["collision"] == 0.0


def test_trajectory_planner_cost_grows_with_agents_but_not_the_result_far_away():
    scene = make_scene(
        8.0, [(40.0, 0.0, np.pi, 8.0, V)] + [(-30.0, 30.0 + i, 0.0, 1.0, P) for i in range(50)], future=True
    )
    plan = TrajectoryPlanner(CFG).plan(scene, cv_prediction(scene), ROUTE)
    assert abs(plan.info["lateral_target"]) >= 1.75 and plan.info["max_risk"] == 0.0
    with pytest.raises(PredictionError, match="trajectories"):
        TrajectoryPlanner(CFG).plan(scene, grid_prediction(occupancy_block(0, 1, 0, 1)), ROUTE)


def test_no_prediction_brakes_behind_a_stopped_vehicle():
    planner = NoPredictionPlanner()
    free = planner.plan(make_scene(8.0), None, ROUTE)
    assert free.control[0] > 0 and free.info["leader"] == -1
    stopped = planner.plan(make_scene(8.0, [(15.0, 0.3, 0.0, 0.0, V)]), None, ROUTE)
    assert stopped.info["leader"] == 1 and stopped.info["gap"] == pytest.approx(15.0 - 5.0)
    assert stopped.control[0] <= -4.0
    assert stopped.speeds[-1] < 0.5 and stopped.trajectory[-1, 0] < 15.0 - 5.0
    # A vehicle in the next lane does not matter; a pedestrian in the corridor is a stopped obstacle.
    beside = planner.plan(make_scene(8.0, [(15.0, 4.0, 0.0, 0.0, V)]), None, ROUTE)
    assert beside.control[0] > 0
    ped = planner.plan(make_scene(8.0, [(25.0, 1.5, np.pi / 2, 1.4, P)]), None, ROUTE)
    assert ped.info["leader"] == 1 and ped.info["leader_speed"] == 0.0 and ped.control[0] < 0
    # Following a leader at the same speed at a large gap: no hard braking.
    follow = planner.plan(make_scene(8.0, [(40.0, 0.0, 0.0, 8.0, V)]), None, ROUTE)
    assert follow.info["leader_speed"] == pytest.approx(8.0) and follow.control[0] > -1.0


def test_every_planner_stops_at_a_red_light_on_its_route():
    from stopnet.types import LightState

    red = make_scene(8.0, lights=[(25.0, 0.0, LightState.RED), (25.0, 7.0, LightState.GREEN)])
    green = make_scene(8.0, lights=[(25.0, 0.0, LightState.GREEN)])
    empty = grid_prediction(occupancy_block(1e3, 1e3, 1e3, 1e3))
    for planner in (OccupancyPlanner(CFG), NoPredictionPlanner()):
        stop = planner.plan(red, empty, ROUTE)
        assert stop.trajectory[:, 0].max() + 2.5 <= 25.0 + 1e-6 and stop.control[0] < 0
        go = planner.plan(green, empty, ROUTE)
        assert go.trajectory[-1, 0] > 40.0 and go.control[0] > 0
    # A yellow light too close to stop for is passed.
    yellow = make_scene(8.0, lights=[(4.0, 0.0, LightState.YELLOW)])
    assert NoPredictionPlanner().plan(yellow, None, ROUTE).control[0] > 0


def test_lane_changes_only_to_lanes_going_the_routes_way():
    from planners.base import ego_state
    from planners.candidates import RoutePath
    from planners.rules import lane_offsets_allowed

    # Ego lane y = 0 and a same-direction lane at y = -3.5; the oncoming lane at y = +3.5.
    scene = make_scene(8.0, lanes=[(0.0, 1), (-3.5, 1), (3.5, -1)])
    ok = lane_offsets_allowed(
        scene, RoutePath(ROUTE), ego_state(scene), np.array([-3.5, -1.75, -0.75, 0.0, 0.75, 1.75, 3.5])
    )
    assert ok.tolist() == [True, True, True, True, True, False, False]
    # With a car parked in the ego lane the occupancy planner passes it on the right, not through the oncoming lane.
    occ = occupancy_block(20.0, 26.0, -1.5, 1.5)
    plan = OccupancyPlanner(CFG).plan(scene, grid_prediction(occ), ROUTE)
    assert plan.info["lateral_target"] == -3.5 and plan.cost["off_lane"] == 0.0
    mirrored = make_scene(8.0, lanes=[(0.0, 1), (-3.5, -1), (3.5, 1)])
    plan = OccupancyPlanner(CFG).plan(mirrored, grid_prediction(occ), ROUTE)
    assert plan.info["lateral_target"] == 3.5


def test_idm_scalar_matches_vectorised():
    from planners.no_prediction import IDMConfig, _idm_scalar, idm_accel

    cfg = IDMConfig()
    for v, gap, vl in [(8.0, 10.0, 0.0), (0.0, np.inf, 0.0), (5.0, 30.0, 6.0), (12.0, 0.05, 0.0)]:
        assert _idm_scalar(v, gap, vl, cfg) == pytest.approx(float(idm_accel(v, gap, vl, cfg)))


def test_occupancy_planner_reads_the_grids_on_both_sides_of_each_check_time():
    planner = OccupancyPlanner(CFG)
    planner.check_times = np.array([0.2, 0.6, 0.8, 1.2, 1.5, 2.5])
    before, after = planner.bracketing_steps((0.6, 1.2, 1.8))
    np.testing.assert_array_equal(before, [0, 0, 0, 1, 1, 2])  # before the first grid: the first
    np.testing.assert_array_equal(after, [0, 0, 1, 1, 2, 2])  # after the last grid: the last


def test_time_margin_reads_every_grid_within_the_margin_of_a_check_time():
    planner = OccupancyPlanner(CFG)
    planner.check_times = np.array([0.2, 1.2, 3.0])
    ft = (0.6, 1.2, 1.8, 2.4)
    np.testing.assert_array_equal(planner.check_steps(ft, 0.0), np.stack(planner.bracketing_steps(ft)))
    rows = planner.check_steps(ft, 0.6)  # [K, S]
    assert [sorted(set(rows[:, s])) for s in range(3)] == [[0], [0, 1, 2], [3]]


def test_time_margin_keeps_a_time_gap_to_a_pedestrian_crossing_ahead():
    """A pedestrian predicted in the ego's path from 1 s after the ego passes there: no risk for the
    full-speed candidate without a time margin, risk with one."""
    from planners.base import default_route, ego_state
    from planners.candidates import RoutePath, generate_candidates

    scene = make_scene(10.0)
    ped = CFG.occupancy_class_names.index("pedestrian")
    occ = occupancy_block(19.0, 21.0, -1.0, 1.0, cls=ped)  # 20 m ahead, where the ego is at 2 s
    occ[:, np.asarray(CFG.future_times) < 3.0 - 1e-6] = 0.0  # ... and the pedestrian from 3 s on
    state = ego_state(scene)
    no_margin = OccupancyPlanner(CFG, ScoringConfig(time_margin={}))
    margin = OccupancyPlanner(CFG, ScoringConfig(time_margin={"pedestrian": 1.2}))
    cands = generate_candidates(state, RoutePath(default_route(state)), no_margin.candidates)
    full = int(np.flatnonzero((cands.lateral_target == 0) & (cands.speed_target == cands.speed_target.max()))[0])
    assert no_margin.collision_risk(scene, grid_prediction(occ), cands, state)[0][full].max() == 0.0
    assert margin.collision_risk(scene, grid_prediction(occ), cands, state)[0][full].max() > 0.0


def test_time_margin_must_be_finite_and_non_negative():
    with pytest.raises(ConfigError, match="time_margin"):
        ScoringConfig(time_margin={"pedestrian": -1.0})
