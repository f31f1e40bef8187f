"""No-prediction baseline: IDM-like following of what is visible now.

The planner keeps to the route centre line and follows the nearest agent ahead inside the
ego's corridor (|lateral offset| below half the ego's width plus the other box's extent across
the route plus a margin, within the look-ahead),
using the Intelligent Driver Model with that agent's current speed along the route.
Pedestrians in the corridor (with a wider margin) are stopped obstacles, and so is a red stop
line on the route (``info["leader"] == -2``). It ignores any
prediction it is given: what it sees now is all it uses.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from planners.base import Plan, default_route, ego_state
from planners.candidates import CandidateConfig, RoutePath, local_route, trajectories_along
from planners.control import ControllerConfig, TrackingController
from planners.rules import stop_line_gap
from stopnet.prediction import Prediction
from stopnet.scene import HEADING, LENGTH, VX, VY, WIDTH, Scene, X, Y
from stopnet.types import AgentType


@dataclass(frozen=True)
class IDMConfig:
    """Intelligent Driver Model parameters.

    Attributes:
        max_speed: desired speed v0 [m/s].
        max_accel: maximum acceleration a [m/s^2].
        comfort_brake: comfortable deceleration b [m/s^2].
        max_brake: hardest deceleration commanded [m/s^2].
        time_headway: desired time gap T [s].
        min_gap: jam distance s0 [m].
        delta: acceleration exponent.
        lookahead: farthest leader considered [m].
        corridor_margin: lateral margin of the corridor for vehicles [m].
        pedestrian_margin: lateral margin for pedestrians [m].
        respect_lights: stop at red (and stoppable yellow) lights on the route (``planners.rules``).
    """

    max_speed: float = 10.0  # [m/s]
    max_accel: float = 2.0  # [m/s^2]
    comfort_brake: float = 3.0  # [m/s^2]
    max_brake: float = 5.0  # [m/s^2]
    time_headway: float = 1.5  # [s]
    min_gap: float = 2.5  # [m]
    delta: float = 4.0
    lookahead: float = 60.0  # [m]
    corridor_margin: float = 0.5  # [m]
    pedestrian_margin: float = 1.0  # [m]
    respect_lights: bool = True


def idm_accel(v: np.ndarray, gap: np.ndarray, v_lead: np.ndarray, cfg: IDMConfig) -> np.ndarray:
    """IDM acceleration [m/s^2] for speed v, bumper gap [m] (inf: free road) and leader speed."""
    v = np.asarray(v, np.float64)
    free = 1.0 - (np.maximum(v, 0.0) / cfg.max_speed) ** cfg.delta
    s_star = cfg.min_gap + np.maximum(
        0.0, v * cfg.time_headway + v * (v - v_lead) / (2 * np.sqrt(cfg.max_accel * cfg.comfort_brake))
    )
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    return np.clip(cfg.max_accel * (free - inter), -cfg.max_brake, cfg.max_accel)


def _idm_scalar(v: float, gap: float, v_lead: float, cfg: IDMConfig) -> float:
    """``idm_accel`` for Python floats."""
    free = 1.0 - (max(v, 0.0) / cfg.max_speed) ** cfg.delta
    s_star = cfg.min_gap + max(
        0.0, v * cfg.time_headway + v * (v - v_lead) / (2 * math.sqrt(cfg.max_accel * cfg.comfort_brake))
    )
    inter = (s_star / max(gap, 0.1)) ** 2 if math.isfinite(gap) else 0.0
    return min(max(cfg.max_accel * (free - inter), -cfg.max_brake), cfg.max_accel)


class NoPredictionPlanner:
    """IDM behind the nearest agent in the ego's corridor; pedestrians there count as stopped."""

    name = "no_prediction"

    def __init__(
        self,
        config: IDMConfig | None = None,
        candidates: CandidateConfig | None = None,
        controller: ControllerConfig | None = None,
    ) -> None:
        self.config = config or IDMConfig()
        self.candidates = candidates or CandidateConfig(max_speed=self.config.max_speed)
        self.controller = TrackingController(controller or ControllerConfig())

    def reset(self) -> None:
        """Stateless; present so the harness can reset every planner alike."""

    def leader(
        self, scene: Scene, path: RoutePath, s_ego: float, ego_len: float, ego_w: float
    ) -> tuple[float, float, int]:
        """(bumper gap [m], leader speed along the route [m/s], agent index) of the nearest agent ahead; (inf, 0, -1) if none."""
        cur = scene.agent_history[:, -1].astype(np.float64)
        others = scene.current_valid & ~scene.agent_is_ego
        if not others.any():
            return np.inf, 0.0, -1
        idx = np.flatnonzero(others)
        s, d = path.project(cur[idx][:, [X, Y]])
        _, heading = path.pose_at(s)
        ped = scene.agent_type[idx] == AgentType.PEDESTRIAN
        margin = np.where(ped, self.config.pedestrian_margin, self.config.corridor_margin)
        # The other's box extent across and along the route (its heading against the route's), so an
        # oncoming car in the next lane is not in the ego's corridor.
        dh = cur[idx, HEADING] - heading
        c, sn = np.abs(np.cos(dh)), np.abs(np.sin(dh))
        half_lat = 0.5 * (sn * cur[idx, LENGTH] + c * cur[idx, WIDTH])
        half_lon = 0.5 * (c * cur[idx, LENGTH] + sn * cur[idx, WIDTH])
        in_corridor = np.abs(d) < ego_w / 2 + half_lat + margin
        gap = s - s_ego - ego_len / 2 - half_lon
        ahead = in_corridor & (s > s_ego) & (gap < self.config.lookahead)
        if not ahead.any():
            return np.inf, 0.0, -1
        v_along = cur[idx, VX] * np.cos(heading) + cur[idx, VY] * np.sin(heading)
        v_along = np.where(ped, 0.0, v_along)
        k = np.flatnonzero(ahead)[np.argmin(gap[ahead])]
        return float(max(gap[k], 0.0)), float(v_along[k]), int(idx[k])

    def plan(self, scene: Scene, prediction: Prediction | None, route: np.ndarray | None) -> Plan:
        """Follow the route centre line at the IDM speed (``prediction`` is ignored)."""
        t0 = time.perf_counter()
        state = ego_state(scene)
        path = RoutePath(default_route(state) if route is None else local_route(route, state.xy))
        s_ego, _ = path.project(state.xy)
        gap, v_lead, lead = self.leader(scene, path, float(s_ego), state.length, state.width)
        stop = (
            stop_line_gap(scene, path, state, yellow_brake=self.config.comfort_brake)
            if self.config.respect_lights
            else np.inf
        )
        if stop < gap:  # a red stop line is the nearest "leader", standing still
            gap, v_lead, lead = stop, 0.0, -2
        # Roll IDM forward against a leader moving on at constant speed.
        cc = self.candidates
        v, g = max(state.speed, 0.0), gap
        speeds, accels = np.empty(cc.steps), np.empty(cc.steps)
        for i in range(cc.steps):  # scalar maths: numpy call overhead would dominate here
            a = _idm_scalar(v, g, v_lead, self.config)
            v_new = max(v + a * cc.dt, 0.0)
            g = g + (v_lead - 0.5 * (v + v_new)) * cc.dt
            accels[i], speeds[i], v = (v_new - v) / cc.dt, v_new, v_new
        cands = trajectories_along(
            state, path, speeds[None], accels[None], np.zeros(1), np.array([self.config.max_speed]), cc
        )
        _, steer = self.controller.control(state, cands.poses[0], cands.speeds[0], cands.times)
        accel = float(idm_accel(state.speed, gap, v_lead, self.config))
        t1 = time.perf_counter()
        return Plan(
            trajectory=cands.poses[0].astype(np.float32),
            speeds=speeds.astype(np.float32),
            times=cands.times.astype(np.float32),
            control=(accel, steer),
            timing={"total": t1 - t0},
            info={"leader": lead, "gap": gap, "leader_speed": v_lead},
        )
