"""Rerun logging of scenes, predictions, plans and closed-loop timelines (rerun-sdk 0.41, pinned in pyproject.toml).

One ``log_*`` function per kind of thing, path-like entity names:

    world/map/<road type>                     road points, world frame (static: logged once)
    world/scene                               Transform3D: the scene frame in the world (the ego pose), per step
    world/scene/agents/<class>/<id>           one agent: Transform3D (its pose) + Boxes2D (its box), label = id
    world/scene/ego                           the ego, the same way
    world/scene/trails/<class>                history trails
    world/scene/lights                        traffic-light points coloured by state
    world/scene/prediction/trajectories       predicted modes (radius by probability)
    world/scene/occupancy/<class>/t=<time>s   predicted occupancy per class and future step (RGBA images)
    world/scene/plan/candidates               every candidate trajectory of the planner (faint)
    world/scene/plan/chosen                   the chosen one (bold)
    metrics/ego_speed, metrics/plan_risk      Scalars [m/s], the chosen plan's peak risk (occupancy planners)
    latency/predictor_ms, latency/planner_ms  Scalars, wall time of the step [ms]
    policy/observation/<channel>              an SB3 policy's observation, one grayscale image per channel
    policy/action/<name>                      Scalars, the action it took (its action mode's components)

Frames: everything read off a Scene is logged as it is, in the scene frame (ego at the origin, +x
along its heading), under ``world/scene``; ``log_scene_pose`` places that frame in the world with
one Transform3D per step (the scene's ``meta.origin_xy`` / ``origin_heading``). The map is then
logged once, statically, in the world frame (``log_road``), and stays put while the ego and its
scene move over it; a scene-frame map would have to be logged again at every step. The transform
also places the occupancy images, which could not be rotated into the world otherwise. Boxes2D
carry no rotation in rerun, so each agent is its own entity whose Transform3D holds its pose
(agents that leave the scene are cleared, ``log_scene``'s ``shown``). For a logged scene that never
moves, skip ``log_scene_pose`` and log its map with ``log_map``: both then share the scene frame.

Coordinates: rerun's 2D views point +y down, so every position is logged as (x, -y) in metres
(and every rotation as -angle); the recording then reads like the matplotlib plots (+y up).
Occupancy images are flipped to match and placed by a static transform on
``world/scene/occupancy`` (one pixel = one cell). ``set_time`` is the only place rerun's time API
is called (its names change across releases). Every function takes ``recording=`` (an
``rr.RecordingStream``; None logs to rerun's global one). ``blueprint`` is the layout sent with a
recording: the world, an ego-centred view of it, and the time series.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from stopnet.config import DataConfig
from stopnet.prediction import Prediction
from stopnet.scene import HEADING, LENGTH, WIDTH, Scene, X, Y
from stopnet.types import AGENT_TYPE_NAMES, LightState, RoadType

TIMELINE = "time"  # [s] since the start of the recording
SCENE = "world/scene"  # the scene frame's entity (children are in scene-frame coordinates)
CLASS_COLOURS = {  # RGB per agent type name
    "vehicle": (70, 130, 220),
    "pedestrian": (240, 140, 30),
    "cyclist": (60, 180, 80),
    "unknown": (150, 150, 150),
}
EGO_COLOUR = (20, 20, 20)
OCCUPANCY_COLOURS = [(70, 130, 220), (240, 140, 30), (60, 180, 80), (200, 60, 160)]  # per occupancy class
LIGHT_COLOURS = {
    LightState.UNKNOWN: (150, 150, 150),
    LightState.GREEN: (40, 200, 40),
    LightState.YELLOW: (230, 200, 30),
    LightState.RED: (220, 40, 40),
}
SERIES = {  # scalar timeline -> (legend name, RGB)
    "metrics/ego_speed": ("ego speed [m/s]", (20, 20, 20)),
    "metrics/plan_risk": ("chosen plan's peak risk", (220, 30, 30)),
    "latency/predictor_ms": ("predictor [ms]", (70, 130, 220)),
    "latency/planner_ms": ("planner [ms]", (240, 140, 30)),
}


def _view(xy: np.ndarray) -> np.ndarray:
    """[..., 2] metres (+y up) -> rerun 2D view coordinates (x, -y), float32."""
    out = np.asarray(xy, np.float32)[..., :2].copy()
    out[..., 1] *= -1
    return out


def _pose(x: float, y: float, heading: float) -> rr.Transform3D:
    """A 2D pose [m, rad] as the Transform3D of an entity in view coordinates (rotation about z)."""
    return rr.Transform3D(
        translation=[float(x), -float(y), 0.0], rotation=rr.RotationAxisAngle(axis=[0.0, 0.0, 1.0], radians=-heading)
    )


def _log(recording: rr.RecordingStream | None, path: str, *entities, static: bool = False) -> None:
    """rr.log on ``recording`` (None: the global recording)."""
    rr.log(path, *entities, static=static, recording=recording)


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


# ---------------------------------------------------------------------- layout
def blueprint(fov_m: float = 80.0, policy_channels: Sequence[str] = (), policy_actions: Sequence[str] = ()):
    """The layout sent with a recording (``send_blueprint``): world and ego views left, time series right.

    Args:
        fov_m: side of the ego-centred view [m] (the predictor's field of view).
        policy_channels: names of ``log_policy_observation``'s channels, one tab each (SB3 runs).
        policy_actions: names of the policy's actions, one time series view for them.
    """
    half = fov_m / 2
    spatial = rrb.Vertical(
        rrb.Spatial2DView(name="world", origin="world"),
        rrb.Spatial2DView(
            name="ego view",
            origin=SCENE,  # shown in the scene frame: the view follows the ego
            contents=["/world/**"],
            visual_bounds=rrb.VisualBounds2D(x_range=[-half, half], y_range=[-half, half]),
        ),
        row_shares=[1, 1],
    )
    series = [
        rrb.TimeSeriesView(name="ego and plan", origin="metrics"),
        rrb.TimeSeriesView(name="latency [ms]", origin="latency"),
    ]
    if policy_actions:
        series.append(rrb.TimeSeriesView(name="policy action", origin="policy/action"))
    if policy_channels:
        series.append(
            rrb.Tabs(
                *[rrb.Spatial2DView(name=c, origin=f"policy/observation/{c}") for c in policy_channels],
                name="policy observation",
            )
        )
    return rrb.Blueprint(rrb.Horizontal(spatial, rrb.Vertical(*series), column_shares=[3, 2]), collapse_panels=False)


def send_blueprint(recording: rr.RecordingStream | None = None, **kwargs) -> None:
    """Send ``blueprint(**kwargs)`` with the recording (stored in the .rrd as its blueprint)."""
    bp = blueprint(**kwargs)
    if recording is None:
        rr.send_blueprint(bp)
    else:
        recording.send_blueprint(bp)


def log_series_styles(recording: rr.RecordingStream | None = None, extra: dict[str, tuple] | None = None) -> None:
    """Legend names and colours of the scalar timelines (static), ``SERIES`` plus ``extra`` {path: (name, RGB)}."""
    for path, (name, colour) in {**SERIES, **(extra or {})}.items():
        _log(recording, path, rr.SeriesLines(names=name, colors=colour, widths=1.5), static=True)


def log_scalar(path: str, value: float | None, recording: rr.RecordingStream | None = None) -> None:
    """One sample of a scalar timeline at the current time (None or NaN: nothing is logged)."""
    if value is not None and np.isfinite(value):
        _log(recording, path, rr.Scalars(float(value)))


# ---------------------------------------------------------------------- map and scene
def log_road(
    points: np.ndarray, road_type: np.ndarray, recording: rr.RecordingStream | None = None, static: bool = True
) -> None:
    """Road points [R, 2] (+ road_type [R]) at world/map/<road type>, in whatever frame they are given (static by default)."""
    for t in np.unique(road_type):
        pts = points[road_type == t]
        name = RoadType(int(t)).name.lower()
        _log(recording, f"world/map/{name}", rr.Points2D(_view(pts), radii=0.15, colors=(160, 160, 160)), static=static)


def log_map(scene: Scene, recording: rr.RecordingStream | None = None, static: bool = True) -> None:
    """A scene's own road points (its frame; right for a logged scene logged without ``log_scene_pose``)."""
    log_road(scene.road_points, scene.road_type, recording, static=static)


def log_scene_pose(scene: Scene, recording: rr.RecordingStream | None = None) -> None:
    """Place the scene frame in the world: world/scene's Transform3D from ``scene.meta.origin_xy / origin_heading``."""
    ox, oy = scene.meta.origin_xy
    _log(recording, SCENE, _pose(ox, oy, float(scene.meta.origin_heading)))


def log_scene(scene: Scene, recording: rr.RecordingStream | None = None, shown: set[str] | None = None) -> set[str]:
    """Every observed agent (its box and pose, coloured by class, labelled by id), history trails, the lights.

    Args:
        shown: the agent entities the previous call logged (its return value); those not in this
            scene are cleared, so an agent that left does not stay at its last pose.

    Returns:
        The agent entities logged now.
    """
    cur = scene.current_valid
    now: set[str] = set()
    for a in np.flatnonzero(cur):
        name = AGENT_TYPE_NAMES[int(scene.agent_type[a])]
        ego = bool(scene.agent_is_ego[a])
        path = f"{SCENE}/ego" if ego else f"{SCENE}/agents/{name}/{int(scene.agent_id[a])}"
        x, y, h, length, width = (float(v) for v in scene.current_state[a, [X, Y, HEADING, LENGTH, WIDTH]])
        box = rr.Boxes2D(
            half_sizes=[[length / 2, width / 2]],
            colors=EGO_COLOUR if ego else CLASS_COLOURS[name],
            labels=["ego" if ego else str(int(scene.agent_id[a]))],
            radii=0.08,
        )
        _log(recording, path, _pose(x, y, h), box)
        now.add(path)
    for path in sorted((shown or set()) - now):
        _log(recording, path, rr.Clear(recursive=False))
    for type_id, name in AGENT_TYPE_NAMES.items():
        sel = cur & (scene.agent_type == type_id) & ~scene.agent_is_ego
        trails = [_view(scene.agent_history[a, scene.agent_history_valid[a], :2]) for a in np.flatnonzero(sel)]
        trails = [t for t in trails if len(t) > 1]
        _log(recording, f"{SCENE}/trails/{name}", rr.LineStrips2D(trails, radii=0.05, colors=CLASS_COLOURS[name]))
    lv = scene.light_valid[:, -1]
    colours = [LIGHT_COLOURS[LightState(int(s))] for s in scene.light_state[lv, -1]]
    _log(recording, f"{SCENE}/lights", rr.Points2D(_view(scene.light_points[lv, -1]), radii=0.6, colors=colours))
    return now


# ---------------------------------------------------------------------- prediction and plan
def log_occupancy(
    occupancy: np.ndarray,
    config: DataConfig,
    future_times: tuple[float, ...],
    recording: rr.RecordingStream | None = None,
) -> None:
    """[C, T, H, W] occupancy as RGBA images (alpha = probability) at world/scene/occupancy/<class>/t=<time>s."""
    grid = config.occupancy_grid
    _log(
        recording,
        f"{SCENE}/occupancy",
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
                f"{SCENE}/occupancy/{name}/t={_time_label(future_times[t])}s",
                rr.Image(img, color_model="RGBA"),
            )


def _time_label(t: float) -> str:
    """3 -> "3.0", 0.25 -> "0.25": one decimal unless more are needed."""
    return f"{t:.1f}" if round(t, 1) == t else f"{t:g}"


def log_prediction(
    prediction: Prediction, scene: Scene, config: DataConfig, recording: rr.RecordingStream | None = None
) -> None:
    """Predicted trajectories (line strips from each agent's current position) and occupancy, in the scene frame."""
    if prediction.trajectories is not None:
        tr, pr = prediction.trajectories, prediction.probabilities
        strips, radii, colours = [], [], []
        for a in np.flatnonzero(scene.current_valid):
            name = AGENT_TYPE_NAMES[int(scene.agent_type[a])]
            for m in range(tr.shape[1]):
                strips.append(_view(np.vstack([scene.current_state[a, [X, Y]], tr[a, m]])))
                radii.append(0.03 + 0.2 * float(pr[a, m]))
                colours.append(CLASS_COLOURS[name])
        _log(recording, f"{SCENE}/prediction/trajectories", rr.LineStrips2D(strips, radii=radii, colors=colours))
    if prediction.occupancy is not None:
        log_occupancy(prediction.occupancy, config, scene.meta.future_times, recording=recording)


def log_plan(
    chosen: np.ndarray, recording: rr.RecordingStream | None = None, candidates: np.ndarray | None = None
) -> None:
    """The ego's chosen trajectory [N, >=2] (x, y, ...) bold, and the candidates [M, N, >=2] faint, in the scene frame."""
    if candidates is not None and len(candidates):
        _log(
            recording,
            f"{SCENE}/plan/candidates",
            rr.LineStrips2D(list(_view(candidates)), radii=0.04, colors=(220, 120, 120, 70)),
        )
    _log(recording, f"{SCENE}/plan/chosen", rr.LineStrips2D([_view(chosen)], radii=0.3, colors=(220, 30, 30)))


# ---------------------------------------------------------------------- an SB3 policy's view
def log_policy_observation(
    observation: np.ndarray, channels: Sequence[str], recording: rr.RecordingStream | None = None
) -> None:
    """An image observation uint8 [C, H, W] (row i along +y) as one grayscale image per channel, +y up.

    Logged at policy/observation/<channel>; ``channels`` names the C channels.
    """
    obs = np.asarray(observation)
    if obs.ndim != 3 or obs.shape[0] != len(channels):
        raise ValueError(f"observation of shape {obs.shape} does not match {len(channels)} channel names")
    for c, name in enumerate(channels):
        img = np.ascontiguousarray(obs[c, ::-1]).astype(np.uint8, copy=False)
        _log(recording, f"policy/observation/{name}", rr.Image(img, color_model="L"))


def log_policy_action(action: np.ndarray, names: Sequence[str], recording: rr.RecordingStream | None = None) -> None:
    """A policy's action [len(names)] as scalars at policy/action/<name>."""
    for name, v in zip(names, np.asarray(action, np.float64).ravel()):
        log_scalar(f"policy/action/{name}", float(v), recording)
