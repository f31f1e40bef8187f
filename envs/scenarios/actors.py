"""Scripted agents of a scenario family: a path and a speed program on a fixed clock.

An ``Actor`` occupies one slot of the crowd (``CrowdWorld.scripted``) and is moved here instead of
by the crowd's models: along its path polyline at a speed that follows its program. Before its
trigger it holds still or cruises; at its trigger time it starts a fixed schedule of target speeds
and optionally a lateral shift of its path (a lane change). The trigger times are set when the
episode starts, from the arrival time of a *nominal* ego at the conflict point (``ego_arrival_s``):
the actors never react to the ego or to anyone else, so the threat is real and the future is a
function of time alone (the oracle's rolled-forward copy sees exactly what will happen). The crowd
still sees the actors (vehicles brake for them, pedestrians step around them).

World frame, metres, seconds. P path points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from envs.route import arc_length

# The nominal ego: the free-road IDM a = 1.8 (1 - (v / 9)^4) [m/s^2], fit to how both planners
# (no_prediction and the occupancy planner) drive off from standstill on an empty road: they pass
# 10 / 25 / 45 / 65 m at 3.3 / 5.5 / 7.8 / 10.2 s (red_light_runner seed 1001, 0 agents), the fit within 0.11 s of each.
EGO_NOMINAL_ACCEL = 1.8  # [m/s^2]
EGO_NOMINAL_SPEED = 9.0  # [m/s]


def ego_arrival_s(distance_m: float, speed: float) -> float:
    """Time [s] the ego needs for ``distance_m`` from ``speed`` [m/s] on its nominal free-road profile.

    The profile is the free-road Intelligent Driver Model fit to the planners' drive
    (``EGO_NOMINAL_ACCEL``, ``EGO_NOMINAL_SPEED``), integrated in 0.1 s steps; an ego above the
    nominal speed keeps its speed. A slower or standing ego arrives later.
    """
    d, v = max(float(distance_m), 0.0), max(float(speed), 0.0)
    if v >= EGO_NOMINAL_SPEED:
        return d / v
    t, dt = 0.0, 0.1
    while d > 0.0 and t < 60.0:
        a = EGO_NOMINAL_ACCEL * (1.0 - (v / EGO_NOMINAL_SPEED) ** 4)
        step = v * dt + 0.5 * a * dt * dt
        if step >= d:
            return t + dt * d / max(step, 1e-9)
        d -= step
        v += a * dt
        t += dt
    return t


def resample(points: np.ndarray, step: float = 0.5) -> np.ndarray:
    """float64 [P', 2]: the polyline ``points`` [P, 2] with points at most ``step`` [m] apart (duplicates dropped)."""
    pts = np.asarray(points, np.float64)
    keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-9]
    pts = pts[keep]
    out = [pts[:1]]
    for p, q in zip(pts[:-1], pts[1:]):
        n = max(1, int(np.ceil(np.hypot(*(q - p)) / step)))
        out.append(p + (np.arange(1, n + 1)[:, None] / n) * (q - p))
    return np.concatenate(out)


def shifted(path: np.ndarray, cum: np.ndarray, s0: float, offset_m: float, over_m: float) -> np.ndarray:
    """float64 [P', 2]: ``path`` from arc length ``s0`` on, moved sideways by ``offset_m`` (+ left) over ``over_m``.

    The offset grows along a smoothstep, so the heading changes smoothly (a lane change).
    """
    start = int(np.searchsorted(cum, s0))
    here, _ = pose_on(path, cum, s0)
    pts = np.vstack([here[None], path[start:]])
    s = np.r_[s0, cum[start:]] - s0
    tangent = np.gradient(pts, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], -1)
    u = np.clip(s / max(over_m, 1e-3), 0.0, 1.0)
    return pts + normal * (offset_m * u * u * (3 - 2 * u))[:, None]


def pose_on(path: np.ndarray, cum: np.ndarray, s: float) -> tuple[np.ndarray, float]:
    """(xy [2], heading [rad]) at arc length ``s`` of ``path`` [P, 2] with cumulative lengths ``cum`` [P]."""
    s = float(np.clip(s, 0.0, cum[-1]))
    i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2))
    seg = path[i + 1] - path[i]
    f = (s - cum[i]) / max(cum[i + 1] - cum[i], 1e-9)
    return path[i] + f * seg, float(np.arctan2(seg[1], seg[0]))


@dataclass
class Program:
    """What an actor does, before and after its trigger.

    Attributes:
        before: "hold" (stand) or "cruise" (keep the speed it starts with).
        after: [(t [s] after the trigger, target speed [m/s])], each target held until the next,
            reached under ``accel`` / ``brake``.
        lead_s: the trigger fires this long before a nominal ego reaches the conflict [s]
            (``Scenario.before_warm_up`` turns it into ``trigger_at``); None: never.
        trigger_s: ... or when the actor reaches this arc length of its path [m] (a cyclist
            swerving round a stopped car does so when it gets there).
        shift_m, shift_over_m: at the trigger, move the path sideways by ``shift_m`` (+ left)
            over ``shift_over_m`` metres (a lane change or a swerve); 0 = none.
        accel, brake: speed change limits [m/s^2] (positive).
        occludable: hidden from the ego's observations while a vehicle box stands in the line of
            sight (``envs.scenarios.scenario.Scenario.hidden``).
        trigger_at: sim time [s] of the trigger (set at the start of the episode).
    """

    before: str = "hold"
    after: list[tuple[float, float]] = field(default_factory=list)
    lead_s: float | None = None
    trigger_s: float = np.inf
    shift_m: float = 0.0
    shift_over_m: float = 10.0
    accel: float = 2.0
    brake: float = 4.0
    occludable: bool = False
    trigger_at: float = np.inf


def go_time_s(distance_m: float, speed: float, accel: float) -> float:
    """Seconds to cover ``distance_m`` from standstill, accelerating at ``accel`` [m/s^2] up to ``speed`` [m/s]."""
    t_up = speed / accel
    d_up = 0.5 * accel * t_up**2
    if distance_m <= d_up:
        return float(np.sqrt(2 * max(distance_m, 0.0) / accel))
    return float(t_up + (distance_m - d_up) / speed)


@dataclass
class Actor:
    """One scripted agent (see the module docstring).

    Attributes:
        slot: its slot in the crowd's arrays.
        path: float64 [P, 2] the path it follows [m]; cum: float64 [P] arc lengths.
        s: arc length now [m]; speed [m/s]; program: what it does.
        started_at: sim time [s] at which its trigger fired and ``after`` began (None: not yet).
    """

    slot: int
    path: np.ndarray
    program: Program
    s: float = 0.0
    speed: float = 0.0
    cum: np.ndarray = field(default=None)  # type: ignore[assignment]
    started_at: float | None = None

    def __post_init__(self) -> None:
        self.path = resample(self.path)
        self.cum = arc_length(self.path)

    @property
    def finished(self) -> bool:
        """At the end of its path."""
        return self.s >= self.cum[-1] - 1e-6

    def pose(self) -> tuple[np.ndarray, float]:
        return pose_on(self.path, self.cum, self.s)

    def target_speed(self, now: float) -> float:
        """The speed [m/s] the program asks for at sim time ``now`` [s] (starting the schedule at the trigger)."""
        p = self.program
        if self.started_at is None and (now >= p.trigger_at - 1e-9 or self.s >= p.trigger_s):
            self.started_at = now
            if p.shift_m:
                self.path = shifted(self.path, self.cum, self.s, p.shift_m, p.shift_over_m)
                self.cum = arc_length(self.path)
                self.s = 0.0
        if self.started_at is None:
            return 0.0 if p.before == "hold" else self.speed
        target = self.speed
        for t_k, v_k in p.after:
            if now - self.started_at >= t_k - 1e-9:
                target = v_k
        return target

    def advance(self, dt: float, target: float) -> None:
        """Move along the path for ``dt`` [s], the speed stepping towards ``target`` within the limits."""
        p = self.program
        dv = np.clip(target - self.speed, -p.brake * dt, p.accel * dt)
        v_new = max(self.speed + dv, 0.0)
        self.s = min(self.s + 0.5 * (self.speed + v_new) * dt, float(self.cum[-1]))
        self.speed = v_new
