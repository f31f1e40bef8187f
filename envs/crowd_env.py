"""StopNetCrowd-v0: a highway-env ego car driving among background agents, one step at a time.

The ego is a highway-env ``Vehicle`` (kinematic bicycle model) driven by a continuous
(acceleration, steering) action normalised like highway-env's ``ContinuousAction``. Around it is
an ``envs.background.Background``: the vectorised urban crowd (``envs.world.CrowdWorld``) or, with
``scenario=``, a replayed log (``envs.replay.LogReplay``). ``step`` runs a fixed sequence of
small overridable hooks, like highway-env's AbstractEnv::

    _simulate -> _rewards -> _is_terminated -> _is_truncated -> _observe, _info

Observations are built from the Scene cut around the ego (``current_scene``); a predictor that
reads the future (the oracle) gets ``oracle_scene`` instead (``scene_for``). Options are set as
in highway-env: ``gymnasium.make("StopNetCrowd-v0", config={...})`` or as keywords,
``env.unwrapped.configure({...})`` (applied at the next reset); ``StopNetCrowdEnv.default_config()``
lists every option with its default.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env import utils as hw_utils
from highway_env.envs.common.action import ContinuousAction
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from envs.background import EGO_LENGTH, EGO_WIDTH, Background, EgoObstacle, EgoStart, WarmUp
from envs.env_config import REWARD_WEIGHTS, check_config, default_config
from envs.observations import (
    DrivableRaster,
    kinematics,
    observation_space,
    observed_occupancy,
    occupancy_image,
    predictor_name,
)
from envs.rendering import CrowdRenderer
from envs.replay import LogReplay
from envs.route import arc_length
from envs.scene_builder import Snapshot, StaticMap, assemble_scene
from envs.urban_map import MAX_MAP_GRID, MapConfig, auto_grid, build_map
from envs.world import CrowdWorld
from stopnet.config import DataConfig, data_preset
from stopnet.errors import ConfigError, StopNetError
from stopnet.geometry import boxes_overlap
from stopnet.prediction import Predictor, make_predictor, needs_future, warm_up
from stopnet.scene import Scene
from stopnet.types import AGENT_TYPE_NAMES, LightState

ACCEL_RANGE = ContinuousAction.ACCELERATION_RANGE  # (-5, 5) [m/s^2]
STEER_RANGE = ContinuousAction.STEERING_RANGE  # (-pi/4, pi/4) [rad]
PROGRESS_SPEED = 10.0  # [m/s] route progress at this speed earns the full progress reward
OFF_ROUTE_M = 8.0  # [m] lateral distance from the route that ends the episode
SHORT_OF_AGENTS = 0.9  # warn at reset when fewer than this share of the requested agents fit on the map
# ... and at least this many are missing: one or two agents cleared from the ego's start box or
# between a despawn and its respawn at the end of the warm-up are churn, not a full map.
SHORT_MIN_MISSING = 3


class ActionError(StopNetError):
    """An action outside the env's action space (wrong shape, NaN, or outside [-1, 1])."""


class EgoVehicle(Vehicle):
    """highway-env's kinematic vehicle; its lane is not re-searched every step (the env tracks the route)."""

    LENGTH = EGO_LENGTH  # [m]
    WIDTH = EGO_WIDTH  # [m]
    MIN_SPEED = 0.0  # [m/s] no reversing
    MAX_SPEED = 25.0  # [m/s]

    def on_state_update(self) -> None:
        pass


class StopNetCrowdEnv(gym.Env):
    """A crowded urban driving env; see the module docstring.

    Configured like highway-env's envs: ``gymnasium.make("StopNetCrowd-v0", config={...})`` (or the
    same options as keywords, ``gymnasium.make("StopNetCrowd-v0", agents=200)``),
    ``env.unwrapped.configure({...})`` to change options from the next ``reset`` on (also
    ``reset(options={"config": {...}})``), and ``StopNetCrowdEnv.default_config()`` for every option
    and its default (documented in ``default_config``). An unknown key is a ConfigError naming it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    @classmethod
    def default_config(cls) -> dict:
        """Every option and its default, a fresh dict (the options: ``envs.env_config.default_config``)."""
        return default_config()

    def __init__(self, config: dict | None = None, render_mode: str | None = None, **options) -> None:
        """
        Args:
            config: options (see ``default_config``); the rest keep their defaults.
            render_mode: None or "rgb_array".
            **options: the same options as keywords (``gymnasium.make("StopNetCrowd-v0", agents=50)``).
        """
        super().__init__()
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        if config is not None and not isinstance(config, dict):
            raise ConfigError(f"config must be a dict of options, got {type(config).__name__}")
        twice = sorted(set(config or {}) & set(options))
        if twice:
            raise ConfigError(f"options {twice} given both in config and as keyword arguments; give each once")
        self.config = self.default_config()
        self.configure({**(config or {}), **options})
        self._apply_config()

    def configure(self, config: dict | None) -> None:
        """Update options (see ``default_config``); like highway-env's, they take effect at the next ``reset``.

        ``self.config`` shows the new values at once. Unknown keys and bad values are a ConfigError
        now (those that need building, a predictor name or a scenario file, at the next reset).
        """
        if not config:
            return
        if not isinstance(config, dict):
            raise ConfigError(f"configure() takes a dict of options, got {type(config).__name__}")
        known = self.default_config()
        unknown = sorted(set(config) - set(known))
        if unknown:
            raise ConfigError(f"unknown config key(s) {unknown}; the options are {sorted(known)}")
        merged = {**self.config, **config}
        check_config(merged)
        self.config = merged
        self._config_pending = True

    def _apply_config(self) -> None:
        """Build everything the options decide (predictor, data config, spaces, background source)."""
        c = self.config
        self.world_config = check_config(c)
        self.predictor = self._resolve_predictor(c["predictor"], c["predictor_kwargs"] or {}, c["data_config"])
        self.data_config = self._resolve_data_config(c["data_config"])
        self.sim_dt = 1.0 / c["simulation_frequency"]
        self.frames_per_action = int(round(c["simulation_frequency"] / c["policy_frequency"]))
        self.record_every = self._whole_steps(self.data_config.history_dt, "data_config.history_dt")
        self.future_steps_idx = [
            self._whole_steps(t, "data_config.future_times") for t in self.data_config.future_times
        ]
        self.oracle_stride = max(
            k
            for k in range(1, max(1, int(0.2 / self.sim_dt + 1e-9)) + 1)
            if all(i % k == 0 for i in self.future_steps_idx)
        )
        self.warmup_steps = max(
            self.data_config.history_steps * self.record_every, int(round(c["warmup"] / self.sim_dt))
        )
        self.duration = float(c["duration"])
        self.timing_in_info = bool(c["timing_in_info"])
        self.crowd_reaction = c["crowd_reaction"]
        self.observation_mode = c["observation"]
        self.defer_prediction = bool(c["defer_prediction"])
        self._deferred_scene: Scene | None = None
        self.kinematics_agents = int(c["kinematics_agents"])
        self.goal_distance = float(c["goal_distance"])
        self.render_size = tuple(int(v) for v in c["render_size"])
        self.weights = {**REWARD_WEIGHTS, **(c["reward_weights"] or {})}
        self._new_background = self._background_source(c["scenario"], c["map_grid"], c["scenario_family"])
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = observation_space(self.observation_mode, self.data_config, self.kinematics_agents)
        self._renderer: CrowdRenderer | None = None
        self.background: Background | None = None
        self.static: StaticMap | None = None  # the background's, from reset on
        self.ego: EgoVehicle | None = None
        self.predictor_latency_ms = 0.0
        self._overlay: np.ndarray | None = None
        self._drivable: DrivableRaster | None = None
        self._config_pending = False

    # ------------------------------------------------------------------ configuration helpers
    def _whole_steps(self, t: float, name: str) -> int:
        k = t / self.sim_dt
        if k < 1 - 1e-9 or abs(k - round(k)) > 1e-6:
            raise ConfigError(f"{name} value {t} s is not a whole number of sim steps of {self.sim_dt:.4g} s")
        return int(round(k))

    @staticmethod
    def _resolve_predictor(predictor, kwargs: dict, data_config) -> Predictor | None:
        """The Predictor object, or one built by name for ``data_config`` (None: the predictor's own)."""
        if not isinstance(predictor, str):
            if predictor is not None and not callable(getattr(predictor, "predict", None)):
                raise ConfigError(
                    f"predictor must be None, a registered name or an object with predict(scene), got {type(predictor).__name__}"
                )
            return predictor
        kw = dict(kwargs)
        try:
            if "data_config" not in kw:
                kw["data_config"] = data_preset(data_config) if isinstance(data_config, str) else data_config
            return make_predictor(predictor, **kw)
        except StopNetError as e:
            raise ConfigError(f"predictor {predictor!r}: {e}") from e

    def _resolve_data_config(self, data_config) -> DataConfig:
        own = getattr(self.predictor, "data_config", None)
        if data_config is None:
            return own if isinstance(own, DataConfig) else data_preset("small")
        cfg = data_preset(data_config) if isinstance(data_config, str) else data_config
        if not isinstance(cfg, DataConfig):
            raise ConfigError(f"data_config must be a DataConfig or preset name, got {type(data_config).__name__}")
        if isinstance(own, DataConfig) and own != cfg:
            raise ConfigError(f"data_config {cfg} differs from the predictor's data_config {own}")
        return cfg

    def _background_source(
        self, scenario: str | Path | None, map_grid: tuple[int, int] | None, family: str | None = None
    ) -> Callable[[np.random.Generator], Background]:
        """How ``reset`` makes each episode's background: a replay of ``scenario``'s log, else a new crowd
        (with an encounter of scenario ``family`` when given).

        The one place that picks the source: a new kind of scenario is a ``Background`` and a line here.
        """
        if scenario is not None:
            from stopnet.data import load_logs

            logs = load_logs(scenario)
            if not logs:
                raise ConfigError(f"scenario {scenario}: holds no log to replay")
            LogReplay(logs[0], self.sim_dt)  # a ConfigError now, not at reset, if it cannot be replayed
            return lambda rng: LogReplay(logs[0], self.sim_dt)
        umap = build_map(MapConfig(grid=tuple(map_grid) if map_grid else auto_grid(self.world_config.agents)))
        if family is not None:
            from envs.scenarios import make_scenario

            difficulty = float(self.config["difficulty"])
            return lambda rng: CrowdWorld(
                umap, self.world_config, int(rng.integers(2**31)), scenario=make_scenario(family, difficulty)
            )
        return lambda rng: CrowdWorld(umap, self.world_config, int(rng.integers(2**31)))

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode: a new background (``_background_source``), the ego at its start, the warm-up.

        Options given to ``configure`` (or as ``options={"config": {...}}``) take effect here, first.
        """
        super().reset(seed=seed)
        if options and "config" in options:
            self.configure(options["config"])
        if self._config_pending:
            self._apply_config()
        rng = self.np_random
        self._episode = f"s{seed}" if seed is not None else f"n{getattr(self, '_resets', 0)}"
        self._resets = getattr(self, "_resets", 0) + 1
        self.t = 0.0
        self.steps = 0
        self._frame = 0
        self.progress_m = 0.0
        self.step_progress_m = 0.0
        self.crashed = False
        self.collision_with = None
        self.goal_reached = False
        self.ran_red_light = False
        self.off_route = False
        self._overlay = None
        self.background = self._new_background(rng)
        self.static = self.background.static
        self._place_ego(self.background.ego_start(rng, self.goal_distance), rng)
        how = WarmUp(self.sim_dt, self.warmup_steps, self.record_every, self.data_config.history_steps)
        history = self.background.warm_up(self._ego_obstacle(), self.ego_id, self._ego_state(), how)
        self._history: deque[Snapshot] = deque(history, maxlen=self.data_config.history_steps)
        obs, info = self._observe(), self._info(dict.fromkeys(self.weights, 0.0))
        self._warn_if_short(info["agents"])
        return obs, info

    def _warn_if_short(self, placed: int) -> None:
        """Warn when the crowd holds clearly fewer agents than requested (the map is full)."""
        requested = self.world_config.agents
        short = placed < SHORT_OF_AGENTS * requested and requested - placed >= SHORT_MIN_MISSING
        if self.config["scenario"] is None and short:
            grid = self.background.map.config.grid
            hint = (
                f"a larger map_grid (at most {MAX_MAP_GRID}) holds more"
                if max(grid) < MAX_MAP_GRID
                else "this is the largest map"
            )
            gym.logger.warn(
                f"StopNetCrowd-v0: only {placed} of the agents={requested} requested fit on the "
                f"{grid[0]} x {grid[1]} map (info['agents'] is the count, info['agents_requested'] the target); {hint}"
            )

    def _place_ego(self, start: EgoStart, rng: np.random.Generator) -> None:
        """The ego vehicle at ``start``, on highway-env's road where the source has one; its route."""
        road = None if start.network is None else Road(network=start.network, vehicles=[], np_random=rng)
        self.ego = EgoVehicle(road, start.xy, start.heading, start.speed)
        if road is not None:
            road.vehicles.append(self.ego)
        self.ego.color = (50, 200, 0)
        self.ego.LENGTH, self.ego.WIDTH = start.length, start.width
        self.ego_id = start.ego_id
        self.route, self.route_stops, self.goal = start.route, start.route_stops, start.goal_m
        self._cum = arc_length(self.route)
        self._route_idx = 0
        self._prev_vel = self.ego.velocity.copy()
        self._ego_acc = np.zeros(2)

    def _require_reset(self, what: str) -> None:
        if self.background is None:
            raise StopNetError(f"call reset() before {what}()")

    def step(self, action):
        """One policy step: the hooks of the module docstring, in order."""
        self._require_reset("step")
        accel, steer = self._check_action(action)
        self._simulate(accel, steer)
        self.steps += 1
        rewards = self._rewards(accel, steer)
        terminated = self._is_terminated()
        truncated = self._is_truncated()
        obs = self._observe()
        info = self._info(rewards)
        return obs, float(sum(rewards.values())), terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() needs render_mode='rgb_array' at make; returning None")
            return None
        self._require_reset("render")
        if self._renderer is None:
            self._renderer = CrowdRenderer(self.render_size, self.data_config.fov_m)
        bg = self.background
        boxes, kinds, _, _ = bg.boxes_kinds()
        overlay_pose = (self.ego.position.copy(), float(self.ego.heading), self.data_config.fov_m)
        # The synthetic map draws itself; a logged one is drawn from its points.
        road_pts = (
            None
            if bg.map is not None
            else (self.static.road_points, self.static.road_type, self.static.road_polyline_id)
        )
        return self._renderer.render(
            self.ego.position, bg.map, road_pts, boxes, kinds, self.static.light_xy, bg.lights, self.ego,
            route=self.route, overlay=self._overlay, overlay_pose=overlay_pose,
        )  # fmt: skip

    def close(self) -> None:
        self._renderer = None

    # ------------------------------------------------------------------ public helpers
    @staticmethod
    def control_to_action(accel_mps2: float, steer_rad: float) -> np.ndarray:
        """float32 [2] normalised action for physical controls (clipped to the action ranges)."""
        a = hw_utils.lmap(float(np.clip(accel_mps2, *ACCEL_RANGE)), list(ACCEL_RANGE), [-1, 1])
        s = hw_utils.lmap(float(np.clip(steer_rad, *STEER_RANGE)), list(STEER_RANGE), [-1, 1])
        return np.array([a, s], np.float32)

    def current_scene(self) -> Scene:
        """The scene-frame Scene now: history of the last history_steps records, no future."""
        self._require_reset("current_scene")
        return assemble_scene(
            self._padded_history(), None, self.ego_id, self.data_config, self.static, self._scene_id(), self._source()
        )

    def oracle_scene(self) -> Scene:
        """``current_scene`` with agent_future from rolling a copy of the background forward (ego at constant velocity).

        The copy is stepped ``oracle_stride`` sim steps at a time (the largest stride that divides
        every future step and is at most 0.2 s: 2 at 10 Hz with future times every 0.6 s), which
        halves the oracle's cost; the scripted agents of a scenario move exactly either way.
        """
        self._require_reset("oracle_scene")
        twin = self.background.clone()
        ego_state = self._ego_state()
        v = ego_state[5:7].astype(np.float64)
        box = self._ego_box()
        stride = self.oracle_stride
        wanted = {k: i for i, k in enumerate(self.future_steps_idx)}
        future: list[Snapshot | None] = [None] * len(wanted)
        for k in range(stride, max(self.future_steps_idx) + 1, stride):
            box = box.copy()
            box[:2] += v * self.sim_dt * stride
            twin.step(self.sim_dt * stride, self._ego_seen(EgoObstacle(box, v)), spawn=False)
            if k in wanted:
                st = ego_state.copy()
                st[:2] = box[:2]
                st[7:9] = 0.0
                future[wanted[k]] = twin.snapshot().with_ego(self.ego_id, st)
            if twin.done and k < max(self.future_steps_idx):
                break
        return assemble_scene(
            self._padded_history(), future, self.ego_id, self.data_config, self.static, self._scene_id(), self._source()
        )

    def scene_for(self, predictor: Predictor, scene: Scene | None = None) -> Scene:
        """The scene ``predictor`` reads now: ``oracle_scene()`` if it needs the future, else ``scene`` (default ``current_scene()``)."""
        if needs_future(predictor):
            return self.oracle_scene()
        return scene if scene is not None else self.current_scene()

    def ego_route(self) -> np.ndarray:
        """float32 [P, 2] the ego's route polyline in the current scene frame, from 10 m behind the ego on."""
        self._require_reset("ego_route")
        c, s = np.cos(-self.ego.heading), np.sin(-self.ego.heading)
        s_now = self._cum[self._route_idx]
        start = int(np.searchsorted(self._cum, s_now - 10.0))
        d = self.route[start:] - self.ego.position
        return np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], -1).astype(np.float32)

    # ------------------------------------------------------------------ step hooks
    def _check_action(self, action) -> tuple[float, float]:
        """(acceleration [m/s^2], steering [rad]) of a normalised action; ActionError when it is not one."""
        try:
            a = np.asarray(action, np.float64)
        except (TypeError, ValueError) as e:
            raise ActionError(f"action must be a numeric array of shape (2,), got {action!r}") from e
        if a.shape != (2,):
            raise ActionError(f"action must have shape (2,) = (acceleration, steering) in [-1, 1], got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ActionError(f"action contains NaN or inf: {a.tolist()}")
        if (np.abs(a) > 1.0 + 1e-6).any():
            raise ActionError(
                f"action {a.tolist()} is outside the action space [-1, 1]^2; use control_to_action(accel, steer)"
            )
        return hw_utils.lmap(a[0], [-1, 1], list(ACCEL_RANGE)), hw_utils.lmap(a[1], [-1, 1], list(STEER_RANGE))

    def _simulate(self, accel: float, steer: float) -> None:
        """Run frames_per_action sim steps of the ego and the background, then update the route progress.

        Records history every ``record_every`` frames and sets ``crashed`` / ``collision_with``,
        ``ran_red_light``, ``step_progress_m`` [m], ``off_route`` and ``goal_reached``.
        """
        red_run = False
        progress_before = self.progress_m
        s_prev = self._route_progress_estimate()
        for _ in range(self.frames_per_action):
            self.ego.act({"acceleration": accel, "steering": steer})
            self.ego.step(self.sim_dt)
            self.ego.speed = max(self.ego.speed, 0.0)
            vel = self.ego.velocity.copy()
            self._ego_acc = (vel - self._prev_vel) / self.sim_dt
            self._prev_vel = vel
            self.background.step(self.sim_dt, self._ego_seen())
            self.t += self.sim_dt
            self._frame += 1
            if self._frame % self.record_every == 0:
                self._record()
            if not self.crashed:
                self._check_collision()
            s_now = self._route_progress_estimate()
            red_run |= self._ran_red(s_prev, s_now)
            s_prev = s_now
        self.ran_red_light = red_run
        self.off_route = self._update_progress() > OFF_ROUTE_M
        self.step_progress_m = self.progress_m - progress_before
        self.goal_reached = self.progress_m >= self.goal

    def _rewards(self, accel: float, steer: float) -> dict[str, float]:
        """The named, weighted reward terms of the last step (their sum is the reward; also in info)."""
        w = self.weights
        progress = self.step_progress_m / (PROGRESS_SPEED * self.sim_dt * self.frames_per_action)
        return {
            "progress": float(np.clip(progress, -1.0, 1.0)) * w["progress"],
            "collision": -w["collision"] if self.crashed else 0.0,
            "comfort": -w["comfort"] * float((accel / ACCEL_RANGE[1]) ** 2 + (steer / STEER_RANGE[1]) ** 2) / 2,
            "off_route": -w["off_route"] if self.off_route else 0.0,
        }

    def _is_terminated(self) -> bool:
        """A collision, the goal reached, or the ego off its route."""
        return bool(self.crashed or self.goal_reached or self.off_route)

    def _is_truncated(self) -> bool:
        """The episode's duration is up, or the background has no further step (the end of a log)."""
        return bool(self.t >= self.duration - 1e-9 or self.background.done)

    def _observe(self) -> np.ndarray:
        """The observation of ``observation_mode`` now (see ``envs.observations``)."""
        if self.observation_mode == "kinematics":
            snap = self._history[-1]
            return kinematics(snap.ids, snap.kinds, snap.states, self.ego_id, self.data_config, self.kinematics_agents)
        scene = self.current_scene()
        if self._drivable is None:
            self._drivable = DrivableRaster(self.background.drivable_boxes())
        road = self._drivable.sample(self.ego.position, float(self.ego.heading), self.data_config.occupancy_grid)
        predicted = None
        if self.observation_mode == "predicted_occupancy" and self.defer_prediction:
            self._deferred_scene = scene if self.predictor is None else self.scene_for(self.predictor, scene)
            return occupancy_image(scene, self.data_config, road, None, deferred=True)
        if self.observation_mode == "predicted_occupancy":
            predicted = self._predict(scene)
        return occupancy_image(scene, self.data_config, road, predicted)

    def _info(self, rewards: dict[str, float]) -> dict:
        """What happened (collision, progress, speed, the reward terms, ...); "off_route" once a step has run."""
        info = {
            "collision": bool(self.crashed),
            "collision_with": self.collision_with,
            "progress_m": float(self.progress_m),
            "goal_m": float(self.goal),
            "ego_speed": float(self.ego.speed),
            "rewards": rewards,
            "goal_reached": bool(self.goal_reached),
            "red_light_violation": bool(self.ran_red_light),
            "time_s": float(self.t),
            "agents": int(len(self._history[-1].ids) - 1) if self._history else 0,
            "agents_requested": None if self.config["scenario"] is not None else int(self.world_config.agents),
            "agent_collisions": int(len(self.background.collision_pairs())),
        }
        if self.predictor is not None and self.timing_in_info:
            info["predictor_latency_ms"] = float(self.predictor_latency_ms)
        if self.steps:
            info["off_route"] = bool(self.off_route)
        if self.defer_prediction:
            info["scene"] = self._deferred_scene
        return info

    # ------------------------------------------------------------------ collisions, lights, route progress
    def _check_collision(self) -> None:
        boxes, kinds, ids, _ = self.background.boxes_kinds()
        if len(boxes) == 0:
            return
        ego = self._ego_box()
        near = (
            np.hypot(*(boxes[:, :2] - ego[:2]).T) < (np.hypot(ego[3], ego[4]) + np.hypot(boxes[:, 3], boxes[:, 4])) / 2
        )
        cand = np.flatnonzero(near)
        if cand.size == 0:
            return
        hit = cand[boxes_overlap(ego[None], boxes[cand])]
        if hit.size:
            k = hit[np.argmin(np.hypot(*(boxes[hit, :2] - ego[:2]).T))]
            self.crashed = True
            self.ego.crashed = True
            self.collision_with = {"class": AGENT_TYPE_NAMES[int(kinds[k])], "id": int(ids[k])}

    def _route_progress_estimate(self) -> float:
        return float(self._project(self.ego.position)[0])

    def _ran_red(self, s_before: float, s_after: float) -> bool:
        """Whether the ego crossed a stop line of its route at red between arc lengths ``s_before`` and ``s_after`` [m]."""
        if len(self.route_stops) == 0:
            return False
        crossed = (self.route_stops[:, 0] > s_before) & (self.route_stops[:, 0] <= s_after)
        if not crossed.any():
            return False
        groups = self.background.group_states()
        return bool((groups[self.route_stops[crossed, 1].astype(np.int64)] == int(LightState.RED)).any())

    def _project(self, xy: np.ndarray) -> tuple[float, float, int]:
        """(arc length, lateral distance, index) of ``xy`` on the route, searched near the last index."""
        if len(self.route) < 2:
            return 0.0, 0.0, 0
        lo = max(0, self._route_idx - 20)
        hi = min(len(self.route) - 1, self._route_idx + 80)
        p0, p1 = self.route[lo:hi], self.route[lo + 1 : hi + 1]
        d = p1 - p0
        seg_len2 = np.maximum((d * d).sum(-1), 1e-12)
        t = np.clip(((xy - p0) * d).sum(-1) / seg_len2, 0.0, 1.0)
        q = p0 + t[:, None] * d
        dist = np.hypot(*(xy - q).T)
        k = int(np.argmin(dist))
        return float(self._cum[lo + k] + t[k] * np.sqrt(seg_len2[k])), float(dist[k]), lo + k

    def _update_progress(self) -> float:
        """Advance ``progress_m`` (never backwards); the lateral distance [m] from the route."""
        s, lateral, idx = self._project(self.ego.position)
        self._route_idx = idx
        self.progress_m = max(self.progress_m, s)
        return lateral

    # ------------------------------------------------------------------ ego state, history, prediction
    def _ego_box(self) -> np.ndarray:
        return np.array([*self.ego.position, self.ego.heading, self.ego.LENGTH, self.ego.WIDTH], np.float64)

    def _ego_obstacle(self) -> EgoObstacle:
        return EgoObstacle(self._ego_box(), self.ego.velocity.copy())

    def _ego_seen(self, ego: EgoObstacle | None = None) -> EgoObstacle:
        """The ego (now, or the given obstacle) as the crowd sees it under ``crowd_reaction``."""
        ego = ego or self._ego_obstacle()
        return EgoObstacle(ego.box, ego.velocity, self.crowd_reaction)

    def _ego_state(self) -> np.ndarray:
        """float32 [9] the ego's state row (``stopnet.scene`` columns, world frame)."""
        h = float(hw_utils.wrap_to_pi(self.ego.heading))
        v = self.ego.velocity
        return np.array(
            [*self.ego.position, h, self.ego.LENGTH, self.ego.WIDTH, v[0], v[1], *self._ego_acc], np.float32
        )

    def _record(self) -> None:
        self._history.append(self.background.snapshot().with_ego(self.ego_id, self._ego_state()))

    def _padded_history(self) -> list[Snapshot | None]:
        """history_steps snapshots, oldest first, None where the episode has not recorded that far back."""
        return [None] * (self.data_config.history_steps - len(self._history)) + list(self._history)

    def _scene_id(self) -> str:
        return f"crowd-{self._source()}-e{self._episode}-t{self.t:.1f}"

    def _source(self) -> str:
        return self.background.source

    def _predict(self, scene: Scene) -> np.ndarray:
        """float [C, T, H, W] predicted occupancy for the observation (rendered from trajectories if need be)."""
        cfg = self.data_config
        name = predictor_name(self.predictor)
        inp = self.scene_for(self.predictor, scene)
        warm_up(self.predictor, inp)  # one-off costs stay out of the timing
        t0 = time.perf_counter()
        pred = self.predictor.predict(inp)
        self.predictor_latency_ms = (time.perf_counter() - t0) * 1e3
        occ = observed_occupancy(pred, inp, cfg, name)
        self._overlay = occ.max(axis=1)
        return occ
