"""What every planner returns (``Plan``) and the interface it implements (``Planner``).

A planner turns the Scene it sees now (scene frame: the ego at the origin heading +x), a
Prediction from any Predictor (or None) and the ego's route polyline into a short ego trajectory
and the physical control that starts executing it. Planners never see the simulator: the same
planner runs on logged scenes.

Dimension letters: N plan steps, P route points.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from stopnet.errors import SceneError
from stopnet.prediction import Prediction
from stopnet.scene import AX, AY, HEADING, LENGTH, VX, VY, WIDTH, Scene, X, Y


@dataclass(frozen=True, eq=False)
class Plan:
    """A planner's decision for one step.

    Attributes:
        trajectory: float32 [N, 3] x, y [m], heading [rad] of the ego in the scene frame at ``times``.
        speeds: float32 [N] ego speed [m/s] at ``times``.
        times: float32 [N] [s] after now (the planner's dt, dt .. N * dt).
        control: (acceleration [m/s^2], steering angle [rad]) to apply now.
        cost: cost terms of the chosen trajectory by name (plus "total"); empty for rule-based planners.
        timing: wall time per stage [s], at least "total".
        info: small extras for logs (chosen candidate index, number of feasible candidates, ...).
        candidates: float32 [M, N, 3] x, y, heading of every candidate the planner scored (the
            chosen one is ``info["candidate"]``), for recordings; None for planners that sample none.
    """

    trajectory: np.ndarray
    speeds: np.ndarray
    times: np.ndarray
    control: tuple[float, float]
    cost: dict[str, float] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    candidates: np.ndarray | None = None


@runtime_checkable
class Planner(Protocol):
    """Anything that turns (Scene, Prediction, route) into a Plan."""

    name: str

    def plan(self, scene: Scene, prediction: Prediction | None, route: np.ndarray | None) -> Plan: ...


@dataclass(frozen=True)
class EgoState:
    """The ego at t = 0 in the scene frame (read from the Scene's ego row).

    Attributes:
        xy: float64 [2] centre [m] (0, 0 in the scene frame).
        heading: [rad] (0 in the scene frame).
        speed: [m/s] (signed along the heading).
        accel: [m/s^2] along the heading.
        length, width: box extent [m].
    """

    xy: np.ndarray
    heading: float
    speed: float
    accel: float
    length: float
    width: float


def ego_state(scene: Scene) -> EgoState:
    """The ego's current state; SceneError if the scene has no observed ego."""
    ego = scene.ego_index
    if ego is None or not scene.current_valid[ego]:
        raise SceneError(f"scene {scene.meta.scene_id!r}: a planner needs an observed ego at t = 0")
    s = scene.agent_history[ego, -1].astype(np.float64)
    c, sn = np.cos(s[HEADING]), np.sin(s[HEADING])
    return EgoState(
        xy=s[[X, Y]].copy(),
        heading=float(s[HEADING]),
        speed=float(s[VX] * c + s[VY] * sn),
        accel=float(s[AX] * c + s[AY] * sn),
        length=float(s[LENGTH]),
        width=float(s[WIDTH]),
    )


def default_route(state: EgoState, length_m: float = 200.0) -> np.ndarray:
    """float64 [2, 2]: a straight route from the ego along its heading (used when route is None)."""
    d = np.array([np.cos(state.heading), np.sin(state.heading)])
    return np.stack([state.xy - 5.0 * d, state.xy + length_m * d])
