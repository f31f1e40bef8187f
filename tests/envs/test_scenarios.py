"""The scenario families: reproducible encounters, scripted actors, triggers, occlusion, left turns."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers StopNetCrowd-v0)
from envs.scenarios import FAMILIES, SUITES, make_scenario, suite_families
from envs.scenarios.actors import Actor, Program, ego_arrival_s, go_time_s, shifted
from envs.scenarios.scenario import _segment_hits_boxes
from envs.urban_map import SEG_LEFT, MapConfig, build_map
from stopnet.errors import ConfigError

AGENTS = 60


def _env(family: str, **kw):
    return gym.make(
        "StopNetCrowd-v0", agents=AGENTS, scenario_family=family, map_grid=(3, 3), policy_frequency=10, **kw
    ).unwrapped


def _actor_state(env) -> np.ndarray:
    w = env.background
    slots = [a.slot for a in w.scenario.actors]
    return np.concatenate([w.pos[slots].ravel(), w.heading[slots], [env.ego.position[0], env.ego.position[1]]])


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_every_family_is_reproducible_by_seed_and_varies_across_seeds(family):
    env = _env(family)
    env.reset(seed=3)
    a = _actor_state(env)
    assert env.background.scenario.actors, "a family places at least one scripted actor"
    assert env.background.scripted.sum() == len(env.background.scenario.actors)
    env.reset(seed=3)
    np.testing.assert_array_equal(a, _actor_state(env))
    env.reset(seed=4)
    b = _actor_state(env)
    assert a.shape != b.shape or not np.allclose(a, b)
    # The goal lies past the intersection of the encounter, the conflict on the way there.
    sc = env.background.scenario
    assert 0 < sc.conflict_s < env.goal
    for _ in range(5):
        env.step(np.zeros(2, np.float32))


def test_the_crowd_keeps_its_target_beside_the_actors():
    env = _env("crowd_dispersal")
    _, info = env.reset(seed=0)
    counts = env.background.counts()
    assert sum(counts.values()) >= 0.9 * AGENTS  # scripted actors are on top of the crowd
    assert info["agents"] >= sum(counts.values())


def test_unknown_family_suite_and_bad_difficulty_are_config_errors():
    with pytest.raises(ConfigError, match="unknown scenario family"):
        gym.make("StopNetCrowd-v0", scenario_family="nope")
    with pytest.raises(ConfigError, match="difficulty"):
        gym.make("StopNetCrowd-v0", scenario_family="jaywalker", difficulty=1.5)
    with pytest.raises(ConfigError, match="unknown suite"):
        suite_families("nope")
    with pytest.raises(ConfigError, match="difficulty"):
        make_scenario("jaywalker", -0.1)
    assert set(SUITES["hard"]) == set(FAMILIES)


def test_hold_actors_stand_still_and_triggered_ones_ignore_the_ego():
    env = _env("jaywalker", crowd_reaction="all")
    env.reset(seed=1)
    w, sc = env.background, env.background.scenario
    parked = [a for a in sc.actors if a.program.lead_s is None]
    assert len(parked) == 4
    before = w.pos[[a.slot for a in parked]].copy()
    walker = next(a for a in sc.actors if a.program.lead_s is not None)
    for _ in range(90):  # the ego stands; the pedestrian runs out on its clock all the same
        env.step(np.zeros(2, np.float32))
    np.testing.assert_allclose(w.pos[[a.slot for a in parked]], before)
    assert walker.started_at is not None


def test_actor_program_trigger_and_schedule():
    path = np.array([[0.0, 0.0], [100.0, 0.0]])
    a = Actor(0, path, Program("hold", [(0.0, 5.0), (2.0, 1.0)], accel=100.0, brake=100.0, trigger_at=1.0))
    assert a.target_speed(0.5) == 0.0 and a.started_at is None
    assert a.target_speed(1.0) == 5.0 and a.started_at == 1.0
    assert a.target_speed(3.0) == 1.0  # the schedule runs on its own clock
    cruise = Actor(0, path, Program("cruise", trigger_s=10.0), speed=3.0)
    assert cruise.target_speed(0.0) == 3.0 and cruise.started_at is None
    cruise.s = 10.5
    cruise.target_speed(0.0)
    assert cruise.started_at == 0.0  # reached its trigger point
    assert go_time_s(8.0, 10.0, 4.0) == pytest.approx(2.0)
    assert go_time_s(32.5, 10.0, 4.0) == pytest.approx(2.5 + 20.0 / 10.0)


def test_the_actors_never_depend_on_the_ego():
    """The same seed, two different egos: every actor is where it was (the oracle's future is exact)."""
    tracks = []
    for throttle in (0.0, 1.0):
        env = _env("left_turn_across", crowd_reaction="none")
        env.reset(seed=7)
        w = env.background
        slots = [a.slot for a in w.scenario.actors]
        for _ in range(60):
            env.step(np.array([throttle, 0.0], np.float32))
        tracks.append(w.pos[slots].copy())
    np.testing.assert_array_equal(tracks[0], tracks[1])


def test_lane_change_path_shifts_smoothly():
    path = np.stack([np.linspace(0, 50, 101), np.zeros(101)], -1)
    cum = np.linspace(0, 50, 101)
    out = shifted(path, cum, 10.0, 3.5, 10.0)
    assert out[0, 1] == pytest.approx(0.0) and out[-1, 1] == pytest.approx(3.5)
    assert np.all(np.diff(out[:, 1]) >= -1e-9)


def test_ego_arrival_follows_the_nominal_profile():
    # Free-road IDM towards 10 m/s at 2 m/s^2: slower than constant acceleration, never faster.
    assert 5.0 < ego_arrival_s(25.0, 0.0) < 6.5
    assert ego_arrival_s(20.0, 10.0) == pytest.approx(2.0)  # at cruise speed
    assert ego_arrival_s(0.0, 3.0) == 0.0
    assert ego_arrival_s(30.0, 0.0) > ego_arrival_s(30.0, 5.0) > ego_arrival_s(30.0, 9.0)


def test_occlusion_hides_the_jaywalker_from_the_scene_not_from_the_oracle():
    env = _env("jaywalker")
    env.reset(seed=2)
    w, sc = env.background, env.background.scenario
    walker = next(a for a in sc.actors if a.program.lead_s is not None)
    wid = int(w.aid[walker.slot])
    assert walker.slot in sc.hidden(w)
    assert wid not in env.current_scene().agent_id
    assert wid in w.clone().snapshot().ids  # the oracle's future is the truth
    box = np.array([[5.0, 0.0, 0.0, 4.0, 2.0]])
    assert _segment_hits_boxes(np.zeros(2), np.array([10.0, 0.0]), box)
    assert not _segment_hits_boxes(np.zeros(2), np.array([0.0, 10.0]), box)


def test_left_turn_connectors_join_inner_lanes_and_leave_the_crowd_unchanged():
    m = build_map(MapConfig())
    left = np.flatnonzero(m.seg_kind == SEG_LEFT)
    assert left.size == 4 * len(m.centers)
    k = m.seg_of[("left", 4, 3, 0)]  # arriving from the south at the centre, turning west
    n = m.seg_npts[k]
    np.testing.assert_allclose(m.seg_xy[k, 0], [1.75, -10.0], atol=1e-6)
    np.testing.assert_allclose(m.seg_xy[k, n - 1], [-10.0, 1.75], atol=1e-6)
    assert m.seg_index[m.seg_succ[k, 0]][0] == "X4:W:out"
    # The crowd never turns left: no road or entry lane leads into a left connector.
    assert not np.isin(m.seg_succ[m.seg_kind != SEG_LEFT], left).any()


def test_oracle_future_of_a_scripted_actor_is_where_it_goes():
    env = _env("cut_in")
    env.reset(seed=5)
    assert env.oracle_stride == 2  # 10 Hz, future times every 0.6 s: the copy steps 0.2 s at a time
    w = env.background
    straggler = next(a for a in w.scenario.actors if a.program.before == "cruise")  # the slow car beside
    oracle = env.oracle_scene()
    row = int(np.flatnonzero(oracle.agent_id == int(w.aid[straggler.slot]))[0])
    assert oracle.agent_future_valid[row, 0]
    x, y = oracle.agent_future[row, 0, :2].astype(np.float64)
    c, s = np.cos(oracle.meta.origin_heading), np.sin(oracle.meta.origin_heading)
    predicted = np.array(oracle.meta.origin_xy) + np.array([c * x - s * y, s * x + c * y])
    for _ in range(int(round(oracle.meta.future_times[0] * 10))):
        env.step(np.zeros(2, np.float32))
    np.testing.assert_allclose(predicted, w.pos[straggler.slot], atol=0.02)


def test_ego_right_turns_are_drawn_wide_enough_to_steer():
    from envs.route import RIGHT_TURN_RADIUS_M, arc_length, route_geometry

    m = build_map(MapConfig())
    approach, turn = m.seg_of[("road", 3, 0, 1)], m.seg_of[("right", 4, 2, 1)]
    route, stops = route_geometry(m, [approach, turn, int(m.seg_succ[turn, 0])], 3.0)
    d = np.diff(route, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    curvature = np.abs(np.diff(heading)) / np.hypot(*d[1:].T)
    assert curvature.max() <= 1.05 / RIGHT_TURN_RADIUS_M  # no kink, no tighter than the radius
    assert heading[-1] - heading[0] == pytest.approx(-np.pi / 2, abs=0.02)  # still a right turn
    # The stop line before the turn keeps its place along the route.
    np.testing.assert_allclose(stops[0, 0], m.seg_stop_s[approach] - 3.0)
    assert arc_length(route)[-1] > 100.0
