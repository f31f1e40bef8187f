"""The constant-velocity baseline: every agent keeps its last observed velocity.

Trajectories (K = 1, probability 1): the position at future time t is the last observed position
plus the last observed velocity (the ``VX``, ``VY`` columns the loader filled, e.g. finite
differences of the last two positions) times the time elapsed since that observation. Waypoint
standard deviations grow linearly with the horizon, sigma(t) = ``stddev_growth_mps`` * t in both
x and y: a fixed heuristic (not fitted), so planners and the occupancy rendering have an
uncertainty to use. Occupancy: the extrapolated boxes rendered by
``stopnet.occupancy.trajectories_to_occupancy`` on the config's grid (heading along the motion).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from stopnet.config import DataConfig, data_preset
from stopnet.occupancy import trajectories_to_occupancy
from stopnet.prediction import Prediction, check_input_scene, register_predictor
from stopnet.scene import VX, VY, Scene, X, Y

DEFAULT_PRESET = "small"  # the data config of the rule-based predictors when none is given


def resolve_data_config(config: DataConfig | str | None) -> DataConfig:
    """A DataConfig, the preset of that name (ConfigError if unknown), or for None the "small" preset."""
    if config is None:
        return data_preset(DEFAULT_PRESET)
    return data_preset(config) if isinstance(config, str) else config


def constant_velocity_positions(scene: Scene) -> np.ndarray:
    """float32 [A, T, 2]: last observed position + last observed velocity x elapsed time.

    The elapsed time to future step t is ``meta.future_times[t]`` plus the age of the agent's
    last valid history step (0 when it is observed at t = 0). Agents never observed stay at
    their (meaningless) last row, i.e. the origin of a zero-filled history.
    """
    valid = scene.agent_history_valid
    H = scene.history_steps
    A = scene.num_agents
    last = np.where(valid.any(1), H - 1 - np.argmax(valid[:, ::-1], axis=1), H - 1)  # [A]
    state = scene.agent_history[np.arange(A), last].astype(np.float64)  # [A, 9]
    age = (H - 1 - last) * scene.meta.history_dt  # [A] seconds since the last observation
    elapsed = np.asarray(scene.meta.future_times, np.float64)[None, :] + age[:, None]  # [A, T]
    xy = state[:, None, [X, Y]] + state[:, None, [VX, VY]] * elapsed[..., None]  # [A, T, 2]
    return xy.astype(np.float32)


@register_predictor("constant_velocity")
@dataclass
class ConstantVelocityPredictor:
    """Constant-velocity trajectories and their rendered occupancy (see the module docstring).

    Attributes:
        data_config: DataConfig or preset name (None: "small"); gives the occupancy grid and classes.
        stddev_growth_mps: growth of the waypoint standard deviation with the horizon [m/s].
    """

    data_config: DataConfig | str | None = DEFAULT_PRESET
    stddev_growth_mps: float = 0.5  # [m/s]
    name: ClassVar[str] = "constant_velocity"

    def __post_init__(self) -> None:
        self.data_config = resolve_data_config(self.data_config)

    def predict_batch(self, scenes: list[Scene]) -> list[Prediction]:
        """``predict`` of each scene (the work is per agent: batching would save nothing)."""
        return [self.predict(s) for s in scenes]

    def predict(self, scene: Scene) -> Prediction:
        """Scene (scene frame) -> Prediction with occupancy [C, T, H, W] and trajectories [A, 1, T, 2]."""
        check_input_scene(scene, self.name)
        t0 = time.perf_counter()
        traj = constant_velocity_positions(scene)[:, None]  # [A, 1, T, 2]
        A, _, T, _ = traj.shape
        prob = np.ones((A, 1), np.float32)
        sigma = self.stddev_growth_mps * np.asarray(scene.meta.future_times, np.float32)  # [T]
        stddevs = np.broadcast_to(sigma[None, None, :, None], (A, 1, T, 2)).astype(np.float32)
        t1 = time.perf_counter()
        occ = trajectories_to_occupancy(scene, traj, prob, self.data_config)
        t2 = time.perf_counter()
        timing = {"trajectories": t1 - t0, "occupancy": t2 - t1, "total": t2 - t0}
        return Prediction(occupancy=occ, trajectories=traj, probabilities=prob, stddevs=stddevs, timing=timing)
