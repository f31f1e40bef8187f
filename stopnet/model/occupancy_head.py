"""Occupancy decoder: a lightweight CNN shared by all future steps, with one output layer per step.

Two 3 x 3 conv layers (BatchNorm, ReLU) read the scene features once; a 1 x 1 conv per future step
t (all steps in one conv with T x C output channels) emits that step's per-class logits. Per-step
output layers rather than T passes of a shared CNN keep the cost at the occupancy resolution
independent of T apart from the last layer (the paper repeats its light CNN per step; this is the
"per-step heads" form of that design).

With ``prior_channels`` the first conv also reads a prior map concatenated after the features (the
trajectory modes' density, ``ModelConfig.occupancy_reads_modes``).
"""

from __future__ import annotations

import torch
from torch import nn


class OccupancyHead(nn.Module):
    """[B, D, H, W] scene features -> [B, C, T, H, W] occupancy logits.

    Args:
        in_channels: D.
        hidden: channels of the shared layers.
        num_classes: C.
        future_steps: T.
        prior_channels: P, channels of the optional prior map [B, P, H, W] (0: none).
    """

    def __init__(
        self, in_channels: int, hidden: int, num_classes: int, future_steps: int, prior_channels: int = 0
    ) -> None:
        super().__init__()
        self.num_classes, self.future_steps, self.prior_channels = num_classes, future_steps, prior_channels
        self.shared = nn.Sequential(
            nn.Conv2d(in_channels + prior_channels, hidden, 3, padding=1, bias=False),
            nn.BatchNorm2d(hidden),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1, bias=False),
            nn.BatchNorm2d(hidden),
            nn.ReLU(inplace=True),
        )
        self.per_step = nn.Conv2d(hidden, future_steps * num_classes, 1)
        # Occupied cells are rare: start near that prior (RetinaNet-style bias) so early steps are stable.
        nn.init.constant_(self.per_step.bias, -4.0)

    def forward(self, features: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        """Features [B, D, H, W] (and the prior [B, P, H, W] when P > 0) -> logits [B, C, T, H, W]."""
        if (prior is None) != (self.prior_channels == 0):
            raise ValueError(
                f"OccupancyHead: built for {self.prior_channels} prior channels, called with prior={prior is not None}"
            )
        if prior is not None:
            features = torch.cat([features, prior.to(features.dtype)], 1)
        B, _, H, W = features.shape
        logits = self.per_step(self.shared(features))  # [B, T * C, H, W]
        return logits.reshape(B, self.future_steps, self.num_classes, H, W).transpose(1, 2)  # [B, C, T, H, W]
