"""Sample-and-score planning shared by the occupancy- and trajectory-aware planners.

Both planners generate the same candidates (``planners.candidates``) and add the same motion
costs; they differ only in how they estimate the collision risk of a candidate at its check
times, ``risk [M, S]`` (a class-weighted probability that something occupies the ego's
footprint). The total cost of candidate m is

    collision * sum_s gamma^t_s * risk[m, s] * dt_check      (risk-seconds, discounted)
  - progress * progress_end / (max_speed * horizon)
  + accel * mean((a / max_accel)^2) + jerk * mean((j / max_jerk)^2)
  + lateral * mean((kappa v^2 / max_lateral_accel)^2)
  + lane * mean((d / lane_width)^2) + switch * |d* - previous d*| / lane_width
  + speed_switch * |v_1s - previous v_1s| / max_speed   (hysteresis; v_1s: mean speed over the first second)
  + infeasible * [not feasible] + red_light * [crosses a red stop line within the horizon]
  + off_lane * [lateral target off the lanes that run the route's way]

The occupancy planner also has a hard safety fallback that no comfort or progress term can
outweigh (``CandidatePlanner.select``, ``emergency_fallback``): when even the least risky feasible
candidate has a mean risk of at least ``emergency_risk`` over the first ``emergency_horizon``
seconds, only the candidates within ``emergency_tolerance`` of that least near-term risk are
kept, and of those the one that travels least (the hard stop where it is among them). Without it
a saturated risk (1.0 on every candidate) leaves progress to decide, and the planner crept on
into what it had predicted (the stop-at-line profile, a few risk-seconds cheaper).

Dimension letters: M candidates, N candidate steps, S check times, C occupancy classes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, replace

import numpy as np

from planners.base import EgoState, Plan, default_route, ego_state
from planners.candidates import CandidateConfig, Candidates, RoutePath, generate_candidates, local_route
from planners.control import ControllerConfig, TrackingController
from planners.rules import lane_offsets_allowed, stop_line_gap
from stopnet.config import DataConfig
from stopnet.errors import ConfigError
from stopnet.prediction import Prediction
from stopnet.scene import Scene


@dataclass(frozen=True)
class ScoringConfig:
    """Cost weights and collision-check settings.

    Attributes:
        collision: weight of the discounted risk-seconds.
        progress: weight of the normalised progress (a reward).
        accel, jerk, lateral: comfort weights.
        lane: weight of the mean squared offset from the route [in lane widths].
        switch: weight of changing the lateral target from the previous plan.
        speed_switch: weight of changing the speed profile from the previous plan, measured as
            the mean speed over the first ``switch_horizon`` seconds (hysteresis against flipping
            between profiles from one replan to the next, e.g. between the stop-at-line profile,
            which creeps up to the line, and the comfortable stop).
        switch_horizon: [s] see ``speed_switch``.
        infeasible: cost added to candidates beyond the steering / lateral-acceleration limits.
        off_lane: cost added to candidates whose lateral target leaves the lanes that run the
            route's way (``planners.rules.lane_offsets_allowed``: oncoming lane, sidewalk).
        red_light: cost added to candidates whose front bumper passes a stop line at red
            (``planners.rules.stop_line_gap``); 0 disables the light rule.
        discount: gamma per second of the risk term (far predictions count less: the planner
            replans at the policy rate, so far-future uncertainty can still be reacted to).
        occupancy_floor, occupancy_full: soft threshold on class-weighted occupancy
            probabilities before they become risk (``calibrated``): below the floor they count as
            0, above ``full`` as 1, linear between. A probabilistic predictor spreads low
            probabilities around every agent (neighbouring lanes, intersections far ahead); these
            should not brake the ego, while confident occupancy still does. 0.075 / 0.4 was chosen
            for the bundled ``crowd`` model on the hard suite's tuning seeds (docs/closed_loop.md,
            "The soft threshold for the model whose head reads the modes"; 0.1 / 0.5 for the model
            before it, 0.5 / 0.9 before that). Binary grids (constant velocity, oracle) are
            unchanged where they are 0 or 1.
        own_box_classes: occupancy classes whose cells under the ego's current box the occupancy
            planner leaves out (self-occupancy of a learned model, which puts vehicle mass on the ego;
            ``planners.occupancy_planner``); () counts every cell. Other classes keep those cells: a
            pedestrian predicted to walk into a standing ego is a risk to move away from.
        check_stride: check the footprint every this many candidate steps (2 x 0.1 s = 0.2 s).
        lane_width: [m].
        class_weights: risk weight per occupancy class name (others weigh ``default_class_weight``).
        time_margin: [s] per occupancy class name: a check at time t also reads that class's
            grids predicted within t +- margin (``CandidatePlanner.check_steps``), so the ego
            keeps a time gap to where such an agent will be, not only a space gap. Without it the
            planner squeezes through a crosswalk 0.5 s ahead of a crossing group at 10 m/s (risk 0
            at every check), and when the group's next walker closes the gap only a hard stop on
            the crosswalk is left (``ped_group``, oracle: 19 of 50 collided, docs/closed_loop.md).
        front_margin, rear_margin, side_margin: growth of the ego box for collision checks [m].
            A negative ``rear_margin`` shrinks the box from the back: the default checks from
            0.4 m behind the centre forward, because occupancy arriving from behind is the
            followers' to avoid (braking cannot escape it, and counting it made the planner
            accelerate into the car ahead and brake again).
        emergency_horizon, emergency_risk, emergency_tolerance: the hard safety fallback of the
            module docstring ([s], mean class-weighted risk, risk);
            ``emergency_risk = inf`` disables it.
        The defaults of the risk and comfort terms (soft threshold 0.5 -> 0.9, discount 0.5 per
        second, speed_switch 1, jerk 2, rear_margin -2) were chosen on seeds 100-111 of the
        ``follow`` crowd at 200 agents with the 1,500-step ``crowd`` model, never on the evaluation
        seeds 0-9 (docs/closed_loop.md). The fallback's emergency_risk 0.9 (mean over the
        first second) was chosen on seeds 100-129 of the same crowd with the 8,000-step model:
        with 0.5 it braked hard for diffuse occupancy (progress 58.0 m, RMS jerk 10.3 against
        67.6 m, 6.9 with 0.9 and 69.7 m, 5.5 without the fallback).
    """

    collision: float = 40.0
    progress: float = 2.0
    accel: float = 0.2
    jerk: float = 2.0
    lateral: float = 0.3
    lane: float = 0.6
    switch: float = 0.3
    speed_switch: float = 1.0
    switch_horizon: float = 1.0  # [s]
    infeasible: float = 1000.0
    red_light: float = 100.0
    off_lane: float = 20.0
    discount: float = 0.5  # [1/s]
    occupancy_floor: float = 0.075
    occupancy_full: float = 0.4
    own_box_classes: tuple[str, ...] = ("vehicle",)
    check_stride: int = 2
    lane_width: float = 3.5  # [m]
    class_weights: dict[str, float] = field(default_factory=lambda: {"vehicle": 1.0, "pedestrian": 3.0})
    default_class_weight: float = 1.0
    time_margin: dict[str, float] = field(default_factory=lambda: {"pedestrian": 1.2})  # [s]
    front_margin: float = 1.0  # [m]
    rear_margin: float = -2.0  # [m] < 0: the rear of the box is left out (see the docstring)
    side_margin: float = 0.4  # [m]
    emergency_horizon: float = 1.0  # [s]
    emergency_risk: float = 0.9
    emergency_tolerance: float = 0.1

    def __post_init__(self) -> None:
        if self.check_stride < 1:
            raise ConfigError(f"ScoringConfig.check_stride must be >= 1, got {self.check_stride}")
        if not 0 < self.discount <= 1:
            raise ConfigError(f"ScoringConfig.discount must be in (0, 1], got {self.discount}")
        if not 0 <= self.occupancy_floor < self.occupancy_full <= 1:
            raise ConfigError(
                "ScoringConfig needs 0 <= occupancy_floor < occupancy_full <= 1, "
                f"got {self.occupancy_floor}, {self.occupancy_full}"
            )
        bad = {k: v for k, v in self.time_margin.items() if not (np.isfinite(v) and v >= 0)}
        if bad:
            raise ConfigError(f"ScoringConfig.time_margin must be finite and >= 0 seconds per class, got {bad}")
        if self.emergency_horizon <= 0 or self.emergency_risk <= 0 or self.emergency_tolerance < 0:
            raise ConfigError(
                "ScoringConfig needs emergency_horizon > 0, emergency_risk > 0 and emergency_tolerance >= 0, got "
                f"{self.emergency_horizon}, {self.emergency_risk}, {self.emergency_tolerance}"
            )

    def scalars(self) -> dict[str, float]:
        """Every scalar field by name (what an SB3 policy records of the planner it was trained on)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.type in ("float", "int")}

    def with_overrides(self, overrides: dict[str, float]) -> ScoringConfig:
        """A copy with the scalar fields in ``overrides`` replaced; ConfigError naming an unknown or non-scalar field."""
        scalar = self.scalars()
        bad = sorted(set(overrides) - set(scalar))
        if bad:
            raise ConfigError(
                f"ScoringConfig has no scalar field {', '.join(map(repr, bad))}; choose from {', '.join(sorted(scalar))}"
            )
        typed = {k: int(v) if k == "check_stride" else float(v) for k, v in overrides.items()}
        if "check_stride" in overrides and typed["check_stride"] != overrides["check_stride"]:
            raise ConfigError(f"ScoringConfig.check_stride must be a whole number, got {overrides['check_stride']}")
        return replace(self, **typed)

    def calibrated(self, occupancy: np.ndarray, weight: float = 1.0) -> np.ndarray:
        """Risk [...] of occupancy probabilities [...] of a class of this ``weight``: weight * soft_threshold(weight * p).

        The threshold applies to the class-weighted probability, so a class that weighs more
        also counts from lower probabilities (pedestrians, weight 3: from floor / 3).
        """
        w = np.float32(weight)
        if self.occupancy_floor == 0 and self.occupancy_full == 1:
            return w * occupancy
        lo, span = np.float32(self.occupancy_floor), np.float32(self.occupancy_full - self.occupancy_floor)
        return w * np.clip((w * occupancy - lo) / span, 0.0, 1.0).astype(occupancy.dtype, copy=False)

    def class_weight_vector(self, data_config: DataConfig) -> np.ndarray:
        """float64 [C] risk weight of each occupancy class of ``data_config``."""
        return np.array(
            [self.class_weights.get(n, self.default_class_weight) for n in data_config.occupancy_class_names]
        )


# The planner every SB3 policy whose policy.json records no ``planner_scoring`` was trained on: the
# defaults before the soft threshold was recalibrated for the fine-tuned ``crowd`` model (docs/closed_loop.md).
SCORING_UNRECORDED = {"occupancy_floor": 0.5, "occupancy_full": 0.9}


class CandidatePlanner:
    """Base of the sampling planners: candidates -> risk (subclass) + motion costs -> best -> control."""

    name = "candidate"
    emergency_fallback = False  # the hard safety fallback of ``select`` (the occupancy planner turns it on)

    def __init__(
        self,
        data_config: DataConfig,
        scoring: ScoringConfig | None = None,
        candidates: CandidateConfig | None = None,
        controller: ControllerConfig | None = None,
    ) -> None:
        self.data_config = data_config
        self.scoring = scoring or ScoringConfig()
        self.candidates = candidates or CandidateConfig()
        self.controller = TrackingController(controller or ControllerConfig())
        self.class_weights = self.scoring.class_weight_vector(data_config)
        n = self.candidates.steps
        self.check_index = np.arange(self.scoring.check_stride - 1, n, self.scoring.check_stride)  # [S]
        self.check_times = self.candidates.times[self.check_index]  # [S]
        self._last_lateral: float | None = None
        self._last_speed: float | None = None

    def reset(self) -> None:
        """Forget the previous plan (call at the start of an episode)."""
        self._last_lateral = None
        self._last_speed = None

    # -------------------------------------------------------------- subclass hook
    def collision_risk(
        self, scene: Scene, prediction: Prediction | None, cands: Candidates, state: EgoState
    ) -> tuple[np.ndarray, dict[str, float]]:
        """(risk [M, S] >= 0 at ``check_times``, extra timing [s]) for the candidates."""
        raise NotImplementedError

    # -------------------------------------------------------------- shared part
    def motion_costs(
        self, cands: Candidates, stop_gap: float = np.inf, lane_ok: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """Cost terms [M] that do not depend on other agents.

        Args:
            stop_gap: metres from the front bumper to a red stop line (inf: none).
            lane_ok: bool [M] the candidate's lateral target keeps to a lane going the route's way.
        """
        w, cc = self.scoring, self.candidates
        terms = {
            "progress": -w.progress * cands.progress[:, -1] / (cc.max_speed * cc.horizon),
            "accel": w.accel * np.mean((cands.accels / cc.max_accel) ** 2, axis=1),
            "jerk": w.jerk * np.mean((cands.jerks / cc.max_jerk) ** 2, axis=1),
            "lateral": w.lateral * np.mean((cands.curvature * cands.speeds**2 / cc.max_lateral_accel) ** 2, axis=1),
            "lane": w.lane * np.mean((cands.offsets / w.lane_width) ** 2, axis=1),
            "infeasible": np.where(cands.feasible, 0.0, w.infeasible),
            "red_light": np.where(cands.progress[:, -1] > stop_gap, w.red_light, 0.0),
            "off_lane": np.zeros(cands.num) if lane_ok is None else np.where(lane_ok, 0.0, w.off_lane),
        }
        prev, prev_v = self._last_lateral, self._last_speed
        terms["switch"] = (
            np.zeros(cands.num) if prev is None else w.switch * np.abs(cands.lateral_target - prev) / w.lane_width
        )
        terms["speed_switch"] = (
            np.zeros(cands.num)
            if prev_v is None
            else w.speed_switch * np.abs(self.early_speed(cands) - prev_v) / cc.max_speed
        )
        return terms

    def plan(self, scene: Scene, prediction: Prediction | None, route: np.ndarray | None) -> Plan:
        """Score every candidate and return the cheapest, with the control that starts it."""
        t0 = time.perf_counter()
        state = ego_state(scene)
        path = RoutePath(default_route(state) if route is None else local_route(route, state.xy))
        gap = stop_line_gap(scene, path, state, self.scoring.lane_width / 2) if self.scoring.red_light else np.inf
        cands = generate_candidates(state, path, self.candidates, gap)
        t1 = time.perf_counter()
        risk, extra_timing = self.collision_risk(scene, prediction, cands, state)
        t2 = time.perf_counter()
        weight = self.scoring.discount**self.check_times * (self.scoring.check_stride * self.candidates.dt)  # [S]
        targets, which = np.unique(cands.lateral_target, return_inverse=True)
        lane_ok = lane_offsets_allowed(scene, path, state, targets, self.scoring.lane_width)[which]
        terms = self.motion_costs(cands, gap, lane_ok)
        terms["collision"] = self.scoring.collision * (risk * weight).sum(1)
        total = sum(terms.values())
        best, emergency = self.select(total, risk, cands)
        self._last_lateral = float(cands.lateral_target[best])
        self._last_speed = float(self.early_speed(cands)[best])
        traj, speeds = cands.poses[best].astype(np.float32), cands.speeds[best].astype(np.float32)
        control = self.controller.control(state, cands.poses[best], cands.speeds[best], cands.times)
        t3 = time.perf_counter()
        cost = {k: float(v[best]) for k, v in terms.items()}
        cost["total"] = float(total[best])
        return Plan(
            trajectory=traj,
            speeds=speeds,
            times=cands.times.astype(np.float32),
            control=control,
            cost=cost,
            timing={"candidates": t1 - t0, "risk": t2 - t1, "select": t3 - t2, "total": t3 - t0, **extra_timing},
            info={
                "candidate": best,
                "lateral_target": float(cands.lateral_target[best]),
                "speed_target": float(cands.speed_target[best]),
                "feasible": int(cands.feasible.sum()),
                "candidates": cands.num,
                "max_risk": float(risk[best].max()) if risk.size else 0.0,
                "stop_line_gap": gap,
                "emergency": int(emergency),
            },
            candidates=cands.poses.astype(np.float32),
        )

    def select(self, total: np.ndarray, risk: np.ndarray, cands: Candidates) -> tuple[int, bool]:
        """(index of the chosen candidate, whether the safety fallback chose it) from costs [M] and risk [M, S].

        Normally the cheapest. With ``emergency_fallback`` on, when the least near-term risk (mean
        over the check times up to ``emergency_horizon``) of the feasible candidates reaches
        ``emergency_risk``: of the candidates within ``emergency_tolerance`` of it, those that
        travel least (within 0.5 m of the shortest progress), and of these the cheapest.
        """
        w = self.scoring
        if not self.emergency_fallback or not np.isfinite(w.emergency_risk) or risk.size == 0:
            return int(np.argmin(total)), False
        near = risk[:, self.check_times <= w.emergency_horizon + 1e-9]
        near = near.mean(1) if near.shape[1] else risk[:, 0]  # [M]
        pool = cands.feasible if cands.feasible.any() else np.ones(cands.num, bool)
        least = near[pool].min()
        if least < w.emergency_risk:
            return int(np.argmin(total)), False
        keep = pool & (near <= least + w.emergency_tolerance)
        travel = cands.progress[:, -1]
        keep &= travel <= travel[keep].min() + 0.5  # [m]: the hard stop and whatever stops as short
        return int(np.argmin(np.where(keep, total, np.inf))), True

    def early_speed(self, cands: Candidates) -> np.ndarray:
        """float64 [M] mean speed of each candidate over its first ``switch_horizon`` seconds [m/s]."""
        n = max(1, int(round(self.scoring.switch_horizon / self.candidates.dt)))
        return cands.speeds[:, :n].mean(1)

    def check_steps(self, future_times: tuple[float, ...], margin: float = 0.0) -> np.ndarray:
        """int [K, S]: the prediction steps each check time reads: the two bracketing it
        (``bracketing_steps``) and every step within ``margin`` [s] of it; rows beyond a check
        time's own count repeat its first step (a max over rows is unchanged by them)."""
        before, after = self.bracketing_steps(future_times)
        if margin <= 0:
            return np.stack([before, after])
        ft = np.asarray(future_times, np.float64)
        near = np.abs(ft[None, :] - self.check_times[:, None]) <= margin + 1e-9  # [S, T]
        near[np.arange(len(before)), before] = near[np.arange(len(after)), after] = True
        k = int(near.sum(1).max())
        order = np.argsort(~near, axis=1, kind="stable")[:, :k]  # [S, k] the steps in the window first
        valid = np.take_along_axis(near, order, 1)
        return np.where(valid, order, order[:, :1]).T.astype(np.int64)

    def bracketing_steps(self, future_times: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
        """(int [S], int [S]): for each check time, the last prediction step at or before it and the
        first at or after it (both the first step before the grids start, both the last after they end)."""
        ft = np.asarray(future_times, np.float64)
        after = np.clip(np.searchsorted(ft, self.check_times - 1e-9), 0, len(ft) - 1)
        before = np.clip(np.searchsorted(ft, self.check_times + 1e-9, side="right") - 1, 0, len(ft) - 1)
        return before, after
