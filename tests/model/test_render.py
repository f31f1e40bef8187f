"""Torch box rendering equals stopnet.occupancy; the soft renderer tends to it and has gradients."""

from __future__ import annotations

import numpy as np
import torch
from tiny_stopnet import TINY_DATA, make_scene

from stopnet.batch import collate_scenes
from stopnet.grid import Grid
from stopnet.model.render import current_occupancy as torch_current
from stopnet.model.render import future_occupancy as torch_future
from stopnet.model.render import render_boxes
from stopnet.occupancy import current_occupancy, future_occupancy, rasterize_boxes


def test_current_and_future_occupancy_match_numpy():
    scenes = [make_scene(i, num_agents=8) for i in range(4)]
    batch = collate_scenes(scenes, min_agents=12)
    cur = torch_current(batch, TINY_DATA).numpy()
    fut = torch_future(batch, TINY_DATA).numpy()
    for b, s in enumerate(scenes):
        np.testing.assert_array_equal(cur[b], current_occupancy(s, TINY_DATA))
        np.testing.assert_array_equal(fut[b], future_occupancy(s, TINY_DATA))
        assert cur[b].any()


def test_hard_render_matches_numpy_on_random_boxes():
    rng = np.random.default_rng(0)
    grid = Grid(50, 40.0)
    boxes = np.c_[
        rng.uniform(-22, 22, (300, 2)), rng.uniform(-3, 3, 300), rng.uniform(0.3, 6, 300), rng.uniform(0.3, 2.5, 300)
    ]
    layer = rng.integers(-1, 3, 300)
    ref = rasterize_boxes(boxes, layer, 3, grid)
    out = render_boxes(torch.from_numpy(boxes)[None], torch.from_numpy(layer)[None], 3, grid)[0].numpy()
    np.testing.assert_array_equal(out, ref)


def test_soft_render_tends_to_hard_and_is_differentiable():
    grid = Grid(20, 20.0)
    boxes = torch.tensor(
        [[[0.3, -2.2, 0.4, 4.5, 1.9], [5.0, 5.0, 0.0, 0.6, 0.6]]], dtype=torch.float64, requires_grad=True
    )
    layer = torch.tensor([[0, 1]])
    hard = render_boxes(boxes.detach(), layer, 2, grid).double()
    soft = render_boxes(boxes, layer, 2, grid, softness_m=1e-3)
    assert float((soft.detach() - hard).abs().max()) < 1e-2
    soft = render_boxes(boxes, layer, 2, grid, softness_m=0.3)
    soft.sum().backward()
    assert boxes.grad is not None and boxes.grad[0, :, :2].abs().sum() > 0
