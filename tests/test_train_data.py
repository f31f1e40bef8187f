"""Dataset specs and deterministic batch sharding."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from tiny_stopnet import TINY_DATA, make_scene, write_sim_dir

from stopnet.config import data_preset
from stopnet.errors import ConfigError, DataFormatError
from stopnet.train_data import Augmentation, load_dataset, make_batch, sample_indices


def test_pieces_partition_the_global_batch_and_epochs_cover_the_data():
    n, gb = 10, 4
    for step in range(6):
        whole = sample_indices(n, gb, step, seed=3)
        parts = [sample_indices(n, gb, step, seed=3, piece=q, pieces=2) for q in range(2)]
        assert sorted(parts[0] + parts[1]) == sorted(whole)
    stream = [i for step in range(5) for i in sample_indices(n, 2, step, seed=3)]
    assert sorted(stream) == list(range(n))  # one epoch = a permutation


def test_sim_spec_split_and_config_check(tmp_path):
    d = write_sim_dir(tmp_path / "sim", 10)
    data = load_dataset(f"sim:{d}", TINY_DATA, eval_fraction=0.2)
    assert (len(data.train), len(data.eval)) == (8, 2)
    assert data.identity["spec"] == f"sim:{d}" and data.identity["train_scenes"] == 8
    with pytest.raises(ConfigError, match="generated for"):
        load_dataset(f"sim:{d}", data_preset("small"))
    # Another pillar / occupancy grid over the same FOV and steps reads the same shards.
    regridded = dataclasses.replace(TINY_DATA, num_pillars=TINY_DATA.num_pillars * 2, occupancy_size=8)
    assert len(load_dataset(f"sim:{d}", regridded, eval_fraction=0.2).train) == 8
    with pytest.raises(DataFormatError, match="envs.generate"):
        load_dataset(f"sim:{tmp_path / 'missing'}", TINY_DATA)
    with pytest.raises(ConfigError, match="unknown kind"):
        load_dataset("foo:bar", TINY_DATA)


def test_make_batch_targets_and_rotation(tmp_path):
    d = write_sim_dir(tmp_path / "sim", 3)
    scenes = load_dataset(f"sim:{d}", TINY_DATA, eval_fraction=0).train
    batch, target = make_batch(scenes, TINY_DATA)
    assert target.shape == (3, 2, 3, 20, 20) and target.any()
    rot, _ = make_batch(scenes, TINY_DATA, augment=Augmentation(rotate=True), seed=(0, 1))
    # A rotation about the origin keeps distances from it.
    r0 = batch.agent_history[..., :2].norm(dim=-1)
    r1 = rot.agent_history[..., :2].norm(dim=-1)
    valid = batch.agent_history_valid
    assert (r0 - r1)[valid].abs().max() < 1e-3 and (
        batch.agent_history[..., :2] - rot.agent_history[..., :2]
    ).abs().max() > 0.1


def test_make_batch_scale_keeps_kinematics_consistent(tmp_path):
    d = write_sim_dir(tmp_path / "sim", 3)
    scenes = load_dataset(f"sim:{d}", TINY_DATA, eval_fraction=0).train
    batch, _ = make_batch(scenes, TINY_DATA, with_targets=False)
    big, _ = make_batch(scenes, TINY_DATA, with_targets=False, augment=Augmentation(max_scale=2.0), seed=(3,))
    valid = batch.agent_history_valid
    ratio = big.agent_history[..., :2].norm(dim=-1)[valid] / batch.agent_history[..., :2].norm(dim=-1)[valid].clamp(
        min=1e-3
    )
    near = batch.agent_history[..., :2].norm(dim=-1)[valid] > 1.0
    # One factor per scene, in [1/2, 2], for positions, extents and speeds alike; headings unchanged.
    for b in range(3):
        v = valid[b]
        f = (big.agent_history[b, ..., 3][v] / batch.agent_history[b, ..., 3][v]).mean()
        assert 0.5 <= f <= 2.0
        torch.testing.assert_close(
            big.agent_history[b][v][:, [0, 1, 3, 4, 5, 6]], batch.agent_history[b][v][:, [0, 1, 3, 4, 5, 6]] * f
        )
        torch.testing.assert_close(big.agent_history[b][v][:, 2], batch.agent_history[b][v][:, 2])
    assert ratio[near].std() > 0.01  # the scenes got different factors
    with pytest.raises(ConfigError, match="max_scale"):
        Augmentation(max_scale=0.5)


def test_jitter_around_ego_moves_the_world_rigidly_and_keeps_the_ego():
    from stopnet.scene import HEADING, VX, VY, X, Y
    from stopnet.train_data import jitter_around_ego

    s = make_scene(3)
    e = s.ego_index
    j = jitter_around_ego(s, (0.5, -0.3), np.pi / 2)
    np.testing.assert_array_equal(j.agent_history[e], s.agent_history[e])
    np.testing.assert_array_equal(j.agent_future[e], s.agent_future[e])
    other = int(np.flatnonzero(~s.agent_is_ego & s.current_valid)[0])
    x, y = s.agent_history[other, -1, [X, Y]]
    np.testing.assert_allclose(j.agent_history[other, -1, [X, Y]], [-(y - 0.3), x + 0.5], atol=1e-4)  # R(90) (p + d)
    np.testing.assert_allclose(
        j.agent_history[other, -1, [VX, VY]],
        [-s.agent_history[other, -1, VY], s.agent_history[other, -1, VX]],
        atol=1e-4,
    )
    dh = np.angle(np.exp(1j * (j.agent_history[other, -1, HEADING] - s.agent_history[other, -1, HEADING])))
    np.testing.assert_allclose(dh, np.pi / 2, atol=1e-5)
    r = s.road_points[0]
    np.testing.assert_allclose(j.road_points[0], [-(r[1] - 0.3), r[0] + 0.5], atol=1e-4)
    assert j.meta == s.meta
    # In a batch: drawn from the seed (the same seed, the same jitter), off by default.
    aug = Augmentation(ego_shift_m=1.0, ego_turn_deg=5.0)
    a, _ = make_batch([s], TINY_DATA, True, aug, (1, 2))
    b, _ = make_batch([s], TINY_DATA, True, aug, (1, 2))
    c, _ = make_batch([s], TINY_DATA, True, None, (1, 2))
    torch.testing.assert_close(a.road_points, b.road_points)
    assert not torch.equal(a.road_points, c.road_points)
    with pytest.raises(ConfigError, match="ego_turn_deg"):
        Augmentation(ego_turn_deg=-1.0)
