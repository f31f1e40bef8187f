"""The current occupancy by the box kernel equals the reference renderer (stopnet.fast.render)."""

from __future__ import annotations

import numpy as np
import torch

from stopnet.batch import collate_scenes
from stopnet.fast.render import current_occupancy, render_boxes_hard
from stopnet.grid import Grid
from stopnet.model.config import model_preset
from stopnet.model.render import RENDER_EPS_M, render_boxes
from stopnet.model.render import current_occupancy as reference_current_occupancy


def test_box_kernel_equals_torch_renderer():
    g = torch.Generator().manual_seed(1)
    grid = Grid(size=80, fov_m=32.0)
    B, N, L = 2, 300, 3
    xy = (torch.rand(B, N, 2, generator=g) - 0.5) * 40.0  # some boxes partly or wholly outside
    heading = (torch.rand(B, N, 1, generator=g) - 0.5) * 2 * np.pi
    size = torch.rand(B, N, 2, generator=g) * torch.tensor([5.0, 2.0]) + 0.05  # pedestrians to trucks
    boxes = torch.cat([xy, heading, size], -1)
    layer = torch.randint(-1, L, (B, N), generator=g)
    want = render_boxes(boxes, layer, L, grid)
    got = torch.zeros(B, grid.size, grid.size, L, dtype=torch.bool)  # channels last
    args = (np.float32(grid.half_m), np.float32(grid.cell_m), np.float32(RENDER_EPS_M), got.numpy())
    render_boxes_hard(boxes.numpy(), layer.numpy(), *args)
    assert torch.equal(got.permute(0, 3, 1, 2), want) and want.any()


def test_current_occupancy_equals_reference(scene_maker):
    cfg = model_preset("small").data
    batch = collate_scenes([scene_maker(80, cfg, seed=s) for s in (4, 5)])
    got, want = current_occupancy(batch, cfg), reference_current_occupancy(batch, cfg)
    assert torch.equal(got, want) and got.any()
    assert got.is_contiguous(memory_format=torch.channels_last)


def test_without_kernels_the_reference_renders(scene_maker, no_kernels):
    cfg = model_preset("small").data
    batch = collate_scenes([scene_maker(20, cfg, seed=6)])
    assert torch.equal(current_occupancy(batch, cfg), reference_current_occupancy(batch, cfg))
