"""The ground-truth oracle: predicts exactly the scene's own future (an upper bound for planners).

It declares ``needs_future = True``, so the env and the closed-loop harness hand it scenes whose
``agent_future`` holds the truth (``env.scene_for(oracle)`` is ``env.oracle_scene()``); logged data
works too. Trajectories (K = 1, probability 1, standard deviation 0): ``agent_future`` where valid,
the constant-velocity extrapolation where not. Occupancy: ``stopnet.occupancy.future_occupancy``,
the ground-truth boxes (including agents not observed at t = 0), as float32.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from stopnet.config import DataConfig
from stopnet.occupancy import future_occupancy
from stopnet.prediction import Prediction, check_input_scene, register_predictor
from stopnet.predictors.constant_velocity import DEFAULT_PRESET, constant_velocity_positions, resolve_data_config
from stopnet.scene import Scene


@register_predictor("oracle")
@dataclass
class OraclePredictor:
    """Ground-truth future as the prediction (see the module docstring).

    Attributes:
        data_config: DataConfig or preset name (None: "small"); gives the occupancy grid and classes.
        needs_future: callers hand it scenes with the true future (``stopnet.prediction.needs_future``).
    """

    data_config: DataConfig | str | None = DEFAULT_PRESET
    name: ClassVar[str] = "oracle"
    needs_future: ClassVar[bool] = True

    def __post_init__(self) -> None:
        self.data_config = resolve_data_config(self.data_config)

    def predict_batch(self, scenes: list[Scene]) -> list[Prediction]:
        """``predict`` of each scene (the work is per agent: batching would save nothing)."""
        return [self.predict(s) for s in scenes]

    def predict(self, scene: Scene) -> Prediction:
        """Scene (scene frame, future filled) -> Prediction [A, 1, T, 2] + occupancy [C, T, H, W]."""
        check_input_scene(scene, self.name)
        t0 = time.perf_counter()
        fallback = constant_velocity_positions(scene)
        traj = np.where(scene.agent_future_valid[..., None], scene.agent_future[..., :2], fallback)[:, None]
        A, _, T, _ = traj.shape
        t1 = time.perf_counter()
        occ = future_occupancy(scene, self.data_config).astype(np.float32)
        t2 = time.perf_counter()
        return Prediction(
            occupancy=occ,
            trajectories=traj.astype(np.float32),
            probabilities=np.ones((A, 1), np.float32),
            stddevs=np.zeros((A, 1, T, 2), np.float32),
            timing={"trajectories": t1 - t0, "occupancy": t2 - t1, "total": t2 - t0},
        )
