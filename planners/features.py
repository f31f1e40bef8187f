"""A small CNN features extractor for StopNetCrowd-v0's occupancy-image observations.

The env's ``observation="predicted_occupancy"`` is uint8 [C, H, W] (predicted occupancy per class
and future step, current occupancy per class, drivable area; ``envs.observations``). SB3 scales
image observations to [0, 1] before the extractor (``normalize_images=True``), so the network
sees probabilities. Four strided 3x3 convolutions (stride 2 each: 100 -> 7 cells at the small
preset) keep the geometry in front of the ego, then one linear layer gives ``features_dim``.
"""

from __future__ import annotations

import numpy as np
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


def pooled_shape(shape: tuple[int, ...], pool: int) -> tuple[int, ...]:
    """The shape ``pool_image`` gives an image of ``shape`` [..., C, H, W]: [..., C, ceil(H / pool), ceil(W / pool)]."""
    return (*shape[:-2], -(-shape[-2] // pool), -(-shape[-1] // pool))


def pool_image(image: np.ndarray, pool: int) -> np.ndarray:
    """Max-pool the cells of occupancy images pool x pool: uint8 [..., C, H, W] -> [..., C, ceil(H/p), ceil(W/p)].

    A pooled cell is occupied as much as its most occupied cell (no agent disappears); edges that
    do not fill a block are padded with 0. ``pool == 1`` returns ``image`` itself. The policy's
    observation when it was trained with ``python -m eval.train_sb3 --obs-pool P`` (its
    ``SB3Policy`` pools the env's observation the same way).
    """
    if not isinstance(pool, int | np.integer) or pool < 1:
        raise ConfigError(f"pool must be a positive integer, got {pool!r}")
    if pool == 1:
        return image
    *lead, H, W = image.shape
    h, w = pooled_shape(image.shape, pool)[-2:]
    if (h * pool, w * pool) != (H, W):
        padded = np.zeros((*lead, h * pool, w * pool), image.dtype)
        padded[..., :H, :W] = image
        image = padded
    # Elementwise maxima of the pool strided row (then column) views: 0.5 ms for 8 x 23 x 100 x 100 at
    # pool 4, where one max over the (pool, pool) axes of a reshape took 15 ms (AMD EPYC, AVX512).
    rows = image[..., 0::pool, :].copy()
    for k in range(1, pool):
        np.maximum(rows, image[..., k::pool, :], out=rows)
    out = rows[..., 0::pool].copy()
    for k in range(1, pool):
        np.maximum(out, rows[..., k::pool], out=out)
    return out
