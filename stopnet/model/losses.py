"""StopNet's training losses: occupancy CE, MultiPath anchor softmax + regression, consistency.

    L = lambda_o L_o + lambda_s L_s + lambda_r L_r + lambda_c L_c        (the paper's eq. 3)

* L_o: binary cross entropy per cell, summed over classes (weighted by ``occupancy_class_weights``)
  and steps, averaged over cells (and scenes).
* L_s: softmax cross entropy over anchors, the target being the anchor closest (squared L2 over the
  valid steps, agent frame) to the ground truth.
* L_r: squared L2 between the assigned mode's waypoints and the ground truth over valid steps
  (or the Gaussian negative log-likelihood with ``regression_loss="nll"``).
* L_c: L_o between the predicted occupancy and the most likely trajectory of every agent rendered
  as soft oriented boxes and aggregated per class.

Trajectory losses cover the agents of an occupancy class with a valid t = 0 state and at least one
valid future step (the ego included). Variants: "T" uses L_s + L_r, "O" uses L_o, "TO" all four.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from stopnet.batch import SceneBatch
from stopnet.model.anchors import assign_anchors
from stopnet.model.config import ModelConfig
from stopnet.model.frames import agent_pose, to_agent_frame
from stopnet.model.output import ModelOutput
from stopnet.model.render import future_occupancy as render_future_occupancy
from stopnet.model.render import (
    heading_along,
    last_extent,
    occupancy_class_lut,
    predicted_agent_layers,
    render_boxes,
)


def occupancy_loss(logits: torch.Tensor, target: torch.Tensor, class_weights: tuple[float, ...] = ()) -> torch.Tensor:
    """Logits, target [B, C, T, H, W] -> scalar: BCE summed over C (weighted) and T, mean over cells and scenes."""
    return occupancy_losses(logits, [target], class_weights)[0]


def occupancy_losses(
    logits: torch.Tensor, targets: list[torch.Tensor], class_weights: tuple[float, ...] = ()
) -> list[torch.Tensor]:
    """``occupancy_loss`` of one logit grid against several targets [B, C, T, H, W] (L_o and L_c).

    BCE with logits is ``softplus(l) - l * y``; the softplus, the costly part, is computed once for
    every target (the same values as ``binary_cross_entropy_with_logits``, to float rounding).
    """
    soft = F.softplus(logits)
    w = None
    if class_weights:
        w = torch.tensor(class_weights, dtype=logits.dtype, device=logits.device).view(1, -1, 1, 1, 1)
    out = []
    for target in targets:
        ce = soft - logits * target.to(logits.dtype)
        if w is not None:
            ce = ce * w
        out.append(ce.sum(dim=(1, 2)).mean())
    return out


def trajectory_agents(batch: SceneBatch, cfg: ModelConfig) -> torch.Tensor:
    """bool [B, A]: agents that get trajectory losses."""
    cls = occupancy_class_lut(cfg.data, batch.agent_type.device)[batch.agent_type]
    return batch.agent_mask & batch.agent_history_valid[:, :, -1] & (cls >= 0) & batch.agent_future_valid.any(-1)


def trajectory_losses(
    output: ModelOutput, batch: SceneBatch, cfg: ModelConfig, anchors: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Anchor softmax CE ("anchor") and in-anchor regression ("regression"), each a mean over selected agents."""
    sel = trajectory_agents(batch, cfg)  # [B, A]
    valid = batch.agent_future_valid & sel[..., None]  # [B, A, T]
    gt = batch.agent_future[..., :2]  # [B, A, T, 2] scene frame
    origin, heading = agent_pose(batch.agent_history)
    target = assign_anchors(to_agent_frame(gt, origin, heading), valid, anchors)  # [B, A]
    n = sel.sum().clamp(min=1)
    ce = F.cross_entropy(output.anchor_logits.flatten(0, 1), target.flatten(), reduction="none").reshape(sel.shape)
    idx = target[..., None, None, None].expand(-1, -1, 1, *output.trajectories.shape[-2:])  # [B, A, 1, T, 2]
    pred = torch.gather(output.trajectories, 2, idx)[:, :, 0]  # [B, A, T, 2] assigned mode
    err2 = ((pred - gt) ** 2).sum(-1)  # [B, A, T]
    if cfg.regression_loss == "nll":
        log_std = torch.gather(output.log_std, 2, idx)[:, :, 0]  # [B, A, T, 2]
        per_step = 0.5 * (((pred - gt) / log_std.exp()) ** 2).sum(-1) + log_std.sum(-1) + math.log(2 * math.pi)
    else:
        per_step = err2
    reg = (per_step * valid).sum(-1)  # [B, A]
    return {
        "anchor": (ce * sel).sum() / n,
        "regression": (reg * sel).sum() / n,
        "ade": (err2.sqrt() * valid).sum() / valid.sum().clamp(min=1),  # assigned-mode ADE [m], a diagnostic
    }


def most_likely_occupancy(output: ModelOutput, batch: SceneBatch, cfg: ModelConfig) -> torch.Tensor:
    """Soft rendering [B, C, T, H, W] of every agent's most likely trajectory (differentiable in the waypoints)."""
    data = cfg.data
    B, A, K, T, _ = output.trajectories.shape
    C = data.num_occupancy_classes
    best = output.anchor_logits.argmax(-1)  # [B, A]
    idx = best[..., None, None, None].expand(-1, -1, 1, T, 2)
    traj = torch.gather(output.trajectories, 2, idx)[:, :, 0]  # [B, A, T, 2]
    origin, heading0 = agent_pose(batch.agent_history)
    heading = heading_along(traj, origin, heading0)  # [B, A, T]
    ext = last_extent(batch.agent_history, batch.agent_history_valid)  # [B, A, 2]
    boxes = torch.cat([traj, heading[..., None], ext[:, :, None].expand(B, A, T, 2)], -1)  # [B, A, T, 5]
    cls = predicted_agent_layers(batch, data)  # [B, A]
    t_idx = torch.arange(T, device=cls.device)
    layer = torch.where(cls[..., None] >= 0, cls[..., None] * T + t_idx, -1)  # [B, A, T]
    occ = render_boxes(
        boxes.reshape(B, A * T, 5),
        layer.reshape(B, A * T),
        C * T,
        data.occupancy_grid,
        softness_m=cfg.consistency_softness_m,
    )
    return occ.reshape(B, C, T, data.occupancy_size, data.occupancy_size)


def compute_losses(
    output: ModelOutput,
    batch: SceneBatch,
    cfg: ModelConfig,
    anchors: torch.Tensor,
    occupancy_target: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """All losses of ``cfg.variant`` plus their weighted sum "total".

    Args:
        output: the model's output on ``batch``.
        batch: scene-frame batch with ground-truth futures.
        cfg: gives the variant and the weights.
        anchors: [K, T, 2] agent-frame anchors.
        occupancy_target: [B, C, T, H, W] ground-truth occupancy; rendered from ``batch`` when None.
    Returns:
        {"occupancy", "anchor", "regression", "consistency", "ade" (where they apply), "total"}.
    """
    losses: dict[str, torch.Tensor] = {}
    total = torch.zeros((), device=batch.agent_history.device)
    if cfg.predicts_trajectories:
        losses.update(trajectory_losses(output, batch, cfg, anchors))
        total = total + cfg.lambda_s * losses["anchor"] + cfg.lambda_r * losses["regression"]
    if cfg.predicts_occupancy:
        if occupancy_target is None:
            occupancy_target = render_future_occupancy(batch, cfg.data)
        targets = [occupancy_target]
        if cfg.predicts_trajectories:
            targets.append(most_likely_occupancy(output, batch, cfg))
        logits = output.occupancy_logits.float()  # the loss in float32, also under bf16 autocast
        ce = occupancy_losses(logits, targets, cfg.occupancy_class_weights)
        losses["occupancy"] = ce[0]
        total = total + cfg.lambda_o * ce[0]
        if cfg.predicts_trajectories:
            losses["consistency"] = ce[1]
            total = total + cfg.lambda_c * ce[1]
    losses["total"] = total
    return losses
