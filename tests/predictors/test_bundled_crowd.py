"""Properties of the bundled ``crowd`` model that the closed loop depends on (a trained model, not a tiny one)."""

from __future__ import annotations

import numpy as np
import pytest

from envs.sim_dataset import generate_scenes
from stopnet.prediction import make_predictor
from stopnet.scene import VX, Scene, X


@pytest.fixture(scope="module")
def crowd():
    predictor = make_predictor("stopnet", model="crowd")
    return predictor, generate_scenes(7, 1, 30, predictor.data_config)[0]


def lone_ego(scene: Scene, speed: float, world: str) -> Scene:
    """Only the ego of ``scene``, driving +x at ``speed`` [m/s] over its history, its lane centre
    line through the origin; ``world``: "lane" keeps the map, "moved" moves it 0.8 m to the side,
    "turned" turns it 2 degrees about the ego, "no map" drops road and lights."""
    lone = scene.select_agents(scene.agent_is_ego)
    hist = lone.agent_history.copy()
    H = scene.history_steps
    hist[0, :, :3] = 0.0
    hist[0, :, X] = speed * scene.meta.history_dt * (np.arange(H) - (H - 1))
    hist[0, :, VX] = speed
    hist[0, :, VX + 1 :] = 0.0
    lone = lone.replace(agent_history=hist, agent_history_valid=np.ones_like(lone.agent_history_valid))
    if world == "no map":
        return lone.replace(
            road_points=lone.road_points[:0],
            road_type=lone.road_type[:0],
            road_polyline_id=lone.road_polyline_id[:0],
            light_points=lone.light_points[:0],
            light_state=lone.light_state[:0],
            light_valid=lone.light_valid[:0],
        )
    a = np.deg2rad(2.0) if world == "turned" else 0.0
    rot = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]], np.float32)  # row vectors: p @ rot
    shift = np.float32([0.0, 0.8 if world == "moved" else 0.0])
    return lone.replace(road_points=lone.road_points @ rot + shift, light_points=lone.light_points @ rot + shift)


@pytest.mark.parametrize("world", ["lane", "moved", "turned", "no map"])
@pytest.mark.parametrize("speed", [0.0, 2.0, 8.0])
def test_a_lone_ego_predicts_no_vehicle_on_its_own_path(crowd, speed, world):
    """The output grids leave the ego out; a model that still puts it there makes the occupancy
    planner stop for itself. The mix run's model did (docs/training.md, "The ego's own path"):
    p ~ 1.0 on the cells ahead of a lone ego with the map moved 0.8 m or turned, or without a map,
    and the ego waited at green lights."""
    predictor, scene = crowd
    cfg = predictor.data_config
    occ = predictor.predict(lone_ego(scene, speed, world)).occupancy[0]  # vehicle class [T, H, W]
    g = cfg.occupancy_grid
    x = g.axis_center(np.arange(g.size))
    ahead = ((x > -2.5) & (x < 2.5 + speed * cfg.future_times[-1] + 5.0))[None, :] & (np.abs(x) < 1.0)[:, None]
    assert occ[:, ahead].max() < 0.3, np.round(occ[:, ahead].max(1), 2)
