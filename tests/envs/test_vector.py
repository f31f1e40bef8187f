"""envs.vector: N deferred-prediction envs predicted in one batch give the observations of N single envs."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

from envs.crowd_env import ActionError
from envs.registration import register_envs
from envs.vector import make_vec_env, prediction_totals
from envs.workers import WorkerError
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
    with pytest.raises(ConfigError, match="needs a picklable callable that builds the predictor"):
        make_vec_env(2, "workers", pred, {})
    with pytest.raises(ConfigError, match="workers must be an integer in \\[1, n_envs=2\\]"):
        make_vec_env(2, "workers", functools.partial(make_predictor, "constant_velocity"), {}, workers=3)


def test_workers_equal_one_process_env_for_env_and_reach_envs_by_global_index():
    """3 envs in 2 workers (2 + 1), each worker predicting its own batch: the same observations,
    rewards, dones and auto-resets as the 3 envs in this process; attributes by global index."""
    register_envs()
    make_cv = functools.partial(make_predictor, "constant_velocity")
    kw = dict(KW, data_config=make_cv().data_config)
    workers = make_vec_env(3, "workers", make_cv, kw, seed=7, workers=2)
    local = make_vec_env(3, "dummy", make_cv(), kw, seed=7)
    try:
        assert workers.num_envs == 3 and list(workers.offsets) == [0, 2, 3]
        np.testing.assert_array_equal(workers.reset(), local.reset())
        rng = np.random.default_rng(1)
        ended = 0
        for _ in range(14):
            actions = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
            obs_w, rew_w, done_w, info_w = workers.step(actions)
            obs_l, rew_l, done_l, info_l = local.step(actions)
            np.testing.assert_array_equal(obs_w, obs_l)
            np.testing.assert_array_equal(rew_w, rew_l)
            np.testing.assert_array_equal(done_w, done_l)
            for a, b in zip(info_w, info_l):
                assert a["progress_m"] == b["progress_m"]
                if "terminal_observation" in b:
                    np.testing.assert_array_equal(a["terminal_observation"], b["terminal_observation"])
            ended += int(done_l.sum())
        assert ended >= 3
        assert workers.get_attr("observation_mode", [2, 0]) == ["predicted_occupancy"] * 2
        # Values come back in the order asked for, across workers (env 2 is worker 1's, 0 and 1 worker 0's).
        routes_w = workers.env_method("ego_route", indices=[0, 2, 1])
        routes_l = local.env_method("ego_route", indices=[0, 2, 1])
        assert not np.array_equal(routes_l[1], routes_l[2])  # the envs differ, so the order is tested
        for a, b in zip(routes_w, routes_l):
            np.testing.assert_array_equal(a, b)
        assert (
            workers.env_method("ego_route", indices=[1])[0].shape == local.env_method("ego_route", indices=[1])[0].shape
        )
        seconds, scenes = prediction_totals(workers)
        assert seconds > 0 and scenes == prediction_totals(local)[1]  # every scene once, terminal ones too
        with pytest.raises(ActionError):  # raised in a worker, raised here as itself
            workers.step(np.full((3, 2), np.nan, np.float32))
        assert workers.closed  # a failed worker closes the VecEnv
    finally:
        workers.close()
        local.close()


def test_a_worker_that_dies_is_an_error_naming_it():
    register_envs()
    make_cv = functools.partial(make_predictor, "constant_velocity")
    venv = make_vec_env(2, "workers", make_cv, dict(KW, data_config=make_cv().data_config), seed=0)
    try:
        venv.reset()
        venv.processes[1].kill()
        venv.processes[1].join(timeout=10)
        with pytest.raises(WorkerError, match="worker 1 exited \\(exit code -9\\)"):
            venv.step(np.zeros((2, 2), np.float32))
    finally:
        venv.close()
