import numpy as np
import pytest
import torch

from stopnet.errors import ConfigError
from stopnet.grid import Grid


def test_cell_convention_rows_along_y_cols_along_x():
    g = Grid(4, 8.0)  # 2 m cells over [-4, 4)
    i, j, inside = g.cell_of(np.array([[-3.9, -3.9], [3.9, -3.9], [-3.9, 3.9], [0.1, 0.1]]))
    assert inside.all()
    assert i.tolist() == [0, 0, 3, 2]
    assert j.tolist() == [0, 3, 0, 2]


def test_outside_is_masked_not_clamped():
    g = Grid(4, 8.0)
    flat, inside = g.flat_index(np.array([[4.0, 0.0], [-4.01, 0.0], [0.0, 100.0], [-4.0, -4.0]]))
    assert inside.tolist() == [False, False, False, True]
    assert flat[3] == 0


def test_torch_and_numpy_agree():
    g = Grid(80, 160.0)
    xy = np.random.default_rng(0).uniform(-90, 90, (1000, 2)).astype(np.float32)
    fn, inn = g.flat_index(xy)
    ft, int_ = g.flat_index(torch.from_numpy(xy))
    assert (inn == int_.numpy()).all()
    assert (fn[inn] == ft.numpy()[inn]).all()


def test_cell_centers_map_back_to_their_cell():
    g = Grid(5, 10.0)
    c = g.cell_centers()
    i, j, inside = g.cell_of(c.reshape(-1, 2))
    assert inside.all()
    ii, jj = np.meshgrid(np.arange(5), np.arange(5), indexing="ij")
    assert (i == ii.ravel()).all() and (j == jj.ravel()).all()
    assert np.allclose(g.center_of(ii, jj), c)


def test_bad_grid_is_config_error():
    with pytest.raises(ConfigError):
        Grid(0, 10.0)
    with pytest.raises(ConfigError):
        Grid(10, -1.0)


def test_axis_index_and_center_agree_with_cell_of_on_numpy_and_torch():
    g = Grid(size=4, fov_m=8.0)  # 2 m cells over [-4, 4)
    v = np.array([-4.0, -2.1, -0.0, 1.9, 3.99, 5.0, -6.5])
    assert g.axis_index(v).tolist() == [0.0, 0.0, 2.0, 2.0, 3.0, 4.0, -2.0]  # not clipped past the grid
    assert g.axis_index(torch.tensor(v)).tolist() == g.axis_index(v).tolist()
    xy = np.stack([v[:5], v[:5]], -1)
    i, j, _ = g.cell_of(xy)
    assert (g.axis_index(v[:5]) == j).all() and (g.axis_center(j) == g.center_of(i, j)[:, 0]).all()
    assert g.axis_center(torch.tensor([0, 3])).tolist() == [-3.0, 3.0]


def test_normalized_puts_cell_centres_where_grid_sample_reads_them():
    g = Grid(size=4, fov_m=8.0)
    img = torch.arange(16.0).reshape(1, 1, 4, 4)  # value = flat index i * size + j
    i, j = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    xy = torch.tensor(g.center_of(i, j), dtype=torch.float32)  # [4, 4, 2]
    got = torch.nn.functional.grid_sample(img, g.normalized(xy)[None], align_corners=False)
    assert got.flatten().tolist() == list(range(16))
