"""envs.vector: N deferred-prediction envs predicted in one batch give the observations of N single envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from envs.registration import register_envs
from envs.vector import make_vec_env
from stopnet.errors import ConfigError
from stopnet.prediction import make_predictor

KW = dict(agents=15, map_grid=(2, 2), duration=2.0, goal_distance=100.0)  # 10 steps: auto-resets happen


class _Counting:
    """Constant velocity that counts its batched calls."""

    name = "counting"

    def __init__(self) -> None:
        self.inner = make_predictor("constant_velocity")
        self.data_config = self.inner.data_config
        self.batches: list[int] = []

    def predict(self, scene):
        return self.inner.predict(scene)

    def predict_batch(self, scenes):
        self.batches.append(len(scenes))
        return [self.inner.predict(s) for s in scenes]


def test_dummy_vec_of_two_equals_two_single_envs_with_the_same_seeds():
    register_envs()
    pred = _Counting()
    venv = make_vec_env(2, "dummy", pred, dict(KW, data_config=pred.data_config), seed=5)
    singles = [gym.make("StopNetCrowd-v0", observation="predicted_occupancy", predictor=pred.inner, **KW) for _ in "ab"]
    obs = venv.reset()
    for i, env in enumerate(singles):
        np.testing.assert_array_equal(obs[i], env.reset(seed=5 + i)[0])
    assert obs.shape == (2, 23, 100, 100) and obs[:, :20].max() > 0  # the predicted block is filled
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(14):
        actions = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
        obs, rewards, dones, infos = venv.step(actions)
        for i, env in enumerate(singles):
            o, r, terminated, truncated, _ = env.step(actions[i])
            assert dones[i] == (terminated or truncated) and rewards[i] == pytest.approx(r)
            assert "scene" not in infos[i]
            if dones[i]:
                ended += 1
                np.testing.assert_array_equal(infos[i]["terminal_observation"], o)
                o, _ = env.reset()
            np.testing.assert_array_equal(obs[i], o)
    assert ended >= 2
    assert pred.batches[0] == 2 and set(pred.batches) <= {2, 3, 4}  # one batch per step; + terminal scenes
    assert max(pred.batches) > 2


def test_deferred_env_leaves_the_predicted_block_to_the_caller():
    register_envs()
    env = gym.make("StopNetCrowd-v0", observation="predicted_occupancy", defer_prediction=True, **KW)
    obs, info = env.reset(seed=1)
    assert obs.shape == (23, 100, 100) and not obs[:20].any() and obs[22].any()  # drivable filled
    assert info["scene"].num_agents > 1 and not info["scene"].agent_future_valid.any()  # the current scene
    with pytest.raises(ConfigError, match="defer_prediction needs observation='predicted_occupancy'"):
        gym.make("StopNetCrowd-v0", defer_prediction=True, **KW)
    with pytest.raises(ConfigError, match="needs a predictor"):
        gym.make("StopNetCrowd-v0", observation="predicted_occupancy", **KW)


def test_subproc_vec_and_the_oracle():
    """Envs in subprocesses; the oracle's scenes (with the future) are built in the env."""
    register_envs()
    oracle = make_predictor("oracle")
    venv = make_vec_env(2, "subproc", oracle, dict(KW, data_config=oracle.data_config), seed=3)
    try:
        obs = venv.reset()
        single = gym.make("StopNetCrowd-v0", observation="predicted_occupancy", predictor=oracle, **KW)
        np.testing.assert_array_equal(obs[1], single.reset(seed=4)[0])
        obs, *_ = venv.step(np.zeros((2, 2), np.float32))
        np.testing.assert_array_equal(obs[1], single.step(np.zeros(2, np.float32))[0])
    finally:
        venv.close()


def test_bad_arguments():
    pred = make_predictor("constant_velocity")
    with pytest.raises(ConfigError, match="vec must be one of"):
        make_vec_env(2, "ray", pred, {})
    with pytest.raises(ConfigError, match="sets \\['observation'\\] itself"):
        make_vec_env(2, "dummy", pred, {"observation": "occupancy"})
