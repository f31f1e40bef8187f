"""Shared fixtures: hand-built scenes and the path of the shared real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stopnet.paths import shared_data_dir
from stopnet.scene import Scene, SceneMeta, empty_map
from stopnet.types import AgentType

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = shared_data_dir()


def make_scene(
    positions: np.ndarray,
    headings: np.ndarray | None = None,
    types: np.ndarray | None = None,
    velocities: np.ndarray | None = None,
    history_steps: int = 3,
    future_times: tuple[float, ...] = (1.0, 2.0),
    extent: tuple[float, float] = (4.0, 2.0),
    has_ego: bool = True,
) -> Scene:
    """A scene of A agents moving at constant velocity; positions [A, 2] at t = 0 (agent 0 is the ego)."""
    positions = np.asarray(positions, np.float32).reshape(-1, 2)
    A, H, T, dt = positions.shape[0], history_steps, len(future_times), 0.1
    headings = np.zeros(A, np.float32) if headings is None else np.asarray(headings, np.float32)
    types = np.full(A, AgentType.VEHICLE, np.int8) if types is None else np.asarray(types, np.int8)
    vel = np.zeros((A, 2), np.float32) if velocities is None else np.asarray(velocities, np.float32)
    t_hist = (np.arange(H) - (H - 1)) * dt
    hist = np.zeros((A, H, 9), np.float32)
    hist[..., 0:2] = positions[:, None] + vel[:, None] * t_hist[None, :, None]
    hist[..., 2] = headings[:, None]
    hist[..., 3], hist[..., 4] = extent
    hist[..., 5:7] = vel[:, None]
    fut = np.zeros((A, T, 3), np.float32)
    fut[..., :2] = positions[:, None] + vel[:, None] * np.asarray(future_times)[None, :, None]
    fut[..., 2] = headings[:, None]
    ego = np.zeros(A, bool)
    if has_ego:
        ego[0] = True
    return Scene(
        agent_history=hist,
        agent_history_valid=np.ones((A, H), bool),
        agent_future=fut,
        agent_future_valid=np.ones((A, T), bool),
        agent_type=types,
        agent_is_ego=ego,
        agent_id=np.arange(A, dtype=np.int64) + 100,
        **empty_map(H),
        meta=SceneMeta("test", "handmade", dt, tuple(future_times), frame="scene", has_ego=has_ego),
    )


@pytest.fixture
def scene_factory():
    return make_scene


@pytest.fixture
def crossing_scene():
    """Factory of a three-agent constant-velocity scene: the ego driving +x at 2 m/s, a vehicle
    heading -y, a pedestrian walking diagonally; ``crossing_scene(future_times)``."""

    def build(future_times: tuple[float, ...] = (1.0, 2.0)) -> Scene:
        return make_scene(
            positions=[[0.0, 0.0], [5.0, 3.0], [-6.0, -2.0]],
            velocities=[[2.0, 0.0], [0.0, -1.5], [1.0, 1.0]],
            headings=[0.0, -np.pi / 2, np.pi / 4],
            types=[AgentType.VEHICLE, AgentType.VEHICLE, AgentType.PEDESTRIAN],
            future_times=future_times,
        )

    return build


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA} not present (set STOPNET_SHARED_DATA)")
    return SHARED_DATA
