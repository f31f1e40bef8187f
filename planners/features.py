"""A small CNN features extractor for StopNetCrowd-v0's occupancy-image observations.

The env's ``observation="predicted_occupancy"`` is uint8 [C, H, W] (predicted occupancy per class
and future step, current occupancy per class, drivable area; ``envs.observations``). SB3 scales
image observations to [0, 1] before the extractor (``normalize_images=True``), so the network
sees probabilities. Four strided 3x3 convolutions (stride 2 each: 100 -> 7 cells at the small
preset) keep the geometry in front of the ego, then one linear layer gives ``features_dim``.
"""

from __future__ import annotations

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from stopnet.errors import ConfigError


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.ReLU(inplace=True))


class OccupancyExtractor(BaseFeaturesExtractor):
    """[B, C, H, W] occupancy images -> [B, features_dim].

    Args:
        observation_space: a Box of shape (C, H, W).
        features_dim: output size.
        channels: conv channels per stage, e.g. (32, 64, 64, 64).
    """

    def __init__(
        self, observation_space: spaces.Box, features_dim: int = 256, channels: tuple[int, ...] = (32, 64, 64, 64)
    ) -> None:
        if len(observation_space.shape) != 3:
            raise ConfigError(f"OccupancyExtractor needs [C, H, W] observations, got shape {observation_space.shape}")
        super().__init__(observation_space, features_dim)
        c = observation_space.shape[0]
        layers = []
        for out in channels:
            layers.append(_block(c, out))
            c = out
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        with torch.no_grad():
            n = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n, features_dim), nn.ReLU(inplace=True))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(observations.float()))
