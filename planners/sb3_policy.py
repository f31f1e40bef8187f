"""Trained SB3 policies behind the harness's "anything with predict(obs)" interface.

``python -m eval.train_sb3 ... --out DIR`` writes DIR/model.zip and DIR/config.json (the
algorithm, observation, predictor and data config it was trained with). ``SB3Policy.load(DIR)``
restores it; ``predict(obs)`` returns the env action (deterministic by default). The closed-loop
harness takes it as ``--planner sb3:DIR``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from stopnet.config import DataConfig
from stopnet.errors import CheckpointError


@runtime_checkable
class ObservationPolicy(Protocol):
    """Anything that maps an env observation to an action (SB3 models, wrapped planners)."""

    def predict(self, observation: np.ndarray) -> np.ndarray: ...


def algorithms() -> dict[str, Any]:
    """SB3 algorithm classes by CLI name."""
    from stable_baselines3 import A2C, PPO, SAC, TD3

    return {"ppo": PPO, "a2c": A2C, "sac": SAC, "td3": TD3}


class SB3Policy:
    """A trained SB3 model plus the config it was trained with."""

    name = "sb3"

    def __init__(self, model: Any, config: dict) -> None:
        self.model = model
        self.config = config

    @property
    def data_config(self) -> DataConfig:
        return DataConfig.from_dict(self.config["data_config"])

    @property
    def predictor(self) -> str:
        return self.config["predictor"]

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> SB3Policy:
        """Load DIR (holding model.zip + config.json) or DIR/model.zip; CheckpointError if missing or foreign."""
        p = Path(path)
        run = p if p.is_dir() else p.parent
        model_file, config_file = run / "model.zip", run / "config.json"
        if not model_file.is_file() or not config_file.is_file():
            raise CheckpointError(
                f"SB3 policy {path}: needs {model_file} and {config_file}; train one with "
                "python -m eval.train_sb3 --algo ppo --agents 100 --timesteps N --out DIR"
            )
        try:
            config = json.loads(config_file.read_text())
            algo = algorithms()[config["algo"]]
        except (json.JSONDecodeError, KeyError) as e:
            raise CheckpointError(f"SB3 policy {path}: {config_file} is not a train_sb3 config ({e})") from e
        return cls(algo.load(model_file, device=device), config)

    def predict(self, observation: np.ndarray, deterministic: bool = True) -> np.ndarray:
        action, _ = self.model.predict(observation, deterministic=deterministic)
        return np.asarray(action, np.float32)
