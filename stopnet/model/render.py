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


def predicted_agent_layers(batch, cfg: DataConfig) -> torch.Tensor:
    """int64 [B, A] output class of every agent whose predicted future is drawn into a grid (the
    consistency loss, ``mode_density``): agents seen at t = 0, -1 for the others (``output_occupancy_classes``)."""
    cls = output_occupancy_classes(batch, cfg)
    valid = batch.agent_mask & batch.agent_history_valid[:, :, -1] & (cls >= 0)
    return torch.where(valid, cls, -1)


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
    S = grid.size
    device = boxes.device
    soft = softness_m is not None
    out_numel = B * num_layers * S * S
    keep = layer >= 0  # [B, N]
    b, n = keep.nonzero(as_tuple=True)  # the M drawn boxes
    if b.numel() == 0:
        shape = (B, num_layers, S, S)
        return torch.zeros(shape, device=device) if soft else torch.zeros(shape, dtype=torch.bool, device=device)
    box = boxes[b, n]  # [M, 5]
    plane = b * num_layers + layer[b, n]  # [M] index of the box's (batch, layer) plane
    margin = 3.0 * softness_m if soft else 0.0  # [m] soft edges reach past the box
    x, y, h, length, width = box.unbind(-1)  # each [M]
    c, s = torch.cos(h), torch.sin(h)
    geometry = {  # per box [M]
        "x": x,
        "y": y,
        "c": c,
        "s": s,
        "hl": length / 2,
        "hw": width / 2,
        "ex": c.abs() * length / 2 + s.abs() * width / 2,  # half extents of the axis-aligned bounding square
        "ey": s.abs() * length / 2 + c.abs() * width / 2,
        "plane": plane,
    }
    if soft and weights is not None:
        geometry["weight"] = weights[b, n]
    with torch.no_grad():  # first and last column / row of each bounding square (may lie outside the grid)
        ex, ey = geometry["ex"], geometry["ey"]
        for key, v in (
            ("j0", x - ex - margin),
            ("i0", y - ey - margin),
            ("j1", x + ex + margin),
            ("i1", y + ey + margin),
        ):
            geometry[key] = grid.axis_index(v).long()
        span = torch.maximum(geometry["j1"] - geometry["j0"], geometry["i1"] - geometry["i0"])
        win = torch.pow(2, torch.log2(span.float() + 1).ceil()).clamp(max=S).long()  # rounded up to a power of two
    # Boxes are drawn in groups of equal window size: one window for all (the largest box's) made a
    # pedestrian's 0.6 m box fill a truck's 16 x 16 cells.
    parts = []
    for w in win.unique().tolist():
        g = (win == w).nonzero(as_tuple=True)[0]
        parts.append(_render_window({k: v[g] for k, v in geometry.items()}, w, grid, softness_m))
    flat = torch.cat([f for f, _ in parts])
    if not soft:
        out = torch.zeros(out_numel, dtype=torch.bool, device=device)
        out[flat] = True
        return out.reshape(B, num_layers, S, S)
    log_free = torch.cat([v for _, v in parts])
    acc = torch.zeros(out_numel, dtype=log_free.dtype, device=device).index_add(0, flat, log_free)
    return (1.0 - torch.exp(acc)).reshape(B, num_layers, S, S)


def _render_window(
    box: dict[str, torch.Tensor], win: int, grid: Grid, softness_m: float | None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The cells of M boxes within a win x win window from each box's bounding square's corner.

    ``box`` holds ``render_boxes``' per-box geometry [M] (centre, cos / sin of the heading, half length
    and width, bounding half extents and cells, output plane, optional weight). Returns the flat output
    indices of the cells (``plane * S * S + row * S + column``) and, for the soft rasteriser, each one's
    log(1 - w p) (hard: only the overlapped cells, and None)."""
    S, cell = grid.size, grid.cell_m
    i0, j0, i1, j1 = (box[k][:, None, None] for k in ("i0", "j0", "i1", "j1"))
    offs = torch.arange(win, device=i0.device)
    ii = i0 + offs[:, None]  # [M, win, 1]
    jj = j0 + offs[None, :]  # [M, 1, win]
    # Cell centres relative to the box centre [m].
    dx = grid.axis_center(jj) - box["x"][:, None, None]  # [M, 1, win]
    dy = grid.axis_center(ii) - box["y"][:, None, None]  # [M, win, 1]
    cs, sn = box["c"][:, None, None], box["s"][:, None, None]
    u = dx * cs + dy * sn  # along the box length  [M, win, win]
    v = -dx * sn + dy * cs  # along the box width
    inside = (ii >= 0) & (ii < S) & (jj >= 0) & (jj < S) & (ii <= i1) & (jj <= j1)
    flat = box["plane"][:, None, None] * (S * S) + ii.clamp(0, S - 1) * S + jj.clamp(0, S - 1)  # [M, win, win]
    # Separating-axis margins (> 0 where the box and the cell overlap): world x, world y, box length, box width.
    hc = cell / 2
    proj = hc * (cs.abs() + sn.abs())
    sat = (
        hc + box["ex"][:, None, None] - dx.abs(),
        hc + box["ey"][:, None, None] - dy.abs(),
        box["hl"][:, None, None] + proj - u.abs(),
        box["hw"][:, None, None] + proj - v.abs(),
    )
    if softness_m is None:
        ok = inside
        for m in sat:
            ok = ok & (m > RENDER_EPS_M)
        return flat.expand(ok.shape)[ok], None
    p = torch.ones_like(u)
    for m in sat:
        p = p * torch.sigmoid(m / softness_m)
    if "weight" in box:
        p = p * box["weight"][:, None, None]
    log_free = torch.log1p(-p.clamp(max=1 - 1e-6)) * inside  # [M, win, win]
    return flat.expand(log_free.shape).reshape(-1), log_free.reshape(-1)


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


def splat_modes(
    trajectories: torch.Tensor, mode_logits: torch.Tensor, layer: torch.Tensor, num_classes: int, grid: Grid
) -> torch.Tensor:
    """Every agent's trajectory modes as an expected density of agent centres [B, C * T, H, W].

    Each waypoint adds its mode's probability (softmax of ``mode_logits``) to the four cells around it,
    bilinearly, in the layer of its class and step (class-major: ``c * T + t``); a cell holds the expected
    number of agent centres there. Centres only, no boxes: for 200 agents x 16 modes x 10 steps on a
    100 x 100 grid this takes 2.8 ms, the soft box renderer (``render_boxes``) on the same waypoints as
    4.5 x 1.8 m boxes 157 ms (one thread, AMD EPYC with AVX512-BF16); the head's convs draw the extent.

    Args:
        trajectories: [B, A, K, T, 2] waypoints in the scene frame [m].
        mode_logits: [B, A, K] mode logits.
        layer: int64 [B, A] each agent's occupancy class, < 0 for agents not drawn.
        num_classes: C.
        grid: the grid to draw on.
    Returns:
        float32 [B, C * T, H, W], >= 0 (summing over the cells gives, per class and step, the number of
        drawn agents whose waypoints lie inside the grid).
    """
    B, A, K, T, _ = trajectories.shape
    S = grid.size
    prob = torch.softmax(mode_logits.float(), -1)  # [B, A, K]
    uv = grid.continuous_cell(trajectories.float()) - 0.5  # [B, A, K, T, 2] (column, row); cell centres at integers
    base = uv.floor()
    frac = uv - base
    base = base.long()
    t_idx = torch.arange(T, device=trajectories.device)
    plane = layer[:, :, None, None] * T + t_idx  # [B, A, 1, T]
    plane = plane + torch.arange(B, device=trajectories.device)[:, None, None, None] * (num_classes * T)
    out = torch.zeros(B * num_classes * T * S * S, device=trajectories.device)
    for dj in (0, 1):
        for di in (0, 1):
            j, i = base[..., 0] + dj, base[..., 1] + di  # [B, A, K, T]
            wj = frac[..., 0] if dj else 1 - frac[..., 0]
            wi = frac[..., 1] if di else 1 - frac[..., 1]
            keep = (layer[:, :, None, None] >= 0) & (i >= 0) & (i < S) & (j >= 0) & (j < S)
            w = torch.where(keep, prob[..., None] * wj * wi, 0.0)
            flat = (plane.clamp(min=0) * S + i.clamp(0, S - 1)) * S + j.clamp(0, S - 1)
            out.index_add_(0, flat.reshape(-1), w.reshape(-1))
    return out.reshape(B, num_classes * T, S, S)


def mode_density(trajectories: torch.Tensor, mode_logits: torch.Tensor, batch, cfg: DataConfig) -> torch.Tensor:
    """``splat_modes`` of the predicted agents (``predicted_agent_layers``) on the occupancy grid:
    [B, A, K, T, 2], [B, A, K] -> float32 [B, C * T, H, W]; what ``ModelConfig.occupancy_reads_modes``
    feeds the occupancy head."""
    layer = predicted_agent_layers(batch, cfg)
    return splat_modes(trajectories, mode_logits, layer, cfg.num_occupancy_classes, cfg.occupancy_grid)
