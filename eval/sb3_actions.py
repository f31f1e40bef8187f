"""StopNetCrowd-v0 in a policy's action mode (``planners.action_modes``), for training and the harness alike.

``wrap_actions(env, mode, data_config)`` returns ``env`` itself for ``continuous`` and otherwise a
``PolicyActionWrapper`` whose ``action_space`` is the mode's and whose ``step(action)`` turns the
action into the env's normalised control through the mode's driver, reading only the env's
public API (``current_scene``, ``ego_route``, ``control_to_action``) and the last observation.
``wrapper.last_control`` is the physical (acceleration [m/s^2], steering [rad]) it applied;
``info["control"]`` carries it too. The env's rewards are unchanged (``envs/README.md``).

On a batched VecEnv (``envs.vector.make_vec_env``) the predicted channels are filled only after
the envs stepped, in this process, so the residual mode cannot plan inside an env there:
``vec_env_wrapper(mode, data_config)`` is what goes into each env (``make_vec_env(wrap=...)``; for
``residual``: ``RouteInInfo``, which only reports the route) and ``wrap_vec_actions(venv, mode,
data_config)`` wraps the VecEnv (for ``residual``: ``BatchedResidual``, one ``ResidualDriver`` per
env that plans on the batch observation it last returned). Either way action 0 drives exactly as
the occupancy planner on the observed grid.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from envs.crowd_env import StopNetCrowdEnv
from envs.vector import BatchedPrediction
from planners.action_modes import ACTION_MODES, MetaActionDriver, PickDriver, ResidualDriver, action_space
from planners.scoring import ScoringConfig
from stopnet.config import DataConfig
from stopnet.errors import ConfigError


class PolicyActionWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The env with the action space of ``mode`` ("meta", "pick" or "residual"); recorded in ``env.spec``, so
    ``gymnasium.make(env.spec)`` rebuilds it."""

    def __init__(self, env: gym.Env, mode: str, data_config: DataConfig, scoring: ScoringConfig | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, mode=mode, data_config=data_config, scoring=scoring)
        super().__init__(env)
        if mode == "meta":
            self.driver: MetaActionDriver | PickDriver | ResidualDriver = MetaActionDriver()
        elif mode == "pick":
            self.driver = PickDriver()
        elif mode == "residual":
            if env.unwrapped.observation_mode != "predicted_occupancy":
                raise ConfigError("the residual action mode needs observation='predicted_occupancy' (it plans on it)")
            self.driver = ResidualDriver(data_config, scoring=scoring)
        else:
            raise ConfigError(f"PolicyActionWrapper: action mode {mode!r} is not meta, pick or residual")
        self.mode = mode
        self.action_space = action_space(mode)
        self._obs: np.ndarray | None = None
        self.last_control: tuple[float, float] | None = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.driver.reset()
        self._obs, self.last_control = obs, None
        return obs, info

    def step(self, action):
        u = self.env.unwrapped
        scene, route = u.current_scene(), u.ego_route()
        if self.mode in ("meta", "pick"):
            a = np.asarray(action).reshape(-1)
            if a.size != 1:
                raise ConfigError(f"a {self.mode} action is one index, got {action!r}")
            control = self.driver.control(int(a[0]), scene, route)
        else:
            control = self.driver.control(action, scene, route, self._obs)
        self.last_control = (float(control[0]), float(control[1]))
        obs, reward, terminated, truncated, info = self.env.step(u.control_to_action(*control))
        self._obs = obs
        info["control"] = self.last_control
        return obs, reward, terminated, truncated, info


def wrap_actions(env: gym.Env, mode: str, data_config: DataConfig, scoring: ScoringConfig | None = None) -> gym.Env:
    """``env`` in action mode ``mode`` (``planners.action_modes.ACTION_MODES``); ConfigError for others.

    ``scoring``: the residual mode's occupancy planner (a policy's ``SB3Policy.planner_scoring``).
    """
    if mode not in ACTION_MODES:
        raise ConfigError(f"unknown action mode {mode!r}; choose one of {ACTION_MODES}")
    return env if mode == "continuous" else PolicyActionWrapper(env, mode, data_config, scoring)


class RouteInInfo(gym.Wrapper):
    """``info["route"]``: float32 [P, 2] the ego's route in the frame of the observation returned (``ego_route``)."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info["route"] = self.env.unwrapped.ego_route()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["route"] = self.env.unwrapped.ego_route()
        return obs, reward, terminated, truncated, info


class BatchedResidual(VecEnvWrapper):
    """The residual action mode on N batched envs: env i's control is its ``ResidualDriver``'s on the
    observation uint8 [C * T + C + 1, H, W] this wrapper last returned for it, the Scene it was made
    from (``BatchedPrediction.scenes``) and the route its ``RouteInInfo`` reported.

    ``last_controls[i]`` is env i's physical (acceleration [m/s^2], steering [rad]); ``infos[i]["control"]`` too.
    """

    def __init__(self, venv: BatchedPrediction, data_config: DataConfig, scoring: ScoringConfig | None = None) -> None:
        if not isinstance(venv, BatchedPrediction):
            raise ConfigError("BatchedResidual wraps the VecEnv of envs.vector.make_vec_env (a BatchedPrediction)")
        super().__init__(venv, action_space=action_space("residual"))
        self.drivers = [ResidualDriver(data_config, scoring=scoring) for _ in range(venv.num_envs)]
        self._obs: np.ndarray | None = None
        self._routes: list[np.ndarray] = []
        self.last_controls: list[tuple[float, float]] = []

    @staticmethod
    def _route(info: dict, i: int) -> np.ndarray:
        route = info.pop("route", None)
        if route is None:
            raise ConfigError(f"BatchedResidual: env {i} reported no info['route']; wrap its envs with RouteInInfo")
        return route

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        for d in self.drivers:
            d.reset()
        self._obs, self._routes = obs, [self._route(info, i) for i, info in enumerate(self.venv.reset_infos)]
        self.reset_infos = self.venv.reset_infos
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        if self._obs is None:
            raise ConfigError("BatchedResidual: call reset() before step()")
        venv: BatchedPrediction = self.venv  # type: ignore[assignment]
        self.last_controls = [
            tuple(float(u) for u in d.control(a, scene, route, obs))
            for d, a, scene, route, obs in zip(self.drivers, actions, venv.scenes, self._routes, self._obs)
        ]
        self.venv.step_async(np.stack([StopNetCrowdEnv.control_to_action(*c) for c in self.last_controls]))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        routes = []
        for i, info in enumerate(infos):
            info["control"] = self.last_controls[i]
            route = self._route(info, i)
            if dones[i]:  # obs[i] is the next episode's first observation
                route = self._route(self.venv.reset_infos[i], i)
                self.drivers[i].reset()
            routes.append(route)
        self._obs, self._routes = obs, routes
        self.reset_infos = self.venv.reset_infos
        return obs, rewards, dones, infos


class _InEnv:
    """``wrap_actions(env, mode, data_config)`` as a picklable callable (it crosses into env subprocesses)."""

    def __init__(self, mode: str, data_config: DataConfig) -> None:
        self.mode, self.data_config = mode, data_config

    def __call__(self, env: gym.Env) -> gym.Env:
        return wrap_actions(env, self.mode, self.data_config)


def vec_env_wrapper(mode: str, data_config: DataConfig) -> Callable[[gym.Env], gym.Env]:
    """What wraps each env of a batched VecEnv in action mode ``mode`` (module docstring); picklable."""
    if mode not in ACTION_MODES:
        raise ConfigError(f"unknown action mode {mode!r}; choose one of {ACTION_MODES}")
    return RouteInInfo if mode == "residual" else _InEnv(mode, data_config)


def wrap_vec_actions(venv: VecEnv, mode: str, data_config: DataConfig, scoring: ScoringConfig | None = None) -> VecEnv:
    """The batched ``venv`` (its envs wrapped by ``vec_env_wrapper(mode, ...)``) in action mode ``mode``."""
    return BatchedResidual(venv, data_config, scoring) if mode == "residual" else venv
