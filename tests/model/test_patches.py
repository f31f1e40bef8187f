"""Agent patches: bilinear samples at the rotated patch points; the per-thread chunking is exact; the
optional history embedding reads each agent's own past."""

from __future__ import annotations

import copy
import math

import torch

from stopnet.batch import collate_scenes
from stopnet.grid import Grid
from stopnet.model.config import ModelConfig, model_preset
from stopnet.model.patches import AgentPatchEncoder, sample_patches


def _linear_map(grid: Grid) -> torch.Tensor:
    """[1, 2, S, S]: channel 0 = x, channel 1 = y of every cell centre (bilinear sampling reproduces it exactly)."""
    centres = torch.from_numpy(grid.cell_centers()).float()  # [S, S, 2], row i along +y, column j along +x
    return centres.permute(2, 0, 1)[None].contiguous()


def test_patch_points_are_rotated_to_the_agent_heading():
    grid = Grid(size=40, fov_m=40.0)
    origin = torch.tensor([[[3.0, -2.0], [0.0, 5.0]]])  # [1, 2, 2]
    heading = torch.tensor([[0.0, math.pi / 2]])
    p = sample_patches(_linear_map(grid), grid, origin, heading, size=3, spacing_m=2.0)  # [1, 2, 2, 3, 3]
    # Agent 0 faces +x: column c runs along +x, row r along +y (its left).
    torch.testing.assert_close(p[0, 0, 0, 1], torch.tensor([1.0, 3.0, 5.0]))  # x along the middle row
    torch.testing.assert_close(p[0, 0, 1, :, 1], torch.tensor([-4.0, -2.0, 0.0]))  # y along the middle column
    # Agent 1 faces +y: its columns run along +y, its rows (its left) along -x.
    torch.testing.assert_close(p[0, 1, 1, 1], torch.tensor([3.0, 5.0, 7.0]))
    torch.testing.assert_close(p[0, 1, 0, :, 1], torch.tensor([2.0, 0.0, -2.0]))


def test_single_scene_chunks_equal_the_batched_path():
    """One scene is split into one chunk per thread (padded); the values equal the unchunked batch path."""
    torch.manual_seed(0)
    grid = Grid(size=32, fov_m=16.0)
    features = torch.randn(1, 5, 32, 32).contiguous(memory_format=torch.channels_last)
    origin, heading = torch.rand(1, 7, 2) * 12 - 6, torch.rand(1, 7) * 6
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(3)  # 7 agents -> chunks of 3, 3, 1 (+2 padded)
        single = sample_patches(features, grid, origin, heading, 5, 0.8)
    finally:
        torch.set_num_threads(threads)
    batched = sample_patches(
        features.expand(2, -1, -1, -1), grid, origin.expand(2, -1, -1), heading.expand(2, -1), 5, 0.8
    )
    assert single.shape == (1, 7, 5, 5, 5)
    torch.testing.assert_close(single[0], batched[0], rtol=0, atol=0)


def test_history_embedding_reads_each_agents_own_past_only(scene_maker):
    """With ``agent_history_in_head`` an agent's features change with its earlier history (not only its
    t = 0 state) and no other agent's do; without it the earlier history does not reach the FC."""
    cfg = model_preset("tiny").data
    batch = collate_scenes([scene_maker(9, cfg, seed=4)])
    D = 6 + cfg.num_occupancy_classes
    features = torch.randn(1, D, cfg.occupancy_size, cfg.occupancy_size)
    moved = copy.deepcopy(batch)
    moved.agent_history[0, 3, :-1, :2] += 1.5  # agent 3's past, not its t = 0 pose
    for history_steps in (cfg.history_steps, None):
        torch.manual_seed(0)
        enc = AgentPatchEncoder(D, 16, cfg.occupancy_grid, 5, 1.5, True, history_steps).eval()
        with torch.no_grad():
            before, after = enc(features, batch), enc(features, moved)
        changed = (before - after).abs().amax(-1)[0] > 1e-6  # [A]
        want = torch.zeros_like(changed)
        want[3] = history_steps is not None
        assert torch.equal(changed, want), (history_steps, changed)


def test_configs_saved_before_the_history_embedding_load_without_it():
    """A checkpoint config written before ``agent_history_in_head`` existed is the patch-only decoder."""
    old = model_preset("tiny").to_dict()
    del old["agent_history_in_head"]
    assert ModelConfig.from_dict(old).agent_history_in_head is False
    assert model_preset("tiny").agent_history_in_head and not model_preset("paper").agent_history_in_head
