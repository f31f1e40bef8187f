import numpy as np
import pytest
import torch

from stopnet.batch import collate_scenes
from stopnet.errors import DataFormatError, SceneError
from stopnet.scene_io import load_scenes, save_scenes


def test_collate_pads_with_masks(scene_factory):
    a = scene_factory([[0, 0], [5, 0], [9, 9]])
    b = scene_factory([[0, 0]])
    batch = collate_scenes([a, b], min_road=4)
    assert batch.agent_history.shape == (2, 3, 3, 9)
    assert batch.agent_mask.tolist() == [[True, True, True], [True, False, False]]
    assert not batch.agent_history_valid[1, 1:].any() and not batch.agent_future_valid[1, 1:].any()
    assert batch.road_points.shape == (2, 4, 2) and not batch.road_mask.any()
    assert (batch.road_polyline_id == -1).all()
    assert torch.equal(batch.agent_history[0], torch.from_numpy(a.agent_history))


def test_extra_padding_leaves_real_entries_unchanged(scene_factory):
    a = scene_factory([[0, 0], [5, 0]])
    tight = collate_scenes([a])
    padded = collate_scenes([a], min_agents=7, min_road=3, min_lights=2)
    assert torch.equal(padded.agent_history[:, :2], tight.agent_history)
    assert not padded.agent_mask[:, 2:].any() and not padded.light_valid.any()


def test_mismatched_steps_is_an_error(scene_factory):
    a = scene_factory([[0, 0]], history_steps=3)
    b = scene_factory([[0, 0]], history_steps=4)
    with pytest.raises(SceneError, match="H=4"):
        collate_scenes([a, b])
    with pytest.raises(SceneError, match="empty"):
        collate_scenes([])


def test_shard_round_trip(tmp_path, scene_factory):
    scenes = [scene_factory([[0, 0], [1, 2]]), scene_factory([[3, 3]])]
    save_scenes(tmp_path / "s.npz", scenes)
    back = load_scenes(tmp_path / "s.npz")
    assert len(back) == 2
    for s, r in zip(scenes, back):
        r.validate()
        for k, v in s.arrays().items():
            assert np.array_equal(v, getattr(r, k)) and v.dtype == getattr(r, k).dtype
        assert r.meta == s.meta
    assert not list(tmp_path.glob(".*tmp"))


def test_truncated_shard_is_data_format_error(tmp_path, scene_factory):
    save_scenes(tmp_path / "s.npz", [scene_factory([[0, 0]])])
    data = (tmp_path / "s.npz").read_bytes()
    (tmp_path / "t.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(DataFormatError, match="t.npz"):
        load_scenes(tmp_path / "t.npz")
    (tmp_path / "e.npz").write_bytes(b"")
    with pytest.raises(DataFormatError, match="e.npz"):
        load_scenes(tmp_path / "e.npz")


def test_atomic_write_uses_normal_permissions(tmp_path):
    import os

    from stopnet.scene_io import atomic_write_text

    atomic_write_text(tmp_path / "a.json", "{}")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o666 & ~umask
