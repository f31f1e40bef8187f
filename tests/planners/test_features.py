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


def test_pool_image_keeps_every_occupied_cell():
    from planners.features import pool_image, pooled_shape

    img = np.zeros((2, 3, 10, 10), np.uint8)
    img[0, 1, 9, 9] = 200
    img[1, 2, 0, 4] = 7
    got = pool_image(img, 4)
    assert got.shape == pooled_shape(img.shape, 4) == (2, 3, 3, 3)
    assert got[0, 1, 2, 2] == 200 and got[1, 2, 0, 1] == 7 and got.sum() == 207
    assert pool_image(img, 1) is img
    with pytest.raises(ConfigError, match="pool must be a positive integer"):
        pool_image(img, 0)


def test_pool_image_is_the_block_maximum():
    from planners.features import pool_image

    rng = np.random.default_rng(0)
    for shape, pool in (((2, 5, 100, 100), 4), ((3, 7, 9), 2), ((4, 10, 10), 3), ((1, 6, 8), 8)):
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        H, W = shape[-2:]
        h, w = -(-H // pool), -(-W // pool)
        padded = np.zeros((*shape[:-2], h * pool, w * pool), np.uint8)
        padded[..., :H, :W] = img
        expected = padded.reshape(*shape[:-2], h, pool, w, pool).max(axis=(-3, -1))
        np.testing.assert_array_equal(pool_image(img, pool), expected)
