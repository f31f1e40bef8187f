"""StopNetCrowd-v0: API checkers, determinism, scenes, bad input, rendering."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import envs
import envs.crowd_env
from envs.crowd_env import ActionError
from envs.scene_builder import FOV_MARGIN_M
from stopnet.errors import ConfigError, PredictionError
from stopnet.prediction import Prediction, make_predictor
from stopnet.scene import X, Y
from stopnet.types import AgentType

MODES = [("kinematics", None), ("occupancy", None), ("predicted_occupancy", "constant_velocity")]


def make(**kw):
    kw.setdefault("agents", 30)
    return gym.make("StopNetCrowd-v0", **kw)


def test_registration_is_idempotent_and_module_prefix_works():
    envs.register_envs()
    envs.register_envs()
    assert "StopNetCrowd-v0" in gym.registry
    env = gym.make("envs:StopNetCrowd-v0", agents=5)
    assert env.unwrapped.world_config.agents == 5


@pytest.mark.parametrize("mode,predictor", MODES)
def test_gymnasium_and_sb3_checkers_pass_without_warnings(mode, predictor):
    # Default settings: the predictor's wall time is not in info unless timing_in_info=True.
    env = make(agents=8, observation=mode, predictor=predictor, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=False)
        sb3_check_env(env.unwrapped)
    # SB3's checker resets without a seed: on 1 layout in 300 only 7 of the 8 agents are there,
    # which is churn, not a full map (``SHORT_MIN_MISSING``), and must not warn either.
    assert [str(w.message) for w in caught] == []
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    if mode != "kinematics":
        assert obs.dtype == np.uint8 and obs.ndim == 3 and obs[-1].any()  # drivable area channel


def rollout(seed: int, steps: int = 8, mode: str = "kinematics"):
    env = make(observation=mode)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    a = env.unwrapped.control_to_action(1.0, 0.02)
    for _ in range(steps):
        obs, r, *_ = env.step(a)
        out.append(obs)
    return np.stack(out), env


def test_same_seed_same_episode_different_seed_differs():
    a, env_a = rollout(3)
    b, env_b = rollout(3)
    c, _ = rollout(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    sa, sb = env_a.unwrapped.current_scene(), env_b.unwrapped.current_scene()
    np.testing.assert_array_equal(sa.agent_history, sb.agent_history)


def test_scene_validates_is_ego_centred_and_within_fov():
    _, env = rollout(0, steps=12)
    u = env.unwrapped
    scene = u.current_scene()
    scene.validate()
    cfg = u.data_config
    assert scene.meta.frame == "scene" and scene.history_steps == cfg.history_steps
    assert scene.agent_history_valid.all(axis=1)[scene.agent_is_ego].all()
    ego = scene.agent_history[scene.ego_index, -1]
    np.testing.assert_allclose(ego[[X, Y]], 0.0, atol=1e-4)
    cur = scene.current_state[scene.current_valid]
    assert (np.abs(cur[:, [X, Y]]) <= cfg.fov_m / 2 + FOV_MARGIN_M).all()
    assert not scene.agent_future_valid.any()
    kinds = set(np.unique(scene.road_type).tolist())
    assert {0, 2, 3, 4, 5} <= kinds  # lane centres, edges, crosswalks, stop lines, sidewalks
    assert scene.light_points.shape[0] > 0
    oracle = u.oracle_scene()
    assert oracle.agent_future_valid.any() and oracle.num_agents == scene.num_agents
    # The ego continues at constant velocity in the oracle future.
    v = ego[5:7]
    np.testing.assert_allclose(oracle.agent_future[0, -1, :2], v * cfg.future_times[-1], atol=1e-3)
    route = u.ego_route()
    assert route.ndim == 2 and route.shape[1] == 2 and np.linalg.norm(route, axis=1).min() < 2.0


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(agents=-1),
        dict(agents=2.5),
        dict(simulation_frequency=0),
        dict(simulation_frequency=1000),
        dict(policy_frequency=3),
        dict(policy_frequency=50),
        dict(observation="lidar"),
        dict(pedestrian_share=1.5),
        dict(pedestrian_share=0.8, cyclist_share=0.5),
        dict(duration=-1),
        dict(observation="predicted_occupancy"),
        dict(predictor="no_such_predictor", observation="predicted_occupancy"),
        dict(render_size=(10, 10)),
        dict(data_config="no_such_preset"),
        dict(simulation_frequency=15),  # 0.1 s history is not a whole number of 1/15 s steps
        dict(map_grid=(1, 1)),  # no road between intersections for the ego's route (ValueError before)
        dict(map_grid=(3, 11)),
    ],
)
def test_bad_kwargs_raise_config_error(kwargs):
    with pytest.raises(ConfigError):
        make(**kwargs)


def test_bad_actions_raise_clear_errors():
    env = make()
    env.reset(seed=0)
    for bad in ([np.nan, 0.0], [0.0, 1.5], [0.0], [[0.0, 0.0]]):
        with pytest.raises(ActionError):
            env.unwrapped.step(np.array(bad, np.float32))
    a = env.unwrapped.control_to_action(2.5, -np.pi / 8)
    np.testing.assert_allclose(a, [0.5, -0.5], atol=1e-6)


class NaNPredictor:
    name = "nan_predictor"

    def predict(self, scene):
        return Prediction(np.full((2, 10, 100, 100), np.nan, np.float32), None, None, None)


def test_predictor_returning_nan_is_caught_by_name():
    env = make(observation="predicted_occupancy", predictor=NaNPredictor())
    with pytest.raises(PredictionError, match="nan_predictor"):
        env.reset(seed=0)


def test_collision_with_a_pedestrian_is_reported():
    env = make(agents=10, pedestrian_share=1.0, cyclist_share=0.0)
    env.reset(seed=0)
    u = env.unwrapped
    w = u.background
    k = int(np.flatnonzero(w.alive)[0])
    ahead = u.ego.position + 3.0 * np.array([np.cos(u.ego.heading), np.sin(u.ego.heading)])
    w.pos[k] = ahead
    w.vel[k] = 0.0
    w.waiting[k] = True  # stands still
    hit = None
    for _ in range(10):
        _, r, terminated, _, info = env.step(u.control_to_action(3.0, 0.0))
        if terminated:
            hit = info
            break
    assert hit is not None and hit["collision"]
    assert hit["collision_with"] == {"class": "pedestrian", "id": int(w.aid[k])}
    assert hit["rewards"]["collision"] < 0


def test_render_shows_agents_lights_and_overlay():
    env = make(agents=120, observation="predicted_occupancy", predictor="constant_velocity", render_mode="rgb_array")
    env.reset(seed=2)
    for _ in range(3):
        env.step(env.unwrapped.control_to_action(1.0, 0.0))
    frame = env.render()
    assert frame.shape == (600, 600, 3) and frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3)[::7]}
    assert frame.std() > 10  # not a blank/black frame
    assert (70, 130, 230) in colours  # a background vehicle
    kinds = env.unwrapped.current_scene().agent_type
    if (kinds == AgentType.PEDESTRIAN).any():
        assert any(c[0] == 255 and 120 < c[1] < 160 and c[2] == 0 for c in {tuple(c) for c in frame.reshape(-1, 3)})
    assert env.unwrapped._overlay is not None


def test_kinematics_features_on_a_hand_built_snapshot():
    from envs.observations import kinematics
    from stopnet.config import data_preset

    cfg = data_preset("small")  # 80 m FOV
    ids = np.array([7, 0, 9, 11])
    kinds = np.array([AgentType.PEDESTRIAN, AgentType.VEHICLE, AgentType.CYCLIST, AgentType.VEHICLE], np.int8)
    st = np.zeros((4, 9), np.float32)
    st[:, 3:5] = (4.0, 2.0)
    st[1, :3] = (10.0, 5.0, np.pi / 2)  # the ego, facing +y
    st[1, 5:7] = (0.0, 6.0)
    st[0, :3] = (10.0, 15.0, np.pi / 2)  # 10 m ahead
    st[2, :3] = (4.0, 5.0, 0.0)  # 6 m to the left (west of a north-facing ego)
    st[3, :3] = (10.0, 200.0, 0.0)  # outside the FOV
    obs = kinematics(ids, kinds, st, 0, cfg, 3).reshape(4, 11)
    np.testing.assert_allclose(obs[0, :7], [1, 0, 0, 6 / 30, 0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(obs[1, :3], [1, 0, 6 / 40], atol=1e-6)  # nearest first: the cyclist
    assert obs[1, 10] == 1 and obs[1, 9] == 0
    np.testing.assert_allclose(obs[2, :3], [1, 10 / 40, 0], atol=1e-6)
    assert obs[2, 9] == 1
    np.testing.assert_array_equal(obs[3], 0)  # padding: the far agent is not seen


def test_occupancy_observation_marks_the_ego_and_the_road():
    env = make(agents=10, observation="occupancy")
    obs, _ = env.reset(seed=0)
    S = env.unwrapped.data_config.occupancy_size
    c = S // 2
    assert obs[0, c - 1 : c + 1, c - 1 : c + 1].min() == 255  # the ego is a vehicle at the centre
    assert obs[-1, c, c] == 255  # on the drivable area
    assert obs[-1].mean() < 200  # blocks are not drivable


def test_occupancy_channels_name_every_channel_in_order():
    from envs.observations import observation_space, occupancy_channels
    from stopnet.config import DataConfig

    cfg = DataConfig(fov_m=40.0, num_pillars=10, occupancy_size=20, future_times=(0.5, 1.0))
    names = occupancy_channels("predicted_occupancy", cfg)
    assert names == [
        "predicted/vehicle/t=0.5s",
        "predicted/vehicle/t=1.0s",
        "predicted/pedestrian/t=0.5s",
        "predicted/pedestrian/t=1.0s",
        "current/vehicle",
        "current/pedestrian",
        "drivable",
    ]
    assert len(names) == observation_space("predicted_occupancy", cfg, 0).shape[0]
    assert occupancy_channels("occupancy", cfg) == names[4:]
    with pytest.raises(ConfigError, match="no image channels"):
        occupancy_channels("kinematics", cfg)


def test_non_reactive_crowd_ignores_the_ego():
    """A braking ego: the reactive crowd brakes/steps around it, the non-reactive one does not."""

    def run(reaction: str) -> tuple[np.ndarray, bool]:  # (agent positions at the end, ego hit)
        env = make(agents=120, crowd_reaction=reaction, map_grid=(2, 2))
        env.reset(seed=4)
        u = env.unwrapped
        hit = False
        for _ in range(40):
            _, _, term, trunc, info = env.step(u.control_to_action(-5.0, 0.0))
            hit |= bool(info["collision"])
            if term or trunc:
                break
        return u.background.snapshot().states[:, :2].copy(), hit

    xy_r, hit_r = run("all")
    xy_n, _ = run("none")
    assert not hit_r
    assert xy_r.shape != xy_n.shape or not np.allclose(xy_r, xy_n)


def background_members() -> set[str]:
    """The names ``envs.background.Background`` asks of an implementation."""
    from envs.background import Background

    return {n for n in vars(Background) if not n.startswith("_")} | set(Background.__annotations__)


def test_the_crowd_implements_the_background_protocol():
    env = make(agents=10)
    env.reset(seed=0)
    bg = env.unwrapped.background
    missing = sorted(n for n in background_members() if not hasattr(bg, n))
    assert missing == []
    assert bg.source == "sim" and bg.map is not None and not bg.done
    twin = bg.clone()
    twin.step(0.1, None, spawn=False)
    assert twin.time > bg.time and twin.map is bg.map  # an independent copy sharing the map


class ShortEnv(envs.crowd_env.StopNetCrowdEnv):
    """A scenario variant made by overriding step hooks only (as highway-env envs do)."""

    def _rewards(self, accel: float, steer: float) -> dict[str, float]:
        return {**super()._rewards(accel, steer), "alive": 0.5}

    def _is_truncated(self) -> bool:
        return self.steps >= 2  # policy steps so far, this one included


def test_step_is_made_of_overridable_hooks():
    env = ShortEnv(agents=10)
    _, info = env.reset(seed=0)
    assert "off_route" not in info and set(info["rewards"]) == {"progress", "collision", "comfort", "off_route"}
    a = env.control_to_action(1.0, 0.0)
    _, r, terminated, truncated, info = env.step(a)
    assert not truncated and info["rewards"]["alive"] == 0.5
    assert r == pytest.approx(sum(info["rewards"].values()))
    assert "off_route" in info
    _, _, _, truncated, _ = env.step(a)
    assert truncated


def test_scene_for_hands_the_oracle_the_future_and_others_the_present():
    env = make(agents=30, observation="predicted_occupancy", predictor="oracle", timing_in_info=False)
    env.reset(seed=1)
    u = env.unwrapped
    assert u.scene_for(u.predictor).agent_future_valid.any()
    cv = make_predictor("constant_velocity", data_config=u.data_config)
    now = u.current_scene()
    assert u.scene_for(cv, now) is now
    assert not u.scene_for(cv).agent_future_valid.any()
