"""PointPillars-style encoder: points -> [B, C, M, N] pillar feature map (the maths of OpenPCDet's PillarVFE).

Each point is augmented with (x_c, y_c, x_offset, y_offset): its offset from the mean of the points
in its pillar and from the pillar centre (in cells), then encoded by FC -> BatchNorm -> ReLU and
max-pooled per pillar with one flat-index ``scatter_reduce`` over the whole batch. BatchNorm sees
only real points, so padding changes nothing. Empty pillars are 0.

The FC's input is ``[xy, source features, augmentation]`` (``stopnet.model.points.feature_layout``
plus 4 columns).
"""

from __future__ import annotations

import torch
from torch import nn

from stopnet.grid import Grid
from stopnet.model.points import PointSet

NUM_AUGMENT = 4  # x_c, y_c, x_offset, y_offset


class PillarEncoder(nn.Module):
    """FC + BatchNorm + ReLU per point, max per pillar.

    Args:
        in_features: F, point features before augmentation.
        channels: C, output channels.
        grid: the M x N pillar grid (M = N = grid.size).
    """

    def __init__(self, in_features: int, channels: int, grid: Grid) -> None:
        super().__init__()
        self.grid = grid
        self.linear = nn.Linear(in_features + NUM_AUGMENT, channels, bias=False)
        self.norm = nn.BatchNorm1d(channels)

    def augment(self, points: PointSet) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (augmentation [P, 4] in pillar cells, flat pillar key b * M * N + i * N + j [P])."""
        g = self.grid
        i, j, _ = g.cell_of(points.xy)  # [P] row along +y, col along +x
        key = points.batch_index * (g.size * g.size) + i * g.size + j  # [P]
        n_pillars = points.batch_size * g.size * g.size
        count = torch.zeros(n_pillars, device=key.device).index_add_(0, key, torch.ones_like(key, dtype=torch.float32))
        total = torch.zeros(n_pillars, 2, device=key.device).index_add_(0, key, points.xy)
        mean = total / count.clamp(min=1)[:, None]  # [B * M * N, 2]
        centre = torch.stack([g.axis_center(j), g.axis_center(i)], -1)  # [P, 2] (x, y) of the pillar centres
        aug = torch.cat([points.xy - mean[key], points.xy - centre], -1) / g.cell_m  # [P, 4]
        return aug, key

    def forward(self, points: PointSet) -> torch.Tensor:
        """PointSet -> pillar features [B, C, M, N] (row M along +y, column N along +x)."""
        B, S, C = points.batch_size, self.grid.size, self.linear.out_features
        if points.xy.shape[0] == 0:
            out = torch.zeros(B * S * S, C, device=points.xy.device)
        else:
            aug, key = self.augment(points)
            x = torch.relu(self.norm(self.linear(torch.cat([points.features, aug], -1))))  # [P, C]
            # In x's dtype: under bf16 autocast the linear layer's output is bf16, and scatter needs one dtype.
            out = x.new_zeros(B * S * S, C).scatter_reduce(
                0, key[:, None].expand(-1, C), x, reduce="amax", include_self=False
            )
        return out.reshape(B, S, S, C).permute(0, 3, 1, 2)  # [B, C, M, N]
