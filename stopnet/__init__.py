"""StopNet: whole-scene sparse trajectory and occupancy prediction (Kim, Mahjourian et al.)."""

from stopnet.config import DATA_PRESETS, DataConfig, data_preset
from stopnet.errors import (
    CheckpointError,
    ConfigError,
    DataFormatError,
    PredictionError,
    SceneError,
    StopNetError,
)
from stopnet.grid import Grid
from stopnet.prediction import Prediction, Predictor, make_predictor, register_predictor
from stopnet.scene import Scene, SceneMeta, to_scene_frame, transform_scene
from stopnet.types import AgentType, LightState, RoadType

__all__ = [
    "AgentType",
    "CheckpointError",
    "ConfigError",
    "DATA_PRESETS",
    "DataConfig",
    "DataFormatError",
    "Grid",
    "LightState",
    "Prediction",
    "PredictionError",
    "Predictor",
    "RoadType",
    "Scene",
    "SceneError",
    "SceneMeta",
    "StopNetError",
    "data_preset",
    "make_predictor",
    "register_predictor",
    "to_scene_frame",
    "transform_scene",
]
