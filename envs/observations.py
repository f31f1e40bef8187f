"""Observation builders: kinematics vectors and occupancy images, both in the scene frame.

* ``kinematics``: float32 [(1 + N) * 11] (a flattened [1 + N, 11] table, as SB3's MlpPolicy wants), row 0 the ego, then the N nearest agents in the FOV;
  features (presence, x, y, vx, vy, cos h, sin h, length, width, is_pedestrian, is_cyclist),
  positions divided by fov/2, velocities by 30 m/s, sizes by 10 m, all clipped to [-1, 1].
* ``occupancy``: uint8 [C + 1, H, W]: current occupancy per class, then the drivable area.
* ``predicted_occupancy``: uint8 [C * T + C + 1, H, W]: predicted occupancy per class and future
  step (class-major), current occupancy per class, drivable area. Values are 255 * probability.

Image layout is channels-first [C, H, W] with row i along +y (``stopnet.grid``), as SB3's
CnnPolicy takes it.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from gymnasium import spaces

from stopnet.config import DataConfig
from stopnet.errors import ConfigError
from stopnet.grid import Grid
from stopnet.occupancy import current_occupancy, rasterize_boxes, trajectories_to_occupancy
from stopnet.prediction import Prediction
from stopnet.scene import HEADING, LENGTH, VX, VY, WIDTH, Scene, X, Y
from stopnet.types import AgentType

OBSERVATIONS = ("kinematics", "occupancy", "predicted_occupancy")
KINEMATICS_FEATURES = 11


def observation_space(mode: str, config: DataConfig, kinematics_agents: int) -> spaces.Space:
    """The gymnasium space of an observation mode."""
    S, C, T = config.occupancy_size, config.num_occupancy_classes, config.future_steps
    if mode == "kinematics":
        return spaces.Box(-1.0, 1.0, ((kinematics_agents + 1) * KINEMATICS_FEATURES,), np.float32)
    if mode == "occupancy":
        return spaces.Box(0, 255, (C + 1, S, S), np.uint8)
    if mode == "predicted_occupancy":
        return spaces.Box(0, 255, (C * T + C + 1, S, S), np.uint8)
    raise ConfigError(f"unknown observation {mode!r}; choose one of {list(OBSERVATIONS)}")


def kinematics(
    ids: np.ndarray, kinds: np.ndarray, states: np.ndarray, ego_id: int, config: DataConfig, num: int
) -> np.ndarray:
    """float32 [(1 + num) * 11]: the ego row, then the ``num`` nearest agents inside the FOV (flattened).

    Args:
        ids, kinds, states: one snapshot's agents (world frame, ego included; see envs.scene_builder).
    """
    e = int(np.flatnonzero(ids == ego_id)[0])
    ex, ey, eh = (float(v) for v in states[e, [X, Y, HEADING]])
    c, s = np.cos(eh), np.sin(eh)
    d = states[:, [X, Y]].astype(np.float64) - (ex, ey)
    x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    vx = c * states[:, VX] + s * states[:, VY]
    vy = -s * states[:, VX] + c * states[:, VY]
    h = states[:, HEADING] - eh
    half = config.fov_m / 2
    inside = (np.abs(x) < half) & (np.abs(y) < half)
    inside[e] = False
    others = np.flatnonzero(inside)
    rows = np.r_[e, others[np.argsort(np.hypot(x[others], y[others]), kind="stable")][:num]]
    feats = np.stack(
        [
            np.ones(rows.size),
            x[rows] / half,
            y[rows] / half,
            vx[rows] / 30.0,
            vy[rows] / 30.0,
            np.cos(h[rows]),
            np.sin(h[rows]),
            states[rows, LENGTH] / 10.0,
            states[rows, WIDTH] / 10.0,
            kinds[rows] == AgentType.PEDESTRIAN,
            kinds[rows] == AgentType.CYCLIST,
        ],
        axis=1,
    )
    out = np.zeros((num + 1, KINEMATICS_FEATURES), np.float32)
    out[: rows.size] = np.clip(feats, -1.0, 1.0)
    return out.reshape(-1)


class DrivableRaster:
    """The drivable area rasterised once in the world frame, sampled at any ego pose.

    Args:
        boxes: float [n, 5] world-frame boxes whose union is the drivable area.
        resolution_m: raster cell size [m].
    """

    def __init__(self, boxes: np.ndarray, resolution_m: float = 0.25) -> None:
        lo = boxes[:, :2].min(0) - boxes[:, 3:5].max() if len(boxes) else np.zeros(2)
        hi = boxes[:, :2].max(0) + boxes[:, 3:5].max() if len(boxes) else np.ones(2)
        self.centre = (lo + hi) / 2
        size = int(min(6000, np.ceil((hi - lo).max() / resolution_m) + 2))
        self.grid = Grid(size, size * resolution_m)
        shifted = boxes.copy()
        shifted[:, :2] -= self.centre
        self.raster = rasterize_boxes(shifted, np.zeros(len(boxes), np.int64), 1, self.grid)[0]

    def sample(self, origin: np.ndarray, heading: float, grid: Grid) -> np.ndarray:
        """bool [H, W]: drivable at the cell centres of ``grid`` (``Grid.cell_centers``) in the frame
        (origin, heading), looked up in the world raster (``Grid.cell_of``: outside it is not drivable)."""
        centres = grid.cell_centers()[0, :, 0].astype(np.float64)  # [W] x of the columns = y of the rows
        out = np.empty(grid.shape, bool)
        c, s = float(np.cos(heading)), float(np.sin(heading))
        ox, oy = float(origin[0]), float(origin[1])
        cx, cy = float(self.centre[0]), float(self.centre[1])
        _sample_raster(self.raster, centres, c, s, ox, oy, cx, cy, self.grid.half_m, self.grid.cell_m, out)
        return out


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _sample_raster(raster, centres, c, s, ox, oy, cx, cy, half, cell, out) -> None:
    """out[i, j] = raster at the world point of cell (i, j): a compiled loop over the cells, 0.07 ms
    for 100 x 100 where the numpy form (rotate every centre, then ``Grid.cell_of``) took 0.3 ms (AMD
    EPYC, one thread). Same arithmetic in the same order as that form, so the same cells, bit for bit
    (checked on 900 random poses)."""
    n, size = centres.shape[0], raster.shape[0]
    for i in range(n):
        y = centres[i]
        for j in range(n):
            x = centres[j]
            wx = c * x - s * y + ox - cx
            wy = s * x + c * y + oy - cy
            if wx >= -half and wx < half and wy >= -half and wy < half:
                col = min(max(int(math.floor((wx + half) / cell)), 0), size - 1)
                row = min(max(int(math.floor((wy + half) / cell)), 0), size - 1)
                out[i, j] = raster[row, col]
            else:
                out[i, j] = False


def occupancy_channels(mode: str, config: DataConfig) -> list[str]:
    """Names of an image observation's channels, in order: ``predicted/<class>/t=<time>s`` (class-major),
    ``current/<class>``, ``drivable``; ConfigError for "kinematics" (not an image)."""
    if mode not in OBSERVATIONS or mode == "kinematics":
        raise ConfigError(f"observation {mode!r} has no image channels; choose occupancy or predicted_occupancy")
    classes = config.occupancy_class_names
    names = []
    if mode == "predicted_occupancy":
        names += [f"predicted/{c}/t={_time_label(t)}s" for c in classes for t in config.future_times]
    return names + [f"current/{c}" for c in classes] + ["drivable"]


def _time_label(t: float) -> str:
    """3 -> "3.0", 0.25 -> "0.25" (as stopnet.rerun_log names its occupancy images)."""
    return f"{t:.1f}" if round(t, 1) == t else f"{t:g}"


def occupancy_image(
    scene: Scene, config: DataConfig, road: np.ndarray, predicted: np.ndarray | None, deferred: bool = False
) -> np.ndarray:
    """uint8 [(C * T) + C + 1, H, W] (the predicted block only when ``predicted`` [C, T, H, W] is given,
    or, with ``deferred``, left 0 for the caller to fill with ``write_predicted``)."""
    cur = current_occupancy(scene, config)  # [C, H, W]
    C, H, W = cur.shape
    CT = C * config.future_steps if (predicted is not None or deferred) else 0
    out = np.empty((CT + C + 1, H, W), np.uint8)
    if predicted is not None:
        write_predicted(out, predicted)
    elif deferred:
        out[:CT] = 0
    out[CT : CT + C] = np.rint(cur.astype(np.float32) * 255)
    out[CT + C] = np.rint(road.astype(np.float32) * 255)
    return out


def predictor_name(predictor: object) -> str:
    """The name errors give a predictor: its ``name``, else its class name."""
    return getattr(predictor, "name", type(predictor).__name__)


def observed_occupancy(prediction: Prediction, scene: Scene, config: DataConfig, name: str) -> np.ndarray:
    """float [C, T, H, W]: the occupancy a predicted-occupancy observation shows for ``prediction`` on ``scene``.

    The prediction is validated first (PredictionError naming ``name``); a trajectory-only one is
    rendered (``stopnet.occupancy.trajectories_to_occupancy``, with its standard deviations).
    """
    shape = (config.num_occupancy_classes, config.future_steps, config.occupancy_size, config.occupancy_size)
    prediction.validate(scene, occupancy_shape=shape if prediction.occupancy is not None else None, name=name)
    if prediction.occupancy is not None:
        return prediction.occupancy
    return trajectories_to_occupancy(
        scene, prediction.trajectories, prediction.probabilities, config, stddevs=prediction.stddevs
    )


def write_predicted(image: np.ndarray, predicted: np.ndarray) -> None:
    """Write ``round(255 * predicted)`` into the predicted block of a predicted-occupancy image, in place.

    Args:
        image: uint8 [C * T + C + 1, H, W] (or [C * T + ..., H, W]: only the first C * T channels are written).
        predicted: float [C, T, H, W] occupancy probabilities in [0, 1] (class-major, as the channels).
    """
    C, T, H, W = predicted.shape
    image[: C * T] = np.rint(predicted.reshape(C * T, H, W) * 255)
