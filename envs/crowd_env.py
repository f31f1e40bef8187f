"""StopNetCrowd-v0: a highway-env ego car driving through a vectorised urban crowd.

The ego is a highway-env ``Vehicle`` (kinematic bicycle model) on highway-env's ``RoadNetwork``,
driven by a continuous (acceleration, steering) action normalised like highway-env's
``ContinuousAction``. The background crowd is ``envs.world.CrowdWorld`` (or, with ``scenario=``,
``envs.replay.LogReplay``). ``step`` runs the fixed sequence of hooks ``_simulate`` ->
``_rewards`` -> ``_terminated`` / ``_truncated`` -> ``_observe``, like highway-env's AbstractEnv.

See ``StopNetCrowdEnv.__init__`` for every keyword argument of ``gymnasium.make``.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env import utils as hw_utils
from highway_env.envs.common.action import ContinuousAction
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from envs.observations import OBSERVATIONS, DrivableRaster, kinematics, observation_space, occupancy_image
from envs.rendering import CrowdRenderer
from envs.replay import LogReplay
from envs.scene_builder import Snapshot, StaticMap, assemble_scene, ego_snapshot_row
from envs.urban_map import SEG_ROAD, MapConfig, UrbanMap, build_map
from envs.world import CROWD_REACTIONS, CrowdWorld, EgoObstacle, WorldConfig
from stopnet.config import DataConfig, data_preset
from stopnet.errors import ConfigError, StopNetError
from stopnet.geometry import boxes_overlap
from stopnet.occupancy import trajectories_to_occupancy
from stopnet.prediction import Predictor, make_predictor
from stopnet.scene import Scene
from stopnet.types import AGENT_TYPE_NAMES, LightState

ACCEL_RANGE = ContinuousAction.ACCELERATION_RANGE  # (-5, 5) [m/s^2]
STEER_RANGE = ContinuousAction.STEERING_RANGE  # (-pi/4, pi/4) [rad]
EGO_ID = 0


class ActionError(StopNetError):
    """An action outside the env's action space (wrong shape, NaN, or outside [-1, 1])."""


class EgoVehicle(Vehicle):
    """highway-env's kinematic vehicle; its lane is not re-searched every step (the env tracks the route)."""

    LENGTH = 4.8  # [m]
    WIDTH = 2.0  # [m]
    MIN_SPEED = 0.0  # [m/s] no reversing
    MAX_SPEED = 25.0  # [m/s]

    def on_state_update(self) -> None:
        pass


def auto_grid(agents: int) -> tuple[int, int]:
    """Intersections per side so that the density stays urban: 3 x 3 up to 405 agents, 5 x 5 at 1,000, at most 7 x 7."""
    side = int(np.clip(np.ceil(np.sqrt(max(agents, 1) / 45.0)), 3, 7))
    return (side, side)


def plan_route(
    umap: UrbanMap, rng: np.random.Generator, goal_m: float, straight_prob: float = 0.6
) -> tuple[list[int], float]:
    """A lane route (segment ids) starting mid-block, long enough for ``goal_m`` [m] plus 20 m, and its start s."""
    roads = np.flatnonzero((umap.seg_kind == SEG_ROAD) & ~umap.seg_is_entry & (umap.seg_light >= 0))
    best: tuple[list[int], float, float] = ([], 0.0, -1.0)
    for _ in range(64):
        seg = int(rng.choice(roads))
        s0 = float(rng.uniform(5.0, max(6.0, umap.seg_len[seg] * 0.5)))
        segs, length = [seg], umap.seg_len[seg] - s0
        while length < goal_m + 20.0:
            succ = umap.seg_succ[segs[-1]]
            if succ[0] < 0:
                break
            nxt = int(succ[1] if succ[1] >= 0 and rng.random() > straight_prob else succ[0])
            segs.append(nxt)
            length += umap.seg_len[nxt]
        if length >= goal_m + 20.0:
            return segs, s0
        if length > best[2]:
            best = (segs, s0, length)
    return best[0], best[1]


class StopNetCrowdEnv(gym.Env):
    """A crowded urban driving env; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        agents: int = 200,
        pedestrian_share: float = 0.4,
        cyclist_share: float = 0.05,
        jaywalker_share: float = 0.1,
        duration: float = 40.0,
        simulation_frequency: int = 10,
        policy_frequency: int = 5,
        observation: str = "kinematics",
        predictor: Predictor | str | None = None,
        predictor_kwargs: dict | None = None,
        data_config: DataConfig | str | None = None,
        render_size: tuple[int, int] = (600, 600),
        render_mode: str | None = None,
        scenario: str | Path | None = None,
        goal_distance: float = 200.0,
        kinematics_agents: int = 16,
        map_grid: tuple[int, int] | None = None,
        warmup: float = 3.0,
        reward_weights: dict[str, float] | None = None,
        timing_in_info: bool = True,
        crowd_reaction: str = "all",
    ) -> None:
        """
        Args:
            agents: target number of background agents (0 .. 5000).
            pedestrian_share, cyclist_share: shares of pedestrians and cyclists in [0, 1].
            jaywalker_share: share of pedestrians who sometimes cross mid-block.
            duration: episode length [s] (truncation).
            simulation_frequency: simulation steps per second [Hz] (1 .. 100); history is recorded
                every ``data_config.history_dt``, which must be a whole number of sim steps.
            policy_frequency: actions per second [Hz]; must divide simulation_frequency.
            observation: "kinematics" | "occupancy" | "predicted_occupancy" (see envs.observations).
            predictor: a Predictor or a registered name (required for "predicted_occupancy").
            predictor_kwargs: keyword arguments for ``make_predictor`` when ``predictor`` is a name.
            data_config: DataConfig or preset name; default the predictor's, else "small".
            render_size: (width, height) of rgb_array frames [px].
            render_mode: None or "rgb_array".
            scenario: a Waymo Scenario TFRecord or AV2 scenario folder to replay (non-reactive).
            goal_distance: route distance to the goal [m] (synthetic map).
            kinematics_agents: agents in the kinematics observation.
            map_grid: intersections per side (default from ``agents``, see ``auto_grid``).
            warmup: simulated seconds before the episode starts (>= the history span).
            reward_weights: overrides of {"progress": 1, "collision": 10, "comfort": 0.1, "off_route": 5}.
            timing_in_info: put "predictor_latency_ms" into info (wall time, so two runs differ;
                gymnasium's check_env determinism test needs False; ``env.unwrapped.predictor_latency_ms``
                always has it).
            crowd_reaction: how the background agents react to the ego after the warm-up (also in
                ``oracle_scene``'s rollout). "all": they see and avoid it (vehicles brake for it,
                pedestrians step around it). "follow": vehicles behind it in its lane still follow
                it as their IDM leader (no rear-ends), but nobody yields to it otherwise
                (crossing / turning vehicles and pedestrians ignore it), so the ego's predictions
                decide collisions. "none": the non-reactive mode of nuPlan / log replay, the crowd
                ignores the ego entirely (followers too).
        """
        super().__init__()
        if observation not in OBSERVATIONS:
            raise ConfigError(f"unknown observation {observation!r}; choose one of {list(OBSERVATIONS)}")
        if not isinstance(simulation_frequency, (int, np.integer)) or not 1 <= simulation_frequency <= 100:
            raise ConfigError(f"simulation_frequency must be an integer in [1, 100] Hz, got {simulation_frequency!r}")
        if not isinstance(policy_frequency, (int, float)) or not 0 < policy_frequency <= simulation_frequency:
            raise ConfigError(
                f"policy_frequency must be in (0, simulation_frequency={simulation_frequency}] Hz, got {policy_frequency!r}"
            )
        ratio = simulation_frequency / policy_frequency
        if abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(
                f"policy_frequency {policy_frequency} Hz must divide simulation_frequency {simulation_frequency} Hz"
            )
        if not (isinstance(duration, (int, float)) and 0 < duration <= 3600):
            raise ConfigError(f"duration must be in (0, 3600] s, got {duration!r}")
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if len(render_size) != 2 or not all(isinstance(v, (int, np.integer)) and 32 <= v <= 4096 for v in render_size):
            raise ConfigError(f"render_size must be (width, height) with 32 .. 4096 px each, got {render_size!r}")
        if not (isinstance(goal_distance, (int, float)) and 0 < goal_distance <= 5000):
            raise ConfigError(f"goal_distance must be in (0, 5000] m, got {goal_distance!r}")
        if not 1 <= int(kinematics_agents) <= 512:
            raise ConfigError(f"kinematics_agents must be in [1, 512], got {kinematics_agents!r}")
        self.world_config = WorldConfig(
            agents=agents,
            pedestrian_share=pedestrian_share,
            cyclist_share=cyclist_share,
            jaywalker_share=jaywalker_share,
        )
        self.predictor = self._resolve_predictor(predictor, predictor_kwargs or {}, data_config)
        if observation == "predicted_occupancy" and self.predictor is None:
            raise ConfigError("observation='predicted_occupancy' needs a predictor (a Predictor or a registered name)")
        if self.predictor is not None and observation != "predicted_occupancy":
            raise ConfigError(
                f"a predictor is only used with observation='predicted_occupancy', got observation={observation!r}"
            )
        self.data_config = self._resolve_data_config(data_config)
        self.sim_dt = 1.0 / simulation_frequency
        self.frames_per_action = int(round(ratio))
        self.record_every = self._whole_steps(self.data_config.history_dt, "data_config.history_dt")
        self.future_steps_idx = [
            self._whole_steps(t, "data_config.future_times") for t in self.data_config.future_times
        ]
        self.warmup_steps = max(self.data_config.history_steps * self.record_every, int(round(warmup / self.sim_dt)))
        self.duration = float(duration)
        self.timing_in_info = bool(timing_in_info)
        if crowd_reaction not in CROWD_REACTIONS:
            raise ConfigError(f"crowd_reaction must be one of {list(CROWD_REACTIONS)}, got {crowd_reaction!r}")
        self.crowd_reaction = crowd_reaction
        self.observation_mode = observation
        self.kinematics_agents = int(kinematics_agents)
        self.goal_distance = float(goal_distance)
        self.render_mode = render_mode
        self.render_size = tuple(int(v) for v in render_size)
        self.weights = {"progress": 1.0, "collision": 10.0, "comfort": 0.1, "off_route": 5.0}
        unknown = set(reward_weights or {}) - set(self.weights)
        if unknown:
            raise ConfigError(f"unknown reward_weights {sorted(unknown)}; choose from {sorted(self.weights)}")
        self.weights.update(reward_weights or {})

        self.log = None
        if scenario is not None:
            self.log = self._load_scenario(scenario)
            if abs(self.sim_dt - self.log.dt) > 1e-6:
                raise ConfigError(
                    f"scenario {scenario}: replay steps at the log's {self.log.dt} s; set simulation_frequency={round(1 / self.log.dt)}"
                )
            self.umap = None
            self.static = None
        else:
            self.umap = build_map(MapConfig(grid=tuple(map_grid) if map_grid else auto_grid(self.world_config.agents)))
            self.static = StaticMap(
                self.umap.road_points,
                self.umap.road_type,
                self.umap.road_polyline_id,
                self.umap.light_xy.astype(np.float32),
            )
            self._drivable_world = _polygon_boxes(self.umap.asphalt)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = observation_space(observation, self.data_config, self.kinematics_agents)
        self._renderer: CrowdRenderer | None = None
        self.world: CrowdWorld | LogReplay | None = None
        self.ego: EgoVehicle | None = None
        self.predictor_latency_ms = 0.0
        self._overlay: np.ndarray | None = None
        self._drivable: DrivableRaster | None = None

    # ------------------------------------------------------------------ configuration helpers
    def _whole_steps(self, t: float, name: str) -> int:
        k = t / self.sim_dt
        if k < 1 - 1e-9 or abs(k - round(k)) > 1e-6:
            raise ConfigError(f"{name} value {t} s is not a whole number of sim steps of {self.sim_dt:.4g} s")
        return int(round(k))

    @staticmethod
    def _resolve_predictor(predictor, kwargs: dict, data_config) -> Predictor | None:
        if predictor is None or not isinstance(predictor, str):
            if predictor is not None and not callable(getattr(predictor, "predict", None)):
                raise ConfigError(
                    f"predictor must be None, a registered name or an object with predict(scene), got {type(predictor).__name__}"
                )
            return predictor
        kw = dict(kwargs)
        if predictor in ("constant_velocity", "oracle") and "data_config" not in kw:
            kw["data_config"] = data_config if data_config is not None else "small"
        try:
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

    @staticmethod
    def _load_scenario(path) -> object:
        from stopnet.data import load_logs

        logs = load_logs(path)
        if not logs:
            raise ConfigError(f"scenario {path}: holds no log to replay")
        return logs[0]

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        self._episode = f"s{seed}" if seed is not None else f"n{getattr(self, '_resets', 0)}"
        self._resets = getattr(self, "_resets", 0) + 1
        self.t = 0.0
        self.steps = 0
        self.progress_m = 0.0
        self.crashed = False
        self.collision_with = None
        self._overlay = None
        self._history: deque[Snapshot] = deque(maxlen=self.data_config.history_steps)
        self._frame = 0
        if self.log is not None:
            self.world = LogReplay(self.log, self.sim_dt)
            xy, heading, speed, length, width = self.world.ego_start()
            self.static = self.world.static
            if self._drivable is None:
                self._drivable_world = _lane_boxes(self.static)
            self.route = self.world.ego_route()
            self.route_stops = np.zeros((0, 2))
            self.ego_id = int(self.log.agent_id[self.log.ego_index])
            self.ego = EgoVehicle(None, xy, heading, speed)  # no highway-env lanes: the log's map is points
            self.ego.color = (50, 200, 0)
            self.ego.LENGTH, self.ego.WIDTH = max(length, 1.0), max(width, 0.5)
            self.goal = float(_arc_length(self.route)[-1]) if len(self.route) > 1 else 0.0
        else:
            self.world = CrowdWorld(self.umap, self.world_config, int(rng.integers(2**31)))
            segs, s0 = plan_route(self.umap, rng, self.goal_distance)
            self.route, self.route_stops = self._route_geometry(segs, s0)
            self.goal = min(self.goal_distance, float(_arc_length(self.route)[-1]) - 5.0)
            self.ego_id = EGO_ID
            road = Road(network=self.umap.network, vehicles=[], np_random=rng)
            xy, h = self.umap.segment_pose(np.array([segs[0]]), np.array([s0]))
            self.ego = EgoVehicle(road, xy[0], float(h[0]), 0.0)
            road.vehicles.append(self.ego)
            self.ego.color = (50, 200, 0)
            self.world.populate(keep_clear=self._ego_obstacle())
        self._cum = _arc_length(self.route)
        self._route_idx = 0
        self._prev_vel = self.ego.velocity.copy()
        self._ego_acc = np.zeros(2)
        warm = self.warmup_steps if self.log is None else 0
        for k in range(warm):
            self.world.step(self.sim_dt, self._ego_obstacle())
            if k == warm - 1:
                # A vehicle turning into the standing ego's lane can end the warm-up inside it: a
                # collision nobody caused at t = 0. It leaves before the last history record.
                self.world.clear_box(self._ego_box())
            if (warm - 1 - k) % self.record_every == 0:
                self._record()
        if self.log is not None:
            self._prefill_replay_history()
        self._record_if_empty()
        return self._observe(), self._info(
            {"progress": 0.0, "collision": 0.0, "comfort": 0.0, "off_route": 0.0}, False, False
        )

    def _require_reset(self, what: str) -> None:
        if self.world is None:
            raise StopNetError(f"call reset() before {what}()")

    def step(self, action):
        self._require_reset("step")
        accel, steer = self._check_action(action)
        moved_before = self.progress_m
        red_run = self._simulate(accel, steer)
        lateral = self._update_progress()
        off_route = lateral > 8.0
        rewards = {
            "progress": float(
                np.clip((self.progress_m - moved_before) / (10.0 * self.sim_dt * self.frames_per_action), -1.0, 1.0)
            )
            * self.weights["progress"],
            "collision": -self.weights["collision"] if self.crashed else 0.0,
            "comfort": -self.weights["comfort"]
            * float((accel / ACCEL_RANGE[1]) ** 2 + (steer / STEER_RANGE[1]) ** 2)
            / 2,
            "off_route": -self.weights["off_route"] if off_route else 0.0,
        }
        self.steps += 1
        goal = self.progress_m >= self.goal
        terminated = bool(self.crashed or goal or off_route)
        truncated = bool(self.t >= self.duration - 1e-9 or (self.log is not None and self.world.done))
        obs = self._observe()
        info = self._info(rewards, goal, red_run)
        info["off_route"] = bool(off_route)
        return obs, float(sum(rewards.values())), terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() needs render_mode='rgb_array' at make; returning None")
            return None
        self._require_reset("render")
        if self._renderer is None:
            self._renderer = CrowdRenderer(self.render_size, self.data_config.fov_m)
        boxes, kinds, _, _ = self.world.boxes_kinds()
        lights = self.world.lights
        overlay_pose = (self.ego.position.copy(), float(self.ego.heading), self.data_config.fov_m)
        road_pts = (
            None
            if self.umap is not None
            else (self.static.road_points, self.static.road_type, self.static.road_polyline_id)
        )
        return self._renderer.render(
            self.ego.position, self.umap, road_pts, boxes, kinds, self.static.light_xy, lights, self.ego,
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
        hist = [None] * (self.data_config.history_steps - len(self._history)) + list(self._history)
        return assemble_scene(hist, None, self.ego_id, self.data_config, self.static, self._scene_id(), self._source())

    def oracle_scene(self) -> Scene:
        """``current_scene`` with agent_future from rolling a copy of the crowd forward (ego at constant velocity)."""
        self._require_reset("oracle_scene")
        twin = self.world.clone()
        ego_state = self._ego_state()
        v = ego_state[5:7].astype(np.float64)
        box = self._ego_box()
        future: list[Snapshot | None] = []
        wanted = {k: i for i, k in enumerate(self.future_steps_idx)}
        future = [None] * len(wanted)
        for k in range(1, max(self.future_steps_idx) + 1):
            box = box.copy()
            box[:2] += v * self.sim_dt
            twin.step(self.sim_dt, self._ego_seen(EgoObstacle(box, v)), spawn=False)
            if k in wanted:
                st = ego_state.copy()
                st[:2] = box[:2]
                st[7:9] = 0.0
                future[wanted[k]] = _with_ego(twin.snapshot(), self.ego_id, st)
            if isinstance(twin, LogReplay) and twin.done and k < max(self.future_steps_idx):
                break
        hist = [None] * (self.data_config.history_steps - len(self._history)) + list(self._history)
        return assemble_scene(
            hist, future, self.ego_id, self.data_config, self.static, self._scene_id(), self._source()
        )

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

    def _simulate(self, accel: float, steer: float) -> bool:
        """Run frames_per_action sim steps; return whether the ego ran a red light."""
        red_run = False
        s_prev = self._route_progress_estimate()
        for _ in range(self.frames_per_action):
            self.ego.act({"acceleration": accel, "steering": steer})
            self.ego.step(self.sim_dt)
            self.ego.speed = max(self.ego.speed, 0.0)
            vel = self.ego.velocity.copy()
            self._ego_acc = (vel - self._prev_vel) / self.sim_dt
            self._prev_vel = vel
            self.world.step(self.sim_dt, self._ego_seen())
            self.t += self.sim_dt
            self._frame += 1
            if self._frame % self.record_every == 0:
                self._record()
            if not self.crashed:
                self._check_collision()
            s_now = self._route_progress_estimate()
            red_run |= self._ran_red(s_prev, s_now)
            s_prev = s_now
        return red_run

    def _check_collision(self) -> None:
        boxes, kinds, ids, _ = self.world.boxes_kinds()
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
        if self.umap is None or len(self.route_stops) == 0:
            return False
        crossed = (self.route_stops[:, 0] > s_before) & (self.route_stops[:, 0] <= s_after)
        if not crossed.any():
            return False
        groups = self.world.group_states()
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
        s, lateral, idx = self._project(self.ego.position)
        self._route_idx = idx
        self.progress_m = max(self.progress_m, s)
        return lateral

    # ------------------------------------------------------------------ state, history, observation
    def _ego_box(self) -> np.ndarray:
        return np.array([*self.ego.position, self.ego.heading, self.ego.LENGTH, self.ego.WIDTH], np.float64)

    def _ego_obstacle(self) -> EgoObstacle:
        return EgoObstacle(self._ego_box(), self.ego.velocity.copy())

    def _ego_seen(self, ego: EgoObstacle | None = None) -> EgoObstacle | None:
        """The ego (now, or the given obstacle) as the crowd sees it under ``crowd_reaction`` (None for "none")."""
        if self.crowd_reaction == "none":
            return None
        ego = ego or self._ego_obstacle()
        return EgoObstacle(ego.box, ego.velocity, self.crowd_reaction)

    def _ego_state(self) -> np.ndarray:
        h = float(hw_utils.wrap_to_pi(self.ego.heading))
        v = self.ego.velocity
        return np.array(
            [*self.ego.position, h, self.ego.LENGTH, self.ego.WIDTH, v[0], v[1], *self._ego_acc], np.float32
        )

    def _record(self) -> None:
        self._history.append(_with_ego(self.world.snapshot(), self.ego_id, self._ego_state()))

    def _record_if_empty(self) -> None:
        if not self._history:
            self._record()

    def _prefill_replay_history(self) -> None:
        """For log replay: the logged past before the start, with the ego at its logged states."""
        log, e = self.log, self.log.ego_index
        start = self.world.index
        for k in range(self.data_config.history_steps - 1, -1, -1):
            i = start - k * self.record_every
            if i < 0:
                continue
            replay = LogReplay(log, self.sim_dt)
            replay.index = i
            snap = replay.snapshot()
            if log.valid[e, i]:
                snap = _with_ego(snap, self.ego_id, log.states[e, i])
            elif k > 0:
                continue
            self._history.append(snap)
        self._history[-1] = _with_ego(self.world.snapshot(), self.ego_id, self._ego_state())

    def _scene_id(self) -> str:
        return f"crowd-{self._source()}-e{self._episode}-t{self.t:.1f}"

    def _source(self) -> str:
        return "sim" if self.log is None else f"replay-{self.log.source}"

    def _observe(self) -> np.ndarray:
        if self.observation_mode == "kinematics":
            snap = self._history[-1]
            return kinematics(snap.ids, snap.kinds, snap.states, self.ego_id, self.data_config, self.kinematics_agents)
        scene = self.current_scene()
        if self._drivable is None:
            self._drivable = DrivableRaster(self._drivable_world)
        road = self._drivable.sample(self.ego.position, float(self.ego.heading), self.data_config.occupancy_grid)
        predicted = None
        if self.observation_mode == "predicted_occupancy":
            predicted = self._predict(scene)
        return occupancy_image(scene, self.data_config, road, predicted)

    def _predict(self, scene: Scene) -> np.ndarray:
        cfg = self.data_config
        name = getattr(self.predictor, "name", type(self.predictor).__name__)
        inp = self.oracle_scene() if name == "oracle" else scene
        t0 = time.perf_counter()
        pred = self.predictor.predict(inp)
        self.predictor_latency_ms = (time.perf_counter() - t0) * 1e3
        shape = (cfg.num_occupancy_classes, cfg.future_steps, cfg.occupancy_size, cfg.occupancy_size)
        pred.validate(inp, occupancy_shape=shape if pred.occupancy is not None else None, name=name)
        occ = pred.occupancy
        if occ is None:
            occ = trajectories_to_occupancy(inp, pred.trajectories, pred.probabilities, cfg, stddevs=pred.stddevs)
        self._overlay = occ.max(axis=1)
        return occ

    def _info(self, rewards: dict[str, float], goal: bool, red_run: bool) -> dict:
        info = {
            "collision": bool(self.crashed),
            "collision_with": self.collision_with,
            "progress_m": float(self.progress_m),
            "goal_m": float(self.goal),
            "ego_speed": float(self.ego.speed),
            "rewards": rewards,
            "goal_reached": bool(goal),
            "red_light_violation": bool(red_run),
            "time_s": float(self.t),
            "agents": int(len(self._history[-1].ids) - 1) if self._history else 0,
            "agent_collisions": int(len(self.world.collision_pairs())),
        }
        if self.predictor is not None and self.timing_in_info:
            info["predictor_latency_ms"] = float(self.predictor_latency_ms)
        return info

    def _route_geometry(self, segs: list[int], s0: float) -> tuple[np.ndarray, np.ndarray]:
        """(route polyline [P, 2] from the ego start, stop lines [(arc length, light group)] along it)."""
        um = self.umap
        full = um.route_polyline(segs)
        cum = _arc_length(full)
        start = int(np.searchsorted(cum, s0))
        route = full[start:]
        stops, base = [], 0.0
        for seg in segs:
            if um.seg_light[seg] >= 0:
                stops.append((base + um.seg_stop_s[seg] - s0, um.seg_light[seg]))
            base += um.seg_len[seg]
        return route, np.array(stops, np.float64).reshape(-1, 2)


def _with_ego(snap: Snapshot, ego_id: int, state: np.ndarray) -> Snapshot:
    keep = snap.ids != ego_id
    ids, kinds, states = ego_snapshot_row(ego_id, state)
    return Snapshot(
        np.r_[snap.ids[keep], ids],
        np.r_[snap.kinds[keep], kinds],
        np.concatenate([snap.states[keep], states]),
        snap.light_state,
    )


def _arc_length(line: np.ndarray) -> np.ndarray:
    """float64 [P] cumulative length along a polyline [P, 2]."""
    if len(line) == 0:
        return np.zeros(1)
    return np.r_[0.0, np.cumsum(np.hypot(*np.diff(line, axis=0).T))]


def _polygon_boxes(polys: list[np.ndarray]) -> np.ndarray:
    """[n, 5] oriented boxes of rectangles given by their 4 corners in order."""
    out = []
    for p in polys:
        a, b = p[1] - p[0], p[2] - p[1]
        out.append([*p.mean(0), np.arctan2(a[1], a[0]), np.hypot(*a), np.hypot(*b)])
    return np.array(out, np.float64).reshape(-1, 5)


def _lane_boxes(static: StaticMap) -> np.ndarray:
    """[n, 5] drivable-area boxes around every lane-centre point of a logged map (4 m wide)."""
    from stopnet.types import RoadType

    pts, pid = static.road_points.astype(np.float64), static.road_polyline_id
    lane = static.road_type == int(RoadType.LANE_CENTER)
    p, q = pts[:-1], pts[1:]
    ok = lane[:-1] & lane[1:] & (pid[:-1] == pid[1:])
    d = q[ok] - p[ok]
    length = np.hypot(*d.T)
    return np.column_stack([(p[ok] + q[ok]) / 2, np.arctan2(d[:, 1], d[:, 0]), length + 0.5, np.full(ok.sum(), 4.0)])
