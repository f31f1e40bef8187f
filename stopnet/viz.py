"""Matplotlib figures of a scene and a prediction, like the paper's Fig. 8.

``plot_scene`` draws, in the scene frame and cropped to a centre window (default 80 m x 80 m as
in the paper): road points dotted in grey (one shade per road type), the current agent boxes as
black oriented rectangles, occupancy as time-coloured contour lines at p = 0.5 (red for the near
future through to purple for the far future), and per-agent trajectories (one colour per agent,
line width and opacity by mode probability; the ground-truth future dashed in the same colour).

Without ``ax`` the figure has one panel per (class, source) — ground truth then prediction for each
occupancy class, as the paper's left four columns — and a trajectory panel (its right column).
With ``ax`` everything is overlaid on that one axis (ground-truth contours solid, predicted dashed).
Grids are drawn with ``Grid.extent`` and ``origin="lower"`` (row i along +y, see stopnet.grid).
Figures are built with ``matplotlib.figure.Figure`` (no pyplot, no GUI backend needed).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure

from stopnet.config import DataConfig, data_preset
from stopnet.geometry import box_corners
from stopnet.prediction import Prediction
from stopnet.scene import HEADING, LENGTH, WIDTH, Scene, X, Y
from stopnet.scene_io import atomic_write_bytes
from stopnet.types import RoadType

# Grey shade per road type (darker = more important for driving).
ROAD_GREY = {
    RoadType.LANE_CENTER: "0.75",
    RoadType.ROAD_LINE: "0.55",
    RoadType.ROAD_EDGE: "0.35",
    RoadType.CROSSWALK: "0.6",
    RoadType.STOP_LINE: "0.45",
    RoadType.SIDEWALK: "0.8",
    RoadType.SPEED_BUMP: "0.65",
    RoadType.OTHER: "0.85",
}
TIME_CMAP = "rainbow_r"  # 0 -> red (near future), 1 -> purple (far future)
AGENT_CMAP = "tab20"


def current_boxes(scene: Scene) -> np.ndarray:
    """[A', 5] boxes of the agents observed at t = 0."""
    cur = scene.current_state[scene.current_valid]
    return cur[:, [X, Y, HEADING, LENGTH, WIDTH]]


def draw_map(ax: Axes, scene: Scene, size: float = 1.0) -> None:
    """Road points as small grey dots, one shade per road type."""
    if scene.road_points.shape[0] == 0:
        return
    colours = [ROAD_GREY.get(RoadType(int(t)), "0.7") for t in scene.road_type]
    ax.scatter(scene.road_points[:, 0], scene.road_points[:, 1], s=size, c=colours, marker=".", linewidths=0, zorder=1)


def draw_boxes(ax: Axes, scene: Scene) -> None:
    """Current boxes as black oriented rectangles; the ego filled light grey."""
    boxes = current_boxes(scene)
    if boxes.shape[0] == 0:
        return
    ego = scene.agent_is_ego[scene.current_valid]
    faces = [to_rgba("0.8") if e else (0, 0, 0, 0) for e in ego]
    ax.add_collection(
        PolyCollection(box_corners(boxes), facecolors=faces, edgecolors="black", linewidths=0.6, zorder=4)
    )


def draw_occupancy_contours(ax: Axes, occupancy: np.ndarray, config: DataConfig, linestyle: str = "solid") -> None:
    """Contours at p = 0.5 of [T, H, W] grids, coloured by step from red (first) to purple (last)."""
    T = occupancy.shape[0]
    cmap = _cmap(TIME_CMAP)
    extent = config.occupancy_grid.extent
    for t in range(T):
        grid = np.asarray(occupancy[t], np.float64)
        if not (grid.max() > 0.5 and grid.min() < 0.5):
            continue  # no level crossing (empty or all occupied)
        colour = cmap(t / max(T - 1, 1))
        ax.contour(
            grid,
            levels=[0.5],
            colors=[colour],
            linewidths=0.9,
            linestyles=linestyle,
            origin="lower",
            extent=extent,
            zorder=3,
        )


def draw_trajectories(ax: Axes, scene: Scene, prediction: Prediction | None, show_ground_truth: bool = True) -> None:
    """Per-agent predicted modes (width/opacity by probability) and dashed ground-truth futures."""
    cmap = _cmap(AGENT_CMAP)
    agents = np.flatnonzero(scene.current_valid)
    colours = {int(a): cmap(i % cmap.N) for i, a in enumerate(agents)}
    start = scene.current_state[:, [X, Y]]
    if prediction is not None and prediction.trajectories is not None:
        tr, pr = prediction.trajectories, prediction.probabilities
        segs, cols, widths = [], [], []
        top = pr.max(1, keepdims=True)
        for a in agents:
            for m in range(tr.shape[1]):
                rel = float(pr[a, m] / top[a, 0]) if top[a, 0] > 0 else 0.0
                if rel < 0.05:
                    continue
                segs.append(np.vstack([start[a], tr[a, m]]))
                cols.append(to_rgba(colours[int(a)], alpha=0.25 + 0.75 * rel))
                widths.append(0.4 + 1.6 * rel)
        if segs:
            ax.add_collection(LineCollection(segs, colors=cols, linewidths=widths, zorder=5))
    if show_ground_truth:
        segs, cols = [], []
        for a in agents:
            v = scene.agent_future_valid[a]
            if v.any():
                segs.append(np.vstack([start[a], scene.agent_future[a, v, :2]]))
                cols.append(colours[int(a)])
        if segs:
            ax.add_collection(LineCollection(segs, colors=cols, linewidths=0.6, linestyles="dashed", zorder=5))


def _cmap(name: str):
    from matplotlib import colormaps

    return colormaps[name]


def _frame(ax: Axes, crop_m: float, title: str | None) -> None:
    h = crop_m / 2
    ax.set_xlim(-h, h)
    ax.set_ylim(-h, h)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    if title:
        ax.set_title(title, fontsize=8)


def plot_scene(
    scene: Scene,
    prediction: Prediction | None = None,
    gt_occupancy: np.ndarray | None = None,
    config: DataConfig | str = "small",
    ax: Axes | None = None,
    crop_m: float = 80.0,
    title: str | None = None,
) -> Figure:
    """Draw a scene-frame scene with ground-truth and predicted occupancy and trajectories.

    Args:
        scene: the scene, in the scene frame.
        prediction: optional Prediction (occupancy [C, T, H, W] and/or trajectories [A, K, T, 2]).
        gt_occupancy: optional [C, T, H, W] ground truth (e.g. ``stopnet.occupancy.future_occupancy``).
        config: DataConfig (or preset name) whose occupancy grid and class names the grids use.
        ax: draw everything overlaid on this axis; None builds the multi-panel figure.
        crop_m: side of the centre crop shown [m].
        title: optional figure (or axis) title; default the scene id.

    Returns:
        The Figure drawn on.
    """
    config = data_preset(config) if isinstance(config, str) else config
    pred_occ = None if prediction is None else prediction.occupancy
    title = title if title is not None else f"{scene.meta.source} {scene.meta.scene_id}"
    if ax is not None:
        draw_map(ax, scene)
        for occ, style in ((gt_occupancy, "solid"), (pred_occ, "dashed")):
            if occ is not None:
                for c in range(occ.shape[0]):
                    draw_occupancy_contours(ax, occ[c], config, linestyle=style)
        draw_boxes(ax, scene)
        draw_trajectories(ax, scene, prediction)
        _frame(ax, crop_m, title)
        return ax.figure

    panels: list[tuple[str, np.ndarray | None]] = []
    for c, name in enumerate(config.occupancy_class_names):
        if gt_occupancy is not None:
            panels.append((f"{name}: ground truth", gt_occupancy[c]))
        if pred_occ is not None:
            panels.append((f"{name}: predicted", pred_occ[c]))
    panels.append(("trajectories", None))
    fig = Figure(figsize=(3.2 * len(panels), 3.5), dpi=150, layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for a, (label, occ) in zip(axes, panels):
        draw_map(a, scene)
        if occ is not None:
            draw_occupancy_contours(a, occ, config)
        draw_boxes(a, scene)
        if occ is None:
            draw_trajectories(a, scene, prediction)
        _frame(a, crop_m, label)
    times = scene.meta.future_times
    fig.suptitle(f"{title}   (contours p > 0.5: red {times[0]:g} s -> purple {times[-1]:g} s)", fontsize=9)
    return fig


def save_scene_png(path: str | Path, scene: Scene, **kwargs) -> Path:
    """``plot_scene(scene, **kwargs)`` saved as a PNG at ``path`` (atomically); returns the path."""
    fig = plot_scene(scene, **kwargs)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return path
