"""Hand-built scenes and predictions for the planner tests (scene frame, ego at the origin)."""

from __future__ import annotations

import numpy as np

from stopnet.config import data_preset
from stopnet.prediction import Prediction
from stopnet.scene import Scene, SceneMeta, empty_map
from stopnet.types import AgentType

CFG = data_preset("small")


def make_scene(
    ego_speed: float = 8.0,
    agents: list[tuple] = (),
    future: bool = False,
    lights: list[tuple] = (),
    lanes: list[tuple] = (),
) -> Scene:
    """A scene with the ego at the origin heading +x and ``agents`` = (x, y, heading, speed, type[, length, width]).

    Every agent moved at constant velocity over the history; with ``future`` its future continues so.
    ``lights`` = (x, y, LightState) stop points, in that state over the whole history.
    ``lanes`` = (y, +1 | -1): straight lane centres along x (-40 .. 40 m, every 2 m), +1 running +x.
    """
    rows = [(0.0, 0.0, 0.0, ego_speed, AgentType.VEHICLE, 5.0, 2.0)]
    for a in agents:
        size = tuple(a[5:7]) if len(a) > 5 else ((0.6, 0.6) if a[4] == AgentType.PEDESTRIAN else (5.0, 2.0))
        rows.append(tuple(a[:5]) + size)
    A, H, T = len(rows), CFG.history_steps, CFG.future_steps
    ht = np.asarray(CFG.history_times)
    ft = np.asarray(CFG.future_times)
    hist = np.zeros((A, H, 9), np.float32)
    fut = np.zeros((A, T, 3), np.float32)
    for i, (x, y, h, v, _, length, width) in enumerate(rows):
        vx, vy = v * np.cos(h), v * np.sin(h)
        hist[i, :, 0], hist[i, :, 1] = x + vx * ht, y + vy * ht
        hist[i, :, 2], hist[i, :, 3], hist[i, :, 4] = h, length, width
        hist[i, :, 5], hist[i, :, 6] = vx, vy
        fut[i, :, 0], fut[i, :, 1], fut[i, :, 2] = x + vx * ft, y + vy * ft, h
    return Scene(
        agent_history=hist,
        agent_history_valid=np.ones((A, H), bool),
        agent_future=fut,
        agent_future_valid=np.full((A, T), future),
        agent_type=np.array([r[4] for r in rows], np.int8),
        agent_is_ego=np.arange(A) == 0,
        agent_id=np.arange(A, dtype=np.int64),
        **{
            **empty_map(H),
            **lane_map(lanes),
            "light_points": np.array([[(x, y)] * H for x, y, _ in lights], np.float32).reshape(-1, H, 2),
            "light_state": np.array([[s] * H for _, _, s in lights], np.int8).reshape(-1, H),
            "light_valid": np.ones((len(lights), H), bool),
        },
        meta=SceneMeta("test", "test", CFG.history_dt, CFG.future_times, frame="scene"),
    ).validate()


def occupancy_block(x0: float, x1: float, y0: float, y1: float, cls: int = 0) -> np.ndarray:
    """float32 [C, T, H, W]: probability 1 in the cells whose centres lie in the rectangle, every step."""
    grid = CFG.occupancy_grid
    c = grid.cell_centers()
    inside = (c[..., 0] >= x0) & (c[..., 0] <= x1) & (c[..., 1] >= y0) & (c[..., 1] <= y1)
    occ = np.zeros((CFG.num_occupancy_classes, CFG.future_steps, *grid.shape), np.float32)
    occ[cls, :, inside] = 1.0
    return occ


def grid_prediction(occ: np.ndarray) -> Prediction:
    return Prediction(occupancy=occ, trajectories=None, probabilities=None, stddevs=None)


def cv_prediction(scene: Scene, with_occupancy: bool = False) -> Prediction:
    """Exact constant-velocity modes (K = 1) built from the scene's own future."""
    traj = scene.agent_future[:, None, :, :2].copy()
    A, _, T, _ = traj.shape
    return Prediction(
        occupancy=None,
        trajectories=traj,
        probabilities=np.ones((A, 1), np.float32),
        stddevs=np.zeros((A, 1, T, 2), np.float32),
    )


def lane_map(lanes: list[tuple]) -> dict[str, np.ndarray]:
    """Road fields for straight lane centres (see ``make_scene``)."""
    xs = np.arange(-40.0, 40.1, 2.0)
    pts = [np.stack([xs[::d], np.full_like(xs, y)], -1) for y, d in lanes]
    return dict(
        road_points=np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 2), np.float32),
        road_type=np.zeros(len(xs) * len(lanes), np.int8),  # RoadType.LANE_CENTER
        road_polyline_id=np.repeat(np.arange(len(lanes)), len(xs)).astype(np.int32),
    )
