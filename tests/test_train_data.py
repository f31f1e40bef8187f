"""Dataset specs and deterministic batch sharding."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tiny_stopnet import TINY_DATA, write_sim_dir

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
