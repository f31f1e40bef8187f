"""eval.scenes: the synthetic scenes are valid; the simulator's hold exactly the requested agents."""

from __future__ import annotations

from eval.scenes import env_scenes, synthetic_scenes
from stopnet.config import data_preset


def test_synthetic_scenes_valid():
    cfg = data_preset("small")
    scenes = synthetic_scenes(0, 2, 30, cfg)
    assert len(scenes) == 2 and all(s.num_agents == 30 for s in scenes)
    assert abs(scenes[0].agent_history[0, -1, :2]).max() < 1e-6  # ego at the origin


def test_env_scenes_hold_exactly_the_requested_agents():
    cfg = data_preset("small")
    for agents in (5, 60):
        (scene,) = env_scenes(3, 1, agents, cfg)
        assert scene.num_agents == agents and scene.current_valid.all()
        ego = scene.ego_index
        assert ego is not None and abs(scene.agent_history[ego, -1, :2]).max() < 1e-5  # scene frame, ego at origin
        assert scene.road_points.shape[0] > 0 and scene.meta.source == "sim"
