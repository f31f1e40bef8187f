"""Occupancy decoder: a lightweight CNN repeated per future step with shared weights.

A shared 3 x 3 conv reads the scene features once; each future step t adds its own learned
embedding e_t (a per-channel bias, so the steps differ) before two shared 1 x 1 layers that emit
one logit per occupancy class. Steps are folded into the batch axis, no loop over T.
"""

from __future__ import annotations

import torch
from torch import nn


class OccupancyHead(nn.Module):
    """[B, D, H, W] scene features -> [B, C, T, H, W] occupancy logits.

    Args:
        in_channels: D.
        hidden: channels of the per-step layers.
        num_classes: C.
        future_steps: T.
    """

    def __init__(self, in_channels: int, hidden: int, num_classes: int, future_steps: int) -> None:
        super().__init__()
        self.trunk = nn.Sequential(nn.Conv2d(in_channels, hidden, 3, padding=1, bias=False), nn.BatchNorm2d(hidden))
        self.step_embedding = nn.Parameter(torch.zeros(future_steps, hidden))
        nn.init.normal_(self.step_embedding, std=0.5)
        self.per_step = nn.Sequential(
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, num_classes, 1),
        )
        # Occupied cells are rare: start near the prior (RetinaNet-style bias) so early steps are stable.
        nn.init.constant_(self.per_step[-1].bias, -4.0)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        B, _, H, W = features.shape
        T, Ch = self.step_embedding.shape
        h = self.trunk(features)  # [B, Ch, H, W]
        z = h[:, None] + self.step_embedding[None, :, :, None, None]  # [B, T, Ch, H, W]
        logits = self.per_step(z.reshape(B * T, Ch, H, W))  # [B * T, C, H, W]
        return logits.reshape(B, T, -1, H, W).transpose(1, 2)  # [B, C, T, H, W]
