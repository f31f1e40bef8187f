"""Closed-loop metrics named and defined as nuPlan names and defines them, and a CLS-like ``score``.

Source of every definition and number: nuplan-devkit (github.com/motional/nuplan-devkit),
``nuplan/planning/metrics/evaluation_metrics/common/*.py`` (the code), the metric configs under
``nuplan/planning/script/config/common/simulation_metric/`` (the thresholds), the aggregator
``nuplan/planning/script/config/simulation/metric_aggregator/closed_loop_reactive_agents_weighted_average.yaml``
(the weights) and ``docs/metrics_description.md``. Where the docs and the configs disagree (TTC
horizon 5 s vs 3 s, driving direction 1 m vs 2 m / 6 m), the configs, which the code runs, win.

Per episode (``episode_metrics``, from the per-step ego records of ``EgoRecorder`` and the
per-step TTCs of ``time_to_collision``):

* ``no_ego_at_fault_collisions`` (multiplier, 0 or 1). A collision is classified at its first
  contact (``classify_collision``): STOPPED_EGO (ego speed <= 0.05 m/s), else STOPPED_TRACK (the
  other's speed <= 0.05 m/s), else ACTIVE_REAR (the other's centre more than 150 deg off the
  ego's heading), else ACTIVE_FRONT (the ego's front edge touches the other's box), else
  ACTIVE_LATERAL. At fault: STOPPED_TRACK, ACTIVE_FRONT, and ACTIVE_LATERAL while the ego's
  footprint is not inside its lane or the drivable area. nuPlan allows 0 at-fault collisions with
  vehicles and VRUs (score 0 on the first) and 1 with static objects (none here). nuPlan
  classifies at the first simulated frame that overlaps; here the first contact is found by
  interpolating ego and agent linearly between the last step before contact and the step that
  overlaps (``first_contact``, 20 sub-steps), so a pedestrian that a 10 m/s ego overruns within one
  0.1 s step is still a front collision. nuPlan measures "behind" from the rear axle; our ego has
  no rear axle (highway-env's bicycle model is centred), so from its centre.
* ``drivable_area_compliance`` (multiplier, 0 or 1): 0 when at some step a corner of the ego box
  lies more than 0.3 m outside the union of the drivable boxes (``Background.drivable_boxes``).
* ``driving_direction_compliance`` (multiplier, 1 / 0.5 / 0): the ego's progress along its route
  summed over every 1 s window; the largest backwards movement < 2 m -> 1, < 6 m -> 0.5, else 0.
  nuPlan takes the baseline of the lane the ego occupies; here the ego's route (its own lane
  sequence), so it sees reversing and U-turns, not driving forward in the oncoming lane.
* ``ego_is_making_progress`` (multiplier, 0 or 1): ``ego_progress_ratio`` > 0.2.
* ``ego_progress_ratio`` (weight 5, [0, 1]) = clip(ego progress / max(reference progress, 2 m), 0, 1),
  progress = the sum of the per-step progress along the route. nuPlan's reference is the expert's
  (logged) drive; here it is the oracle's progress on the same (family, seed, agents) (the
  configuration whose predictor is "oracle"), or, where no oracle ran, the best progress of any
  configuration on that key. Filled at summary time by ``score_episodes``.
* ``time_to_collision_within_bound`` (weight 5, 0 or 1): 1 when the TTC of every step is > 0.95 s.
  TTC per step: ego and agents move on at their speed along their heading (0.1 s steps up to
  3 s, as nuPlan's config); agents considered: those ahead (centre within 30 deg of the ego's
  heading), and, while the ego is off its lane or in an intersection, all not behind (150 deg);
  no TTC while the ego stands (<= 0.005 m/s); TTC 0 at an at-fault collision.
* ``speed_limit_compliance`` (weight 4, [0, 1]): 1 without over-speeding, else
  max(0, 1 - sum(overspeed) dt / (2.23 m/s * duration)). The synthetic map has no speed limits:
  13.9 m/s (50 km/h) unless the env has ``speed_limit_mps``.
* ``ego_is_comfortable`` (weight 2, 0 or 1): every step within nuPlan's bounds: longitudinal
  acceleration in [-4.05, 2.40] m/s^2, |lateral acceleration| <= 4.89 m/s^2, |yaw rate| <= 0.95
  rad/s, |yaw acceleration| <= 1.93 rad/s^2, |longitudinal jerk| <= 4.13 m/s^3, |jerk of the
  acceleration magnitude| <= 8.37 m/s^3. Derivatives as nuPlan takes them: accelerations smoothed
  by a Savitzky-Golay filter (window 15, order 2), jerks its derivative (window 15, order 2), yaw
  rate / acceleration the first / second derivative of the unwrapped heading (window 5, order 2 /
  3). Accelerations come from differentiating the recorded velocity vector (central differences),
  projected on the heading (longitudinal) and its normal (lateral).
* ``score`` = product of the four multipliers x (5 progress + 5 TTC + 4 speed limit + 2 comfort) / 16
  (nuPlan's closed_loop_reactive_agents weighted average), in [0, 1].

Also reported, not in the score (nuPlan's CLS has no term for them): ``collision_type``,
``collision_delta_v`` (nuPlan's collision energy: the other's mass share (1/2) x the relative
speed [m/s]), ``red_light_violations``, the comfort extrema, the min TTC, the worst drivable area
excess and the worst backwards progress.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stopnet.geometry import box_corners, boxes_overlap, point_box_distance
from stopnet.scene import HEADING, LENGTH, VX, VY, WIDTH, Scene, X, Y

# ---------------------------------------------------------------------- nuPlan's constants
STOPPED_SPEED_MPS = 5e-2  # [m/s] no_ego_at_fault_collisions / is_track_stopped
BEHIND_ANGLE_DEG = 150.0  # [deg] idm utils is_agent_behind
AHEAD_ANGLE_DEG = 30.0  # [deg] idm utils is_agent_ahead (TTC's lead agents)
DRIVABLE_TOLERANCE_M = 0.3  # [m] drivable_area_compliance max_violation_threshold
DIRECTION_HORIZON_S = 1.0  # [s] driving_direction_compliance time_horizon
DIRECTION_COMPLIANCE_M = 2.0  # [m] backwards below this: 1
DIRECTION_VIOLATION_M = 6.0  # [m] backwards below this: 0.5, else 0
TTC_STEP_S = 0.1  # [s] time_to_collision_within_bound time_step_size
TTC_HORIZON_S = 3.0  # [s] time_horizon (its config; the docs say 5 s)
TTC_BOUND_S = 0.95  # [s] least_min_ttc
TTC_STOPPED_MPS = 5e-3  # [m/s] no TTC for a standing ego
OVERSPEED_SCALE_MPS = 2.23  # [m/s] speed_limit_compliance max_overspeed_value_threshold (5 mph)
SPEED_LIMIT_MPS = 13.9  # [m/s] ours: 50 km/h on the synthetic map (nuPlan reads the lane's)
PROGRESS_MIN_REFERENCE_M = 2.0  # [m] ego_progress_along_expert_route score_progress_threshold
MAKING_PROGRESS_MIN_RATIO = 0.2  # ego_is_making_progress min_progress_threshold
COMFORT_BOUNDS = {  # ego_is_comfortable's low-level metrics
    "min_lon_accel": -4.05,  # [m/s^2] lower bound
    "max_lon_accel": 2.40,  # [m/s^2]
    "max_abs_lat_accel": 4.89,  # [m/s^2]
    "max_abs_yaw_rate": 0.95,  # [rad/s]
    "max_abs_yaw_accel": 1.93,  # [rad/s^2]
    "max_abs_lon_jerk": 4.13,  # [m/s^3]
    "max_abs_mag_jerk": 8.37,  # [m/s^3]
}
ACCEL_WINDOW, JERK_WINDOW, YAW_WINDOW = 15, 15, 5  # Savitzky-Golay windows (state_extractors)
CLS_MULTIPLIERS = (
    "no_ego_at_fault_collisions",
    "drivable_area_compliance",
    "ego_is_making_progress",
    "driving_direction_compliance",
)
CLS_WEIGHTS = {
    "ego_progress_ratio": 5.0,  # nuPlan: ego_progress_along_expert_route
    "time_to_collision_within_bound": 5.0,
    "speed_limit_compliance": 4.0,
    "ego_is_comfortable": 2.0,
}
ORACLE = "oracle"  # the predictor whose progress is the reference

STOPPED_EGO = "stopped_ego"
STOPPED_TRACK = "stopped_track"
ACTIVE_FRONT = "active_front"
ACTIVE_REAR = "active_rear"
ACTIVE_LATERAL = "active_lateral"
COLLISION_TYPES = (STOPPED_EGO, STOPPED_TRACK, ACTIVE_FRONT, ACTIVE_REAR, ACTIVE_LATERAL)

DEFAULT_LANE_WIDTH_M = 4.0  # [m] where the source names none (envs.replay's lane corridor)
FIRST_CONTACT_SUBSTEPS = 20


# ---------------------------------------------------------------------- the map the metrics read
@dataclass(frozen=True)
class RoadInfo:
    """What the metrics need of the map, world frame.

    Attributes:
        route: float64 [P, 2] the ego's route polyline (its lane centres) [m].
        lane_half_width_m: half the width of the ego's lane [m].
        drivable_boxes: float64 [n, 5] boxes whose union is the drivable area (``stopnet.geometry`` layout).
        intersections: float64 [I, 2] intersection centres [m] (empty: none known).
        intersection_half_m: half side of the (axis-aligned, square) intersection boxes [m].
    """

    route: np.ndarray
    lane_half_width_m: float
    drivable_boxes: np.ndarray
    intersections: np.ndarray
    intersection_half_m: float = 0.0

    @classmethod
    def from_env(cls, u) -> RoadInfo:
        """From a reset StopNetCrowd env (``env.unwrapped``): its route, drivable boxes and map."""
        umap = getattr(u.background, "map", None)
        cfg = getattr(umap, "config", None)
        lane = float(getattr(cfg, "lane_width_m", DEFAULT_LANE_WIDTH_M))
        centers = getattr(umap, "centers", None)
        return cls(
            route=np.asarray(u.route, np.float64),
            lane_half_width_m=lane / 2,
            drivable_boxes=np.asarray(u.background.drivable_boxes(), np.float64).reshape(-1, 5),
            intersections=np.zeros((0, 2)) if centers is None else np.asarray(centers, np.float64),
            intersection_half_m=float(getattr(cfg, "box_m", 0.0)),
        )


class RouteProjector:
    """Arc length and signed lateral offset of points on a polyline, searched near the last hit."""

    def __init__(self, route: np.ndarray) -> None:
        self.p0 = np.asarray(route, np.float64)[:-1]
        d = np.diff(np.asarray(route, np.float64), axis=0)
        self.seg_len = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        self.u = d / self.seg_len[:, None]  # unit directions [P-1, 2]
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.idx = 0

    def project(self, xy: np.ndarray, window: tuple[int, int] = (40, 160), reach_m: float = 5.0) -> np.ndarray:
        """float64 [N, 2] (arc length [m], lateral offset [m], + to the left) of points xy [N, 2].

        Searches the segments around the last index first (a route may pass near itself), all of
        them when the nearest there is farther than ``reach_m``; the index follows the first point.
        Before its start and past its end the route extends straight on (negative arc length behind it).
        """
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        if len(self.p0) == 0:
            return np.zeros((len(xy), 2))
        lo, hi = max(0, self.idx - window[0]), min(len(self.p0), self.idx + window[1])
        out, k = self._nearest(xy, lo, hi)
        if abs(out[0, 1]) > reach_m and (lo > 0 or hi < len(self.p0)):
            out, k = self._nearest(xy, 0, len(self.p0))
        self.idx = k
        return out

    def _nearest(self, xy: np.ndarray, lo: int, hi: int) -> tuple[np.ndarray, int]:
        p0, u, L = self.p0[lo:hi], self.u[lo:hi], self.seg_len[lo:hi]
        rel = xy[:, None, :] - p0[None]  # [N, S, 2]
        t_min = np.where(np.arange(lo, hi) == 0, -np.inf, 0.0)  # the route's ends extend straight on
        t_max = np.where(np.arange(lo, hi) == len(self.p0) - 1, np.inf, L)
        t = np.clip((rel * u[None]).sum(-1), t_min[None], t_max[None])  # [N, S] along each segment
        lat = rel[..., 1] * u[None, :, 0] - rel[..., 0] * u[None, :, 1]  # cross(u, rel): + left
        dist = np.hypot(rel[..., 0] - t * u[None, :, 0], rel[..., 1] - t * u[None, :, 1])
        j = np.argmin(dist, axis=1)  # [N]
        n = np.arange(len(xy))
        s = self.cum[lo + j] + t[n, j]
        return np.stack([s, np.sign(lat[n, j]) * dist[n, j]], -1), int(lo + j[0])


def drivable_excess(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """float64 [N]: distance of points [N, 2] outside the union of boxes [n, 5] (0 inside or on an edge).

    No boxes (a source without a drivable area) is no evidence of a violation: 0 everywhere.
    """
    points = np.atleast_2d(np.asarray(points, np.float64))
    if len(boxes) == 0:
        return np.zeros(len(points))
    d = point_box_distance(points[:, None, :], boxes[None])  # [N, n]
    return d.min(1)


# ---------------------------------------------------------------------- per-step records
@dataclass(frozen=True)
class EgoTrace:
    """The ego's per-step records of one episode, world frame, one row per state (reset included).

    Attributes:
        dt: time between records [s].
        x, y, heading, vx, vy, speed: float64 [N] pose [m, rad], velocity [m/s], speed [m/s].
        route_s: float64 [N] arc length of the ego centre along its route [m] (not clamped).
        off_lane: bool [N] a corner of the ego box is outside its lane or the drivable area.
        in_intersection: bool [N] the ego centre is inside an intersection box.
        drivable_excess_m: float64 [N] farthest corner outside the drivable area [m] (0 inside).
    """

    dt: float
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    speed: np.ndarray
    route_s: np.ndarray
    off_lane: np.ndarray
    in_intersection: np.ndarray
    drivable_excess_m: np.ndarray

    def __len__(self) -> int:
        return len(self.x)


class EgoRecorder:
    """Collects an ``EgoTrace``: call ``record`` once after reset and once after every step."""

    def __init__(self, road: RoadInfo, dt: float, length: float, width: float) -> None:
        self.road, self.dt, self.length, self.width = road, float(dt), float(length), float(width)
        self.proj = RouteProjector(road.route)
        self.rows: list[tuple] = []

    @classmethod
    def from_env(cls, u, dt: float) -> EgoRecorder:
        return cls(RoadInfo.from_env(u), dt, float(u.ego.LENGTH), float(u.ego.WIDTH))

    def record_env(self, u) -> None:
        """Record the env's ego now (``env.unwrapped``)."""
        v = np.asarray(u.ego.velocity, np.float64)
        self.record(float(u.ego.position[0]), float(u.ego.position[1]), float(u.ego.heading), float(v[0]), float(v[1]))

    def box(self, x: float, y: float, heading: float) -> np.ndarray:
        return np.array([x, y, heading, self.length, self.width], np.float64)

    def lane_status(self, box: np.ndarray) -> tuple[bool, float, float]:
        """(off its lane or the drivable area, route arc length of the centre [m], drivable excess [m]) of an ego box."""
        pts = np.concatenate([box[None, :2], box_corners(box)], 0)  # centre, 4 corners
        sl = self.proj.project(pts)
        excess = float(drivable_excess(pts[1:], self.road.drivable_boxes).max())
        off = bool((np.abs(sl[1:, 1]) > self.road.lane_half_width_m).any() or excess > 0.0)
        return off, float(sl[0, 0]), excess

    def in_intersection(self, x: float, y: float) -> bool:
        c, h = self.road.intersections, self.road.intersection_half_m
        return bool(len(c) and ((np.abs(c[:, 0] - x) <= h) & (np.abs(c[:, 1] - y) <= h)).any())

    def record(self, x: float, y: float, heading: float, vx: float, vy: float) -> None:
        off, s, excess = self.lane_status(self.box(x, y, heading))
        self.rows.append((x, y, heading, vx, vy, float(np.hypot(vx, vy)), s, off, self.in_intersection(x, y), excess))

    @property
    def last_wide_view(self) -> bool:
        """TTC looks beside the ego too: its last record is off its lane or in an intersection."""
        return bool(self.rows and (self.rows[-1][7] or self.rows[-1][8]))

    def trace(self) -> EgoTrace:
        a = np.array(self.rows, np.float64).reshape(-1, 10)
        return EgoTrace(self.dt, *(a[:, i] for i in range(7)), a[:, 7].astype(bool), a[:, 8].astype(bool), a[:, 9])


# ---------------------------------------------------------------------- collisions
@dataclass(frozen=True)
class AgentState:
    """One agent (or the ego) at one instant, world frame: box float64 [5], velocity float64 [2] [m/s]."""

    box: np.ndarray
    velocity: np.ndarray

    @property
    def speed(self) -> float:
        return float(np.hypot(*self.velocity))


def _relative_angles(ego_box: np.ndarray, points: np.ndarray) -> np.ndarray:
    """float64 [N]: angle [rad] between the ego heading and the vectors ego centre -> points [N, 2] (0 where they coincide)."""
    d = np.atleast_2d(np.asarray(points, np.float64)) - ego_box[:2]
    n = np.hypot(d[:, 0], d[:, 1])
    cos = (d[:, 0] * np.cos(ego_box[2]) + d[:, 1] * np.sin(ego_box[2])) / np.maximum(n, 1e-9)
    return np.where(n < 1e-9, 0.0, np.arccos(np.clip(cos, -1.0, 1.0)))


def front_edge(box: np.ndarray) -> np.ndarray:
    """float64 [5] the front edge of a box as a zero-width box (front-left to front-right corner)."""
    c, s = np.cos(box[2]), np.sin(box[2])
    return np.array([box[0] + c * box[3] / 2, box[1] + s * box[3] / 2, box[2], 0.0, box[4]], np.float64)


def classify_collision(ego: AgentState, other: AgentState) -> str:
    """nuPlan's collision type of ego and other at their first contact (see the module docstring)."""
    if ego.speed <= STOPPED_SPEED_MPS:
        return STOPPED_EGO
    if other.speed <= STOPPED_SPEED_MPS:
        return STOPPED_TRACK
    if _relative_angles(ego.box, other.box[:2])[0] > np.deg2rad(BEHIND_ANGLE_DEG):
        return ACTIVE_REAR
    if bool(boxes_overlap(front_edge(ego.box), other.box, eps=0.0)):
        return ACTIVE_FRONT
    return ACTIVE_LATERAL


def is_at_fault(collision_type: str, ego_off_lane: bool) -> bool:
    """nuPlan's at-fault rule: a stopped track or active front always, active lateral when off the lane."""
    if collision_type not in COLLISION_TYPES:
        raise ValueError(f"collision_type must be one of {COLLISION_TYPES}, got {collision_type!r}")
    return collision_type in (STOPPED_TRACK, ACTIVE_FRONT) or (collision_type == ACTIVE_LATERAL and ego_off_lane)


def collision_delta_v(
    ego: AgentState, other: AgentState, ego_mass: float = 2000.0, other_mass: float = 2000.0
) -> float:
    """nuPlan's collision energy [m/s]: other's mass share x |v_ego - v_other| along their headings."""
    ve, vo = ego.speed, other.speed
    rel2 = ve**2 + vo**2 - 2 * ve * vo * np.cos(ego.box[2] - other.box[2])
    return float(other_mass / (ego_mass + other_mass) * np.sqrt(max(rel2, 0.0)))


def _lerp_state(a: AgentState, b: AgentState, f: float) -> AgentState:
    box = a.box + f * (b.box - a.box)
    box[2] = a.box[2] + f * float(np.angle(np.exp(1j * (b.box[2] - a.box[2]))))
    return AgentState(box, a.velocity + f * (b.velocity - a.velocity))


def first_contact(
    ego_before: AgentState,
    other_before: AgentState | None,
    ego_after: AgentState,
    other_after: AgentState,
    substeps: int = FIRST_CONTACT_SUBSTEPS,
) -> tuple[AgentState, AgentState]:
    """(ego, other) at the first overlap on the straight-line interpolation between two steps.

    ``other_before`` None (not seen before contact) or no overlap found: the states after.
    """
    if other_before is None:
        return ego_after, other_after
    for f in np.linspace(0.0, 1.0, substeps + 1):
        e, o = _lerp_state(ego_before, ego_after, float(f)), _lerp_state(other_before, other_after, float(f))
        if bool(boxes_overlap(e.box, o.box)):
            return e, o
    return ego_after, other_after


def scene_agent_world(scene: Scene, agent_id: int) -> AgentState | None:
    """Agent ``agent_id``'s current state in a scene-frame Scene, mapped to the world frame (None if unseen)."""
    rows = np.flatnonzero(scene.agent_id == agent_id)
    if rows.size == 0 or not scene.current_valid[rows[0]]:
        return None
    st = scene.current_state[rows[0]].astype(np.float64)
    (ox, oy), oh = scene.meta.origin_xy, float(scene.meta.origin_heading)
    c, s = np.cos(oh), np.sin(oh)
    box = np.array([ox + c * st[X] - s * st[Y], oy + s * st[X] + c * st[Y], st[HEADING] + oh, st[LENGTH], st[WIDTH]])
    return AgentState(box, np.array([c * st[VX] - s * st[VY], s * st[VX] + c * st[VY]]))


@dataclass(frozen=True)
class CollisionRecord:
    """A classified collision: nuPlan's type, at fault or not, the energy [m/s], the other's class."""

    collision_type: str
    at_fault: bool
    delta_v: float
    other_class: str | None


def record_collision(
    recorder: EgoRecorder,
    ego_before: AgentState,
    other_before: AgentState | None,
    ego_after: AgentState,
    other_after: AgentState,
    other_class: str | None,
) -> CollisionRecord:
    """Classify a collision at its first contact; the lane status there decides a lateral collision."""
    ego, other = first_contact(ego_before, other_before, ego_after, other_after)
    kind = classify_collision(ego, other)
    off_lane, _, _ = recorder.lane_status(ego.box)
    return CollisionRecord(kind, is_at_fault(kind, off_lane), collision_delta_v(ego, other), other_class)


def ego_state_env(u) -> AgentState:
    """The env's ego now (``env.unwrapped``) as an AgentState."""
    e = u.ego
    return AgentState(
        np.array([e.position[0], e.position[1], e.heading, e.LENGTH, e.WIDTH], np.float64),
        np.asarray(e.velocity, np.float64).copy(),
    )


def collision_from_env(
    recorder: EgoRecorder, u, hit: dict, ego_before: AgentState, scene_before: Scene | None
) -> CollisionRecord:
    """Classify the collision the env just reported (``info["collision_with"]`` = ``hit``).

    ``ego_before`` and ``scene_before`` are the ego and the scene of the step before contact; the
    other agent's state now comes from the background (when it is no longer there, from the scene
    before alone). Seen in neither: STOPPED_EGO if the ego stood, else ACTIVE_FRONT (at fault).
    """
    agent_id = hit.get("id")
    boxes, _, ids, vel = u.background.boxes_kinds()
    rows = np.flatnonzero(np.asarray(ids) == agent_id) if agent_id is not None else np.zeros(0, int)
    before = None if scene_before is None or agent_id is None else scene_agent_world(scene_before, int(agent_id))
    if rows.size:
        after = AgentState(np.asarray(boxes[rows[0]], np.float64), np.asarray(vel[rows[0]], np.float64))
    elif before is not None:
        after = before
    else:
        ego = ego_state_env(u)
        kind = STOPPED_EGO if ego.speed <= STOPPED_SPEED_MPS else ACTIVE_FRONT
        return CollisionRecord(kind, kind == ACTIVE_FRONT, 0.0, hit.get("class"))
    return record_collision(recorder, ego_before, before, ego_state_env(u), after, hit.get("class"))


# ---------------------------------------------------------------------- time to collision
def time_to_collision(scene: Scene, wide_view: bool) -> float:
    """nuPlan's TTC [s] for the ego of a scene-frame Scene (ego at the origin, heading 0); inf if none.

    Ego and agents move on at their speed along their heading in TTC_STEP_S steps up to
    TTC_HORIZON_S. Agents ahead (within AHEAD_ANGLE_DEG) count; with ``wide_view`` (ego off its lane
    or in an intersection) every agent not behind (BEHIND_ANGLE_DEG) does. No TTC for a standing ego.
    """
    cur = scene.current_state.astype(np.float64)
    ego = cur[scene.ego_index]
    ego_speed = float(np.hypot(ego[VX], ego[VY]))
    if ego_speed <= TTC_STOPPED_MPS:
        return float("inf")
    rows = scene.current_valid & ~scene.agent_is_ego
    o = cur[rows]
    if len(o) == 0:
        return float("inf")
    ego_box = ego[[X, Y, HEADING, LENGTH, WIDTH]]
    angle = _relative_angles(ego_box, o[:, [X, Y]])
    limit = BEHIND_ANGLE_DEG if wide_view else AHEAD_ANGLE_DEG
    speed = np.hypot(o[:, VX], o[:, VY])
    reach = (ego_speed + speed) * TTC_HORIZON_S + (
        np.hypot(ego[LENGTH], ego[WIDTH]) + np.hypot(o[:, LENGTH], o[:, WIDTH])
    ) / 2
    keep = (angle < np.deg2rad(limit)) & (np.hypot(o[:, X] - ego[X], o[:, Y] - ego[Y]) < reach)
    if not keep.any():
        return float("inf")
    o, speed = o[keep], speed[keep]
    boxes = o[:, [X, Y, HEADING, LENGTH, WIDTH]]
    t = np.arange(1, int(round(TTC_HORIZON_S / TTC_STEP_S))) * TTC_STEP_S  # [S] 0.1 .. 2.9 s, as nuPlan
    other = np.broadcast_to(boxes, (t.size, *boxes.shape)).copy()  # [S, A, 5]
    other[..., 0] += t[:, None] * speed * np.cos(boxes[:, 2])
    other[..., 1] += t[:, None] * speed * np.sin(boxes[:, 2])
    eb = np.broadcast_to(ego_box, (t.size, 5)).copy()
    eb[:, 0] += t * ego_speed * np.cos(ego_box[2])
    eb[:, 1] += t * ego_speed * np.sin(ego_box[2])
    hit = boxes_overlap(eb[:, None, :], other).any(1)  # [S]
    return float(t[np.argmax(hit)]) if hit.any() else float("inf")


# ---------------------------------------------------------------------- episode metrics
def _savgol(y: np.ndarray, window: int, order: int, deriv: int, dt: float) -> np.ndarray:
    """Savitzky-Golay smoothing / derivative with the window cut to the series (odd, > order)."""
    from scipy.signal import savgol_filter

    n = len(y)
    w = min(window, n if n % 2 else n - 1)
    if w <= order:  # too short to fit: plain finite differences
        out = np.asarray(y, np.float64)
        for _ in range(deriv):
            out = np.gradient(out, dt) if len(out) > 1 else np.zeros_like(out)
        return out
    return savgol_filter(np.asarray(y, np.float64), w, order, deriv=deriv, delta=dt)


def comfort(trace: EgoTrace) -> dict:
    """nuPlan's comfort quantities over the episode and ``ego_is_comfortable`` (1.0 / 0.0)."""
    dt = trace.dt
    if len(trace) < 2:
        vals = dict.fromkeys(COMFORT_BOUNDS, 0.0)
    else:
        ax = np.gradient(trace.vx, dt)
        ay = np.gradient(trace.vy, dt)
        c, s = np.cos(trace.heading), np.sin(trace.heading)
        lon = _savgol(c * ax + s * ay, ACCEL_WINDOW, 2, 0, dt)
        lat = _savgol(-s * ax + c * ay, ACCEL_WINDOW, 2, 0, dt)
        mag = _savgol(np.hypot(ax, ay), ACCEL_WINDOW, 2, 0, dt)
        yaw = np.unwrap(trace.heading)
        vals = {
            "min_lon_accel": float(lon.min()),
            "max_lon_accel": float(lon.max()),
            "max_abs_lat_accel": float(np.abs(lat).max()),
            "max_abs_yaw_rate": float(np.abs(_savgol(yaw, YAW_WINDOW, 2, 1, dt)).max()),
            "max_abs_yaw_accel": float(np.abs(_savgol(yaw, YAW_WINDOW, 3, 2, dt)).max()),
            "max_abs_lon_jerk": float(np.abs(_savgol(lon, JERK_WINDOW, 2, 1, dt)).max()),
            "max_abs_mag_jerk": float(np.abs(_savgol(mag, JERK_WINDOW, 2, 1, dt)).max()),
        }
    ok = vals["min_lon_accel"] >= COMFORT_BOUNDS["min_lon_accel"] and all(
        vals[k] <= b for k, b in COMFORT_BOUNDS.items() if k != "min_lon_accel"
    )
    return {"ego_is_comfortable": float(ok), "comfort": {k: round(v, 4) for k, v in vals.items()}}


def driving_direction(trace: EgoTrace) -> tuple[float, float]:
    """(driving_direction_compliance 1 / 0.5 / 0, the largest backwards progress in a 1 s window [m])."""
    if len(trace) < 2:
        return 1.0, 0.0
    step = np.concatenate([[0.0], np.diff(trace.route_s)])  # per-record progress [m]
    n = max(1, int(round(DIRECTION_HORIZON_S / trace.dt)))
    csum = np.concatenate([[0.0], np.cumsum(step)])
    k = np.arange(len(step))
    window = csum[k + 1] - csum[np.maximum(0, k - n)]  # sum of step[max(0, k - n) .. k], as nuPlan
    back = float(max(0.0, -window.min()))
    score = 1.0 if back < DIRECTION_COMPLIANCE_M else 0.5 if back < DIRECTION_VIOLATION_M else 0.0
    return score, back


def speed_limit(trace: EgoTrace, limit_mps: float = SPEED_LIMIT_MPS) -> tuple[float, float]:
    """(speed_limit_compliance in [0, 1], the largest over-speed [m/s])."""
    over = np.maximum(trace.speed - limit_mps, 0.0)
    duration = (len(trace) - 1) * trace.dt
    if not (over > 0).any() or duration <= 0:
        return 1.0, float(over.max()) if len(over) else 0.0
    loss = over.sum() * trace.dt / (OVERSPEED_SCALE_MPS * duration)
    return float(max(0.0, 1.0 - loss)), float(over.max())


def episode_metrics(
    trace: EgoTrace,
    ttcs: list[float],
    collision: CollisionRecord | None,
    speed_limit_mps: float = SPEED_LIMIT_MPS,
) -> dict:
    """The nuPlan-named fields of one episode's row (all but the progress ratio and the score).

    Args:
        trace: the ego's records, reset included.
        ttcs: nuPlan TTC [s] per policy step (inf = none).
        collision: the episode's collision, None without one.
        speed_limit_mps: the speed limit [m/s].
    """
    ttc = np.asarray(list(ttcs) + ([0.0] if collision is not None and collision.at_fault else []), np.float64)
    direction, back = driving_direction(trace)
    speed_score, overspeed = speed_limit(trace, speed_limit_mps)
    min_ttc = float(ttc.min()) if ttc.size else float("inf")
    return {
        "collision_type": None if collision is None else collision.collision_type,
        "at_fault": bool(collision is not None and collision.at_fault),
        "collision_delta_v": None if collision is None else round(collision.delta_v, 4),
        "no_ego_at_fault_collisions": 0.0 if collision is not None and collision.at_fault else 1.0,
        "drivable_area_compliance": float(not (trace.drivable_excess_m > DRIVABLE_TOLERANCE_M).any()),
        "max_drivable_excess_m": float(trace.drivable_excess_m.max()) if len(trace) else 0.0,
        "driving_direction_compliance": direction,
        "max_backwards_progress_1s_m": back,
        "ego_progress_along_route_m": float(trace.route_s[-1] - trace.route_s[0]) if len(trace) else 0.0,
        "time_to_collision_within_bound": float(bool((ttc > TTC_BOUND_S).all())),
        "min_time_to_collision_s": min(min_ttc, TTC_HORIZON_S),
        "speed_limit_mps": float(speed_limit_mps),
        "speed_limit_compliance": speed_score,
        "max_overspeed_mps": overspeed,
        **comfort(trace),
    }


# ---------------------------------------------------------------------- progress reference and score
def pair_key(e: dict) -> tuple:
    """The key under which episodes of different configurations saw the same scenario: (family, seed, agents)."""
    return (e.get("family"), e["seed"], e["agents"])


def cls_score(e: dict) -> float:
    """nuPlan's CLS for one episode row that holds the multipliers and weighted terms (see the module docstring)."""
    mult = float(np.prod([float(e[k]) for k in CLS_MULTIPLIERS]))
    total = sum(CLS_WEIGHTS.values())
    return mult * sum(w * float(e[k]) for k, w in CLS_WEIGHTS.items()) / total


def score_episodes(episodes: list[dict]) -> list[dict]:
    """Copies of the rows with the progress reference, ``ego_progress_ratio``, ``ego_is_making_progress`` and ``score``.

    Rows that are not "ok" or predate the nuPlan fields are returned unchanged. The reference of
    a key (``pair_key``) is the logged ego's progress over the same time on a log replay
    ("expert", nuPlan's reference), else the largest progress of its oracle episodes ("oracle"),
    or where none ran, of all its episodes ("best").
    """
    scored = [e for e in episodes if e.get("status") == "ok" and "ego_progress_along_route_m" in e]
    oracle: dict[tuple, float] = {}
    best: dict[tuple, float] = {}
    for e in scored:
        k, p = pair_key(e), float(e["ego_progress_along_route_m"])
        best[k] = max(best.get(k, -np.inf), p)
        if e.get("predictor") == ORACLE:
            oracle[k] = max(oracle.get(k, -np.inf), p)
    out = []
    for e in episodes:
        if not (e.get("status") == "ok" and "ego_progress_along_route_m" in e):
            out.append(e)
            continue
        k = pair_key(e)
        if e.get("expert_progress_m") is not None:  # a log replay: the logged ego is the reference
            ref, kind = float(e["expert_progress_m"]), "expert"
        else:
            ref, kind = (oracle[k], "oracle") if k in oracle else (best[k], "best")
        ratio = float(np.clip(float(e["ego_progress_along_route_m"]) / max(ref, PROGRESS_MIN_REFERENCE_M), 0.0, 1.0))
        row = {
            **e,
            "progress_reference": kind,
            "progress_reference_m": ref,
            "ego_progress_ratio": ratio,
            "ego_is_making_progress": float(ratio > MAKING_PROGRESS_MIN_RATIO),
        }
        row["score"] = cls_score(row)
        out.append(row)
    return out
