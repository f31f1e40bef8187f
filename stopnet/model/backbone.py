"""ResNet backbone on the pillar map, upsampled to the occupancy grid (torchvision's resnet.py style).

Stages of BasicBlocks (a block list like [2, 2, 2]); each stage's output is projected by a 1 x 1
conv to ``out_channels``, upsampled bilinearly to W x H and summed (a light FPN), so the scene
feature map keeps both fine and coarse context.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv3x3(in_ch: int, out_ch: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_ch, out_ch, kernel_size=3, stride=stride, padding=1, bias=False)


def conv1x1(in_ch: int, out_ch: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_ch, out_ch, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3 x 3 convs with BatchNorm and a residual connection (projected when the shape changes)."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1, self.bn1 = conv3x3(in_ch, out_ch, stride), nn.BatchNorm2d(out_ch)
        self.conv2, self.bn2 = conv3x3(out_ch, out_ch), nn.BatchNorm2d(out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(conv1x1(in_ch, out_ch, stride), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = torch.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return torch.relu(out + identity)


class ResNetBackbone(nn.Module):
    """[B, C_in, M, N] pillar map -> [B, out_channels, size, size] scene features.

    Args:
        in_channels: pillar channels.
        channels, blocks, strides: per stage.
        out_channels: channels of the output map.
        out_size: W = H of the output map (the occupancy grid).
    """

    def __init__(
        self,
        in_channels: int,
        channels: tuple[int, ...],
        blocks: tuple[int, ...],
        strides: tuple[int, ...],
        out_channels: int,
        out_size: int,
    ) -> None:
        super().__init__()
        self.out_size = out_size
        stages, prev = [], in_channels
        for ch, n, stride in zip(channels, blocks, strides):
            stages.append(
                nn.Sequential(*[BasicBlock(prev if k == 0 else ch, ch, stride if k == 0 else 1) for k in range(n)])
            )
            prev = ch
        self.stages = nn.ModuleList(stages)
        self.laterals = nn.ModuleList(
            [nn.Sequential(conv1x1(ch, out_channels), nn.BatchNorm2d(out_channels)) for ch in channels]
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = None
        for stage, lateral in zip(self.stages, self.laterals):
            x = stage(x)
            up = F.interpolate(lateral(x), size=(self.out_size, self.out_size), mode="bilinear", align_corners=False)
            out = up if out is None else out + up
        return torch.relu(out)  # [B, out_channels, H, W]
