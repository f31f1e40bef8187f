"""Shared fixtures: hand-built scenes, random scenes with a map, and the path of the shared real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stopnet.config import DataConfig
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


def random_scene(num_agents: int, cfg: DataConfig, seed: int = 0, num_polylines: int = 6, num_lights: int = 2) -> Scene:
    """A scene-frame scene: agents scattered over the FOV moving straight, polylines and lights."""
    rng = np.random.default_rng(seed)
    A, H, T = num_agents, cfg.history_steps, cfg.future_steps
    half = cfg.fov_m / 2 * 0.8
    pos = rng.uniform(-half, half, (A, 2)).astype(np.float32)
    pos[0] = 0.0
    heading = rng.uniform(-np.pi, np.pi, A).astype(np.float32)
    heading[0] = 0.0
    speed = rng.uniform(0, 8, A).astype(np.float32)
    types = rng.choice([AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST], A).astype(np.int8)
    types[0] = AgentType.VEHICLE
    vel = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[:, None]
    t_hist = (np.arange(H) - (H - 1)) * cfg.history_dt
    hist = np.zeros((A, H, 9), np.float32)
    hist[..., :2] = pos[:, None] + vel[:, None] * t_hist[None, :, None]
    hist[..., 2] = heading[:, None]
    hist[..., 3] = np.where(types == AgentType.PEDESTRIAN, 0.6, 4.5)[:, None]
    hist[..., 4] = np.where(types == AgentType.PEDESTRIAN, 0.6, 2.0)[:, None]
    hist[..., 5:7] = vel[:, None]
    hvalid = np.ones((A, H), bool)
    hvalid[1:, :2] = rng.random((A - 1, 2)) > 0.3  # some agents appear late
    fut = np.zeros((A, T, 3), np.float32)
    fut[..., :2] = pos[:, None] + vel[:, None] * np.asarray(cfg.future_times)[None, :, None]
    fut[..., 2] = heading[:, None]
    pts, ids, rtypes = [], [], []
    for p in range(num_polylines):
        n = int(rng.integers(5, 40))
        start = rng.uniform(-half, half, 2)
        d = rng.normal(size=2)
        d /= np.linalg.norm(d)
        pts.append(start + np.arange(n)[:, None] * 2.0 * d)
        ids.append(np.full(n, p))
        rtypes.append(np.full(n, p % 5))
    L = num_lights
    ego = np.zeros(A, bool)
    ego[0] = True
    return Scene(
        agent_history=np.where(hvalid[..., None], hist, 0).astype(np.float32),
        agent_history_valid=hvalid,
        agent_future=fut,
        agent_future_valid=np.ones((A, T), bool),
        agent_type=types,
        agent_is_ego=ego,
        agent_id=np.arange(A, dtype=np.int64),
        road_points=np.concatenate(pts).astype(np.float32),
        road_type=np.concatenate(rtypes).astype(np.int8),
        road_polyline_id=np.concatenate(ids).astype(np.int32),
        light_points=np.repeat(rng.uniform(-half, half, (L, 1, 2)), H, 1).astype(np.float32),
        light_state=rng.integers(0, 4, (L, H)).astype(np.int8),
        light_valid=np.ones((L, H), bool),
        meta=SceneMeta(f"rand{seed}", "test", cfg.history_dt, cfg.future_times, frame="scene"),
    ).validate()


@pytest.fixture
def scene_maker():
    """``random_scene``: random scenes with a map (baselines, fast path)."""
    return random_scene
