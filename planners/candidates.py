"""Candidate ego trajectories: lateral offsets from the route x speed profiles, vectorised.

The route polyline defines a path frame (arc length s, signed lateral offset d, +d to the left).
Every candidate keeps a target offset d* (reached along a smooth S-curve over a distance that
grows with speed) and a target speed v* (reached under acceleration and jerk limits). Positions
are the route point at s plus d times the route normal, all in the scene frame; headings follow
the direction of motion. Curvature and lateral acceleration are checked against the ego's
steering limit, and candidates that break them are marked infeasible (never dropped, so a
planner always has a choice).

Dimension letters: M candidates, N steps (dt .. horizon), P route points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planners.base import EgoState
from stopnet.errors import ConfigError, SceneError


@dataclass(frozen=True)
class CandidateConfig:
    """How candidates are sampled.

    Attributes:
        dt: step of the candidate trajectories [s].
        horizon: last time [s] (6 s: StopNet's last future step).
        lateral_offsets: target offsets from the route centre line [m] (+ to the left).
        speed_fractions: target speeds as fractions of ``max_speed``.
        max_speed: speed limit the candidates never exceed [m/s].
        max_accel: comfortable acceleration [m/s^2].
        comfort_brake: comfortable deceleration [m/s^2] (positive).
        hard_brake: emergency deceleration of the extra full-stop profile [m/s^2] (positive).
        max_jerk: jerk limit of the comfortable profiles [m/s^3].
        speed_gain: proportional gain of the speed profiles towards their target [1/s].
        lane_change_time: time to reach a lateral target at the current speed [s].
        min_lane_change_m: shortest distance over which a lateral target is reached [m].
        wheelbase: ego wheelbase [m] (highway-env's bicycle: the vehicle length).
        max_steer: steering limit [rad].
        max_lateral_accel: lateral acceleration limit [m/s^2].
    """

    dt: float = 0.1  # [s]
    horizon: float = 6.0  # [s]
    lateral_offsets: tuple[float, ...] = (-3.5, -1.75, -0.75, 0.0, 0.75, 1.75, 3.5)  # [m]
    speed_fractions: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
    max_speed: float = 10.0  # [m/s]
    max_accel: float = 2.0  # [m/s^2]
    comfort_brake: float = 3.5  # [m/s^2]
    hard_brake: float = 6.0  # [m/s^2]
    max_jerk: float = 6.0  # [m/s^3]
    speed_gain: float = 1.5  # [1/s]
    lane_change_time: float = 3.0  # [s]
    min_lane_change_m: float = 8.0  # [m]
    wheelbase: float = 4.8  # [m] (StopNetCrowd-v0 ego length)
    max_steer: float = np.pi / 4  # [rad]
    max_lateral_accel: float = 4.0  # [m/s^2]

    def __post_init__(self) -> None:
        if not (self.dt > 0 and self.horizon >= self.dt):
            raise ConfigError(
                f"CandidateConfig needs dt > 0 and horizon >= dt, got dt={self.dt}, horizon={self.horizon}"
            )
        if not self.lateral_offsets or not self.speed_fractions:
            raise ConfigError("CandidateConfig needs at least one lateral offset and one speed fraction")
        if min(self.max_speed, self.max_accel, self.comfort_brake, self.hard_brake, self.max_jerk) <= 0:
            raise ConfigError("CandidateConfig speed, acceleration, brake and jerk limits must be > 0")

    @property
    def steps(self) -> int:
        return int(round(self.horizon / self.dt))

    @property
    def times(self) -> np.ndarray:
        """float64 [N] dt .. horizon [s]."""
        return self.dt * np.arange(1, self.steps + 1)

    @property
    def max_curvature(self) -> float:
        """Path curvature at full steering [1/m] for highway-env's bicycle (slip angle at the centre)."""
        beta = np.arctan(0.5 * np.tan(self.max_steer))
        return float(2.0 * np.sin(beta) / self.wheelbase)


class RoutePath:
    """A route polyline [P, 2] as a path frame: arc length s and signed offset d (+ left).

    Coarse polylines (median segment longer than ``smooth_above_m``) get their corners rounded
    by ``smoothing`` rounds of Chaikin corner cutting (end points kept), so they still give
    candidates within the steering limit; beyond either end the path continues straight along
    the end segment.
    """

    def __init__(self, points: np.ndarray, smoothing: int = 3, smooth_above_m: float = 2.0) -> None:
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
            raise SceneError(f"route must be a [P, 2] polyline with P >= 2, got shape {pts.shape}")
        if not np.isfinite(pts).all():
            raise SceneError("route contains NaN or inf")
        seg = np.diff(pts, axis=0)
        keep = np.concatenate([[True], np.linalg.norm(seg, axis=1) > 1e-6])
        pts = pts[keep]
        if pts.shape[0] < 2:
            raise SceneError("route has fewer than two distinct points")
        coarse = pts.shape[0] > 2 and np.median(np.linalg.norm(np.diff(pts, axis=0), axis=1)) > smooth_above_m
        for _ in range(smoothing if coarse else 0):
            q, r = 0.75 * pts[:-1] + 0.25 * pts[1:], 0.25 * pts[:-1] + 0.75 * pts[1:]
            pts = np.concatenate([pts[:1], np.stack([q, r], 1).reshape(-1, 2)[1:-1], pts[-1:]])
        seg = np.diff(pts, axis=0)
        self.points = pts
        self.seg_len = np.linalg.norm(seg, axis=1)  # [P-1]
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])  # [P]
        self.seg_heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))  # [P-1]
        self.length = float(self.s[-1])

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[..., 2] positions -> (s [...], d [...]) of their closest points on the path."""
        q = np.asarray(xy, np.float64)[..., None, :]  # [..., 1, 2]
        a = self.points[:-1]
        seg = self.points[1:] - a  # [P-1, 2]
        u = ((q - a) * seg).sum(-1) / self.seg_len**2  # [..., P-1]
        last = len(self.seg_len) - 1
        lo = np.where(np.arange(len(self.seg_len)) == 0, -np.inf, 0.0)
        hi = np.where(np.arange(len(self.seg_len)) == last, np.inf, 1.0)
        u = np.clip(u, lo, hi)
        foot = a + u[..., None] * seg
        dist = np.linalg.norm(q - foot, axis=-1)
        k = np.argmin(dist, axis=-1)  # [...]
        uk = np.take_along_axis(u, k[..., None], -1)[..., 0]
        s = self.s[k] + uk * self.seg_len[k]
        rel = np.asarray(xy, np.float64) - np.take_along_axis(foot, k[..., None, None].repeat(2, -1), -2)[..., 0, :]
        t = seg[k] / self.seg_len[k][..., None]
        d = t[..., 0] * rel[..., 1] - t[..., 1] * rel[..., 0]
        return s, d

    def pose_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc lengths [...] -> (xy [..., 2], heading [...]) of the path (straight beyond the ends).

        The heading is interpolated between segment headings around each vertex so offsets
        from the path do not jump at corners.
        """
        s = np.asarray(s, np.float64)
        k = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.seg_len) - 1)
        t = np.stack([np.cos(self.seg_heading[k]), np.sin(self.seg_heading[k])], -1)
        xy = self.points[k] + (s - self.s[k])[..., None] * t
        mids = 0.5 * (self.s[:-1] + self.s[1:])
        heading = np.interp(s, mids, self.seg_heading) if len(mids) > 1 else np.full_like(s, self.seg_heading[0])
        return xy, heading


def local_route(route: np.ndarray, xy: np.ndarray, behind_m: float = 10.0, ahead_m: float = 120.0) -> np.ndarray:
    """The part [P', 2] of a route polyline [P, 2] from ``behind_m`` before to ``ahead_m`` after its point nearest ``xy``.

    Keeps planning cost independent of how long the whole route is.
    """
    pts = np.asarray(route, np.float64)
    if pts.ndim != 2 or pts.shape[0] < 2:
        return pts
    k = int(np.argmin(((pts - np.asarray(xy)) ** 2).sum(-1)))
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    lo = max(0, int(np.searchsorted(cum, cum[k] - behind_m)) - 1)
    hi = min(pts.shape[0], int(np.searchsorted(cum, cum[k] + ahead_m)) + 1)
    return pts[lo:hi] if hi - lo >= 2 else pts[max(0, hi - 2) : hi]


@dataclass(frozen=True, eq=False)
class Candidates:
    """M candidate trajectories at ``times``.

    Attributes:
        poses: float64 [M, N, 3] x, y [m], heading [rad] in the scene frame.
        speeds, accels, jerks: float64 [M, N] [m/s], [m/s^2], [m/s^3].
        progress: float64 [M, N] arc length travelled along the route since now [m].
        offsets: float64 [M, N] lateral offset from the route [m].
        curvature: float64 [M, N] path curvature [1/m].
        lateral_target, speed_target: float64 [M] the candidate's targets [m], [m/s].
        feasible: bool [M] within the steering and lateral-acceleration limits.
        times: float64 [N] [s].
    """

    poses: np.ndarray
    speeds: np.ndarray
    accels: np.ndarray
    jerks: np.ndarray
    progress: np.ndarray
    offsets: np.ndarray
    curvature: np.ndarray
    lateral_target: np.ndarray
    speed_target: np.ndarray
    feasible: np.ndarray
    times: np.ndarray

    @property
    def num(self) -> int:
        return int(self.poses.shape[0])


def speed_profiles(v0: float, a0: float, targets: np.ndarray, config: CandidateConfig) -> tuple[np.ndarray, np.ndarray]:
    """Speeds and accelerations [M, N] towards ``targets`` [M] under the config's limits.

    Each profile follows a = clip(gain * (v* - v), -brake, max_accel), with the change of a per
    step bounded by the jerk limit; a negative target means "stop with the hard brake" (no jerk
    limit). Speeds never go below 0.
    """
    targets = np.asarray(targets, np.float64)
    hard = targets < 0
    vt = np.where(hard, 0.0, targets)
    brake = np.where(hard, config.hard_brake, config.comfort_brake)
    dj = np.where(hard, np.inf, config.max_jerk * config.dt)
    dt, n = config.dt, config.steps
    v = np.full(targets.shape, max(v0, 0.0))
    a = np.full(targets.shape, float(np.clip(a0, -config.hard_brake, config.max_accel)))
    vs, as_ = np.empty((targets.size, n)), np.empty((targets.size, n))
    for i in range(n):  # N small steps, vectorised over candidates (min/max: cheaper than clip here)
        want = np.where(
            hard, -config.hard_brake, np.minimum(np.maximum(config.speed_gain * (vt - v), -brake), config.max_accel)
        )
        a = np.minimum(np.maximum(want, a - dj), a + dj)
        v_new = np.minimum(np.maximum(v + a * dt, 0.0), config.max_speed)
        a = (v_new - v) / dt
        v = v_new
        vs[:, i], as_[:, i] = v, a
    return vs, as_


def stop_profile(
    v0: float, gap: float, config: CandidateConfig, min_gap: float = 1.0, headway: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Speeds and accelerations [N] that come to rest ``min_gap`` before a point ``gap`` metres ahead.

    The Intelligent Driver Model against a standing obstacle (desired speed ``max_speed``,
    acceleration ``max_accel``, comfortable deceleration ``comfort_brake``, braking up to
    ``hard_brake``): the natural "stop at the line" profile that constant-speed targets lack.
    """
    v, g, dt = max(v0, 0.0), float(gap), config.dt
    root = 2.0 * np.sqrt(config.max_accel * config.comfort_brake)
    vs, as_ = np.empty(config.steps), np.empty(config.steps)
    for i in range(config.steps):  # scalar maths: N small steps
        s_star = min_gap + max(0.0, v * headway + v * v / root)
        a = config.max_accel * (1.0 - (v / config.max_speed) ** 4 - (s_star / max(g, 0.1)) ** 2)
        a = min(max(a, -config.hard_brake), config.max_accel)
        v_new = max(v + a * dt, 0.0)
        g -= 0.5 * (v + v_new) * dt
        vs[i], as_[i], v = v_new, (v_new - v) / dt, v_new
    return vs, as_


def generate_candidates(
    state: EgoState, route: RoutePath, config: CandidateConfig, stop_gap: float = np.inf
) -> Candidates:
    """All lateral offsets x speed profiles (+ one hard stop per offset) from the ego's state.

    With a finite ``stop_gap`` (metres from the front bumper to a stop line) every offset also
    gets the ``stop_profile`` that halts before it (its speed_target is -2).

    Returns M = len(lateral_offsets) * (len(speed_fractions) + 1 [+ 1]) candidates; the
    hard-stop (and stop-at-line) profiles of each offset come last within its block.
    """
    offsets = np.asarray(config.lateral_offsets, np.float64)
    speeds = np.concatenate([np.asarray(config.speed_fractions) * config.max_speed, [-1.0]])
    v, a = speed_profiles(state.speed, state.accel, speeds, config)  # [V, N], one per speed target
    if np.isfinite(stop_gap):
        sv, sa = stop_profile(state.speed, stop_gap, config)
        speeds, v, a = np.r_[speeds, -2.0], np.vstack([v, sv]), np.vstack([a, sa])
    lat_t = np.repeat(offsets, speeds.size)  # [M]
    spd_t = np.tile(speeds, offsets.size)  # [M]
    return trajectories_along(
        state, route, np.tile(v, (offsets.size, 1)), np.tile(a, (offsets.size, 1)), lat_t, spd_t, config
    )


def trajectories_along(
    state: EgoState,
    route: RoutePath,
    speeds: np.ndarray,
    accels: np.ndarray,
    lateral_target: np.ndarray,
    speed_target: np.ndarray,
    config: CandidateConfig,
) -> Candidates:
    """Place M speed profiles [M, N] on the route, each moving to its lateral target [M].

    The lateral offset follows a quintic S-curve from the ego's current offset to the target
    over max(lane_change_time * speed, min_lane_change_m) metres of progress.
    """
    s0, d0 = route.project(state.xy)
    s0, d0 = float(s0), float(d0)
    v, a = np.asarray(speeds, np.float64), np.asarray(accels, np.float64)
    lat_t, spd_t = np.asarray(lateral_target, np.float64), np.asarray(speed_target, np.float64)
    M, dt = v.shape[0], config.dt
    jerk = np.diff(np.concatenate([np.full((M, 1), state.accel), a], axis=1), axis=1) / dt
    ds = 0.5 * (np.concatenate([np.full((M, 1), max(state.speed, 0.0)), v[:, :-1]], axis=1) + v) * dt
    prog = np.cumsum(ds, axis=1)  # [M, N]

    dist = np.maximum(
        config.lane_change_time * np.maximum(max(state.speed, 0.0), 0.5 * spd_t.clip(0)), config.min_lane_change_m
    )
    u = np.clip(prog / dist[:, None], 0.0, 1.0)
    blend = u**3 * (10 - 15 * u + 6 * u**2)  # quintic smoothstep, zero slope and curvature at both ends
    dblend = np.where((u > 0) & (u < 1), 30 * u**2 * (1 - u) ** 2, 0.0) / dist[:, None]  # d blend / d s
    d = d0 + (lat_t - d0)[:, None] * blend

    xy_c, h_c = route.pose_at(s0 + prog)
    normal = np.stack([-np.sin(h_c), np.cos(h_c)], -1)
    xy = xy_c + d[..., None] * normal  # [M, N, 2]
    # Heading from the smooth path heading plus the slope of the offset, so it stays defined
    # (and free of discretisation noise) at any speed, standstill included.
    heading = h_c + np.arctan((lat_t - d0)[:, None] * dblend)  # [M, N]
    dh = np.diff(np.concatenate([np.full((M, 1), state.heading), heading], axis=1), axis=1)
    dh = np.mod(dh + np.pi, 2 * np.pi) - np.pi
    curv = np.where(ds > 1e-4, dh / np.maximum(ds, 1e-4), 0.0)
    # The first step may turn towards the path from a heading that differs from it; judge
    # feasibility from the second step on (the tracking controller absorbs the first).
    ok_curv = (np.abs(curv[:, 1:]) <= config.max_curvature * 1.05).all(1)
    ok_lat = (np.abs(curv[:, 1:]) * v[:, 1:] ** 2 <= config.max_lateral_accel).all(1)
    wrapped = np.mod(heading + np.pi, 2 * np.pi) - np.pi
    return Candidates(
        poses=np.concatenate([xy, wrapped[..., None]], axis=-1),
        speeds=v,
        accels=a,
        jerks=jerk,
        progress=prog,
        offsets=d,
        curvature=curv,
        lateral_target=lat_t,
        speed_target=spd_t,
        feasible=ok_curv & ok_lat,
        times=config.times,
    )
