"""Pillar encoder: augmentation values, scatter-max against a loop reference."""

from __future__ import annotations

import torch

from stopnet.grid import Grid
from stopnet.model.pillars import PillarEncoder
from stopnet.model.points import PointSet


def _points(xy: list[list[float]], batch: list[int], F: int = 3, seed: int = 0) -> PointSet:
    g = torch.Generator().manual_seed(seed)
    xy_t = torch.tensor(xy, dtype=torch.float32)
    return PointSet(
        xy=xy_t,
        features=torch.randn(len(xy), F, generator=g),
        batch_index=torch.tensor(batch),
        num_dropped=torch.zeros(2, dtype=torch.long),
        batch_size=2,
    )


def test_augmentation_exact():
    grid = Grid(4, 8.0)  # 2 m pillars, pillar (row 2, col 2) spans [0, 2) x [0, 2)
    enc = PillarEncoder(3, 4, grid)
    pts = _points([[0.5, 0.5], [1.5, 0.5], [-3.0, -3.0]], [0, 0, 1])
    aug, key = enc.augment(pts)
    # Mean of the first two points is (1.0, 0.5); pillar centre (1, 1); offsets in pillar cells (2 m).
    expected = torch.tensor([[-0.25, 0.0, -0.25, -0.25], [0.25, 0.0, 0.25, -0.25], [0.0, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(aug, expected)
    assert key.tolist() == [2 * 4 + 2, 2 * 4 + 2, 16 + 0]


def test_scatter_max_matches_loop_reference():
    torch.manual_seed(0)
    grid = Grid(5, 10.0)
    enc = PillarEncoder(3, 6, grid).eval()
    with torch.no_grad():
        enc.norm.running_mean.uniform_(-1, 1)
        enc.norm.running_var.uniform_(0.5, 2)
    xy = (torch.rand(200, 2) * 10 - 5).tolist()
    batch = torch.randint(0, 2, (200,)).tolist()
    pts = _points(xy, batch)
    out = enc(pts)  # [2, 6, 5, 5]
    assert out.shape == (2, 6, 5, 5)
    aug, _ = enc.augment(pts)
    feats = torch.relu(enc.norm(enc.linear(torch.cat([pts.features, aug], -1))))
    ref = torch.zeros(2, 6, 5, 5)
    i, j, _ = grid.cell_of(pts.xy)
    for p in range(200):
        b = batch[p]
        ref[b, :, i[p], j[p]] = torch.maximum(ref[b, :, i[p], j[p]], feats[p])
    torch.testing.assert_close(out, ref)


def test_empty_input_gives_zero_map():
    enc = PillarEncoder(3, 4, Grid(4, 8.0))
    pts = PointSet(
        torch.zeros(0, 2), torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), torch.zeros(2, dtype=torch.long), 2
    )
    assert torch.equal(enc(pts), torch.zeros(2, 4, 4, 4))


def test_bf16_autocast_scatters_in_the_linear_layers_dtype():
    # Training under bf16 autocast (--precision auto on AMX / AVX512-BF16 CPUs): the point features
    # come out of the linear layer in bf16, and the pillar map must take them.
    torch.manual_seed(1)
    enc = PillarEncoder(3, 4, Grid(4, 8.0))
    pts = _points([[0.5, 0.5], [1.5, 0.5], [-3.0, -3.0]], [0, 0, 1])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = enc(pts)
    assert out.dtype == torch.bfloat16 and out.shape == (2, 4, 4, 4)
    torch.testing.assert_close(out.float(), enc(pts), atol=0.05, rtol=0.02)
