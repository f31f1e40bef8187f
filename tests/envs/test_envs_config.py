"""StopNetCrowd-v0 the highway-env way: config dicts, configure(), default_config(); the agent count; videos."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers StopNetCrowd-v0)
from envs.crowd_env import REWARD_WEIGHTS, StopNetCrowdEnv
from envs.urban_map import auto_grid
from stopnet.errors import ConfigError


def test_default_config_lists_every_option_with_its_default():
    cfg = StopNetCrowdEnv.default_config()
    assert cfg["agents"] == 200 and cfg["observation"] == "kinematics" and cfg["policy_frequency"] == 5
    assert cfg["reward_weights"] == REWARD_WEIGHTS and cfg["timing_in_info"] is False
    cfg["reward_weights"]["collision"] = 0.0  # a fresh dict every call
    assert StopNetCrowdEnv.default_config()["reward_weights"] == REWARD_WEIGHTS
    env = gym.make("StopNetCrowd-v0", agents=5)
    assert set(env.unwrapped.config) == set(cfg)


def test_config_dict_and_keywords_are_the_same_options():
    a = gym.make("StopNetCrowd-v0", config={"agents": 7, "goal_distance": 50.0})
    b = gym.make("StopNetCrowd-v0", agents=7, goal_distance=50.0)
    for env in (a, b):
        u = env.unwrapped
        assert u.world_config.agents == 7 and u.goal_distance == 50.0 and u.config["agents"] == 7
    oa, ia = a.reset(seed=2)
    ob, ib = b.reset(seed=2)
    np.testing.assert_array_equal(oa, ob)
    assert ia == ib


@pytest.mark.parametrize(
    "make",
    [
        lambda: gym.make("StopNetCrowd-v0", config={"agentss": 5}),
        lambda: gym.make("StopNetCrowd-v0", agentss=5),
        lambda: gym.make("StopNetCrowd-v0", agents=5).unwrapped.configure({"agentss": 5}),
    ],
)
def test_an_unknown_option_is_an_error_naming_it(make):
    with pytest.raises(ConfigError, match=r"unknown config key\(s\) \['agentss'\]"):
        make()


def test_an_option_given_twice_or_a_bad_value_is_an_error():
    with pytest.raises(ConfigError, match=r"\['agents'\] given both"):
        gym.make("StopNetCrowd-v0", config={"agents": 5}, agents=6)
    env = gym.make("StopNetCrowd-v0", agents=5)
    with pytest.raises(ConfigError, match="duration"):
        env.unwrapped.configure({"duration": -1.0})  # at configure, not at the next reset
    assert env.unwrapped.config["duration"] == 40.0  # the bad value was not taken


def test_configure_takes_effect_at_the_next_reset():
    env = gym.make("StopNetCrowd-v0", agents=5)
    u = env.unwrapped
    _, info = env.reset(seed=0)
    assert info["agents_requested"] == 5
    u.configure({"agents": 12, "observation": "occupancy"})
    assert u.config["agents"] == 12 and u.world_config.agents == 5  # as highway-env: applied at reset
    obs, info = env.reset(seed=0)
    assert info["agents_requested"] == 12 and info["agents"] == 12
    assert obs.ndim == 3 and env.observation_space.contains(obs)
    _, info = env.reset(seed=0, options={"config": {"agents": 3}})
    assert info["agents_requested"] == 3 and u.config["agents"] == 3


def test_timings_are_in_info_only_on_request():
    kw = dict(agents=5, observation="predicted_occupancy", predictor="constant_velocity")
    env = gym.make("StopNetCrowd-v0", **kw)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    assert "predictor_latency_ms" not in info and env.unwrapped.predictor_latency_ms > 0
    timed = gym.make("StopNetCrowd-v0", timing_in_info=True, **kw)
    timed.reset(seed=0)
    assert timed.step(np.zeros(2, np.float32))[-1]["predictor_latency_ms"] > 0


def test_a_full_map_is_reported_in_info_and_warned_about():
    # Four intersections hold far fewer than 600 agents: the count is in info, with a warning.
    env = gym.make("StopNetCrowd-v0", agents=600, map_grid=(2, 2))
    with pytest.warns(UserWarning, match=r"only \d+ of the agents=600 requested fit on the 2 x 2 map"):
        _, info = env.reset(seed=0)
    assert info["agents_requested"] == 600 and info["agents"] < 540
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an ordinary count: no warning
        _, info = gym.make("StopNetCrowd-v0", agents=20).reset(seed=0)
    assert info["agents"] == info["agents_requested"] == 20


def test_auto_grid_grows_the_map_up_to_ten_intersections_per_side():
    assert [auto_grid(n) for n in (200, 405, 1000, 2000, 3000, 5000)] == [
        (3, 3),
        (3, 3),
        (5, 5),
        (7, 7),
        (9, 9),
        (10, 10),
    ]


def test_record_video_writes_a_file(tmp_path):
    pytest.importorskip("moviepy")  # the `.[video]` extra
    from gymnasium.wrappers import RecordVideo

    env = gym.make("StopNetCrowd-v0", agents=5, render_mode="rgb_array", render_size=(96, 96), duration=0.4)
    env = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
        done = terminated or truncated
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


def test_one_missing_agent_is_churn_not_a_full_map():
    # Seed 134 at agents=8 (the one of seeds 0-299): an agent is cleared at the end of the warm-up.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, info = gym.make("StopNetCrowd-v0", agents=8).reset(seed=134)
    assert info["agents"] == 7 and info["agents_requested"] == 8
