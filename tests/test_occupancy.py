import numpy as np

from stopnet.config import DataConfig
from stopnet.grid import Grid
from stopnet.occupancy import current_occupancy, future_occupancy, rasterize_boxes, trajectories_to_occupancy
from stopnet.types import AgentType

G = Grid(10, 10.0)  # 1 m cells over [-5, 5)


def cells(occ):
    return sorted(map(tuple, np.argwhere(occ).tolist()))


def test_axis_aligned_box_on_cell_edges_covers_exactly_its_cells():
    # x in [0, 2], y in [0, 1]: touches but does not overlap neighbours.
    occ = rasterize_boxes(np.array([[1.0, 0.5, 0.0, 2.0, 1.0]]), np.array([0]), 1, G)
    assert cells(occ[0]) == [(5, 5), (5, 6)]


def test_box_slightly_larger_spills_into_neighbours():
    occ = rasterize_boxes(np.array([[1.0, 0.5, 0.0, 2.2, 1.0]]), np.array([0]), 1, G)
    assert cells(occ[0]) == [(5, 4), (5, 5), (5, 6), (5, 7)]


def test_rotated_square_diamond():
    # A 1 x 1 m square rotated 45 deg at the origin: a diamond reaching +-0.707 m along the axes.
    occ = rasterize_boxes(np.array([[0.0, 0.0, np.pi / 4, 1.0, 1.0]]), np.array([0]), 1, G)
    assert cells(occ[0]) == [(4, 4), (4, 5), (5, 4), (5, 5)]
    # A long thin box along the diagonal covers the diagonal cells and only their edge-neighbours.
    occ = rasterize_boxes(np.array([[0.0, 0.0, np.pi / 4, 6.0, 0.1]]), np.array([0]), 1, G)
    for k in range(3, 7):
        assert occ[0, k, k]
    assert not occ[0, 3, 6] and not occ[0, 6, 3]


def test_rotation_by_90_degrees_swaps_extent():
    a = rasterize_boxes(np.array([[0.5, 0.5, 0.0, 3.0, 1.0]]), np.array([0]), 1, G)
    b = rasterize_boxes(np.array([[0.5, 0.5, np.pi / 2, 3.0, 1.0]]), np.array([0]), 1, G)
    assert (a[0] == b[0].T).all()
    assert a.sum() == 3


def test_box_on_grid_border_is_clipped_not_wrapped():
    occ = rasterize_boxes(np.array([[4.9, -4.9, 0.0, 2.0, 2.0]]), np.array([0]), 1, G)
    assert cells(occ[0]) == [(0, 8), (0, 9), (1, 8), (1, 9)]
    far = rasterize_boxes(np.array([[50.0, 0.0, 0.0, 2.0, 2.0]]), np.array([0]), 1, G)
    assert not far.any()


def test_box_larger_than_the_fov_fills_every_cell_it_covers():
    # A 30 m x 1 m box over the 10 m grid: all of row 5 (y in [0, 1]), every column.
    occ = rasterize_boxes(np.array([[0.0, 0.5, 0.0, 30.0, 1.0]]), np.array([0]), 1, G)
    assert cells(occ[0]) == [(5, j) for j in range(10)]
    # The case: a 120 m box over an 80 m, 100-column grid fills all 100 columns.
    wide = rasterize_boxes(np.array([[0.0, 0.0, 0.0, 120.0, 2.0]]), np.array([0]), 1, Grid(100, 80.0))
    assert wide[0].any(axis=0).sum() == 100
    # A 1e6 m square covers the whole grid, boolean and weighted alike.
    huge = np.array([[0.0, 0.0, 0.3, 1e6, 1e6]])
    assert rasterize_boxes(huge, np.array([0]), 1, G).all()
    assert (rasterize_boxes(huge, np.array([0]), 1, G, weights=np.array([0.5])) == np.float32(0.5)).all()


def test_box_reaching_in_from_far_outside_fills_exactly_its_cells():
    # x in [-198, -2], y in [0, 1]: columns 0..2 of row 5 (column 3 starts at x = -2: touching only).
    occ = rasterize_boxes(np.array([[-100.0, 0.5, 0.0, 196.0, 1.0]]), np.array([0]), 1, G)
    assert cells(occ[0]) == [(5, 0), (5, 1), (5, 2)]
    # A 100 m thin box along the diagonal covers every diagonal cell, never the far corners.
    diag = rasterize_boxes(np.array([[0.0, 0.0, np.pi / 4, 100.0, 0.1]]), np.array([0]), 1, G)
    assert all(diag[0, k, k] for k in range(10)) and not diag[0, 0, 9] and not diag[0, 9, 0]
    # A huge box and an ordinary one in the same call: the ordinary box keeps its exact cells.
    both = rasterize_boxes(
        np.array([[-100.0, 0.5, 0.0, 196.0, 1.0], [1.0, -2.5, 0.0, 2.0, 1.0]]), np.array([0, 1]), 2, G
    )
    assert cells(both[0]) == [(5, 0), (5, 1), (5, 2)] and cells(both[1]) == [(2, 5), (2, 6)]


def test_layers_and_skipped_boxes():
    boxes = np.array([[0.5, 0.5, 0, 1, 1], [-0.5, -0.5, 0, 1, 1], [2.5, 2.5, 0, 1, 1]], float)
    occ = rasterize_boxes(boxes, np.array([1, 0, -1]), 2, G)
    assert cells(occ[0]) == [(4, 4)]
    assert cells(occ[1]) == [(5, 5)]


def test_weights_combine_as_probabilistic_or():
    boxes = np.array([[0.5, 0.5, 0, 1, 1], [0.5, 0.5, 0, 1, 1]], float)
    occ = rasterize_boxes(boxes, np.array([0, 0]), 1, G, weights=np.array([0.5, 0.5]))
    assert np.isclose(occ[0, 5, 5], 0.75) and occ.sum() == np.float32(0.75)


def test_matches_brute_force_polygon_overlap_on_random_boxes():
    rng = np.random.default_rng(3)
    boxes = np.c_[rng.uniform(-4, 4, (40, 2)), rng.uniform(-np.pi, np.pi, 40), rng.uniform(0.3, 3, (40, 2))]
    fast = rasterize_boxes(boxes, np.arange(40), 40, G)
    # Brute force: sample each cell densely and test point-in-box.
    s = (np.arange(20) + 0.5) / 20
    for n, (x, y, h, ln, w) in enumerate(boxes):
        for i in range(10):
            for j in range(10):
                px = -5 + j + s[None, :]
                py = -5 + i + s[:, None]
                dx, dy = px - x, py - y
                u = dx * np.cos(h) + dy * np.sin(h)
                v = -dx * np.sin(h) + dy * np.cos(h)
                hit = ((np.abs(u) < ln / 2) & (np.abs(v) < w / 2)).any()
                if hit:  # dense sampling can miss slivers, but never reports a false hit
                    assert fast[n, i, j], (n, i, j)


def test_scene_occupancy_per_class(scene_factory):
    cfg = DataConfig(fov_m=10.0, num_pillars=5, occupancy_size=10, future_times=(1.0, 2.0))
    scene = scene_factory(
        [[0.5, 0.5], [-2.5, -2.5]],
        types=[AgentType.VEHICLE, AgentType.PEDESTRIAN],
        velocities=[[1.0, 0.0], [0.0, 0.0]],
        extent=(1.0, 1.0),
        has_ego=False,
    )
    cur = current_occupancy(scene, cfg)
    assert cells(cur[0]) == [(5, 5)] and cells(cur[1]) == [(2, 2)]
    fut = future_occupancy(scene, cfg)
    assert fut.shape == (2, 2, 10, 10)
    assert cells(fut[0, 0]) == [(5, 6)] and cells(fut[0, 1]) == [(5, 7)]
    assert cells(fut[1, 1]) == [(2, 2)]
    # Trajectory -> occupancy with one certain mode reproduces the ground truth.
    traj = scene.agent_future[:, None, :, :2]
    occ = trajectories_to_occupancy(scene, traj, np.ones((2, 1)), cfg)
    assert ((occ > 0.5) == fut).all()


def test_output_occupancy_leaves_the_ego_out_inputs_keep_it(scene_factory):
    import dataclasses

    cfg = DataConfig(fov_m=10.0, num_pillars=5, occupancy_size=10, future_times=(1.0, 2.0))
    scene = scene_factory([[0.5, 0.5], [-2.5, -2.5]], extent=(1.0, 1.0))  # agent 0 is the ego
    assert cells(current_occupancy(scene, cfg)[0]) == [(2, 2), (5, 5)]
    assert cells(future_occupancy(scene, cfg)[0, 0]) == [(2, 2)]
    occ = trajectories_to_occupancy(scene, scene.agent_future[:, None, :, :2], np.ones((2, 1)), cfg)
    assert cells(occ[0, 0] > 0.5) == [(2, 2)]
    with_ego = dataclasses.replace(cfg, ego_in_occupancy=True)
    assert cells(future_occupancy(scene, with_ego)[0, 0]) == [(2, 2), (5, 5)]
