"""One closed-loop episode: env -> Scene -> Predictor -> Planner -> control -> env, with metrics.

Everything here runs inside a worker process of ``eval.closed_loop`` (or in-process with one
worker). ``run_episode(spec)`` never raises: a failure becomes a row with ``status: "error"``, the
seed and the traceback, so one crashing episode cannot lose the others.

Metrics per episode (from the Scene before each step and the env's ``info`` after it):
    collision, collision_class, collision_pedestrian: what the env reported.
    collision_type, at_fault, collision_delta_v, no_ego_at_fault_collisions, drivable_area_compliance,
        driving_direction_compliance, time_to_collision_within_bound, speed_limit_compliance,
        ego_is_comfortable (and comfort), ego_progress_along_route_m, ...: nuPlan's metrics, defined
        in ``eval.nuplan_metrics`` (at_fault by nuPlan's collision classes); the progress ratio
        against the oracle and the CLS-like ``score`` are added at summary time.
    progress_m, success: metres along the route; goal reached without a collision.
    min_distance_m: smallest gap between the ego box and any agent box (exact box distance).
    min_ttc_s: smallest constant-velocity time to collision over the next 3 s (box overlap
        sampled every 0.1 s; 3 s = none), ttc_below_1_5s_frac: share of steps with TTC < 1.5 s.
    rms_jerk, max_abs_accel: longitudinal comfort from the ego speed series [m/s^3, m/s^2].
    env_agents: background agents the env actually holds at reset (``agents`` is the target; a
        full map or a replayed log holds a different number).
    predictor_latency_ms / planner_latency_ms: p50 / p99 / mean of the wall time per step, and the
        raw samples (``*_samples_ms``) so a configuration's percentiles pool every step.
"""

from __future__ import annotations

import os
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from eval import nuplan_metrics
from planners.base import Planner
from planners.no_prediction import NoPredictionPlanner
from planners.occupancy_planner import OccupancyPlanner
from planners.scoring import ScoringConfig
from planners.trajectory_planner import TrajectoryPlanner
from stopnet.cli import rss_mb
from stopnet.config import DataConfig
from stopnet.geometry import box_distance, boxes_overlap
from stopnet.prediction import Predictor, make_predictor, warm_up
from stopnet.scene import HEADING, LENGTH, VX, VY, WIDTH, Scene, X, Y

TTC_HORIZON_S = 3.0  # [s]
TTC_DT_S = 0.1  # [s]
TTC_REACH_M = 40.0  # [m] agents farther than this cannot collide within the TTC horizon

# The crowd the harness drives in unless told otherwise (its --jaywalker-share, --pedestrian-share).
CROWD_DEFAULTS = {"jaywalker_share": 0.3, "pedestrian_share": 0.4}
# Classes the stopnet predictor also renders from its trajectory head (the harness's --trajectory-classes).
STOPNET_TRAJECTORY_CLASSES = ("pedestrian", "cyclist")

# Planner factories by name: f(data_config, scoring) -> Planner. "sb3:PATH" is handled separately.
PLANNER_FACTORIES = {
    "occupancy": lambda cfg, scoring: OccupancyPlanner(cfg, scoring),
    "trajectory": lambda cfg, scoring: TrajectoryPlanner(cfg, scoring),
    "no_prediction": lambda cfg, scoring: NoPredictionPlanner(),
}


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything a worker needs to run one episode (picklable).

    Attributes:
        planner: planner name (PLANNER_FACTORIES) or "sb3:PATH".
        predictor: predictor name, or "none".
        agents: background agents of the env.
        seed: env reset seed.
        max_steps: policy steps at most (the episode's time budget).
        data_config: DataConfig.to_dict() shared by env, predictor and planner.
        model: StopNet model name or path (for predictor "stopnet").
        trajectory_classes: occupancy classes or agent types the "stopnet" predictor also renders
            from its trajectory head (``stopnet.predictors.stopnet_model``), e.g. ("pedestrian", "cyclist").
        device: torch device for learned predictors.
        trust_pickle: an ``sb3:`` planner may load SB3's pickle format (``planners.sb3_policy``).
        policy_frequency: planner / action rate [Hz].
        goal_m: route distance to the goal [m].
        map_grid: intersections per side of the env map (fixed, so more agents = denser).
        crowd_reaction: how the background agents react to the ego after the warm-up, the env's
            ``crowd_reaction``: "all" (they yield to it), "follow" (only followers in its lane see
            it), "none" (nobody does).
        suite: the suite this episode belongs to (``envs.scenarios.SUITES``), or None.
        family: the scenario family of the episode (``envs.scenarios.FAMILIES``), None for the
            plain crowd; its route and goal are the family's (``goal_m`` is not used).
        difficulty: the family's difficulty in [0, 1].
        rerun: write a rerun recording of this episode to this path ("" = none).
        rerun_steps: log at most this many steps to the recording.
        env_kwargs: extra StopNetCrowd-v0 keyword arguments.
        scoring: ``ScoringConfig`` fields the sampling planners use instead of their defaults
            (``ScoringConfig.with_overrides``), e.g. {"occupancy_floor": 0.3}; {} = the defaults.
    """

    planner: str
    predictor: str
    agents: int
    seed: int
    max_steps: int
    data_config: dict
    model: str = "crowd"
    trajectory_classes: tuple[str, ...] = ()
    device: str = "cpu"
    trust_pickle: bool = False
    policy_frequency: int = 10
    goal_m: float = 120.0
    map_grid: int = 3
    crowd_reaction: str = "all"
    suite: str | None = None
    family: str | None = None
    difficulty: float = 0.5
    rerun: str = ""
    rerun_steps: int = 100
    env_kwargs: dict = field(default_factory=dict)
    scoring: dict = field(default_factory=dict)

    @property
    def key(self) -> tuple:
        return episode_key(self.__dict__)

    def identity(self) -> dict:
        """The fields every result row of this episode starts with (what it is, not how it went)."""
        names = ("planner", "predictor", "agents", "seed", "suite", "family", "difficulty")
        return {n: getattr(self, n) for n in names}


def episode_key(row: dict) -> tuple:
    """What identifies an episode of a sweep, from a spec's fields or a result row: (planner, predictor, agents, family, seed)."""
    return (row["planner"], row["predictor"], row["agents"], row.get("family"), row["seed"])


# Called after every env step of every episode in this process (the sweep's step counter), or None.
STEP_HOOK: Callable[[], None] | None = None


# ---------------------------------------------------------------------- construction (cached per process)
_PREDICTORS: dict[tuple, Predictor] = {}


def build_predictor(
    name: str,
    data_config: DataConfig,
    model: str = "crowd",
    device: str = "cpu",
    trajectory_classes: tuple[str, ...] = (),
) -> Predictor:
    """A predictor by name for ``data_config`` (None: its own), cached per process (a model loads once per worker).

    ``model``, ``device`` and ``trajectory_classes`` are the learned (``stopnet``) predictor's options.
    """
    key = (name, model, device, data_config, tuple(trajectory_classes))
    if key not in _PREDICTORS:
        options = dict(model=model, device=device, trajectory_classes=trajectory_classes) if name == "stopnet" else {}
        _PREDICTORS[key] = make_predictor(name, data_config=data_config, **options)
    return _PREDICTORS[key]


def build_planner(name: str, data_config: DataConfig, scoring: dict | None = None) -> Planner:
    """Planner ``name`` for ``data_config``; ``scoring``: ScoringConfig overrides of the sampling planners."""
    if name not in PLANNER_FACTORIES:
        raise KeyError(f"unknown planner {name!r}; choose one of {sorted(PLANNER_FACTORIES)} or sb3:PATH")
    return PLANNER_FACTORIES[name](data_config, ScoringConfig().with_overrides(scoring or {}))


def env_options(spec: EpisodeSpec, data_config: DataConfig) -> dict:
    """The StopNetCrowd-v0 options of this spec's episodes (duration = max_steps / policy_frequency), less
    the observation and predictor; ``eval.train_sb3`` trains in the same env."""
    kwargs = dict(
        agents=spec.agents,
        simulation_frequency=max(10, spec.policy_frequency),
        policy_frequency=spec.policy_frequency,
        duration=spec.max_steps / spec.policy_frequency,
        goal_distance=spec.goal_m,
        data_config=data_config,
        map_grid=(spec.map_grid, spec.map_grid),
        crowd_reaction=spec.crowd_reaction,
        scenario_family=spec.family,
        difficulty=spec.difficulty,
    )
    kwargs.update(spec.env_kwargs)
    return kwargs


def make_env(
    spec: EpisodeSpec, data_config: DataConfig, observation: str = "kinematics", predictor: Predictor | None = None
):
    """A StopNetCrowd-v0 env for this spec (``env_options``)."""
    import gymnasium as gym

    from envs.registration import register_envs

    register_envs()  # what `import envs` does (explicit: works however envs is found on the path)
    return gym.make("StopNetCrowd-v0", observation=observation, predictor=predictor, **env_options(spec, data_config))


# ---------------------------------------------------------------------- per-step metrics
def _boxes(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ego box [5], other boxes [A', 5], other velocities [A', 2]) of the agents observed now."""
    cur = scene.current_state.astype(np.float64)
    ego = scene.ego_index
    others = scene.current_valid & ~scene.agent_is_ego
    cols = [X, Y, HEADING, LENGTH, WIDTH]
    return cur[ego, cols], cur[others][:, cols], cur[others][:, [VX, VY]]


def time_to_collision(scene: Scene) -> float:
    """Constant-velocity time to the first ego-agent box overlap within TTC_HORIZON_S [s] (the horizon if none)."""
    ego_box, boxes, vel = _boxes(scene)
    ego_v = scene.current_state[scene.ego_index, [VX, VY]].astype(np.float64)
    near = np.hypot(boxes[:, 0], boxes[:, 1]) < TTC_REACH_M
    if not near.any():
        return TTC_HORIZON_S
    boxes, vel = boxes[near], vel[near]
    t = np.arange(0.0, TTC_HORIZON_S + 1e-9, TTC_DT_S)  # [S]
    other = np.broadcast_to(boxes, (t.size, *boxes.shape)).copy()  # [S, A, 5]
    other[..., :2] += t[:, None, None] * vel[None]
    ego = np.broadcast_to(ego_box, other.shape).copy()
    ego[..., :2] += t[:, None, None] * ego_v
    hit = boxes_overlap(ego, other).any(1)  # [S]
    return float(t[np.argmax(hit)]) if hit.any() else TTC_HORIZON_S


def _percentiles(samples: list[float]) -> dict[str, float | None]:
    if not samples:
        return {"p50": None, "p99": None, "mean": None}
    a = np.asarray(samples)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}


# ---------------------------------------------------------------------- the episode
def run_episode(spec: EpisodeSpec) -> dict:
    """Run one episode; a dict row (see the module docstring), ``status`` "ok" or "error"."""
    t_start = time.perf_counter()
    row: dict = {**spec.identity(), "pid": os.getpid(), "rss_mb_start": rss_mb()}
    try:
        row.update(_run(spec))
        row["status"] = "ok"
    except Exception as e:  # noqa: BLE001  (the row carries the error; the sweep goes on)
        row.update(status="error", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc(limit=8))
    row["rss_mb_end"] = rss_mb()
    row["wall_s"] = time.perf_counter() - t_start
    return row


def _run(spec: EpisodeSpec) -> dict:
    cfg = DataConfig.from_dict(spec.data_config)
    sb3 = spec.planner.startswith("sb3:")
    predictor = (
        None
        if spec.predictor == "none"
        else build_predictor(spec.predictor, cfg, spec.model, spec.device, spec.trajectory_classes)
    )
    if sb3:
        from planners.sb3_policy import SB3Policy

        policy = SB3Policy.load(spec.planner[4:], device=spec.device, trust_pickle=spec.trust_pickle)
        from eval.sb3_actions import wrap_actions

        env = make_env(spec, cfg, observation=policy.observation, predictor=predictor)
        env = wrap_actions(env, policy.action, cfg, policy.planner_scoring)
        planner = None
    else:
        policy = None
        env = make_env(spec, cfg)
        planner = build_planner(spec.planner, cfg, spec.scoring)
        getattr(planner, "reset", lambda: None)()
    u = env.unwrapped
    rec = None
    try:
        obs, info = env.reset(seed=spec.seed)
        if spec.rerun:
            from eval.closed_loop_recording import EpisodeRecording

            rec = EpisodeRecording(
                spec.rerun,
                u,
                cfg,
                observation=policy.observation if sb3 else None,
                action=policy.action if sb3 else None,
            )
        env_agents = int(info["agents"])
        warm_up(predictor, u.current_scene())  # one-off costs (and the fast path's speed check) untimed
        pred_ms: list[float] = []
        plan_ms: list[float] = []
        speeds: list[float] = [float(info["ego_speed"])]
        min_dist, ttcs, scene_agents, red = np.inf, [], [], 0
        dt = 1.0 / spec.policy_frequency
        ego_rec = nuplan_metrics.EgoRecorder.from_env(u, dt)  # per-step ego records (world frame)
        ego_rec.record_env(u)
        speed_limit = float(getattr(u, "speed_limit_mps", None) or nuplan_metrics.SPEED_LIMIT_MPS)
        nuplan_ttcs: list[float] = []
        collision = None
        steps, terminated, truncated = 0, False, False
        scene = None
        while steps < spec.max_steps and not (terminated or truncated):
            scene = u.current_scene()
            ego_box, boxes, _ = _boxes(scene)
            if len(boxes):
                min_dist = min(min_dist, float(box_distance(ego_box, boxes).min()))
            ttcs.append(time_to_collision(scene))
            nuplan_ttcs.append(nuplan_metrics.time_to_collision(scene, ego_rec.last_wide_view))
            ego_before = nuplan_metrics.ego_state_env(u)
            scene_agents.append(scene.num_agents)
            prediction, plan = None, None
            if policy is not None:
                t0 = time.perf_counter()
                action = policy.predict(obs)
                plan_ms.append((time.perf_counter() - t0) * 1e3)
            else:
                if predictor is not None:
                    inp = u.scene_for(predictor, scene)  # the oracle reads the rolled-forward future
                    t0 = time.perf_counter()
                    prediction = predictor.predict(inp)  # output occupancy leaves the ego out
                    pred_ms.append((time.perf_counter() - t0) * 1e3)
                t0 = time.perf_counter()
                plan = planner.plan(scene, prediction, u.ego_route())
                plan_ms.append((time.perf_counter() - t0) * 1e3)
                action = u.control_to_action(*plan.control)
            if rec is not None and steps < spec.rerun_steps:
                rec.step(
                    steps * dt,
                    scene,
                    speeds[-1],
                    prediction,
                    plan,
                    predictor_ms=pred_ms[-1] if prediction is not None else _env_predictor_ms(u, policy),
                    planner_ms=plan_ms[-1],
                    observation=obs if policy is not None else None,
                    action=action if policy is not None else None,
                )
            obs, _, terminated, truncated, info = env.step(action)
            if policy is not None and u.predictor is not None:  # the env timed its predictor (not in info)
                pred_ms.append(float(u.predictor_latency_ms))
            if STEP_HOOK is not None:
                STEP_HOOK()
            speeds.append(float(info["ego_speed"]))
            red += int(info.get("red_light_violation", False))
            ego_rec.record_env(u)
            if info["collision"] and collision is None:
                hit_now = info.get("collision_with") or {}
                collision = nuplan_metrics.collision_from_env(ego_rec, u, hit_now, ego_before, scene)
            steps += 1
    finally:
        env.close()
        if rec is not None:
            rec.close()
    expert = getattr(u.background, "expert_progress_m", None)
    expert_progress = float(expert()) if callable(expert) else None
    collided = bool(info["collision"])
    hit = info.get("collision_with") or {}
    v = np.asarray(speeds)
    acc = np.diff(v) / dt
    jerk = np.diff(acc) / dt
    ttc = np.asarray(ttcs) if ttcs else np.array([TTC_HORIZON_S])
    return {
        "steps": steps,
        "sim_time_s": steps * dt,
        "collision": collided,
        "collision_class": hit.get("class") if collided else None,
        "collision_pedestrian": bool(collided and hit.get("class") == "pedestrian"),
        "progress_m": float(info["progress_m"]),
        "goal_m": float(info.get("goal_m", spec.goal_m)),
        "goal_reached": bool(info["goal_reached"]),
        "success": bool(info["goal_reached"] and not collided),
        "min_distance_m": None if not np.isfinite(min_dist) else min_dist,
        "min_ttc_s": float(ttc.min()),
        "ttc_below_1_5s_frac": float((ttc < 1.5).mean()),
        "rms_jerk": float(np.sqrt((jerk**2).mean())) if jerk.size else 0.0,
        "max_abs_accel": float(np.abs(acc).max()) if acc.size else 0.0,
        "mean_speed": float(v.mean()),
        "red_light_violations": red,
        **nuplan_metrics.episode_metrics(ego_rec.trace(), nuplan_ttcs, collision, speed_limit),
        "scene_agents_mean": float(np.mean(scene_agents)) if scene_agents else 0.0,
        "env_agents": env_agents,
        "expert_progress_m": expert_progress,  # log replays: the logged ego's progress, the score's reference
        "predictor_path": getattr(predictor, "path", None),  # StopNet: "fast-fp32" / "fast-bf16" / "reference"
        "predictor_latency_ms": _percentiles(pred_ms),
        "planner_latency_ms": _percentiles(plan_ms),
        "predictor_samples_ms": [round(x, 3) for x in pred_ms],
        "planner_samples_ms": [round(x, 3) for x in plan_ms],
    }


def _env_predictor_ms(env, policy) -> float | None:
    """The env's own predictor latency of the observation a policy reads now [ms] (None without one)."""
    return float(env.predictor_latency_ms) if policy is not None and env.predictor is not None else None
