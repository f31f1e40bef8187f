"""Torch box rendering equals stopnet.occupancy; the soft renderer tends to it and has gradients."""

from __future__ import annotations

import numpy as np
import torch
from tiny_stopnet import TINY_DATA, make_scene

from stopnet.batch import collate_scenes
from stopnet.grid import Grid
from stopnet.model.render import current_occupancy as torch_current
from stopnet.model.render import future_occupancy as torch_future
from stopnet.model.render import render_boxes, splat_modes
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


def test_soft_render_of_boxes_of_every_size_combines_the_boxes_one_by_one():
    """Boxes are drawn in groups by window size; together they equal 1 - prod(1 - w p) of each alone."""
    grid = Grid(40, 32.0)
    rng = np.random.default_rng(1)
    n = 12
    boxes = torch.from_numpy(
        np.c_[rng.uniform(-14, 14, (n, 2)), rng.uniform(-3, 3, n), rng.uniform(0.3, 12, n), rng.uniform(0.3, 2.5, n)]
    )[None]
    layer = torch.from_numpy(rng.integers(0, 2, n))[None]
    weights = torch.from_numpy(rng.uniform(0.2, 1.0, n))[None]
    together = render_boxes(boxes, layer, 2, grid, softness_m=0.3, weights=weights)
    free = torch.ones_like(together)
    for i in range(n):
        alone = render_boxes(
            boxes[:, i : i + 1], layer[:, i : i + 1], 2, grid, softness_m=0.3, weights=weights[:, i : i + 1]
        )
        free = free * (1 - alone)
    torch.testing.assert_close(together, 1 - free, atol=1e-5, rtol=0)


def test_splat_modes_puts_each_mode_probability_at_its_waypoints():
    grid = Grid(fov_m=10.0, size=10)  # 1 m cells, centres at -4.5 .. 4.5
    B, A, K, T = 1, 3, 2, 2
    traj = torch.zeros(B, A, K, T, 2)
    traj[0, 0, 0] = torch.tensor([[0.5, 0.5], [1.5, 0.5]])  # on cell centres: one cell each
    traj[0, 0, 1] = torch.tensor([[-4.5, 4.5], [9.0, 9.0]])  # the second waypoint leaves the grid
    traj[0, 1] = torch.tensor([1.0, -0.5])  # halfway between two cells along x
    logits = torch.log(torch.tensor([[[0.75, 0.25], [0.5, 0.5], [0.5, 0.5]]]))
    layer = torch.tensor([[0, 1, -1]])  # agent 2 is not drawn
    out = splat_modes(traj, logits, layer, num_classes=2, grid=grid)  # [1, C * T, 10, 10]
    assert out.shape == (1, 4, 10, 10)
    at = out[0, [0, 1, 0], [5, 5, 9], [5, 6, 0]]  # class 0 at steps 0, 1, 0: (row, col) of (x, y)
    torch.testing.assert_close(at, torch.tensor([0.75, 0.75, 0.25]))
    torch.testing.assert_close(out[0, 1].sum(), torch.tensor(0.75))  # step 1 of mode 1 is off the grid
    torch.testing.assert_close(out[0, 2, 4, 5:7], torch.tensor([0.5, 0.5]))  # class 1: split between two cells
    torch.testing.assert_close(out[0, 2:].sum((1, 2)), torch.tensor([1.0, 1.0]))  # both modes of agent 1
    assert out.min() >= 0
