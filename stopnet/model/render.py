"""Torch box rendering on a Grid: the hard rasteriser (equal to ``stopnet.occupancy``) and a soft one.

``render_boxes`` draws B x N oriented boxes into per-layer grids with no loop over boxes or cells:
every box gets the same window of candidate cells around its bounding square. Hard mode is the
separating-axis test of ``stopnet.occupancy.rasterize_boxes`` (cells overlapped with positive area);
soft mode (``softness_m``) is a differentiable relaxation of the same test, the product of the
sigmoids of the four separating-axis margins (it tends to the hard rendering as softness -> 0), combined per cell as 1 - prod(1 - w p).

Box layout: ``[..., 5]`` = (x, y, heading, length, width) in the scene frame [m, rad].
"""

from __future__ import annotations

import torch

from stopnet.config import DataConfig
from stopnet.grid import Grid
from stopnet.scene import HEADING, LENGTH, WIDTH, X, Y
from stopnet.types import AgentType

RENDER_EPS_M = 1e-6  # [m] touching is not overlapping (same as stopnet.occupancy)


def occupancy_class_lut(cfg: DataConfig, device: torch.device | str = "cpu") -> torch.Tensor:
    """int64 [num AgentTypes] occupancy class of each AgentType id, -1 for types in no class."""
    lut = torch.full((len(AgentType),), -1, dtype=torch.long, device=device)
    for t, c in cfg.occupancy_class_of().items():
        lut[t] = c
    return lut


def output_occupancy_classes(batch, cfg: DataConfig) -> torch.Tensor:
    """int64 [B, A] class of every agent in *output* occupancy (targets, consistency): -1 for
    types in no class and, unless ``cfg.ego_in_occupancy``, for the ego."""
    cls = occupancy_class_lut(cfg, batch.agent_type.device)[batch.agent_type]
    return cls if cfg.ego_in_occupancy else torch.where(batch.agent_is_ego, -1, cls)


def render_boxes(
    boxes: torch.Tensor,
    layer: torch.Tensor,
    num_layers: int,
    grid: Grid,
    softness_m: float | None = None,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Render boxes [B, N, 5] into [B, num_layers, H, W].

    Args:
        boxes: [B, N, 5] (x, y, heading, length, width).
        layer: int64 [B, N] target layer; < 0 skips the box.
        num_layers: L.
        grid: the grid to render on.
        softness_m: None for the hard (bool) rasteriser; else the sigmoid temperature [m] of the soft one.
        weights: optional [B, N] box probabilities for the soft rasteriser (default 1).
    Returns:
        bool [B, L, H, W] (hard) or float [B, L, H, W] in [0, 1] (soft, differentiable in boxes and weights).
    """
    B, N, _ = boxes.shape
    S, cell = grid.size, grid.cell_m
    device = boxes.device
    soft = softness_m is not None
    out_numel = B * num_layers * S * S
    keep = layer >= 0  # [B, N]
    if not bool(keep.any()):
        shape = (B, num_layers, S, S)
        return torch.zeros(shape, device=device) if soft else torch.zeros(shape, dtype=torch.bool, device=device)

    x, y, h, length, width = boxes.unbind(-1)  # each [B, N]
    c, s = torch.cos(h), torch.sin(h)
    hl, hw = length / 2, width / 2
    ex = c.abs() * hl + s.abs() * hw  # half extents of the axis-aligned bounding square
    ey = s.abs() * hl + c.abs() * hw
    margin = 3.0 * softness_m if soft else 0.0  # [m] soft edges reach past the box
    with torch.no_grad():  # first and last column / row of each bounding square (may lie outside the grid)
        j0 = grid.axis_index(x - ex - margin).long()
        i0 = grid.axis_index(y - ey - margin).long()
        j1 = grid.axis_index(x + ex + margin).long()
        i1 = grid.axis_index(y + ey + margin).long()
        span = torch.maximum(j1 - j0, i1 - i0)[keep].max()
        win = int(min(S, int(span) + 1))
    offs = torch.arange(win, device=device)
    ii = i0[..., None, None] + offs[:, None]  # [B, N, win, 1]
    jj = j0[..., None, None] + offs[None, :]  # [B, N, 1, win]
    # Cell centres relative to the box centre [m].
    dx = grid.axis_center(jj) - x[..., None, None]  # [B, N, 1, win]
    dy = grid.axis_center(ii) - y[..., None, None]  # [B, N, win, 1]
    cs, sn = c[..., None, None], s[..., None, None]
    u = dx * cs + dy * sn  # along the box length  [B, N, win, win]
    v = -dx * sn + dy * cs  # along the box width
    inside = (ii >= 0) & (ii < S) & (jj >= 0) & (jj < S) & keep[..., None, None]
    inside = inside & (ii <= i1[..., None, None]) & (jj <= j1[..., None, None])
    flat = (
        torch.arange(B, device=device)[:, None, None, None] * (num_layers * S * S)
        + layer.clamp(min=0)[..., None, None] * (S * S)
        + ii.clamp(0, S - 1) * S
        + jj.clamp(0, S - 1)
    )  # [B, N, win, win]
    flat = flat.expand(inside.shape)
    # Separating-axis margins (> 0 where the box and the cell overlap): world x, world y, box length, box width.
    hc = cell / 2
    proj = hc * (cs.abs() + sn.abs())
    sat = (
        hc + ex[..., None, None] - dx.abs(),
        hc + ey[..., None, None] - dy.abs(),
        hl[..., None, None] + proj - u.abs(),
        hw[..., None, None] + proj - v.abs(),
    )
    if not soft:
        ok = inside
        for m in sat:
            ok = ok & (m > RENDER_EPS_M)
        out = torch.zeros(out_numel, dtype=torch.bool, device=device)
        out[flat[ok]] = True
        return out.reshape(B, num_layers, S, S)

    p = torch.ones_like(u)
    for m in sat:
        p = p * torch.sigmoid(m / softness_m)
    if weights is not None:
        p = p * weights[..., None, None]
    log_free = torch.log1p(-p.clamp(max=1 - 1e-6)) * inside  # [B, N, win, win]
    acc = torch.zeros(out_numel, dtype=log_free.dtype, device=device)
    acc = acc.index_add(0, flat.reshape(-1), log_free.reshape(-1))
    return (1.0 - torch.exp(acc)).reshape(B, num_layers, S, S)


def current_boxes(agent_history: torch.Tensor) -> torch.Tensor:
    """[B, A, H, 9] -> [B, A, 5] boxes at t = 0."""
    return agent_history[:, :, -1][..., [X, Y, HEADING, LENGTH, WIDTH]]


def last_extent(agent_history: torch.Tensor, agent_history_valid: torch.Tensor) -> torch.Tensor:
    """[B, A, 2] (length, width) at each agent's last valid history step (1 x 1 m if never seen)."""
    H = agent_history_valid.shape[-1]
    steps = torch.arange(H, device=agent_history.device)
    last = torch.where(agent_history_valid, steps, -1).amax(-1)  # [B, A]
    ext = torch.gather(agent_history[..., [LENGTH, WIDTH]], 2, last.clamp(min=0)[..., None, None].expand(-1, -1, 1, 2))
    return torch.where((last >= 0)[..., None], ext[:, :, 0], torch.ones_like(ext[:, :, 0]))


def current_boxes_and_layers(batch, cfg: DataConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The boxes [B, A, 5] at t = 0 and their occupancy layer [B, A] (-1: not drawn) of ``current_occupancy``."""
    cls = occupancy_class_lut(cfg, batch.agent_type.device)[batch.agent_type]  # [B, A]
    valid = batch.agent_mask & batch.agent_history_valid[:, :, -1] & (cls >= 0)
    return current_boxes(batch.agent_history), torch.where(valid, cls, -1)


def current_occupancy(batch, cfg: DataConfig, grid: Grid | None = None) -> torch.Tensor:
    """bool [B, C, H, W]: current agent boxes per occupancy class (equals stopnet.occupancy.current_occupancy)."""
    boxes, layer = current_boxes_and_layers(batch, cfg)
    return render_boxes(boxes, layer, cfg.num_occupancy_classes, grid or cfg.occupancy_grid)


def future_occupancy(batch, cfg: DataConfig, grid: Grid | None = None) -> torch.Tensor:
    """bool [B, C, T, H, W]: ground-truth future boxes (equals stopnet.occupancy.future_occupancy)."""
    grid = grid or cfg.occupancy_grid
    B, A, T, _ = batch.agent_future.shape
    C = cfg.num_occupancy_classes
    cls = output_occupancy_classes(batch, cfg)  # [B, A]
    ext = last_extent(batch.agent_history, batch.agent_history_valid)  # [B, A, 2]
    boxes = torch.cat([batch.agent_future, ext[:, :, None].expand(B, A, T, 2)], -1)  # [B, A, T, 5]
    t_idx = torch.arange(T, device=cls.device)
    valid = batch.agent_future_valid & batch.agent_mask[..., None] & (cls[..., None] >= 0)
    layer = torch.where(valid, cls[..., None] * T + t_idx, -1)  # [B, A, T]
    occ = render_boxes(boxes.reshape(B, A * T, 5), layer.reshape(B, A * T), C * T, grid)
    return occ.reshape(B, C, T, grid.size, grid.size)


def heading_along(
    traj: torch.Tensor, start_xy: torch.Tensor, start_heading: torch.Tensor, min_step_m: float = 0.2
) -> torch.Tensor:
    """[B, A, T, 2] waypoints -> [B, A, T] heading of motion (the t = 0 heading where a step is < min_step_m)."""
    prev = torch.cat([start_xy[:, :, None], traj[:, :, :-1]], 2)  # [B, A, T, 2]
    d = traj - prev
    moving = d.norm(dim=-1) >= min_step_m
    safe = torch.where(moving[..., None], d, torch.ones_like(d))
    return torch.where(moving, torch.atan2(safe[..., 1], safe[..., 0]), start_heading[..., None].expand_as(moving))
