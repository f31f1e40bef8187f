"""Bird's-eye-view rendering of a SceneBatch for the raster baseline (MultiPath / ChauffeurNet style).

Channels of the image ``[B, C_in, S, S]`` (S = the occupancy grid size, cells by ``stopnet.grid``):

* one per road type: road polylines drawn as densely sampled points (every half cell along each
  segment), so lines have no gaps;
* one per traffic-light state, at t = 0;
* one per (occupancy class, history step): the agent boxes of that class at that step
  (``stopnet.model.render.render_boxes``, exact box/cell overlap).

Everything is vectorised over agents, steps, points and the batch (no Python loop over any of them).
"""

from __future__ import annotations

import torch

from stopnet.batch import SceneBatch
from stopnet.config import DataConfig
from stopnet.model.points import road_samples
from stopnet.model.render import occupancy_class_lut, render_boxes
from stopnet.scene import HEADING, LENGTH, WIDTH, X, Y
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES


def raster_channels(cfg: DataConfig) -> int:
    """Number of input channels the renderer produces for ``cfg``."""
    return NUM_ROAD_TYPES + NUM_LIGHT_STATES + cfg.num_occupancy_classes * cfg.history_steps


@torch.no_grad()
def render_batch(batch: SceneBatch, cfg: DataConfig) -> torch.Tensor:
    """Render float32 [B, C_in, S, S] images (1 where something is drawn) in the scene frame."""
    grid = cfg.occupancy_grid
    S = grid.size
    B, A, H, _ = batch.agent_history.shape
    C = cfg.num_occupancy_classes
    n_ch = raster_channels(cfg)
    img = torch.zeros(B * n_ch * S * S, dtype=torch.float32)

    # Road: densified points, one channel per type.
    xy, rtype, _, bb = road_samples(batch, grid.cell_m / 2)
    flat, inside = grid.flat_index(xy)
    idx = (bb * n_ch + rtype) * S * S + flat
    img[idx[inside]] = 1.0

    # Lights at t = 0, one channel per state.
    l_xy, l_state, l_ok = batch.light_points[:, :, -1], batch.light_state[:, :, -1], batch.light_valid[:, :, -1]
    flat, inside = grid.flat_index(l_xy)
    b_l = torch.arange(B).view(B, 1).expand_as(l_state)
    idx = (b_l * n_ch + NUM_ROAD_TYPES + l_state) * S * S + flat
    img[idx[inside & l_ok]] = 1.0

    # Agent boxes: one layer per (class, history step).
    cls = occupancy_class_lut(cfg)[batch.agent_type]  # [B, A]
    ok = batch.agent_history_valid & batch.agent_mask[..., None] & (cls[..., None] >= 0)  # [B, A, H]
    boxes = batch.agent_history[..., [X, Y, HEADING, LENGTH, WIDTH]]  # [B, A, H, 5]
    layer = torch.where(ok, cls[..., None] * H + torch.arange(H), -1)  # [B, A, H]
    agents = render_boxes(boxes.reshape(B, A * H, 5), layer.reshape(B, A * H), C * H, grid)  # bool [B, C*H, S, S]
    img = img.view(B, n_ch, S, S)
    img[:, NUM_ROAD_TYPES + NUM_LIGHT_STATES :] = agents
    return img
