"""Snapshots of the world and the Scene cut from them (history, optional future, map, lights).

A ``Snapshot`` is everything observable at one instant: the agents' ids, types and 9-column
states (``stopnet.scene`` columns; the ego included under its own id) and the light states.
``assemble_scene`` matches agents across snapshots by id (vectorised per step, never per agent),
keeps only the agents, road points and lights within the data config's field of view (plus a
margin) around the ego at t = 0, and returns a validated scene-frame ``Scene``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stopnet.config import DataConfig
from stopnet.scene import HEADING, Scene, SceneMeta, X, Y, to_scene_frame
from stopnet.types import AgentType

FOV_MARGIN_M = 10.0  # [m] agents and map this far outside the FOV are still included


@dataclass(frozen=True)
class Snapshot:
    """One instant.

    Attributes:
        ids: int64 [n] agent ids (unique).
        kinds: int8 [n] AgentType ids.
        states: float32 [n, 9] x, y, heading, length, width, vx, vy, ax, ay (world frame).
        light_state: int8 [L] LightState of every light point.
    """

    ids: np.ndarray
    kinds: np.ndarray
    states: np.ndarray
    light_state: np.ndarray

    def with_ego(self, ego_id: int, state: np.ndarray) -> Snapshot:
        """This instant with the ego (a vehicle) in state ``state`` [9] under ``ego_id`` as its last row."""
        keep = self.ids != ego_id
        return Snapshot(
            np.r_[self.ids[keep], np.array([ego_id], np.int64)],
            np.r_[self.kinds[keep], np.array([int(AgentType.VEHICLE)], np.int8)],
            np.concatenate([self.states[keep], state.reshape(1, 9).astype(np.float32)]),
            self.light_state,
        )


@dataclass(frozen=True)
class StaticMap:
    """World-frame road points and light positions shared by all snapshots of a source."""

    road_points: np.ndarray  # float32 [R, 2]
    road_type: np.ndarray  # int8 [R]
    road_polyline_id: np.ndarray  # int32 [R]
    light_xy: np.ndarray  # float32 [L, 2]


def _lookup(snap: Snapshot, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(states [A, 9], found [A]) of ``ids`` in ``snap``."""
    if snap.ids.size == 0:
        return np.zeros((ids.size, 9), np.float32), np.zeros(ids.size, bool)
    order = np.argsort(snap.ids)
    sorted_ids = snap.ids[order]
    pos = np.clip(np.searchsorted(sorted_ids, ids), 0, sorted_ids.size - 1)
    found = sorted_ids[pos] == ids
    return snap.states[order[pos]], found


def in_view(xy: np.ndarray, origin: np.ndarray, heading: float, half: float) -> np.ndarray:
    """bool [...]: world points [..., 2] inside the square of half side ``half`` around the ego frame."""
    c, s = np.cos(heading), np.sin(heading)
    d = xy - origin
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    return (np.abs(lx) < half) & (np.abs(ly) < half)


def assemble_scene(
    history: list[Snapshot | None],
    future: list[Snapshot | None] | None,
    ego_id: int,
    config: DataConfig,
    static: StaticMap,
    scene_id: str,
    source: str = "sim",
) -> Scene:
    """Cut a scene-frame Scene around agent ``ego_id`` at the last history snapshot.

    Args:
        history: config.history_steps snapshots, oldest first, the last at t = 0 (None = not recorded).
        future: config.future_steps snapshots at config.future_times (None entries = beyond the
            recording), or None for a scene without ground truth.
        ego_id: id of the ego in the last history snapshot.
    """
    now = history[-1]
    ego_row = np.flatnonzero(now.ids == ego_id)
    ego_state = now.states[ego_row[0]]
    half = config.fov_m / 2 + FOV_MARGIN_M
    keep = in_view(now.states[:, :2].astype(np.float64), ego_state[:2], float(ego_state[HEADING]), half)
    keep[ego_row[0]] = True
    others = np.flatnonzero(keep & (now.ids != ego_id))
    rows = np.r_[ego_row[0], others]
    ids = now.ids[rows]
    H, A = len(history), rows.size
    hist = np.zeros((A, H, 9), np.float32)
    hist_valid = np.zeros((A, H), bool)
    L = static.light_xy.shape[0]
    light_state = np.zeros((L, H), np.int8)
    light_valid = np.zeros((L, H), bool)
    for t, snap in enumerate(history):
        if snap is None:
            continue
        st, ok = _lookup(snap, ids)
        hist[:, t] = np.where(ok[:, None], st, 0.0)
        hist_valid[:, t] = ok
        light_state[:, t] = snap.light_state
        light_valid[:, t] = True
    T = config.future_steps
    fut = np.zeros((A, T, 3), np.float32)
    fut_valid = np.zeros((A, T), bool)
    if future is not None:
        for t, snap in enumerate(future):
            if snap is None:
                continue
            st, ok = _lookup(snap, ids)
            fut[:, t] = np.where(ok[:, None], st[:, [X, Y, HEADING]], 0.0)
            fut_valid[:, t] = ok
    lview = in_view(static.light_xy.astype(np.float64), ego_state[:2], float(ego_state[HEADING]), half)
    rview = in_view(static.road_points.astype(np.float64), ego_state[:2], float(ego_state[HEADING]), half)
    is_ego = np.zeros(A, bool)
    is_ego[0] = True
    scene = Scene(
        agent_history=hist,
        agent_history_valid=hist_valid,
        agent_future=fut,
        agent_future_valid=fut_valid,
        agent_type=now.kinds[rows].astype(np.int8),
        agent_is_ego=is_ego,
        agent_id=ids.astype(np.int64),
        road_points=static.road_points[rview].astype(np.float32),
        road_type=static.road_type[rview].astype(np.int8),
        road_polyline_id=static.road_polyline_id[rview].astype(np.int32),
        light_points=np.repeat(static.light_xy[lview][:, None].astype(np.float32), H, axis=1),
        light_state=light_state[lview],
        light_valid=light_valid[lview],
        meta=SceneMeta(scene_id, source, config.history_dt, tuple(config.future_times), frame="world", has_ego=True),
    )
    return to_scene_frame(scene).validate()
