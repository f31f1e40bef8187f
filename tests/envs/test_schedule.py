"""envs.scenarios.schedule: training episodes cycle through a suite's families on seeds the harness never evaluates."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from envs.registration import register_envs
from envs.scenarios.schedule import TRAIN_SEED_START, EpisodeSchedule
from envs.vector import make_vec_env
from stopnet.errors import ConfigError
from stopnet.prediction import make_predictor

KW = dict(agents=15, map_grid=(2, 2), duration=1.0, goal_distance=100.0)  # 5 steps: auto-resets happen


def test_episodes_cycle_families_and_seeds_and_each_reproduces_the_harness_episode():
    register_envs()
    pred = make_predictor("constant_velocity")
    schedule = EpisodeSchedule(("jaywalker", "cut_in", None), n_envs=2)
    assert [schedule.episode(i, j) for j in range(2) for i in range(2)] == [
        ("jaywalker", TRAIN_SEED_START),
        ("cut_in", TRAIN_SEED_START + 1),
        (None, TRAIN_SEED_START + 2),
        ("jaywalker", TRAIN_SEED_START + 3),
    ]
    venv = make_vec_env(2, "dummy", pred, dict(KW, data_config=pred.data_config), seed=0, schedule=schedule)
    obs = venv.reset()  # SB3's seed 0, 1 are ignored: the schedule's decide
    assert [(r["family"], r["seed"]) for r in venv.reset_infos] == [schedule.episode(i, 0) for i in range(2)]
    for i in range(2):
        family, seed = schedule.episode(i, 0)
        single = gym.make(
            "StopNetCrowd-v0", observation="predicted_occupancy", predictor=pred, scenario_family=family, **KW
        )
        np.testing.assert_array_equal(obs[i], single.reset(seed=seed)[0])
    for _ in range(5):
        obs, _, dones, _ = venv.step(np.zeros((2, 2), np.float32))
    assert dones.all()
    assert [(r["family"], r["seed"]) for r in venv.reset_infos] == [schedule.episode(i, 1) for i in range(2)]
    single = gym.make("StopNetCrowd-v0", observation="predicted_occupancy", predictor=pred, **KW)  # the plain crowd
    np.testing.assert_array_equal(obs[0], single.reset(seed=TRAIN_SEED_START + 2)[0])
    assert venv.get_attr("episodes") == [2, 2]
    venv.close()


def test_bad_schedules_are_refused():
    with pytest.raises(ConfigError, match="must be an integer >= 100000"):
        EpisodeSchedule(seed_start=0)
    with pytest.raises(ConfigError, match="unknown scenario family"):
        EpisodeSchedule(("teleport",))
    with pytest.raises(ConfigError, match="at least one family"):
        EpisodeSchedule(())
    with pytest.raises(ConfigError, match="schedule is for 3 envs"):
        make_vec_env(2, "dummy", make_predictor("constant_velocity"), dict(KW), schedule=EpisodeSchedule(n_envs=3))
