"""nuPlan-named closed-loop metrics on hand-built situations with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from eval import nuplan_metrics as nm
from stopnet.config import data_preset
from stopnet.scene import Scene, SceneMeta, empty_map
from stopnet.types import AgentType

CFG = data_preset("small")
EGO_L, EGO_W = 4.8, 2.0


def state(x, y, heading=0.0, speed=0.0, length=EGO_L, width=EGO_W, course=None) -> nm.AgentState:
    """An agent at (x, y) with ``heading``, moving at ``speed`` along ``course`` (default: its heading)."""
    c = heading if course is None else course
    return nm.AgentState(
        np.array([x, y, heading, length, width], np.float64), np.array([speed * np.cos(c), speed * np.sin(c)])
    )


def straight_road(length: float = 200.0, lanes_half_width: float = 1.75) -> nm.RoadInfo:
    """A straight route along +x from x = 0, on a drivable road 7 m wide (y in [-3.5, 3.5])."""
    route = np.stack([np.arange(0.0, length + 0.5, 0.5), np.zeros(int(length / 0.5) + 1)], 1)
    road = np.array([[length / 2, 0.0, 0.0, length + 40.0, 7.0]])
    return nm.RoadInfo(route, lanes_half_width, road, np.zeros((0, 2)))


def recorder(road: nm.RoadInfo | None = None, dt: float = 0.1) -> nm.EgoRecorder:
    return nm.EgoRecorder(road or straight_road(), dt, EGO_L, EGO_W)


def drive(xs, ys=None, headings=None, dt: float = 0.1, road: nm.RoadInfo | None = None, v=None) -> nm.EgoTrace:
    """An EgoTrace through the given positions; velocities ``v`` [N, 2] (default: finite differences)."""
    xs = np.asarray(xs, np.float64)
    ys = np.zeros_like(xs) if ys is None else np.asarray(ys, np.float64)
    hs = np.zeros_like(xs) if headings is None else np.asarray(headings, np.float64)
    vx, vy = (np.gradient(xs, dt), np.gradient(ys, dt)) if v is None else np.asarray(v, np.float64).T
    rec = recorder(road, dt)
    for k in range(len(xs)):
        rec.record(xs[k], ys[k], hs[k], vx[k], vy[k])
    return rec.trace()


# ---------------------------------------------------------------------- collision classes
def test_a_car_rear_ending_the_standing_ego_is_not_the_egos_fault():
    ego = state(0.0, 0.0, speed=0.0)
    other = state(-4.7, 0.0, speed=6.0)  # its front touches the ego's rear
    kind = nm.classify_collision(ego, other)
    assert kind == nm.STOPPED_EGO
    assert not nm.is_at_fault(kind, ego_off_lane=False) and not nm.is_at_fault(kind, ego_off_lane=True)


def test_a_car_rear_ending_the_moving_ego_is_an_active_rear_collision_not_at_fault():
    kind = nm.classify_collision(state(0.0, 0.0, speed=4.0), state(-4.7, 0.0, speed=9.0))
    assert kind == nm.ACTIVE_REAR and not nm.is_at_fault(kind, ego_off_lane=False)


def test_the_ego_driving_into_a_stopped_car_is_at_fault():
    kind = nm.classify_collision(state(0.0, 0.0, speed=8.0), state(4.7, 0.0, speed=0.0))
    assert kind == nm.STOPPED_TRACK and nm.is_at_fault(kind, ego_off_lane=False)


def test_the_ego_driving_into_a_slower_car_ahead_is_an_active_front_collision_at_fault():
    kind = nm.classify_collision(state(0.0, 0.0, speed=10.0), state(4.7, 0.0, speed=3.0))
    assert kind == nm.ACTIVE_FRONT and nm.is_at_fault(kind, ego_off_lane=False)


def test_a_side_swipe_is_at_fault_only_while_the_ego_is_off_its_lane():
    # A car beside the ego, overlapping its left flank by 0.1 m, both moving: not at the front edge.
    kind = nm.classify_collision(state(0.0, 0.0, speed=8.0), state(-0.5, 1.9, speed=9.0))
    assert kind == nm.ACTIVE_LATERAL
    assert not nm.is_at_fault(kind, ego_off_lane=False)
    assert nm.is_at_fault(kind, ego_off_lane=True)


def test_a_pedestrian_overrun_within_one_step_is_classified_at_first_contact():
    """At 10 m/s the ego moves 1 m a step: after the step the pedestrian is behind the front edge."""
    ego_before, ego_after = state(0.0, 0.0, speed=10.0), state(1.0, 0.0, speed=10.0)
    ped = dict(length=0.5, width=0.5, heading=np.pi / 2)
    ped_before, ped_after = state(2.75, 0.0, speed=1.0, **ped), state(2.75, 0.1, speed=1.0, **ped)
    assert nm.classify_collision(ego_after, ped_after) == nm.ACTIVE_LATERAL  # the naive reading
    ego, ped_now = nm.first_contact(ego_before, ped_before, ego_after, ped_after)
    assert 0.0 < ego.box[0] < 1.0  # between the two steps
    assert nm.classify_collision(ego, ped_now) == nm.ACTIVE_FRONT
    rec = nm.record_collision(recorder(), ego_before, ped_before, ego_after, ped_after, "pedestrian")
    assert rec.collision_type == nm.ACTIVE_FRONT and rec.at_fault and rec.other_class == "pedestrian"


def test_first_contact_without_a_state_before_uses_the_state_after():
    after = (state(1.0, 0.0, speed=5.0), state(5.0, 0.0, speed=0.0))
    e, o = nm.first_contact(state(0.0, 0.0, speed=5.0), None, *after)
    assert e is after[0] and o is after[1]


def test_collision_delta_v_is_half_the_relative_speed():
    head_on = nm.collision_delta_v(state(0, 0, 0.0, 10.0), state(4.8, 0, np.pi, 10.0))
    assert head_on == pytest.approx(10.0)  # 0.5 * 20 m/s
    assert nm.collision_delta_v(state(0, 0, 0.0, 7.0), state(5, 0, 0.0, 7.0)) == pytest.approx(0.0, abs=1e-6)


def test_unknown_collision_types_are_refused():
    with pytest.raises(ValueError, match="collision_type"):
        nm.is_at_fault("sideways", False)


# ---------------------------------------------------------------------- lane, drivable area, direction
def test_route_projection_on_an_l_shaped_route():
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    p = nm.RouteProjector(route)
    np.testing.assert_allclose(p.project([[5.0, 1.0]]), [[5.0, 1.0]])  # left of the first leg
    np.testing.assert_allclose(p.project([[11.0, 5.0]]), [[15.0, -1.0]])  # right of the second leg


def test_drivable_area_compliance_off_the_road():
    on = drive(np.linspace(0, 20, 21), ys=np.full(21, 2.3))  # corners at y = 3.3: inside the 3.5 m half road
    assert on.drivable_excess_m.max() == 0.0
    assert nm.episode_metrics(on, [], None)["drivable_area_compliance"] == 1.0
    slight = drive(np.linspace(0, 20, 21), ys=np.full(21, 2.7))  # 0.2 m over: within nuPlan's 0.3 m
    assert nm.episode_metrics(slight, [], None)["drivable_area_compliance"] == 1.0
    ys = np.concatenate([np.zeros(10), np.linspace(0.0, 4.0, 11)])  # drifts 1.5 m off the road edge
    off = drive(np.linspace(0, 20, 21), ys=ys)
    m = nm.episode_metrics(off, [], None)
    assert m["drivable_area_compliance"] == 0.0 and m["max_drivable_excess_m"] == pytest.approx(1.5, abs=1e-6)
    assert off.off_lane[-1] and not off.off_lane[0]


def test_off_lane_when_a_corner_leaves_the_lane():
    rec = recorder()
    assert rec.lane_status(rec.box(10.0, 0.5, 0.0))[0] is False  # corners at y = 1.5 < 1.75
    assert rec.lane_status(rec.box(10.0, 1.0, 0.0))[0] is True  # corners at y = 2.0: in the next lane


@pytest.mark.parametrize("back_m, score", [(0.0, 1.0), (1.5, 1.0), (3.0, 0.5), (7.0, 0.0)])
def test_driving_direction_compliance_on_a_reversing_path(back_m, score):
    """Forward 10 m, then back ``back_m`` within 0.5 s, then standing."""
    xs = np.concatenate([np.linspace(0, 10, 21), np.linspace(10, 10 - back_m, 6)[1:], np.full(10, 10 - back_m)])
    got, back = nm.driving_direction(drive(xs))
    assert got == score and back == pytest.approx(back_m, abs=1e-6)


def test_driving_direction_window_is_one_second():
    # 1 m backwards per second for 5 s: never 2 m within 1 s (11 records span 1 s), so compliant.
    xs = 10 - np.arange(51) * 0.1
    assert nm.driving_direction(drive(xs))[0] == 1.0
    xs = 10 - np.arange(51) * 0.3  # 3 m/s backwards: 3 m per second
    assert nm.driving_direction(drive(xs))[0] == 0.5


# ---------------------------------------------------------------------- comfort and speed
def test_steady_driving_is_comfortable():
    m = nm.comfort(drive(np.arange(60) * 0.8))  # 8 m/s straight
    assert m["ego_is_comfortable"] == 1.0
    assert all(abs(v) < 1e-6 for v in m["comfort"].values())


def test_hard_braking_breaks_the_longitudinal_bound():
    v = np.concatenate([np.full(20, 12.0), np.maximum(12.0 - 6.0 * np.arange(1, 21) * 0.1, 0.0)])  # -6 m/s^2
    x = np.concatenate([[0.0], np.cumsum(v[1:] * 0.1)])
    m = nm.comfort(drive(x))
    assert m["ego_is_comfortable"] == 0.0
    assert m["comfort"]["min_lon_accel"] == pytest.approx(-6.0, abs=0.5)
    assert m["comfort"]["min_lon_accel"] < nm.COMFORT_BOUNDS["min_lon_accel"]


@pytest.mark.parametrize("radius, comfortable", [(40.0, True), (15.0, False)])
def test_lateral_acceleration_on_a_circle(radius, comfortable):
    """10 m/s around a circle: lateral acceleration v^2 / r (2.5 or 6.7 m/s^2 against nuPlan's 4.89)."""
    v, dt = 10.0, 0.1
    t = np.arange(80) * dt
    a = v * t / radius
    xs, ys, hs = radius * np.sin(a), radius * (1 - np.cos(a)), a
    road = nm.RoadInfo(np.stack([xs, ys], 1), 50.0, np.array([[0.0, 0.0, 0.0, 500.0, 500.0]]), np.zeros((0, 2)))
    m = nm.comfort(drive(xs, ys, hs, road=road, v=np.stack([v * np.cos(a), v * np.sin(a)], 1)))
    assert m["comfort"]["max_abs_lat_accel"] == pytest.approx(v**2 / radius, rel=0.03)
    assert m["comfort"]["max_abs_yaw_rate"] == pytest.approx(v / radius, rel=0.03)
    assert m["ego_is_comfortable"] == float(comfortable)


def test_speed_limit_compliance_follows_nuplans_formula():
    x = np.arange(51) * 1.5  # 15 m/s for 5 s, 1.1 m/s over 13.9 at every record
    score, over = nm.speed_limit(drive(x))
    assert over == pytest.approx(1.1, abs=1e-6)
    assert score == pytest.approx(1 - 1.1 * 51 * 0.1 / (2.23 * 5.0), abs=1e-6)
    assert nm.speed_limit(drive(np.arange(51) * 1.0)) == (1.0, 0.0)  # 10 m/s: compliant
    assert nm.speed_limit(drive(np.arange(51) * 3.0))[0] == 0.0  # 30 m/s: floor at 0


# ---------------------------------------------------------------------- time to collision
def make_scene(ego_speed: float, agents: list[tuple]) -> Scene:
    """Scene frame, the ego at the origin heading +x; agents = (x, y, heading, speed[, length, width])."""
    rows = [(0.0, 0.0, 0.0, ego_speed, EGO_L, EGO_W)] + [tuple(a) + ((4.8, 2.0) if len(a) == 4 else ()) for a in agents]
    A, H = len(rows), CFG.history_steps
    ht = np.asarray(CFG.history_times)
    hist = np.zeros((A, H, 9), np.float32)
    for i, (x, y, h, v, length, width) in enumerate(rows):
        vx, vy = v * np.cos(h), v * np.sin(h)
        hist[i, :, 0], hist[i, :, 1], hist[i, :, 2] = x + vx * ht, y + vy * ht, h
        hist[i, :, 3], hist[i, :, 4], hist[i, :, 5], hist[i, :, 6] = length, width, vx, vy
    return Scene(
        agent_history=hist,
        agent_history_valid=np.ones((A, H), bool),
        agent_future=np.zeros((A, CFG.future_steps, 3), np.float32),
        agent_future_valid=np.zeros((A, CFG.future_steps), bool),
        agent_type=np.full(A, int(AgentType.VEHICLE), np.int8),
        agent_is_ego=np.arange(A) == 0,
        agent_id=np.arange(A, dtype=np.int64),
        **empty_map(H),
        meta=SceneMeta("ttc", "test", CFG.history_dt, CFG.future_times, frame="scene"),
    ).validate()


def test_ttc_to_a_standing_car_ahead():
    # 5.2 m of gap at 10 m/s: the boxes first overlap at 0.6 s (0.1 s steps).
    scene = make_scene(10.0, [(10.0, 0.0, 0.0, 0.0)])
    assert nm.time_to_collision(scene, wide_view=False) == pytest.approx(0.6)
    assert nm.time_to_collision(make_scene(0.0, [(10.0, 0.0, 0.0, 0.0)]), False) == np.inf  # standing ego
    assert nm.time_to_collision(make_scene(10.0, [(40.0, 0.0, 0.0, 0.0)]), False) == np.inf  # beyond 3 s


def test_ttc_ignores_agents_behind_and_sees_crossing_ones_only_in_a_wide_view():
    behind = make_scene(2.0, [(-8.0, 0.0, 0.0, 8.0)])  # closing in from behind
    assert nm.time_to_collision(behind, wide_view=False) == np.inf
    assert nm.time_to_collision(behind, wide_view=True) == np.inf
    crossing = make_scene(5.0, [(6.0, -6.0, np.pi / 2, 5.0)])  # 45 deg to the right, on a collision course
    assert nm.time_to_collision(crossing, wide_view=False) == np.inf
    assert 0.0 < nm.time_to_collision(crossing, wide_view=True) < 2.0


def test_ttc_within_bound_and_the_at_fault_collision_sets_it_to_zero():
    trace = drive(np.arange(11) * 1.0)
    assert nm.episode_metrics(trace, [np.inf, 2.0, 1.0], None)["time_to_collision_within_bound"] == 1.0
    assert nm.episode_metrics(trace, [np.inf, 0.9], None)["time_to_collision_within_bound"] == 0.0
    fault = nm.CollisionRecord(nm.ACTIVE_FRONT, True, 3.0, "vehicle")
    m = nm.episode_metrics(trace, [np.inf, 2.0], fault)
    assert m["time_to_collision_within_bound"] == 0.0 and m["min_time_to_collision_s"] == 0.0
    assert m["no_ego_at_fault_collisions"] == 0.0 and m["at_fault"] and m["collision_type"] == nm.ACTIVE_FRONT
    hit = nm.CollisionRecord(nm.STOPPED_EGO, False, 3.0, "vehicle")
    m = nm.episode_metrics(trace, [np.inf, 2.0], hit)
    assert m["time_to_collision_within_bound"] == 1.0 and m["no_ego_at_fault_collisions"] == 1.0


# ---------------------------------------------------------------------- score
def row(predictor: str, seed: int, progress: float, **kw) -> dict:
    base = {
        "status": "ok",
        "planner": "occupancy" if predictor != "none" else "no_prediction",
        "predictor": predictor,
        "seed": seed,
        "agents": 10,
        "family": "jaywalker",
        "collision": False,
        "ego_progress_along_route_m": progress,
        "no_ego_at_fault_collisions": 1.0,
        "drivable_area_compliance": 1.0,
        "driving_direction_compliance": 1.0,
        "time_to_collision_within_bound": 1.0,
        "speed_limit_compliance": 1.0,
        "ego_is_comfortable": 1.0,
    }
    return base | kw


def test_cls_score_is_multipliers_times_the_weighted_average():
    e = row("oracle", 0, 50.0) | {"ego_progress_ratio": 0.5, "ego_is_making_progress": 1.0}
    assert nm.cls_score(e) == pytest.approx((5 * 0.5 + 5 + 4 + 2) / 16)
    assert nm.cls_score(e | {"ego_is_comfortable": 0.0, "time_to_collision_within_bound": 0.0}) == pytest.approx(
        (5 * 0.5 + 4) / 16
    )
    assert nm.cls_score(e | {"driving_direction_compliance": 0.5}) == pytest.approx(0.5 * (5 * 0.5 + 11) / 16)
    assert nm.cls_score(e | {"no_ego_at_fault_collisions": 0.0}) == 0.0
    assert nm.cls_score(e | {"ego_is_making_progress": 0.0}) == 0.0


def test_progress_is_measured_against_the_oracle_on_the_same_scenario():
    eps = [
        row("oracle", 0, 80.0),
        row("none", 0, 40.0),
        row("constant_velocity", 0, 100.0),  # more than the oracle: ratio capped at 1
        row("none", 1, 10.0),  # seed 1 has no oracle: the best of its key is the reference
        row("constant_velocity", 1, 20.0),
        row("none", 2, 0.5) | {"family": "cut_in"},  # alone on its key, under the 2 m floor
        {"status": "error", "planner": "no_prediction", "predictor": "none", "seed": 3, "agents": 10},
    ]
    out = nm.score_episodes(eps)
    ratios = [e.get("ego_progress_ratio") for e in out]
    assert ratios[:6] == pytest.approx([1.0, 0.5, 1.0, 0.5, 1.0, 0.25])
    assert [e.get("progress_reference") for e in out[:6]] == ["oracle"] * 3 + ["best"] * 3
    assert out[6] is eps[6] and "score" not in out[6]
    assert out[1]["score"] == pytest.approx((5 * 0.5 + 11) / 16)
    assert out[5]["ego_is_making_progress"] == 1.0  # 0.25 > 0.2
    slow = nm.score_episodes([row("oracle", 0, 80.0), row("none", 0, 10.0)])[1]
    assert slow["ego_is_making_progress"] == 0.0 and slow["score"] == 0.0  # 0.125 <= 0.2
    assert nm.score_episodes(out)[1]["score"] == out[1]["score"]  # idempotent
