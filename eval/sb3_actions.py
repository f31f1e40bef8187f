"""StopNetCrowd-v0 in a policy's action mode (``planners.action_modes``), for training and the harness alike.

``wrap_actions(env, mode, data_config)`` returns ``env`` itself for ``continuous`` and otherwise a
``PolicyActionWrapper`` whose ``action_space`` is the mode's and whose ``step(action)`` turns the
action into the env's normalised control through the mode's driver, reading only the env's
public API (``current_scene``, ``ego_route``, ``control_to_action``) and the last observation.
``wrapper.last_control`` is the physical (acceleration [m/s^2], steering [rad]) it applied;
``info["control"]`` carries it too. The env's rewards are unchanged (``envs/README.md``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from planners.action_modes import ACTION_MODES, MetaActionDriver, ResidualDriver, action_space
from stopnet.config import DataConfig
from stopnet.errors import ConfigError


class PolicyActionWrapper(gym.Wrapper):
    """The env with the action space of ``mode`` ("meta" or "residual")."""

    def __init__(self, env: gym.Env, mode: str, data_config: DataConfig) -> None:
        super().__init__(env)
        if mode == "meta":
            self.driver: MetaActionDriver | ResidualDriver = MetaActionDriver()
        elif mode == "residual":
            if env.unwrapped.observation_mode != "predicted_occupancy":
                raise ConfigError("the residual action mode needs observation='predicted_occupancy' (it plans on it)")
            self.driver = ResidualDriver(data_config)
        else:
            raise ConfigError(f"PolicyActionWrapper: action mode {mode!r} is not meta or residual")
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
        if self.mode == "meta":
            a = np.asarray(action).reshape(-1)
            if a.size != 1:
                raise ConfigError(f"a meta-action is one index, got {action!r}")
            control = self.driver.control(int(a[0]), scene, route)
        else:
            control = self.driver.control(action, scene, route, self._obs)
        self.last_control = (float(control[0]), float(control[1]))
        obs, reward, terminated, truncated, info = self.env.step(u.control_to_action(*control))
        self._obs = obs
        info["control"] = self.last_control
        return obs, reward, terminated, truncated, info


def wrap_actions(env: gym.Env, mode: str, data_config: DataConfig) -> gym.Env:
    """``env`` in action mode ``mode`` (``planners.action_modes.ACTION_MODES``); ConfigError for others."""
    if mode not in ACTION_MODES:
        raise ConfigError(f"unknown action mode {mode!r}; choose one of {ACTION_MODES}")
    return env if mode == "continuous" else PolicyActionWrapper(env, mode, data_config)
