"""The Scene: one multi-agent sample, in numpy, before batching.

Dimension letters: A agents, H history steps, T future steps, R road points, L light points.

Every loader (simulated logs, ETH/UCY, Argoverse 2, Waymo) and the env produce this same type,
so nothing downstream knows where the data came from. A Scene is either in a *world* frame (as
read from a file) or in the *scene* frame of DESIGN.md: origin at the ego centre at t = 0, +x
along the ego heading at t = 0, +y to its left. ``to_scene_frame`` maps the first to the second.

Fields:
    agent_history: float32 [A, H, 9] x, y [m], heading [rad], length, width [m], vx, vy [m/s],
        ax, ay [m/s^2] per history step; the last step is t = 0.
    agent_history_valid: bool [A, H] observed at that step.
    agent_future: float32 [A, T, 3] x, y [m], heading [rad] at ``meta.future_times``.
    agent_future_valid: bool [A, T] ground truth exists (all False at inference).
    agent_type: int8 [A] ``AgentType`` id.
    agent_is_ego: bool [A] exactly one True when ``meta.has_ego``, none otherwise.
    agent_id: int64 [A] track id, unique within the scene.
    road_points: float32 [R, 2] x, y [m] along lane centres, lines, edges, crosswalks, stop lines.
    road_type: int8 [R] ``RoadType`` id.
    road_polyline_id: int32 [R] which polyline a point belongs to (points of one polyline in order).
    light_points: float32 [L, H, 2] traffic-light stop points per history step.
    light_state: int8 [L, H] ``LightState`` id per history step.
    light_valid: bool [L, H] the light was observed at that step.
    meta: provenance (``SceneMeta``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from stopnet.errors import SceneError
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES, AgentType

# Columns of agent_history.
X, Y, HEADING, LENGTH, WIDTH, VX, VY, AX, AY = range(9)
NUM_STATE = 9
_MAX_AGENT_TYPE = max(int(t) for t in AgentType)


@dataclass(frozen=True)
class SceneMeta:
    """Provenance of a Scene.

    Attributes:
        scene_id: identifier unique within its source.
        source: dataset name ("sim", "eth_ucy", "womd", "av2", ...).
        history_dt: time between history steps [s].
        future_times: output times [s] of agent_future's T steps.
        frame: "scene" (ego-centred, DESIGN.md) or "world" (as read from the source).
        has_ego: whether one agent is the ego (False for pedestrian datasets without an AV).
        origin_xy: world position of the scene-frame origin [m] (after ``to_scene_frame``).
        origin_heading: world heading of the scene-frame +x axis [rad].
        extra: free-form small metadata (str -> str/int/float) kept by loaders.
    """

    scene_id: str
    source: str
    history_dt: float
    future_times: tuple[float, ...]
    frame: str = "world"
    has_ego: bool = True
    origin_xy: tuple[float, float] = (0.0, 0.0)
    origin_heading: float = 0.0
    extra: dict = field(default_factory=dict)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    w = np.mod(np.asarray(a) + np.pi, 2 * np.pi) - np.pi  # [-pi, pi)
    return np.where(w == -np.pi, np.pi, w).astype(np.asarray(a).dtype)


_DTYPES: dict[str, tuple[type, int]] = {
    # name: (dtype, ndim)
    "agent_history": (np.float32, 3),
    "agent_history_valid": (np.bool_, 2),
    "agent_future": (np.float32, 3),
    "agent_future_valid": (np.bool_, 2),
    "agent_type": (np.int8, 1),
    "agent_is_ego": (np.bool_, 1),
    "agent_id": (np.int64, 1),
    "road_points": (np.float32, 2),
    "road_type": (np.int8, 1),
    "road_polyline_id": (np.int32, 1),
    "light_points": (np.float32, 3),
    "light_state": (np.int8, 2),
    "light_valid": (np.bool_, 2),
}


@dataclass(frozen=True, eq=False)
class Scene:
    """One multi-agent sample; see the module docstring for every field."""

    agent_history: np.ndarray
    agent_history_valid: np.ndarray
    agent_future: np.ndarray
    agent_future_valid: np.ndarray
    agent_type: np.ndarray
    agent_is_ego: np.ndarray
    agent_id: np.ndarray
    road_points: np.ndarray
    road_type: np.ndarray
    road_polyline_id: np.ndarray
    light_points: np.ndarray
    light_state: np.ndarray
    light_valid: np.ndarray
    meta: SceneMeta

    # ------------------------------------------------------------------ derived values
    @property
    def num_agents(self) -> int:
        return int(self.agent_history.shape[0])

    @property
    def history_steps(self) -> int:
        return int(self.agent_history.shape[1])

    @property
    def future_steps(self) -> int:
        return int(self.agent_future.shape[1])

    @property
    def ego_index(self) -> int | None:
        idx = np.flatnonzero(self.agent_is_ego)
        return int(idx[0]) if idx.size else None

    @property
    def current_valid(self) -> np.ndarray:
        """bool [A]: observed at t = 0 (the last history step)."""
        return self.agent_history_valid[:, -1]

    @property
    def current_state(self) -> np.ndarray:
        """float32 [A, 9]: the state at t = 0."""
        return self.agent_history[:, -1]

    def replace(self, **changes) -> Scene:
        return dataclasses.replace(self, **changes)

    def select_agents(self, rows: np.ndarray) -> Scene:
        """The scene restricted to the agents ``rows`` (an index array or bool mask [A]), in that order."""
        return self.replace(**{k: v[rows] for k, v in self.arrays().items() if k.startswith("agent_")})

    def arrays(self) -> dict[str, np.ndarray]:
        """All array fields by name (no meta)."""
        return {name: getattr(self, name) for name in _DTYPES}

    # ------------------------------------------------------------------ validation
    def validate(self) -> Scene:
        """Check every contract of the Scene; raise ``SceneError`` naming the field and problem.

        Returns self, so ``Scene(...).validate()`` reads naturally.
        """
        sid = f"scene {self.meta.scene_id!r} ({self.meta.source})"
        for name, (dtype, ndim) in _DTYPES.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray):
                raise SceneError(f"{sid}: field {name} must be a numpy array, got {type(a).__name__}")
            if a.dtype != dtype:
                raise SceneError(f"{sid}: field {name} must have dtype {np.dtype(dtype)}, got {a.dtype}")
            if a.ndim != ndim:
                raise SceneError(f"{sid}: field {name} must have {ndim} dims, got shape {a.shape}")
        A, H = self.agent_history_valid.shape
        T = self.agent_future_valid.shape[1]
        R = self.road_points.shape[0]
        L = self.light_points.shape[0]
        expected = {
            "agent_history": (A, H, NUM_STATE),
            "agent_future": (A, T, 3),
            "agent_future_valid": (A, T),
            "agent_type": (A,),
            "agent_is_ego": (A,),
            "agent_id": (A,),
            "road_points": (R, 2),
            "road_type": (R,),
            "road_polyline_id": (R,),
            "light_points": (L, H, 2),
            "light_state": (L, H),
            "light_valid": (L, H),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise SceneError(f"{sid}: field {name} has shape {got}, expected {shape}")
        if T != len(self.meta.future_times):
            raise SceneError(
                f"{sid}: agent_future has {T} steps but meta.future_times has {len(self.meta.future_times)}"
            )
        if A == 0:
            raise SceneError(f"{sid}: the scene has no agents (agent_history has shape {self.agent_history.shape})")
        self._check_finite(sid, "agent_history", self.agent_history, self.agent_history_valid)
        self._check_finite(sid, "agent_future", self.agent_future, self.agent_future_valid)
        self._check_finite(sid, "road_points", self.road_points, None)
        self._check_finite(sid, "light_points", self.light_points, self.light_valid)
        for name, arr, mask in (
            ("agent_history", self.agent_history[..., HEADING], self.agent_history_valid),
            ("agent_future", self.agent_future[..., 2], self.agent_future_valid),
        ):
            if arr.size and arr.min() > -np.pi - 1e-5 and arr.max() <= np.pi + 1e-5:
                continue  # every entry in range (the common case): no masked pass
            bad = mask & ((arr <= -np.pi - 1e-5) | (arr > np.pi + 1e-5))
            if bad.any():
                a, t = np.argwhere(bad)[0]
                raise SceneError(
                    f"{sid}: field {name} heading {arr[a, t]:.4f} rad at agent {a}, step {t} is outside (-pi, pi]"
                )
        hist = self.agent_history
        bad = self.agent_history_valid & ~((hist[..., LENGTH] > 0) & (hist[..., WIDTH] > 0))
        if bad.any():
            a, t = np.argwhere(bad)[0]
            raise SceneError(f"{sid}: field agent_history has non-positive length/width at agent {a}, step {t}")
        if not self.agent_history_valid[:, -1].any():
            raise SceneError(f"{sid}: no agent is observed at t = 0 (agent_history_valid[:, -1] is all False)")
        for name, ids, hi in (
            ("agent_type", self.agent_type, _MAX_AGENT_TYPE + 1),
            ("road_type", self.road_type, NUM_ROAD_TYPES),
            ("light_state", self.light_state, NUM_LIGHT_STATES),
        ):
            if ids.size and (ids.min() < 0 or ids.max() >= hi):
                allowed = [int(t) for t in AgentType] if name == "agent_type" else f"[0, {hi})"
                raise SceneError(f"{sid}: field {name} has ids outside {allowed}")
        ids = np.sort(self.agent_id)
        if (ids[1:] == ids[:-1]).any():
            ids, counts = np.unique(self.agent_id, return_counts=True)
            raise SceneError(f"{sid}: field agent_id has duplicate ids {ids[counts > 1][:5].tolist()}")
        n_ego = int(self.agent_is_ego.sum())
        if self.meta.has_ego and n_ego != 1:
            raise SceneError(f"{sid}: field agent_is_ego must mark exactly one ego, found {n_ego}")
        if not self.meta.has_ego and n_ego != 0:
            raise SceneError(f"{sid}: meta.has_ego is False but agent_is_ego marks {n_ego} agents")
        if self.meta.has_ego and not self.agent_history_valid[self.ego_index, -1]:
            raise SceneError(f"{sid}: the ego (agent {self.ego_index}) is not observed at t = 0")
        if self.meta.frame not in ("scene", "world"):
            raise SceneError(f"{sid}: meta.frame must be 'scene' or 'world', got {self.meta.frame!r}")
        return self

    @staticmethod
    def _check_finite(sid: str, name: str, arr: np.ndarray, mask: np.ndarray | None) -> None:
        if np.isfinite(arr).all():
            return  # the common case: one flat pass, no per-entry mask
        finite = np.isfinite(arr).all(axis=-1)
        bad = ~finite if mask is None else (mask & ~finite)
        if bad.any():
            where = tuple(int(v) for v in np.argwhere(bad)[0])
            raise SceneError(f"{sid}: field {name} has NaN/inf in a valid entry at index {where}")


def empty_map(history_steps: int) -> dict[str, np.ndarray]:
    """Road and light fields of a scene without a map (R = L = 0)."""
    return dict(
        road_points=np.zeros((0, 2), np.float32),
        road_type=np.zeros((0,), np.int8),
        road_polyline_id=np.zeros((0,), np.int32),
        light_points=np.zeros((0, history_steps, 2), np.float32),
        light_state=np.zeros((0, history_steps), np.int8),
        light_valid=np.zeros((0, history_steps), bool),
    )


# ---------------------------------------------------------------------- frames
def _rotate(xy: np.ndarray, c: float, s: float) -> np.ndarray:
    """Rotate [..., 2] vectors by the angle whose cos/sin are c, s."""
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def transform_scene(scene: Scene, origin_xy: tuple[float, float], origin_heading: float) -> Scene:
    """Express a scene in the frame whose origin is ``origin_xy`` with +x along ``origin_heading``.

    Positions are translated and rotated, headings shifted and wrapped, velocities and
    accelerations rotated. Invalid entries are transformed too (they stay meaningless).
    """
    ox, oy = float(origin_xy[0]), float(origin_xy[1])
    c, s = np.cos(-origin_heading), np.sin(-origin_heading)
    shift = np.array([ox, oy], np.float64)

    hist = scene.agent_history.astype(np.float64).copy()
    hist[..., [X, Y]] = _rotate(hist[..., [X, Y]] - shift, c, s)
    hist[..., HEADING] = wrap_angle(hist[..., HEADING] - origin_heading)
    hist[..., [VX, VY]] = _rotate(hist[..., [VX, VY]], c, s)
    hist[..., [AX, AY]] = _rotate(hist[..., [AX, AY]], c, s)
    fut = scene.agent_future.astype(np.float64).copy()
    fut[..., :2] = _rotate(fut[..., :2] - shift, c, s)
    fut[..., 2] = wrap_angle(fut[..., 2] - origin_heading)

    # Compose with any earlier transform so meta.origin_* always refers to the source frame.
    pc, ps = np.cos(scene.meta.origin_heading), np.sin(scene.meta.origin_heading)
    prev = np.array(scene.meta.origin_xy)
    new_origin = prev + _rotate(np.array([ox, oy]), pc, ps)
    new_heading = float(wrap_angle(np.array(scene.meta.origin_heading + origin_heading)))
    meta = dataclasses.replace(
        scene.meta, frame="scene", origin_xy=(float(new_origin[0]), float(new_origin[1])), origin_heading=new_heading
    )
    return scene.replace(
        agent_history=np.where(scene.agent_history_valid[..., None], hist, 0.0).astype(np.float32),
        agent_future=np.where(scene.agent_future_valid[..., None], fut, 0.0).astype(np.float32),
        road_points=_rotate(scene.road_points.astype(np.float64) - shift, c, s).astype(np.float32),
        light_points=_rotate(scene.light_points.astype(np.float64) - shift, c, s).astype(np.float32),
        meta=meta,
    )


def to_scene_frame(scene: Scene) -> Scene:
    """Map a scene into DESIGN.md's whole-scene frame.

    With an ego: origin at the ego centre at t = 0, +x along its heading. Without one
    (``meta.has_ego`` False, e.g. ETH/UCY): origin at the mean position of the agents observed
    at t = 0, axes kept (heading 0), so the world's orientation is preserved.
    """
    if scene.meta.has_ego:
        ego = scene.ego_index
        if ego is None:
            raise SceneError(f"scene {scene.meta.scene_id!r}: to_scene_frame needs an ego, agent_is_ego marks none")
        x, y, heading = scene.agent_history[ego, -1, [X, Y, HEADING]]
        return transform_scene(scene, (float(x), float(y)), float(heading))
    valid = scene.current_valid
    if not valid.any():
        raise SceneError(f"scene {scene.meta.scene_id!r}: no agent observed at t = 0 to centre the frame on")
    centre = scene.agent_history[valid, -1, :2].astype(np.float64).mean(0)
    return transform_scene(scene, (float(centre[0]), float(centre[1])), 0.0)


def finite_differences(xy: np.ndarray, valid: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration [..., S, 2] from positions [..., S, 2] sampled every ``dt`` s.

    Uses backward differences where the previous step is valid, forward ones at the first valid
    step; entries with no valid neighbour are 0. Shared by every loader that lacks velocities.
    """

    def diff(a: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.zeros_like(a)
        ok = np.zeros(m.shape, bool)
        back = m[..., 1:] & m[..., :-1]
        d[..., 1:, :] = np.where(back[..., None], (a[..., 1:, :] - a[..., :-1, :]) / dt, 0.0)
        ok[..., 1:] = back
        # First valid step: forward difference when the next step is valid.
        fwd = m[..., :-1] & m[..., 1:] & ~ok[..., :-1]
        d[..., :-1, :] = np.where(fwd[..., None], (a[..., 1:, :] - a[..., :-1, :]) / dt, d[..., :-1, :])
        ok[..., :-1] |= fwd
        return d, ok

    vel, vok = diff(xy.astype(np.float64), valid)
    acc, _ = diff(vel, vok)
    return vel.astype(np.float32), acc.astype(np.float32)
