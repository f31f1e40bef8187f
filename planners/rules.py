"""Traffic rules the planners apply the same way: stop at red lights, change lanes only to lanes going your way.

A light point of the Scene (its position at t = 0) applies to the ego when it lies on the route
(|lateral offset| below ``lane_half_width``) ahead of the ego's front bumper. Yellow counts as
red when the ego can still stop before the line at ``yellow_brake``. The work is O(L) in the
lights of the scene, never in its agents.
"""

from __future__ import annotations

import numpy as np

from planners.base import EgoState
from planners.candidates import RoutePath
from stopnet.scene import Scene
from stopnet.types import LightState, RoadType


def stop_line_gap(
    scene: Scene,
    path: RoutePath,
    state: EgoState,
    lane_half_width: float = 2.0,
    yellow_brake: float = 3.0,
    overshoot: float = 1.0,
) -> float:
    """Distance [m] from the ego's front bumper to the nearest light on its route that says stop; inf if none.

    Args:
        lane_half_width: lateral reach of a light from the route centre line [m].
        yellow_brake: deceleration [m/s^2] at which a yellow light can still be stopped for.
        overshoot: a line up to this far behind the front bumper [m] is already passed.
    """
    if scene.light_points.shape[0] == 0:
        return np.inf
    valid = scene.light_valid[:, -1]
    state_now = scene.light_state[:, -1]
    xy = scene.light_points[:, -1].astype(np.float64)
    s_ego, _ = path.project(state.xy)
    s, d = path.project(xy)
    gap = s - float(s_ego) - state.length / 2
    v = max(state.speed, 0.0)
    stoppable = gap >= v * v / (2 * yellow_brake)
    stop = (state_now == LightState.RED) | ((state_now == LightState.YELLOW) & stoppable)
    applies = valid & stop & (np.abs(d) < lane_half_width) & (gap > -overshoot)
    return float(max(gap[applies].min(), 0.0)) if applies.any() else np.inf


def lane_offsets_allowed(
    scene: Scene,
    path: RoutePath,
    state: EgoState,
    offsets: np.ndarray,
    lane_width: float = 3.5,
    probes_m: tuple[float, ...] = (8.0, 20.0),
    max_heading_diff: float = np.pi / 4,
) -> np.ndarray:
    """bool [len(offsets)]: a lateral offset stays on a lane that runs the route's way.

    The probe is the ego's outer side at that offset (offset + its half width, less a 0.25 m
    tolerance, away from the route). The offset is allowed when the probe stays within the
    route's own lane, or when at every probe distance ahead the lane-centre point of the Scene
    nearest the probe lies within half a lane of it and its polyline runs within
    ``max_heading_diff`` of the route heading there (a same-direction neighbour lane, never the
    oncoming lane or a sidewalk). Scenes without lane centres allow every offset. O(R) in the
    road points.
    """
    offsets = np.asarray(offsets, np.float64)
    probe = offsets + np.sign(offsets) * max(state.width / 2 - 0.25, 0.0)
    allowed = np.abs(probe) <= lane_width / 2 + 1e-9
    lane = scene.road_type == RoadType.LANE_CENTER
    if not lane.any() or allowed.all():
        return np.ones(offsets.shape, bool) if not lane.any() else allowed
    pts = scene.road_points[lane].astype(np.float64)
    pid = scene.road_polyline_id[lane]
    nxt = np.r_[pts[1:], pts[-1:]]
    same = np.r_[pid[1:] == pid[:-1], False]
    step = np.where(same[:, None], nxt - pts, pts - np.r_[pts[:1], pts[:-1]])  # last point: backward
    lane_heading = np.arctan2(step[:, 1], step[:, 0])
    s0, _ = path.project(state.xy)
    xy_c, h_c = path.pose_at(float(s0) + np.asarray(probes_m))  # [Q, 2], [Q]
    normal = np.stack([-np.sin(h_c), np.cos(h_c)], -1)
    q = xy_c[None] + probe[:, None, None] * normal[None]  # [O, Q, 2]
    d2 = ((q[:, :, None, :] - pts[None, None]) ** 2).sum(-1)  # [O, Q, R]
    k = d2.argmin(-1)
    near = np.take_along_axis(d2, k[..., None], -1)[..., 0] <= (lane_width / 2) ** 2
    dh = np.abs(np.mod(lane_heading[k] - h_c[None] + np.pi, 2 * np.pi) - np.pi)
    return allowed | (near & (dh <= max_heading_diff)).all(1)
