"""The fast form of ``stopnet.model.render.current_occupancy``: the current boxes rendered by a numba kernel.

On the CPU each box is tested on its own bounding cells (the reference tests every box on the window of
the largest box) and the map is written channels-last; elsewhere the reference renders it.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from stopnet.batch import SceneBatch
from stopnet.config import DataConfig
from stopnet.fast.cells import axis_center, axis_index
from stopnet.fast.numba_runtime import NJIT, call_kernel, kernels_run_on
from stopnet.model import render as reference


def current_occupancy(batch: SceneBatch, cfg: DataConfig) -> torch.Tensor:
    """bool [B, C, H, W] equal to ``stopnet.model.render.current_occupancy``; channels_last on the CPU."""
    if not kernels_run_on(batch.agent_history):
        return reference.current_occupancy(batch, cfg)
    boxes, layer = reference.current_boxes_and_layers(batch, cfg)
    g = cfg.occupancy_grid
    out = torch.zeros(batch.batch_size, g.size, g.size, cfg.num_occupancy_classes, dtype=torch.bool)
    args = (np.float32(g.half_m), np.float32(g.cell_m), np.float32(reference.RENDER_EPS_M), out.numpy())
    call_kernel(render_boxes_hard, boxes.float().contiguous().numpy(), layer.contiguous().numpy(), *args)
    return out.permute(0, 3, 1, 2)  # [B, C, H, W], channels_last


@numba.njit(**NJIT)
def render_boxes_hard(boxes, layer, half, cell, eps, out) -> None:
    """Rasterise oriented boxes into bool grids in place: ``stopnet.model.render.render_boxes`` (hard mode)
    with the same separating-axis test, one box at a time over its own bounding cells only.

    Args:
        boxes: float32 [B, N, 5] (x, y, heading, length, width) [m, rad].
        layer: int64 [B, N] target layer, < 0 skips the box.
        half, cell, eps: float32 grid half width, cell size and the touching tolerance [m].
        out: bool [B, S, S, L] (channels last), set where a box overlaps a cell with positive area.
    """
    S = out.shape[1]
    hc = cell / np.float32(2.0)
    for b in range(boxes.shape[0]):
        for n in range(boxes.shape[1]):
            k = layer[b, n]
            if k < 0:
                continue
            x, y, h, hl, hw = boxes[b, n, 0], boxes[b, n, 1], boxes[b, n, 2], boxes[b, n, 3] / 2, boxes[b, n, 4] / 2
            c, s = np.float32(math.cos(h)), np.float32(math.sin(h))
            ex, ey = abs(c) * hl + abs(s) * hw, abs(s) * hl + abs(c) * hw
            proj = hc * (abs(c) + abs(s))
            j0, j1 = max(axis_index(x - ex, half, cell), 0), min(axis_index(x + ex, half, cell), S - 1)
            i0, i1 = max(axis_index(y - ey, half, cell), 0), min(axis_index(y + ey, half, cell), S - 1)
            for i in range(i0, i1 + 1):
                dy = axis_center(i, half, cell) - y
                for j in range(j0, j1 + 1):
                    dx = axis_center(j, half, cell) - x
                    u, v = dx * c + dy * s, -dx * s + dy * c
                    if (
                        hc + ex - abs(dx) > eps
                        and hc + ey - abs(dy) > eps
                        and hl + proj - abs(u) > eps
                        and hw + proj - abs(v) > eps
                    ):
                        out[b, i, j, k] = True
