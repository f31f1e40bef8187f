"""Rerun logging of scenes, predictions and plans (rerun-sdk 0.41, pinned in pyproject.toml).

One ``log_*`` function per kind of thing, path-like entity names:

    world/map/<road type>              road points (static, logged once)
    world/agents/<class>               current boxes as closed line strips, per agent class
    world/agents/<class>/history       history trails
    world/lights                       traffic-light points coloured by state
    world/prediction/trajectories      predicted modes (radius by probability)
    world/occupancy/<class>/t=<time>s  predicted occupancy per class and future step (RGBA images)
    world/plan/best, world/plan/candidates

Coordinates: rerun's 2D views point +y down, so every position is logged as (x, -y) in metres;
the recording then reads like the matplotlib plots (+y up, scene frame). Occupancy images are
flipped to match and placed by a static transform on ``world/occupancy`` (one pixel = one cell).
``set_time`` is the only place rerun's time API is called (its names change across releases).
Every function takes ``recording=`` (an ``rr.RecordingStream``; None logs to rerun's global one).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from stopnet.config import DataConfig
from stopnet.geometry import box_corners
from stopnet.prediction import Prediction
from stopnet.scene import HEADING, LENGTH, WIDTH, Scene, X, Y
from stopnet.types import AGENT_TYPE_NAMES, LightState, RoadType

TIMELINE = "time"  # [s] since the start of the recording
CLASS_COLOURS = {  # RGB per agent type name
    "vehicle": (70, 130, 220),
    "pedestrian": (240, 140, 30),
    "cyclist": (60, 180, 80),
    "unknown": (150, 150, 150),
}
OCCUPANCY_COLOURS = [(70, 130, 220), (240, 140, 30), (60, 180, 80), (200, 60, 160)]  # per occupancy class
LIGHT_COLOURS = {
    LightState.UNKNOWN: (150, 150, 150),
    LightState.GREEN: (40, 200, 40),
    LightState.YELLOW: (230, 200, 30),
    LightState.RED: (220, 40, 40),
}


def _view(xy: np.ndarray) -> np.ndarray:
    """[..., 2] scene-frame metres -> rerun 2D view coordinates (x, -y), float32."""
    out = np.asarray(xy, np.float32)[..., :2].copy()
    out[..., 1] *= -1
    return out


def _log(recording: rr.RecordingStream | None, path: str, entity, static: bool = False) -> None:
    """rr.log on ``recording`` (None: the global recording)."""
    rr.log(path, entity, static=static, recording=recording)


def open_recording(path: str | Path, application_id: str = "stopnet") -> rr.RecordingStream:
    """A new recording streaming to the ``.rrd`` file at ``path`` (no viewer is spawned)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id)
    rec.save(path)
    return rec


def close_recording(recording: rr.RecordingStream) -> None:
    """Flush and close the recording (this writes the .rrd footer)."""
    recording.flush()
    recording.disconnect()


def set_time(seconds: float, recording: rr.RecordingStream | None = None) -> None:
    """Set the recording's current time on the ``time`` timeline [s]."""
    rr.set_time(TIMELINE, duration=float(seconds), recording=recording)


def log_map(scene: Scene, recording: rr.RecordingStream | None = None, static: bool = True) -> None:
    """Road points as Points2D, one entity per road type.

    ``static`` (default) logs them once for the whole recording, right when the scene frame stays
    put (logged data); pass False when the frame moves with the ego (closed loop) to log them at
    the current time instead.
    """
    for t in np.unique(scene.road_type):
        pts = scene.road_points[scene.road_type == t]
        name = RoadType(int(t)).name.lower()
        _log(recording, f"world/map/{name}", rr.Points2D(_view(pts), radii=0.15, colors=(160, 160, 160)), static=static)


def log_scene(scene: Scene, recording: rr.RecordingStream | None = None) -> None:
    """Current agent boxes and history trails per agent class, the ego, and the current lights."""
    cur = scene.current_valid
    for type_id, name in AGENT_TYPE_NAMES.items():
        sel = cur & (scene.agent_type == type_id) & ~scene.agent_is_ego
        _log_boxes(f"world/agents/{name}", scene, sel, CLASS_COLOURS[name], recording)
        trails = [_view(scene.agent_history[a, scene.agent_history_valid[a], :2]) for a in np.flatnonzero(sel)]
        trails = [t for t in trails if len(t) > 1]
        _log(recording, f"world/agents/{name}/history", rr.LineStrips2D(trails, radii=0.05, colors=CLASS_COLOURS[name]))
    _log_boxes("world/ego", scene, cur & scene.agent_is_ego, (0, 0, 0), recording)
    lv = scene.light_valid[:, -1]
    colours = [LIGHT_COLOURS[LightState(int(s))] for s in scene.light_state[lv, -1]]
    _log(recording, "world/lights", rr.Points2D(_view(scene.light_points[lv, -1]), radii=0.6, colors=colours))


def _log_boxes(
    path: str, scene: Scene, sel: np.ndarray, colour: tuple[int, int, int], recording: rr.RecordingStream | None
) -> None:
    boxes = scene.current_state[sel][:, [X, Y, HEADING, LENGTH, WIDTH]]
    corners = box_corners(boxes)  # [N, 4, 2]
    closed = np.concatenate([corners, corners[:, :1]], axis=1)  # [N, 5, 2]
    ids = [str(i) for i in scene.agent_id[sel]]
    _log(recording, path, rr.LineStrips2D(list(_view(closed)), radii=0.1, colors=colour, labels=ids, show_labels=False))


def log_occupancy(
    occupancy: np.ndarray,
    config: DataConfig,
    future_times: tuple[float, ...],
    recording: rr.RecordingStream | None = None,
) -> None:
    """[C, T, H, W] occupancy as RGBA images (alpha = probability) at world/occupancy/<class>/t=<time>s."""
    grid = config.occupancy_grid
    _log(
        recording,
        "world/occupancy",
        rr.Transform3D(translation=[-grid.half_m, -grid.half_m, 0.0], scale=[grid.cell_m, grid.cell_m, 1.0]),
        static=True,
    )
    C, T = occupancy.shape[:2]
    for c in range(C):
        name = config.occupancy_class_names[c]
        rgb = np.array(OCCUPANCY_COLOURS[c % len(OCCUPANCY_COLOURS)], np.uint8)
        for t in range(T):
            alpha = np.round(np.clip(occupancy[c, t][::-1], 0, 1) * 255).astype(np.uint8)  # row 0 = top = +y max
            img = np.empty(alpha.shape + (4,), np.uint8)
            img[..., :3] = rgb
            img[..., 3] = alpha
            _log(
                recording,
                f"world/occupancy/{name}/t={_time_label(future_times[t])}s",
                rr.Image(img, color_model="RGBA"),
            )


def _time_label(t: float) -> str:
    """3 -> "3.0", 0.25 -> "0.25": one decimal unless more are needed."""
    return f"{t:.1f}" if round(t, 1) == t else f"{t:g}"


def log_prediction(
    prediction: Prediction, scene: Scene, config: DataConfig, recording: rr.RecordingStream | None = None
) -> None:
    """Predicted trajectories (line strips from each agent's current position) and occupancy."""
    if prediction.trajectories is not None:
        tr, pr = prediction.trajectories, prediction.probabilities
        strips, radii, colours = [], [], []
        for a in np.flatnonzero(scene.current_valid):
            name = AGENT_TYPE_NAMES[int(scene.agent_type[a])]
            for m in range(tr.shape[1]):
                strips.append(_view(np.vstack([scene.current_state[a, [X, Y]], tr[a, m]])))
                radii.append(0.03 + 0.2 * float(pr[a, m]))
                colours.append(CLASS_COLOURS[name])
        _log(recording, "world/prediction/trajectories", rr.LineStrips2D(strips, radii=radii, colors=colours))
    if prediction.occupancy is not None:
        log_occupancy(prediction.occupancy, config, scene.meta.future_times, recording=recording)


def log_plan(
    best: np.ndarray, recording: rr.RecordingStream | None = None, candidates: np.ndarray | None = None
) -> None:
    """The ego's chosen trajectory [N, >=2] (x, y, ...) and optional candidates [M, N, >=2]."""
    _log(recording, "world/plan/best", rr.LineStrips2D([_view(best)], radii=0.25, colors=(220, 30, 30)))
    if candidates is not None:
        _log(
            recording,
            "world/plan/candidates",
            rr.LineStrips2D(list(_view(candidates)), radii=0.05, colors=(220, 120, 120)),
        )
