"""What an RL policy's action means: raw controls, highway-env-style meta-actions, a planner candidate, or a residual.

A policy trained on StopNetCrowd-v0 acts in one of ``ACTION_MODES``; each turns the policy's
action, the Scene and the route into the physical control (acceleration [m/s^2], steering [rad])
the env applies (``eval.sb3_actions`` wraps the env with it, for training and the harness alike):

* ``continuous``: Box(-1, 1, (2,)), the env's own normalised (acceleration, steering).
* ``meta``: Discrete(5), highway-env's ``DiscreteMetaAction`` set and order: 0 ``lane_left``,
  1 ``keep``, 2 ``lane_right``, 3 ``faster``, 4 ``slower`` (``META_ACTIONS``). The driver keeps a
  target speed (one of ``MetaActionConfig.target_speeds``) and a target lateral offset from the
  route (one of ``lateral_offsets``, + to the left); an action moves one of them one step (at the
  ends it stays). The targets become one candidate of ``planners.candidates`` (the S-curve to the
  offset, the jerk-limited speed profile), which ``planners.control.TrackingController`` tracks.
  The first step of an episode starts at the target speed nearest the ego's speed, offset 0.
* ``pick``: Discrete(K), one of the occupancy planner's K candidates (``planners.candidates``
  with its default ``CandidateConfig``: 7 lateral offsets x (6 speed fractions + the hard stop),
  K = 49), index k = offset_index * 7 + speed_index in ``generate_candidates``' order, the hard
  stop last in each offset's block; ``pick_candidate_names`` names them. The candidate is
  generated from the ego's state now and tracked by ``planners.control.TrackingController``, like
  the planner's own choice (an infeasible one too: the controller clips to its limits). The policy
  does the planner's selection; nothing scores the candidates for it.
* ``residual``: Box(-1, 1, (2,)), a correction to the occupancy planner's control: the planner
  plans on the occupancy the policy observes (its predicted channels, 8-bit), and the control is
  ``planner + action * (ResidualConfig.accel, ResidualConfig.steer)``, so action 0 drives exactly as
  the planner does on that grid. The env clips the sum to its action ranges.

Dimension letters: C occupancy classes, T future steps, H, W grid cells.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from gymnasium import spaces

from planners.base import EgoState, Plan, default_route, ego_state
from planners.candidates import CandidateConfig, RoutePath, generate_candidates, local_route
from planners.control import ControllerConfig, TrackingController
from planners.occupancy_planner import OccupancyPlanner
from planners.scoring import ScoringConfig
from stopnet.config import DataConfig
from stopnet.errors import ConfigError
from stopnet.prediction import Prediction
from stopnet.scene import Scene

ACTION_MODES = ("continuous", "meta", "pick", "residual")
META_ACTIONS = ("lane_left", "keep", "lane_right", "faster", "slower")  # highway-env's DiscreteMetaAction order


def action_space(mode: str) -> spaces.Space:
    """The policy's action space in ``mode``; ConfigError for an unknown mode."""
    if mode == "meta":
        return spaces.Discrete(len(META_ACTIONS))
    if mode == "pick":
        return spaces.Discrete(PickConfig().num_candidates)
    if mode in ("continuous", "residual"):
        return spaces.Box(-1.0, 1.0, (2,), np.float32)
    raise ConfigError(f"unknown action mode {mode!r}; choose one of {ACTION_MODES}")


def action_names(mode: str) -> tuple[str, ...]:
    """Names of the action's components, as the rerun recording logs them (``policy/action/<name>``)."""
    return {
        "continuous": ("accel", "steer"),
        "meta": ("meta",),
        "pick": ("pick",),
        "residual": ("residual_accel", "residual_steer"),
    }[mode]


@dataclass(frozen=True)
class MetaActionConfig:
    """Targets the meta-actions step through.

    Attributes:
        target_speeds: speeds ``faster`` / ``slower`` step through [m/s], increasing.
        lateral_offsets: offsets from the route centre line ``lane_left`` / ``lane_right`` step
            through [m] (+ to the left), increasing, containing 0.
        candidates: the candidate settings the targets are turned into a trajectory with.
        controller: the tracking controller's gains and limits.
    """

    target_speeds: tuple[float, ...] = (0.0, 2.5, 5.0, 7.5, 10.0)  # [m/s]
    lateral_offsets: tuple[float, ...] = (-1.75, -0.75, 0.0, 0.75, 1.75)  # [m]
    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        for name in ("target_speeds", "lateral_offsets"):
            v = np.asarray(getattr(self, name), np.float64)
            if v.size == 0 or not np.all(np.diff(v) > 0) or not np.isfinite(v).all():
                raise ConfigError(f"MetaActionConfig.{name} must be finite and increasing, got {getattr(self, name)}")
        if min(self.target_speeds) < 0 or max(self.target_speeds) > self.candidates.max_speed:
            raise ConfigError(
                f"MetaActionConfig.target_speeds must lie in [0, {self.candidates.max_speed}] m/s "
                f"(the candidates' max_speed), got {self.target_speeds}"
            )
        if 0.0 not in self.lateral_offsets:
            raise ConfigError(
                f"MetaActionConfig.lateral_offsets must contain 0 (the route), got {self.lateral_offsets}"
            )


class MetaActionDriver:
    """Meta-action index -> (acceleration, steering): a target speed and offset, tracked (module docstring)."""

    def __init__(self, config: MetaActionConfig | None = None) -> None:
        self.config = config or MetaActionConfig()
        self.controller = TrackingController(self.config.controller)
        self.reset()

    def reset(self) -> None:
        """Forget the targets (call at the start of an episode)."""
        self.speed_index: int | None = None
        self.offset_index = self.config.lateral_offsets.index(0.0)

    @property
    def targets(self) -> tuple[float, float]:
        """(target speed [m/s], target lateral offset [m]); the speed is NaN before the first step."""
        v = np.nan if self.speed_index is None else self.config.target_speeds[self.speed_index]
        return v, self.config.lateral_offsets[self.offset_index]

    def control(self, action: int, scene: Scene, route: np.ndarray | None) -> tuple[float, float]:
        """Apply meta-action ``action`` (an index of ``META_ACTIONS``) and return the control tracking the targets."""
        a = int(action)
        if not 0 <= a < len(META_ACTIONS):
            raise ConfigError(f"meta-action {action!r} is not an index of {META_ACTIONS}")
        cfg, state = self.config, ego_state(scene)
        if self.speed_index is None:
            self.speed_index = int(np.argmin(np.abs(np.asarray(cfg.target_speeds) - state.speed)))
        step = {"lane_left": (0, 1), "lane_right": (0, -1), "faster": (1, 0), "slower": (-1, 0)}.get(
            META_ACTIONS[a], (0, 0)
        )
        self.speed_index = int(np.clip(self.speed_index + step[0], 0, len(cfg.target_speeds) - 1))
        self.offset_index = int(np.clip(self.offset_index + step[1], 0, len(cfg.lateral_offsets) - 1))
        v, d = self.targets
        cc = cfg.candidates
        one = replace(cc, lateral_offsets=(d,), speed_fractions=(v / cc.max_speed,))
        return track_candidate(self.controller, state, route, one, 0)  # of [the target profile, the hard stop]


def track_candidate(
    controller: TrackingController, state: EgoState, route: np.ndarray | None, config: CandidateConfig, k: int
) -> tuple[float, float]:
    """(acceleration, steering) tracking candidate ``k`` of ``generate_candidates`` (no stop line) along ``route``."""
    path = RoutePath(default_route(state) if route is None else local_route(route, state.xy))
    cands = generate_candidates(state, path, config)
    return controller.control(state, cands.poses[k], cands.speeds[k], cands.times)


@dataclass(frozen=True)
class PickConfig:
    """The candidates a ``pick`` action chooses among and how they are tracked.

    Attributes:
        candidates: the candidate set (default: the occupancy planner's).
        controller: the tracking controller's gains and limits (default: the planner's).
    """

    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    @property
    def num_candidates(self) -> int:
        """K = offsets x (speed fractions + the hard stop)."""
        c = self.candidates
        return len(c.lateral_offsets) * (len(c.speed_fractions) + 1)


def pick_candidate_names(config: PickConfig | None = None) -> tuple[str, ...]:
    """[K] "d=+0.75m,v=6.0m/s" (or "v=stop") for each pick action, in index order."""
    c = (config or PickConfig()).candidates
    speeds = [f"v={f * c.max_speed:.1f}m/s" for f in c.speed_fractions] + ["v=stop"]
    return tuple(f"d={d:+.2f}m,{v}" for d in c.lateral_offsets for v in speeds)


class PickDriver:
    """Pick-action index -> (acceleration, steering) tracking that candidate (module docstring)."""

    def __init__(self, config: PickConfig | None = None) -> None:
        self.config = config or PickConfig()
        self.controller = TrackingController(self.config.controller)

    def reset(self) -> None:
        """Nothing to forget: a pick depends only on the state now."""

    def control(self, action: int, scene: Scene, route: np.ndarray | None) -> tuple[float, float]:
        a, K = int(action), self.config.num_candidates
        if not 0 <= a < K:
            raise ConfigError(f"pick action {action!r} is not a candidate index in [0, {K})")
        return track_candidate(self.controller, ego_state(scene), route, self.config.candidates, a)


@dataclass(frozen=True)
class ResidualConfig:
    """Scale of a residual action: action 1 adds this much to the planner's control.

    Attributes:
        accel: [m/s^2] per unit of the first action component.
        steer: [rad] per unit of the second.
    """

    accel: float = 2.0  # [m/s^2]
    steer: float = 0.15  # [rad]

    def __post_init__(self) -> None:
        if not (self.accel > 0 and self.steer > 0 and np.isfinite([self.accel, self.steer]).all()):
            raise ConfigError(f"ResidualConfig needs accel > 0 and steer > 0, got {self.accel}, {self.steer}")


def observed_occupancy(observation: np.ndarray, data_config: DataConfig) -> np.ndarray:
    """float32 [C, T, H, W] in [0, 1]: the predicted block of a ``predicted_occupancy`` observation uint8 [C * T + C + 1, H, W]."""
    C, T = data_config.num_occupancy_classes, data_config.future_steps
    obs = np.asarray(observation)
    if obs.ndim != 3 or obs.shape[0] != C * T + C + 1:
        raise ConfigError(
            f"a predicted_occupancy observation of {C} classes x {T} steps has {C * T + C + 1} channels, got shape {obs.shape}"
        )
    return (obs[: C * T].astype(np.float32) / 255.0).reshape(C, T, *obs.shape[1:])


class ResidualDriver:
    """(residual action, observation) -> the occupancy planner's control plus the scaled residual."""

    def __init__(
        self, data_config: DataConfig, config: ResidualConfig | None = None, scoring: ScoringConfig | None = None
    ) -> None:
        self.data_config = data_config
        self.config = config or ResidualConfig()
        self.planner = OccupancyPlanner(data_config, scoring)
        self.last_plan: Plan | None = None

    def reset(self) -> None:
        self.planner.reset()
        self.last_plan = None

    def control(
        self, action: np.ndarray, scene: Scene, route: np.ndarray | None, observation: np.ndarray
    ) -> tuple[float, float]:
        """The planner's (acceleration, steering) on the observed occupancy, plus ``action`` [2] scaled."""
        r = np.asarray(action, np.float64).reshape(-1)
        if r.shape != (2,) or not np.isfinite(r).all():
            raise ConfigError(f"a residual action is 2 finite numbers in [-1, 1], got {action!r}")
        r = np.clip(r, -1.0, 1.0)
        occ = observed_occupancy(observation, self.data_config)
        self.last_plan = self.planner.plan(scene, Prediction(occ, None, None, None), route)
        accel, steer = self.last_plan.control
        return accel + r[0] * self.config.accel, steer + r[1] * self.config.steer
