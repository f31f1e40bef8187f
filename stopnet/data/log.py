"""The Log: a whole recorded source scene over time, and cutting Scenes out of it.

Dimension letters: A agents (tracks), S source steps, R road points, L traffic lights.

Every loader turns its format into a ``Log`` (world frame, the source's own time step); the
``Scene`` a model sees is then cut out with ``Log.scene_at(current_index, config)``, which
samples the history every ``config.history_dt`` back from ``current_index`` and the future at
``config.future_times``. Loaders share ``build_states`` so velocities, accelerations, headings
and extents are derived one way for every source.

Default extents, used where a source gives none (ETH/UCY, Argoverse 2) or gives a non-positive
one for a valid state:

| AgentType  | length [m] | width [m] |
| ---------- | ---------- | --------- |
| VEHICLE    | 4.5        | 2.0       |
| PEDESTRIAN | 0.6        | 0.6       |
| CYCLIST    | 1.8        | 0.7       |
| UNKNOWN    | 1.0        | 1.0       |
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace

import numpy as np

from stopnet.config import DataConfig
from stopnet.errors import ConfigError, DataFormatError
from stopnet.scene import (
    AX,
    AY,
    HEADING,
    LENGTH,
    NUM_STATE,
    VX,
    VY,
    WIDTH,
    Scene,
    SceneMeta,
    X,
    Y,
    finite_differences,
    wrap_angle,
)
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES, AgentType

DEFAULT_EXTENTS: dict[int, tuple[float, float]] = {
    int(AgentType.VEHICLE): (4.5, 2.0),  # [m] length, width
    int(AgentType.PEDESTRIAN): (0.6, 0.6),
    int(AgentType.CYCLIST): (1.8, 0.7),
    int(AgentType.UNKNOWN): (1.0, 1.0),
}

_TOL = 1e-6  # relative tolerance when checking that a stride is a whole number of source steps


@dataclass(frozen=True, eq=False)
class Log:
    """A whole recorded scene in its world frame.

    Attributes:
        times: float64 [S] time of each source step [s].
        states: float32 [A, S, 9] the Scene columns x, y, heading, length, width, vx, vy, ax, ay;
            zero where invalid.
        valid: bool [A, S] the track is observed at that step.
        agent_type: int8 [A] ``AgentType`` id.
        agent_id: int64 [A] track id, unique within the log.
        ego_index: index of the ego (AV) track, or None when the source has no ego.
        road_points: float32 [R, 2] map polyline points [m].
        road_type: int8 [R] ``RoadType`` id.
        road_polyline_id: int32 [R] polyline of each point (points of a polyline in order).
        light_points: float32 [L, 2] traffic-light stop points [m].
        light_state: int8 [L, S] ``LightState`` id per step.
        light_valid: bool [L, S] the light is observed at that step.
        source: dataset name ("womd", "av2", "eth_ucy").
        scene_id: identifier of the log within its source.
        current_index: the source's own "now" (WOMD 10, AV2 49).
        dt: source time step [s].
        extra: small provenance (str -> str/int/float), e.g. the file it came from.
    """

    times: np.ndarray
    states: np.ndarray
    valid: np.ndarray
    agent_type: np.ndarray
    agent_id: np.ndarray
    ego_index: int | None
    road_points: np.ndarray
    road_type: np.ndarray
    road_polyline_id: np.ndarray
    light_points: np.ndarray
    light_state: np.ndarray
    light_valid: np.ndarray
    source: str
    scene_id: str
    current_index: int
    dt: float
    extra: dict = field(default_factory=dict)

    @property
    def num_agents(self) -> int:
        return int(self.states.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.times.shape[0])

    @property
    def where(self) -> str:
        """The input this log came from, for error messages."""
        return f"{self.extra.get('path', self.source)}: log {self.scene_id!r}"

    def validate(self) -> Log:
        """Check shapes, dtypes, finiteness and ranges; raise ``DataFormatError`` naming the input."""
        A, S = self.valid.shape if self.valid.ndim == 2 else (-1, -1)
        R, L = len(self.road_points), len(self.light_points)
        expected = {
            "times": ((S,), np.float64),
            "states": ((A, S, NUM_STATE), np.float32),
            "valid": ((A, S), np.bool_),
            "agent_type": ((A,), np.int8),
            "agent_id": ((A,), np.int64),
            "road_points": ((R, 2), np.float32),
            "road_type": ((R,), np.int8),
            "road_polyline_id": ((R,), np.int32),
            "light_points": ((L, 2), np.float32),
            "light_state": ((L, S), np.int8),
            "light_valid": ((L, S), np.bool_),
        }
        for name, (shape, dtype) in expected.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != dtype:
                got = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
                raise DataFormatError(f"{self.where}: field {name} must be {np.dtype(dtype)} {shape}, got {got}")
        if A == 0 or S == 0:
            raise DataFormatError(f"{self.where}: the log has no tracks or no time steps (A={A}, S={S})")
        if not (np.isfinite(self.times).all() and (np.diff(self.times) > 0).all()):
            raise DataFormatError(f"{self.where}: timestamps are not finite and strictly increasing")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise DataFormatError(f"{self.where}: time step dt={self.dt} must be > 0")
        bad = self.valid & ~np.isfinite(self.states).all(-1)
        if bad.any():
            a, s = np.argwhere(bad)[0]
            raise DataFormatError(f"{self.where}: NaN/inf in the state of track {self.agent_id[a]} at step {s}")
        if not np.isfinite(self.road_points).all() or not np.isfinite(self.light_points).all():
            raise DataFormatError(f"{self.where}: NaN/inf in the map (road or light points)")
        if (self.valid & ~(self.states[..., [LENGTH, WIDTH]] > 0).all(-1)).any():
            raise DataFormatError(f"{self.where}: a valid state has a non-positive length or width")
        if ((self.agent_type < 0) | (self.agent_type > max(AgentType))).any():
            raise DataFormatError(f"{self.where}: agent_type has ids outside {[int(t) for t in AgentType]}")
        if ((self.road_type < 0) | (self.road_type >= NUM_ROAD_TYPES)).any():
            raise DataFormatError(f"{self.where}: road_type has ids outside [0, {NUM_ROAD_TYPES})")
        if ((self.light_state < 0) | (self.light_state >= NUM_LIGHT_STATES)).any():
            raise DataFormatError(f"{self.where}: light_state has ids outside [0, {NUM_LIGHT_STATES})")
        if np.unique(self.agent_id).size != A:
            raise DataFormatError(f"{self.where}: duplicate track ids")
        if self.ego_index is not None and not 0 <= self.ego_index < A:
            raise DataFormatError(f"{self.where}: ego index {self.ego_index} is outside the {A} tracks")
        if not 0 <= self.current_index < S:
            raise DataFormatError(f"{self.where}: current index {self.current_index} is outside the {S} steps")
        return self

    # ------------------------------------------------------------------ cutting scenes
    def _stride(self, seconds: float, what: str) -> int:
        ratio = seconds / self.dt
        steps = int(round(ratio))
        if steps < 1 or abs(ratio - steps) > _TOL * max(1.0, ratio):
            raise ConfigError(
                f"{what} = {seconds} s is not a whole multiple of the {self.source} time step {self.dt} s "
                f"({self.where})"
            )
        return steps

    def scene_at(self, current_index: int, config: DataConfig, agents: np.ndarray | None = None) -> Scene:
        """Cut the world-frame Scene whose t = 0 is source step ``current_index``.

        History step i (of H = config.history_steps) is source step
        ``current_index - (H - 1 - i) * round(history_dt / dt)``; future step k is
        ``current_index + round(future_times[k] / dt)``. Steps outside the log are invalid.

        Args:
            current_index: the source step that becomes t = 0.
            config: gives history_steps, history_dt and future_times.
            agents: int [A'] track indices to keep, in order; default: every track valid at some
                history or future step of this scene.

        Returns:
            A validated Scene in the world frame (meta.frame "world"), scene id
            ``"<log scene_id>@<current_index>"``.

        Raises:
            ConfigError: a stride is not a whole number of source steps, or current_index is
                outside the log.
            SceneError: the cut breaks a Scene contract (e.g. the ego is not observed at t = 0).
        """
        S = self.num_steps
        if not 0 <= current_index < S:
            raise ConfigError(f"current_index {current_index} is outside the {S} steps of {self.where}")
        H = config.history_steps
        stride = self._stride(config.history_dt, "history_dt")
        hist_idx = current_index - stride * np.arange(H - 1, -1, -1)
        fut_idx = current_index + np.array([self._stride(t, "future time") for t in config.future_times])

        def cut(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            inside = (idx >= 0) & (idx < S)
            return np.clip(idx, 0, S - 1), inside

        hc, h_in = cut(hist_idx)
        fc, f_in = cut(fut_idx)
        hist_valid = self.valid[:, hc] & h_in
        fut_valid = self.valid[:, fc] & f_in
        if agents is None:
            agents = np.flatnonzero(hist_valid.any(1) | fut_valid.any(1))
        agents = np.asarray(agents, np.int64)
        hist_valid, fut_valid = hist_valid[agents], fut_valid[agents]
        hist = np.where(hist_valid[..., None], self.states[agents][:, hc], 0.0).astype(np.float32)
        fut = np.where(fut_valid[..., None], self.states[agents][:, fc][..., [X, Y, HEADING]], 0.0).astype(np.float32)
        light_valid = self.light_valid[:, hc] & h_in
        meta = SceneMeta(
            scene_id=f"{self.scene_id}@{current_index}",
            source=self.source,
            history_dt=float(config.history_dt),
            future_times=tuple(float(t) for t in config.future_times),
            frame="world",
            has_ego=self.ego_index is not None,
            extra={"log_id": self.scene_id, "current_index": int(current_index), **self.extra},
        )
        return Scene(
            agent_history=hist,
            agent_history_valid=hist_valid,
            agent_future=fut,
            agent_future_valid=fut_valid,
            agent_type=self.agent_type[agents].copy(),
            agent_is_ego=agents == (-1 if self.ego_index is None else self.ego_index),
            agent_id=self.agent_id[agents].copy(),
            road_points=self.road_points.copy(),
            road_type=self.road_type.copy(),
            road_polyline_id=self.road_polyline_id.copy(),
            light_points=np.repeat(self.light_points[:, None], H, axis=1).astype(np.float32),
            light_state=np.where(light_valid, self.light_state[:, hc], 0).astype(np.int8),
            light_valid=light_valid,
            meta=meta,
        ).validate()


def no_map_fields(steps: int) -> dict[str, np.ndarray]:
    """The road and light fields of a ``Log`` of tracks alone (no map, no lights: ETH/UCY, DUT)."""
    return {
        "road_points": np.zeros((0, 2), np.float32),
        "road_type": np.zeros(0, np.int8),
        "road_polyline_id": np.zeros(0, np.int32),
        "light_points": np.zeros((0, 2), np.float32),
        "light_state": np.zeros((0, steps), np.int8),
        "light_valid": np.zeros((0, steps), bool),
    }


def build_states(
    xy: np.ndarray,
    valid: np.ndarray,
    agent_type: np.ndarray,
    dt: float,
    heading: np.ndarray | None = None,
    extent: np.ndarray | None = None,
    velocity: np.ndarray | None = None,
) -> np.ndarray:
    """Assemble Log.states from per-source columns, deriving what the source lacks.

    Args:
        xy: float [A, S, 2] positions [m].
        valid: bool [A, S].
        agent_type: int [A] ``AgentType`` ids (for default extents).
        dt: source time step [s].
        heading: float [A, S] [rad]; None: from the direction of motion (``heading_from_motion``).
        extent: float [A, S, 2] length, width [m]; None or non-positive entries: ``DEFAULT_EXTENTS``.
        velocity: float [A, S, 2] [m/s]; None: ``finite_differences`` of the positions.

    Returns:
        float32 [A, S, 9]; heading wrapped to (-pi, pi]; accelerations are finite differences of
        the velocities; every invalid entry is 0.
    """
    A, S = valid.shape
    # Overflowing or NaN source values (corrupt files) are caught by Log.validate, not warned about here.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        states = np.zeros((A, S, NUM_STATE), np.float64)
        states[..., [X, Y]] = xy
        fd_vel, _ = finite_differences(xy, valid, dt)
        vel = fd_vel if velocity is None else np.asarray(velocity, np.float64)
        states[..., [VX, VY]] = vel
        states[..., [AX, AY]] = finite_differences(vel, valid, dt)[0]
        states[..., HEADING] = heading_from_motion(fd_vel * dt, valid) if heading is None else heading
        states[..., HEADING] = wrap_angle(states[..., HEADING])
        default = np.array([DEFAULT_EXTENTS[int(t)] for t in range(len(AgentType))], np.float64)[np.asarray(agent_type)]
        ext = np.broadcast_to(default[:, None], (A, S, 2)) if extent is None else np.asarray(extent, np.float64)
        use_default = ~(np.isfinite(ext) & (ext > 0)).all(-1)
        states[..., [LENGTH, WIDTH]] = np.where(use_default[..., None], default[:, None], ext)
        return np.where(valid[..., None], states, 0.0).astype(np.float32)


def heading_from_motion(displacement: np.ndarray, valid: np.ndarray, min_step: float = 1e-3) -> np.ndarray:
    """Heading [A, S] = atan2 of each step's displacement [A, S, 2]; a standing agent keeps its last heading.

    Steps whose displacement is shorter than ``min_step`` [m] (or invalid) take the heading of the
    most recent moving step of the same agent, and 0 if it has not moved yet.
    """
    moving = valid & (np.linalg.norm(displacement, axis=-1) >= min_step)
    raw = np.arctan2(displacement[..., 1], displacement[..., 0])
    S = valid.shape[1]
    last = np.where(moving, np.arange(S)[None, :], -1)
    last = np.maximum.accumulate(last, axis=1)  # index of the latest moving step so far
    out = np.take_along_axis(raw, np.maximum(last, 0), axis=1)
    return np.where(last >= 0, out, 0.0)


def window_indices(log: Log, config: DataConfig, stride_s: float) -> np.ndarray:
    """int [W] current indices of the sliding windows of ``log`` whose history and future lie inside it.

    A window's t = 0 is at ``back = (H - 1) * round(history_dt / dt)`` steps from the log's start,
    then every ``round(stride_s / dt)`` steps while its last future step is inside the log.

    Raises:
        ConfigError: history_dt, a future time or stride_s is not a whole number of log steps.
    """
    back = (config.history_steps - 1) * log._stride(config.history_dt, "history_dt")
    ahead = max(log._stride(t, "future time") for t in config.future_times)
    return np.arange(back, log.num_steps - ahead, log._stride(stride_s, "window stride"), dtype=np.int64)


def sliding_scenes(log: Log, config: DataConfig, stride_s: float, min_agents: int = 1) -> list[Scene]:
    """World-frame Scenes cut from ``log`` at every ``window_indices`` index (``Log.scene_at``).

    A window is kept when at least ``min_agents`` tracks of an occupancy class of ``config`` are
    observed at its t = 0 and, for a log with an ego, the ego is observed then too (the scene
    frame is centred on it). Tracks observed anywhere in the window come with the scene.
    """
    classed = np.isin(log.agent_type, list(config.occupancy_class_of()))
    out = []
    for c in window_indices(log, config, stride_s):
        if int((log.valid[:, c] & classed).sum()) < min_agents:
            continue
        if log.ego_index is not None and not log.valid[log.ego_index, c]:
            continue
        out.append(log.scene_at(int(c), config))
    return out


def with_pseudo_ego(scene: Scene) -> Scene:
    """``scene`` (world frame) with one of its agents marked as the ego, when it has none.

    Logs without an ego (DUT, ETH/UCY) would otherwise be centred on the agents' mean position
    with every agent in the occupancy targets, while every simulated and AV log puts a target-free
    ego at the origin. Mixed in one run, the two teach a model that the agent at the origin is
    left out only in some contexts: trained on the ``crowd`` mix, it predicted p ~ 0.99 vehicle
    occupancy on the closed-loop ego's own path when the scene looked unlike the simulator's
    (a lone ego, an unfamiliar map), and the planner stopped for it. Marking a pseudo-ego makes
    every training scene say the same thing, as the simulator does (``envs.sim_dataset`` picks a
    random background vehicle as each scene's ego).

    The choice mirrors the simulator's: a vehicle observed at every history and future step,
    else any agent observed at every step, else any agent observed at t = 0; among those, one
    drawn by a generator seeded from the scene id (the same scene always gets the same ego). A
    scene that has an ego, or no agent observed at t = 0, is returned unchanged. The chosen id is
    recorded in ``meta.extra["pseudo_ego_id"]``.
    """
    if scene.meta.has_ego:
        return scene
    now = scene.current_valid
    whole = now & scene.agent_history_valid.all(1) & scene.agent_future_valid.all(1)
    for pool in (whole & (scene.agent_type == int(AgentType.VEHICLE)), whole, now):
        if pool.any():
            break
    else:
        return scene
    seed = int.from_bytes(hashlib.sha256(scene.meta.scene_id.encode()).digest()[:8], "little")
    ego = int(np.random.default_rng(seed).choice(np.flatnonzero(pool)))
    is_ego = np.zeros(scene.num_agents, bool)
    is_ego[ego] = True
    extra = {**scene.meta.extra, "pseudo_ego_id": int(scene.agent_id[ego])}
    meta = replace(scene.meta, has_ego=True, extra=extra)
    return scene.replace(agent_is_ego=is_ego, meta=meta).validate()
