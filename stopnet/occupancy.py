"""Ground-truth occupancy: oriented agent boxes rasterised into per-class grids.

A cell is occupied when any part of a box overlaps it with positive area (boxes that only touch a
cell's edge do not occupy it: stopnet.geometry's rule). The overlap test is the separating-axis
theorem between the box and the square cell, tested for every box on the cells of its own bounding
square clipped to the grid (a compiled loop: ``_rasterize_kernel``), so a box larger than the FOV
fills every cell it covers and a box far outside costs nothing.

Box layout everywhere: ``[..., 5]`` = (x, y, heading, length, width) in the scene frame [m, rad].
"""

from __future__ import annotations

import math

import numba
import numpy as np

from stopnet.config import DataConfig
from stopnet.geometry import OVERLAP_EPS
from stopnet.grid import Grid
from stopnet.scene import HEADING, LENGTH, WIDTH, Scene, X, Y

_EPS = OVERLAP_EPS  # [m] touching is not overlapping


def rasterize_boxes(
    boxes: np.ndarray,
    layer: np.ndarray,
    num_layers: int,
    grid: Grid,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Rasterise N oriented boxes into ``num_layers`` grids.

    Args:
        boxes: float [N, 5] (x, y, heading, length, width).
        layer: int [N] target layer of each box in [0, num_layers); boxes with a layer < 0 are skipped.
        num_layers: number of output layers.
        grid: the grid to render on.
        weights: optional float [N] in [0, 1]; then a cell's value is the probability that at
            least one box covers it, 1 - prod(1 - w), instead of a boolean.

    Returns:
        bool [num_layers, H, W] (float32 when ``weights`` is given).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
    layer = np.asarray(layer, np.int64).reshape(-1)
    keep = layer >= 0
    if weights is not None:
        weights = np.asarray(weights, np.float64).reshape(-1)
        keep &= weights > 0
    boxes, layer = boxes[keep], layer[keep]
    S = grid.size
    if weights is None:
        out = np.zeros((num_layers, S, S), bool)
        log_miss = np.zeros(0)
        log_out = np.zeros((0, 0, 0))
    else:
        out = np.zeros((0, 0, 0), bool)
        # log P(no box covers the cell), summed per cell; 1 - exp of it is the probabilistic OR.
        log_miss = np.log1p(-np.minimum(weights[keep], 1 - 1e-7))
        log_out = np.zeros((num_layers, S, S))
    if boxes.shape[0]:
        # Trigonometry and extents in numpy (the kernel then does only comparisons, so its cells are
        # those of the vectorised separating-axis test it replaced, bit for bit).
        c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
        hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
        # Half extents of each box's axis-aligned bounding square.
        ex = np.abs(c) * hl + np.abs(s) * hw
        ey = np.abs(s) * hl + np.abs(c) * hw
        geometry = np.stack([boxes[:, 0], boxes[:, 1], c, s, hl, hw, ex, ey], axis=1)
        _rasterize_kernel(geometry, layer, log_miss, grid.half_m, grid.cell_m, _EPS, out.view(np.uint8), log_out)
    if weights is None:
        return out
    probability = np.zeros((num_layers, S, S), np.float32)
    _probability_kernel(log_out, probability)
    return probability


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _rasterize_kernel(geometry, layer, log_miss, half, cell, eps, out, log_out) -> None:
    """The separating-axis test of every box on its own bounding cells, in place.

    A compiled loop over the boxes: at 4,800 weighted pedestrian-mode boxes on a 100 x 100 grid
    (the SB3 observation's trajectory rendering) it takes 0.2 ms where the vectorised numpy test of
    every box on the largest box's window took 1.7 ms (AMD EPYC, one thread).

    Args:
        geometry: float64 [N, 8] per box x, y, cos, sin of the heading, half length, half width and
            the half extents of its axis-aligned bounding square [m].
        layer: int64 [N] target layer of each box (>= 0).
        log_miss: float64 [N] log(1 - weight) of each box, or empty for boolean grids.
        half, cell, eps: the grid's half width, its cell side and the touching tolerance [m].
        out: uint8 [L, S, S] set to 1 where a box overlaps a cell (boolean grids; else empty).
        log_out: float64 [L, S, S] += log_miss where a box overlaps a cell (weighted; else empty).
    """
    weighted = log_miss.shape[0] > 0
    S = out.shape[1] if not weighted else log_out.shape[1]
    hc = cell / 2
    for n in range(geometry.shape[0]):
        x, y, c, s, hl, hw, ex, ey = geometry[n]
        # First and last column / row of the bounding square; a box whose square misses the grid (or
        # has a NaN coordinate) is skipped, one larger than the FOV is clipped to it.
        fj0, fj1 = math.floor((x - ex + half) / cell), math.floor((x + ex + half) / cell)
        fi0, fi1 = math.floor((y - ey + half) / cell), math.floor((y + ey + half) / cell)
        if not (fj1 >= 0 and fj0 <= S - 1 and fi1 >= 0 and fi0 <= S - 1):
            continue
        j0, j1 = int(max(fj0, 0.0)), int(min(fj1, S - 1.0))
        i0, i1 = int(max(fi0, 0.0)), int(min(fi1, S - 1.0))
        proj = hc * (abs(c) + abs(s))
        k = layer[n]
        for i in range(i0, i1 + 1):
            dy = (i + 0.5) * cell - half - y
            if not abs(dy) < hc + ey - eps:
                continue
            for j in range(j0, j1 + 1):
                dx = (j + 0.5) * cell - half - x
                # Separating axes: world x, world y, box length axis u, box width axis v.
                if (
                    abs(dx) < hc + ex - eps
                    and abs(dx * c + dy * s) < hl + proj - eps
                    and abs(-dx * s + dy * c) < hw + proj - eps
                ):
                    if weighted:
                        log_out[k, i, j] += log_miss[n]
                    else:
                        out[k, i, j] = 1


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _probability_kernel(log_out, probability) -> None:
    """probability [L, S, S] float32 = 1 - exp(log_out) where a box was drawn (log_out != 0); the rest stay 0."""
    flat_log, flat_p = log_out.reshape(-1), probability.reshape(-1)
    for n in range(flat_log.shape[0]):
        if flat_log[n] != 0.0:
            flat_p[n] = np.float32(1.0 - math.exp(flat_log[n]))


def agent_occupancy_class(scene: Scene, config: DataConfig) -> np.ndarray:
    """int64 [A] occupancy class of every agent, -1 for types in no class."""
    lut = config.occupancy_class_of()
    return np.array([lut.get(int(t), -1) for t in scene.agent_type], np.int64)


def output_occupancy_class(scene: Scene, config: DataConfig) -> np.ndarray:
    """int64 [A] class of every agent in *output* occupancy: also -1 for the ego unless
    ``config.ego_in_occupancy`` (inputs, like ``current_occupancy``, keep the ego)."""
    cls = agent_occupancy_class(scene, config)
    return cls if config.ego_in_occupancy else np.where(scene.agent_is_ego, -1, cls)


def current_occupancy(scene: Scene, config: DataConfig, grid: Grid | None = None) -> np.ndarray:
    """bool [C, H, W]: the boxes at t = 0 (the model's binary occupancy input)."""
    grid = grid or config.occupancy_grid
    cls = agent_occupancy_class(scene, config)
    cur = scene.agent_history[:, -1]
    boxes = cur[:, [X, Y, HEADING, LENGTH, WIDTH]]
    layer = np.where(scene.current_valid, cls, -1)
    return rasterize_boxes(boxes, layer, config.num_occupancy_classes, grid)


def last_extent(scene: Scene) -> np.ndarray:
    """float32 [A, 2] (length, width) at each agent's last valid history step (1 x 1 m if never seen)."""
    valid = scene.agent_history_valid
    last = np.where(valid.any(1), valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1), 0)
    ext = scene.agent_history[np.arange(scene.num_agents), last][:, [LENGTH, WIDTH]]
    return np.where(valid.any(1)[:, None], ext, 1.0).astype(np.float32)


def future_occupancy(scene: Scene, config: DataConfig, grid: Grid | None = None) -> np.ndarray:
    """bool [C, T, H, W]: ground-truth boxes at every future step (extent from the last observation).

    The ego is left out unless ``config.ego_in_occupancy``."""
    grid = grid or config.occupancy_grid
    C, T = config.num_occupancy_classes, scene.future_steps
    cls = output_occupancy_class(scene, config)
    ext = last_extent(scene)
    A = scene.num_agents
    boxes = np.concatenate([scene.agent_future, np.broadcast_to(ext[:, None], (A, T, 2))], axis=-1)  # [A, T, 5]
    t_idx = np.broadcast_to(np.arange(T)[None], (A, T))
    layer = np.where(scene.agent_future_valid & (cls[:, None] >= 0), cls[:, None] * T + t_idx, -1)
    return rasterize_boxes(boxes.reshape(-1, 5), layer.reshape(-1), C * T, grid).reshape(C, T, grid.size, grid.size)


def trajectories_to_occupancy(
    scene: Scene,
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    config: DataConfig,
    stddevs: np.ndarray | None = None,
    grid: Grid | None = None,
) -> np.ndarray:
    """Render per-agent modes into float32 [C, T, H, W] occupancy (the paper's Fig. 7 conversion).

    Each agent box is drawn along each mode with that mode's probability; overlapping boxes
    combine as 1 - prod(1 - p). With ``stddevs`` [A, K, T, 2] each step's rendering is convolved
    with that waypoint's Gaussian (approximated by 3 x 3 sigma-point samples, weights summing to
    the mode's probability).

    Args:
        trajectories: [A, K, T, 2] positions; headings follow the direction of motion.
        probabilities: [A, K].
    """
    grid = grid or config.occupancy_grid
    A, K, T, _ = trajectories.shape
    C = config.num_occupancy_classes
    cls = output_occupancy_class(scene, config)
    ext = last_extent(scene)
    heading = heading_along(
        trajectories, scene.agent_history[:, -1, [X, Y]], scene.agent_history[:, -1, HEADING]
    )  # [A, K, T]
    if stddevs is None:
        offsets = np.zeros((1, 2))
        ow = np.ones(1)
    else:
        g = np.array([-1.0, 0.0, 1.0])
        offsets = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)  # [9, 2] in sigmas
        w1 = np.array([0.25, 0.5, 0.25])
        ow = np.outer(w1, w1).reshape(-1)
    S = offsets.shape[0]
    sd = np.zeros((A, K, T, 2)) if stddevs is None else stddevs
    xy = trajectories[:, :, :, None, :] + sd[:, :, :, None, :] * offsets[None, None, None]  # [A, K, T, S, 2]
    boxes = np.concatenate(
        [
            xy,
            np.broadcast_to(heading[..., None, None], (A, K, T, S, 1)),
            np.broadcast_to(ext[:, None, None, None, :], (A, K, T, S, 2)),
        ],
        axis=-1,
    )
    weights = probabilities[:, :, None, None] * ow[None, None, None, :]
    weights = np.broadcast_to(weights, (A, K, T, S))
    t_idx = np.broadcast_to(np.arange(T)[None, None, :, None], (A, K, T, S))
    valid = scene.current_valid & (cls >= 0)
    layer = np.where(valid[:, None, None, None], cls[:, None, None, None] * T + t_idx, -1)
    occ = rasterize_boxes(boxes.reshape(-1, 5), layer.reshape(-1), C * T, grid, weights=weights.reshape(-1))
    return occ.reshape(C, T, grid.size, grid.size)


def heading_along(traj: np.ndarray, current_xy: np.ndarray, current_heading: np.ndarray) -> np.ndarray:
    """[A, K, T] heading of motion along each mode; the current heading where a step is < 0.2 m."""
    A, K, T, _ = traj.shape
    start = np.broadcast_to(current_xy[:, None, None, :], (A, K, 1, 2))
    prev = np.concatenate([start, traj[:, :, :-1]], axis=2)  # [A, K, T, 2]
    d = traj - prev
    h = np.arctan2(d[..., 1], d[..., 0])
    slow = np.linalg.norm(d, axis=-1) < 0.2
    return np.where(slow, current_heading[:, None, None], h)
