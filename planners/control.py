"""Track a planned trajectory: speed P-control for acceleration, pure pursuit for steering.

The vehicle model is highway-env's kinematic bicycle with the reference point at the centre of
a vehicle of wheelbase L (lr = lf = L / 2): slip angle beta = atan(tan(delta) / 2), yaw rate
v sin(beta) / (L / 2), so the centre moves on an arc of curvature 2 sin(beta) / L.
``steer_for_curvature`` inverts that exactly; ``bicycle_step`` is the forward model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planners.base import EgoState


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and limits of the tracking controller.

    Attributes:
        wheelbase: ego wheelbase [m]; None uses the ego's length (highway-env's bicycle).
        speed_time: the plan's speed at this time ahead is the speed target [s]; the P gain is 1 / speed_time.
        lookahead_min: shortest pure-pursuit look-ahead distance [m].
        lookahead_time: look-ahead distance per unit speed [s].
        max_accel: acceleration limit [m/s^2].
        max_brake: deceleration limit [m/s^2] (positive).
        max_steer: steering limit [rad].
    """

    wheelbase: float | None = None  # [m]
    speed_time: float = 0.3  # [s]
    lookahead_min: float = 4.0  # [m]
    lookahead_time: float = 0.8  # [s]
    max_accel: float = 3.0  # [m/s^2]
    max_brake: float = 5.0  # [m/s^2]
    max_steer: float = np.pi / 4  # [rad]


def steer_for_curvature(curvature: np.ndarray | float, wheelbase: float, max_steer: float = np.pi / 4) -> np.ndarray:
    """Steering angle [rad] that makes the centre follow an arc of ``curvature`` [1/m]."""
    sin_beta = np.clip(0.5 * np.asarray(curvature, np.float64) * wheelbase, -1.0, 1.0)
    delta = np.arctan(2.0 * np.tan(np.arcsin(sin_beta)))
    return np.clip(delta, -max_steer, max_steer)


def bicycle_step(state: np.ndarray, accel: float, steer: float, dt: float, wheelbase: float) -> np.ndarray:
    """One explicit-Euler step of highway-env's bicycle: state [4] (x, y, heading, speed) -> [4]."""
    x, y, h, v = (float(a) for a in state)
    beta = np.arctan(0.5 * np.tan(steer))
    return np.array(
        [
            x + v * np.cos(h + beta) * dt,
            y + v * np.sin(h + beta) * dt,
            h + v * np.sin(beta) / (wheelbase / 2) * dt,
            v + accel * dt,
        ]
    )


class TrackingController:
    """Turns (trajectory, speeds, times) into (acceleration, steering) for the ego now."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()

    def control(
        self, state: EgoState, trajectory: np.ndarray, speeds: np.ndarray, times: np.ndarray
    ) -> tuple[float, float]:
        """Physical controls tracking a plan.

        Args:
            state: the ego now (same frame as the trajectory).
            trajectory: [N, 3] x, y, heading at ``times``.
            speeds: [N] planned speeds [m/s].
            times: [N] [s] after now, increasing.

        Returns:
            (acceleration [m/s^2], steering angle [rad]), within the config's limits.
        """
        cfg = self.config
        v_ref = float(
            np.interp(cfg.speed_time, np.concatenate([[0.0], times]), np.concatenate([[state.speed], speeds]))
        )
        accel = float(np.clip((v_ref - state.speed) / cfg.speed_time, -cfg.max_brake, cfg.max_accel))

        # Pure pursuit towards the first plan point at least one look-ahead away.
        c, s = np.cos(state.heading), np.sin(state.heading)
        rel = trajectory[:, :2] - state.xy
        local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)  # ego frame [N, 2]
        dist = np.linalg.norm(local, axis=1)
        ahead = local[:, 0] > 0.0
        lookahead = max(cfg.lookahead_min, cfg.lookahead_time * max(state.speed, 0.0))
        far = np.flatnonzero(ahead & (dist >= lookahead))
        if far.size:
            target = local[far[0]]
        elif (ahead & (dist > 0.5)).any():
            target = local[np.flatnonzero(ahead & (dist > 0.5))[-1]]
        else:  # standing (or nothing ahead): keep the wheels straight
            return accel, 0.0
        ld2 = float(target @ target)
        curvature = 2.0 * target[1] / ld2  # 2 sin(alpha) / Ld
        wheelbase = state.length if cfg.wheelbase is None else cfg.wheelbase
        steer = float(steer_for_curvature(curvature, wheelbase, cfg.max_steer))
        return accel, steer
