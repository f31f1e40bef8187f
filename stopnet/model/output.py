"""ModelOutput: what every registered model's ``forward(batch)`` returns.

Dimension letters: B batch, A agents (the batch's padded agent axis), K anchors/modes, T future
steps, C occupancy classes, H x W occupancy cells. Everything is in the scene frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class ModelOutput:
    """Raw network outputs (before sigmoid / softmax).

    Attributes:
        occupancy_logits: [B, C, T, H, W] per-class occupancy logits, or None (trajectory-only models);
            a strided view of [B, T, C, H, W] memory (the per-step channels as the heads compute
            them): ``.contiguous()`` where a consumer needs one.
        anchor_logits: [B, A, K] mode logits, or None (occupancy-only models).
        trajectories: [B, A, K, T, 2] waypoints in the scene frame [m] (anchor + delta, rotated and
            translated from the agent frame), or None.
        log_std: [B, A, K, T, 2] log standard deviations [log m] of each waypoint along the scene x and
            y axes (the marginals of the agent-frame Gaussian), or None.
    """

    occupancy_logits: torch.Tensor | None = None
    anchor_logits: torch.Tensor | None = None
    trajectories: torch.Tensor | None = None
    log_std: torch.Tensor | None = None
