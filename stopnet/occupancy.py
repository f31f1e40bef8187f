"""Ground-truth occupancy: oriented agent boxes rasterised into per-class grids.

A cell is occupied when any part of a box overlaps it with positive area (boxes that only touch a
cell's edge do not occupy it: stopnet.geometry's rule). The overlap test is the separating-axis
theorem between the box and the square cell, evaluated for every candidate cell of every box at
once: each box gets a window of candidate cells around its bounding square clipped to the grid (the
same window size for all boxes, chunked to bound memory), so there is no Python loop over agents or
cells, and a box larger than the FOV fills every cell it covers.

Box layout everywhere: ``[..., 5]`` = (x, y, heading, length, width) in the scene frame [m, rad].
"""

from __future__ import annotations

import numpy as np

from stopnet.config import DataConfig
from stopnet.geometry import OVERLAP_EPS
from stopnet.grid import Grid
from stopnet.scene import HEADING, LENGTH, WIDTH, Scene, X, Y

_EPS = OVERLAP_EPS  # [m] touching is not overlapping
_MAX_CANDIDATES = 4_000_000  # cells tested per chunk (bounds memory to ~100 MB)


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
    w = None if weights is None else weights[keep]
    S = grid.size
    flat_out = np.zeros(num_layers * S * S, np.float64 if w is not None else bool)
    if boxes.shape[0] == 0:
        return flat_out.reshape(num_layers, S, S).astype(np.float32 if w is not None else bool)

    half_cell = grid.cell_m / 2
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    # Half extents of each box's axis-aligned bounding square.
    ex = np.abs(c) * hl + np.abs(s) * hw
    ey = np.abs(s) * hl + np.abs(c) * hw
    # First and last column / row of each bounding square, clipped to the grid (a box larger than the
    # FOV covers the whole span, not a window from its far-off first cell); boxes whose square misses
    # the grid entirely are dropped. Clipping only removes cells outside the grid, so boxes inside it
    # are tested on the same cells, in the same order, as before.
    j0, j1 = grid.axis_index(boxes[:, 0] - ex), grid.axis_index(boxes[:, 0] + ex)
    i0, i1 = grid.axis_index(boxes[:, 1] - ey), grid.axis_index(boxes[:, 1] + ey)
    hits = (j1 >= 0) & (j0 <= S - 1) & (i1 >= 0) & (i0 <= S - 1)  # False for NaN too
    if not hits.all():
        boxes, layer, c, s, hl, hw, ex, ey = (a[hits] for a in (boxes, layer, c, s, hl, hw, ex, ey))
        j0, j1, i0, i1 = j0[hits], j1[hits], i0[hits], i1[hits]
        w = None if w is None else w[hits]
        if boxes.shape[0] == 0:
            return flat_out.reshape(num_layers, S, S).astype(np.float32 if w is not None else bool)
    j0, j1, i0, i1 = (np.clip(a, 0, S - 1).astype(np.int64) for a in (j0, j1, i0, i1))
    win = int(max((j1 - j0).max(), (i1 - i0).max()) + 1)
    offs = np.arange(win)

    chunk = max(1, _MAX_CANDIDATES // (win * win))
    for start in range(0, boxes.shape[0], chunk):
        sl = slice(start, start + chunk)
        ii = i0[sl, None, None] + offs[None, :, None]  # [n, win, 1]
        jj = j0[sl, None, None] + offs[None, None, :]  # [n, 1, win]
        # Cell centre relative to the box centre [m].
        dx = grid.axis_center(jj) - boxes[sl, 0, None, None]
        dy = grid.axis_center(ii) - boxes[sl, 1, None, None]
        cs, sn = c[sl, None, None], s[sl, None, None]
        hls, hws = hl[sl, None, None], hw[sl, None, None]
        # Separating axes: world x, world y, box length axis u, box width axis v.
        ok = (np.abs(dx) < half_cell + ex[sl, None, None] - _EPS) & (np.abs(dy) < half_cell + ey[sl, None, None] - _EPS)
        ok &= np.abs(dx * cs + dy * sn) < hls + half_cell * (np.abs(cs) + np.abs(sn)) - _EPS
        ok &= np.abs(-dx * sn + dy * cs) < hws + half_cell * (np.abs(cs) + np.abs(sn)) - _EPS
        ok &= (ii >= 0) & (ii < S) & (jj >= 0) & (jj < S)
        ok &= (ii <= i1[sl, None, None]) & (jj <= j1[sl, None, None])
        n_idx, wi, wj = np.nonzero(ok)
        flat = layer[sl][n_idx] * S * S + ii[n_idx, wi, 0] * S + jj[n_idx, 0, wj]
        if w is None:
            flat_out[flat] = True
        else:
            np.add.at(flat_out, flat, np.log1p(-np.minimum(w[sl][n_idx], 1 - 1e-7)))
    if w is None:
        return flat_out.reshape(num_layers, S, S)
    return (1.0 - np.exp(flat_out)).reshape(num_layers, S, S).astype(np.float32)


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
