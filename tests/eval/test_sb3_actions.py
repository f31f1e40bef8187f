"""eval.sb3_actions: the action modes on single envs and on the batched VecEnv drive alike."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs.registration import register_envs
from envs.vector import make_vec_env
from eval.sb3_actions import BatchedResidual, vec_env_wrapper, wrap_actions, wrap_vec_actions
from planners.action_modes import ACTION_MODES, action_space, observed_occupancy
from planners.occupancy_planner import OccupancyPlanner
from planners.scoring import ScoringConfig
from stopnet.errors import ConfigError
from stopnet.prediction import Prediction, make_predictor

KW = dict(agents=15, map_grid=(2, 2), duration=1.6, goal_distance=100.0)  # 8 steps: auto-resets happen


def _batched_residual(pred, n: int = 2):
    venv = make_vec_env(
        n,
        "dummy",
        pred,
        dict(KW, data_config=pred.data_config),
        wrap=vec_env_wrapper("residual", pred.data_config),
        seed=3,
    )
    return wrap_vec_actions(venv, "residual", pred.data_config)


def _single(pred):
    return gym.make("StopNetCrowd-v0", observation="predicted_occupancy", predictor=pred, **KW)


def test_batched_residual_zero_drives_exactly_as_the_occupancy_planner_on_the_observed_grid():
    register_envs()
    pred = make_predictor("constant_velocity")
    venv = _batched_residual(pred)
    assert isinstance(venv, BatchedResidual) and venv.action_space.shape == (2,)
    envs = [_single(pred) for _ in range(2)]
    planners = [OccupancyPlanner(pred.data_config) for _ in envs]
    obs = venv.reset()
    ref = [env.reset(seed=3 + i)[0] for i, env in enumerate(envs)]
    moved, ended = 0.0, 0
    for _ in range(12):
        controls = []
        for i, (env, planner) in enumerate(zip(envs, planners)):
            np.testing.assert_array_equal(obs[i], ref[i])
            u = env.unwrapped
            occ = observed_occupancy(ref[i], pred.data_config)  # the grid the policy sees, 8-bit
            controls.append(planner.plan(u.current_scene(), Prediction(occ, None, None, None), u.ego_route()).control)
        obs, rewards, dones, infos = venv.step(np.zeros((2, 2), np.float32))
        for i, env in enumerate(envs):
            assert infos[i]["control"] == pytest.approx(controls[i], abs=0, rel=0)  # exactly the planner's
            moved = max(moved, abs(controls[i][0]))
            ref[i], r, terminated, truncated, _ = env.step(env.unwrapped.control_to_action(*controls[i]))
            assert rewards[i] == pytest.approx(r) and dones[i] == (terminated or truncated)
            if dones[i]:
                ended += 1
                ref[i] = env.reset()[0]
                planners[i].reset()
    assert ended >= 2 and moved > 0.5 and "route" not in infos[0]  # real plans, through a reset
    venv.close()


def test_batched_residual_equals_the_single_env_wrapper_for_any_action():
    register_envs()
    pred = make_predictor("constant_velocity")
    venv = _batched_residual(pred, n=1)
    single = wrap_actions(_single(pred), "residual", pred.data_config)
    obs, (o, _) = venv.reset(), single.reset(seed=3)
    rng = np.random.default_rng(1)
    for _ in range(10):
        np.testing.assert_array_equal(obs[0], o)
        a = rng.uniform(-1, 1, (1, 2)).astype(np.float32)
        obs, _, dones, infos = venv.step(a)
        o, _, terminated, truncated, info = single.step(a[0])
        assert infos[0]["control"] == info["control"]
        if dones[0]:
            o, _ = single.reset()
    venv.close()


def test_batched_residual_needs_a_batched_vec_env_that_reports_routes():
    pred = make_predictor("constant_velocity")
    with pytest.raises(ConfigError, match="BatchedPrediction"):
        BatchedResidual(object(), pred.data_config)  # type: ignore[arg-type]
    venv = make_vec_env(1, "dummy", pred, dict(KW, data_config=pred.data_config))  # no RouteInInfo
    with pytest.raises(ConfigError, match="RouteInInfo"):
        BatchedResidual(venv, pred.data_config).reset()
    with pytest.raises(ConfigError, match="unknown action mode"):
        vec_env_wrapper("teleport", pred.data_config)


@pytest.mark.parametrize("mode", ACTION_MODES)
def test_gymnasium_check_env_passes_in_every_action_mode(mode):
    register_envs()
    pred = make_predictor("constant_velocity")
    env = gym.make("StopNetCrowd-v0", agents=8, observation="predicted_occupancy", predictor=pred)
    env = wrap_actions(env, mode, pred.data_config)
    assert env.action_space == action_space(mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    assert [str(w.message) for w in caught if "wrapped" not in str(w.message)] == []


def test_the_residual_drivers_plan_with_the_scoring_they_are_given():
    register_envs()
    pred = make_predictor("constant_velocity")
    strict = ScoringConfig(occupancy_floor=0.1, occupancy_full=0.3)
    venv = make_vec_env(
        2, "dummy", pred, dict(KW, data_config=pred.data_config), wrap=vec_env_wrapper("residual", pred.data_config)
    )
    batched = wrap_vec_actions(venv, "residual", pred.data_config, strict)
    assert [d.planner.scoring for d in batched.drivers] == [strict, strict]
    single = wrap_actions(_single(pred), "residual", pred.data_config, strict)
    assert single.driver.planner.scoring == strict
    assert wrap_actions(_single(pred), "residual", pred.data_config).driver.planner.scoring == ScoringConfig()
