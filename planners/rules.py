"""Traffic rules every planner applies the same way: stop at red (and stoppable yellow) lights.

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
from stopnet.types import LightState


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
