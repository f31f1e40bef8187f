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
from stopnet.model.render import occupancy_class_lut, render_boxes
from stopnet.scene import HEADING, LENGTH, WIDTH, X, Y
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES

_MAX_SAMPLES_PER_SEGMENT = 256


def raster_channels(cfg: DataConfig) -> int:
    """Number of input channels the renderer produces for ``cfg``."""
    return NUM_ROAD_TYPES + NUM_LIGHT_STATES + cfg.num_occupancy_classes * cfg.history_steps


def _densify(batch: SceneBatch, step_m: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points every ``step_m`` along each road segment -> (xy [N, 2], road type [N], batch index [N])."""
    pts, pid, mask = batch.road_points, batch.road_polyline_id, batch.road_mask
    B, R, _ = pts.shape
    if R == 0:
        z = torch.zeros(0, dtype=torch.long)
        return pts.new_zeros((0, 2)), z, z
    b_idx = torch.arange(B).view(B, 1).expand(B, R)
    # Segment r -> r + 1 when both belong to the same polyline; the last point of a polyline is a 0-length segment.
    same = torch.zeros_like(mask)
    same[:, :-1] = (pid[:, 1:] == pid[:, :-1]) & mask[:, 1:] & mask[:, :-1]
    nxt = torch.cat([pts[:, 1:], pts[:, -1:]], 1)
    end = torch.where(same[..., None], nxt, pts)
    seg = end - pts
    n = (seg.norm(dim=-1) / step_m).ceil().long().clamp(1, _MAX_SAMPLES_PER_SEGMENT)  # [B, R]
    keep = mask.reshape(-1)
    start, seg, n = pts.reshape(-1, 2)[keep], seg.reshape(-1, 2)[keep], n.reshape(-1)[keep]
    rtype, bb = batch.road_type.reshape(-1)[keep], b_idx.reshape(-1)[keep]
    owner = torch.repeat_interleave(torch.arange(n.numel()), n)  # [N] segment of each sample
    first = torch.cumsum(n, 0) - n
    frac = (torch.arange(owner.numel()) - first[owner]).to(pts.dtype) / n[owner].to(pts.dtype)
    xy = start[owner] + seg[owner] * frac[:, None]
    return xy, rtype[owner], bb[owner]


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
    xy, rtype, bb = _densify(batch, grid.cell_m / 2)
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
