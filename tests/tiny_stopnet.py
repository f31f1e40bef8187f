"""A tiny StopNet config, hand-built scene-frame scenes and sim datasets, and a timed-forward check, shared
by the tests of the networks, checkpoints, training and the predictor (``from tiny_stopnet import ...``;
pytest puts tests/ on sys.path)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from stopnet.batch import SceneBatch
from stopnet.config import DataConfig
from stopnet.model.config import ModelConfig
from stopnet.scene import Scene, SceneMeta, empty_map
from stopnet.scene_io import save_scenes
from stopnet.types import AgentType, RoadType

TINY_DATA = DataConfig(
    fov_m=40.0, num_pillars=10, occupancy_size=20, history_steps=3, history_dt=0.2, future_times=(0.5, 1.0, 1.5)
)


def tiny_config(**changes) -> ModelConfig:
    """A very small StopNet for fast tests."""
    cfg = ModelConfig(
        data=TINY_DATA,
        points_per_side=2,
        pillar_channels=8,
        backbone_channels=(8, 12),
        backbone_blocks=(1, 1),
        backbone_strides=(1, 2),
        decoder_channels=8,
        occupancy_hidden=8,
        patch_size=5,
        patch_spacing_m=1.0,
        traj_hidden=16,
        num_anchors=4,
    )
    return cfg.replace(**changes)


def make_scene(
    seed: int, num_agents: int = 6, cfg: DataConfig = TINY_DATA, num_road: int = 12, num_lights: int = 2
) -> Scene:
    """Ego at the origin heading +x plus agents moving at constant velocity (with a ground-truth future)."""
    rng = np.random.default_rng(seed)
    H, T = cfg.history_steps, cfg.future_steps
    A = num_agents
    half = cfg.fov_m / 2 * 0.7
    pos0 = rng.uniform(-half, half, (A, 2))
    pos0[0] = 0.0
    heading = rng.uniform(-np.pi, np.pi, A)
    heading[0] = 0.0
    speed = rng.uniform(0.5, 6.0, A)
    vel = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[:, None]
    types = rng.choice([AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST], A).astype(np.int8)
    types[0] = AgentType.VEHICLE
    length = np.where(types == AgentType.PEDESTRIAN, 0.6, 4.5)
    width = np.where(types == AgentType.PEDESTRIAN, 0.6, 1.9)
    t_hist = np.asarray(cfg.history_times)
    t_fut = np.asarray(cfg.future_times)
    hist = np.zeros((A, H, 9), np.float32)
    hist[..., :2] = pos0[:, None] + vel[:, None] * t_hist[None, :, None]
    hist[..., 2] = heading[:, None]
    hist[..., 3] = length[:, None]
    hist[..., 4] = width[:, None]
    hist[..., 5:7] = vel[:, None]
    fut = np.zeros((A, T, 3), np.float32)
    fut[..., :2] = pos0[:, None] + vel[:, None] * t_fut[None, :, None]
    fut[..., 2] = heading[:, None]
    hist_valid = np.ones((A, H), bool)
    hist_valid[A - 1, 0] = False  # one agent not seen at the first step
    fut_valid = np.ones((A, T), bool)
    m = empty_map(H)
    m["road_points"] = rng.uniform(-half, half, (num_road, 2)).astype(np.float32)
    m["road_type"] = rng.integers(0, len(RoadType), num_road).astype(np.int8)
    m["road_polyline_id"] = np.arange(num_road, dtype=np.int32) // 4
    m["light_points"] = np.repeat(rng.uniform(-half, half, (num_lights, 1, 2)), H, 1).astype(np.float32)
    m["light_state"] = rng.integers(0, 4, (num_lights, H)).astype(np.int8)
    m["light_valid"] = np.ones((num_lights, H), bool)
    scene = Scene(
        agent_history=hist,
        agent_history_valid=hist_valid,
        agent_future=fut,
        agent_future_valid=fut_valid,
        agent_type=types,
        agent_is_ego=np.arange(A) == 0,
        agent_id=np.arange(A, dtype=np.int64) + 100,
        **m,
        meta=SceneMeta(
            scene_id=f"test-{seed}",
            source="test",
            history_dt=cfg.history_dt,
            future_times=cfg.future_times,
            frame="scene",
        ),
    )
    return scene.validate()


def write_sim_dir(directory: Path, num_scenes: int, cfg: DataConfig = TINY_DATA, seed: int = 0) -> Path:
    """A sim-style dataset (manifest.json + one shard) of hand-built scenes."""
    directory.mkdir(parents=True, exist_ok=True)
    scenes = [make_scene(seed * 1000 + i, num_agents=4 + i % 5, cfg=cfg) for i in range(num_scenes)]
    save_scenes(directory / "shard-00000.npz", scenes)
    manifest = {
        "config": {},
        "data_config": cfg.to_dict(),
        "shards": [{"file": "shard-00000.npz", "scenes": num_scenes, "seed": seed}],
        "generator": "tests",
    }
    (directory / "manifest.json").write_text(json.dumps(manifest))
    return directory


def timed_forward(model: torch.nn.Module, batch: SceneBatch) -> dict[str, float]:
    """The timing dict of ``model(batch, timing=...)`` [s], after checking its output equals ``model(batch)``'s bit for bit."""
    timing: dict[str, float] = {}
    with torch.no_grad():
        timed, plain = model(batch, timing=timing), model(batch)
    for f in dataclasses.fields(plain):
        a, b = getattr(timed, f.name), getattr(plain, f.name)
        assert (a is None and b is None) or torch.equal(a, b), f.name
    assert all(v >= 0 for v in timing.values())
    return timing
