"""planners.features: the occupancy-image extractor's output shape; a clear error on a non-image space."""

import numpy as np
import pytest
import torch
from gymnasium import spaces

from planners.features import OccupancyExtractor
from stopnet.errors import ConfigError


def test_extractor_shapes_and_bad_space():
    space = spaces.Box(0, 255, (23, 100, 100), np.uint8)
    ext = OccupancyExtractor(space, features_dim=64)
    out = ext(torch.rand(3, 23, 100, 100))
    assert out.shape == (3, 64) and (out >= 0).all()
    with pytest.raises(ConfigError, match="C, H, W"):
        OccupancyExtractor(spaces.Box(0, 1, (10,), np.float32))
