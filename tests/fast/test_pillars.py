"""FastPillarEncoder equals the reference PillarEncoder on build_points (stopnet.fast.pillars)."""

from __future__ import annotations

import pytest
import torch

from stopnet.batch import collate_scenes
from stopnet.fast import optimize_for_inference, pillars
from stopnet.fast.pillars import FastPillarEncoder
from stopnet.model.points import agent_state_source, build_points
from stopnet.scene import HEADING, NUM_STATE


def _batch(scene_maker, cfg, agents, seeds, fov_scale=1.0):
    scenes = [scene_maker(agents, cfg.data, seed=s) for s in seeds]
    if fov_scale != 1.0:  # some boxes (and road points) straddle or leave the FOV
        scenes = [
            s.replace(agent_history=s.agent_history * fov_scale, road_points=s.road_points * fov_scale) for s in scenes
        ]
    return collate_scenes(scenes, min_agents=agents + 3)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize(
    "seed,fov_scale,preset", [(0, 1.0, "small"), (1, 1.4, "small"), (2, 0.2, "small"), (3, 1.0, "paper")]
)
def test_pillar_kernels_equal_reference(scene_maker, model_maker, seed, fov_scale, preset, threads):
    model = model_maker("stopnet", preset, seed)
    cfg = model.cfg
    batch = _batch(scene_maker, cfg, 60, (seed, seed + 1), fov_scale)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)  # the kernel splits the box-steps into one chunk per thread
    try:
        got = FastPillarEncoder(model.encoder, cfg)(batch)
        half = FastPillarEncoder(model.encoder, cfg, dtype=torch.bfloat16)(batch)
    finally:
        torch.set_num_threads(before)
    with torch.no_grad():
        ref = model.encoder(build_points(batch, cfg))
    torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)
    assert (ref > 0).float().mean() > 0.001  # some pillars are occupied
    assert got.is_contiguous(memory_format=torch.channels_last)
    # written in bf16 (the backbone's dtype): the same numbers, rounded like torch rounds them
    assert half.dtype == torch.bfloat16 and torch.equal(half, got.to(torch.bfloat16))


def test_pillar_kernels_with_densified_roads(scene_maker, model_maker):
    model = model_maker("stopnet", "small", 6, road_point_spacing_m=0.5)
    batch = _batch(scene_maker, model.cfg, 20, (6,), 1.3)
    with torch.no_grad():
        ref = model.encoder(build_points(batch, model.cfg))
    torch.testing.assert_close(FastPillarEncoder(model.encoder, model.cfg)(batch), ref, atol=1e-4, rtol=1e-4)
    plain = model_maker("stopnet", "small", 6)
    assert not torch.allclose(FastPillarEncoder(plain.encoder, plain.cfg)(batch), ref)  # densified roads count


def test_pillars_in_the_fast_model_after_batchnorm_folding(scene_maker, model_maker):
    model = model_maker("stopnet", "tiny", 3)
    batch = collate_scenes([scene_maker(9, model.cfg.data, seed=4), scene_maker(13, model.cfg.data, seed=5)])
    with torch.no_grad():
        ref = model.encoder(build_points(batch, model.cfg))
    fast = optimize_for_inference(model, dtype=None)
    torch.testing.assert_close(fast.fast_encoder(batch), ref, atol=1e-4, rtol=1e-4)


def test_without_kernels_the_reference_encoder_runs(scene_maker, model_maker, no_kernels):
    model = model_maker("stopnet", "tiny", 3)
    batch = collate_scenes([scene_maker(9, model.cfg.data, seed=4)])
    with torch.no_grad():
        ref = model.encoder(build_points(batch, model.cfg))
    assert torch.equal(FastPillarEncoder(model.encoder, model.cfg, dtype=torch.bfloat16)(batch), ref)


def test_state_feature_folding_follows_agent_state_source(monkeypatch):
    """The pillar kernel's folded state weights reproduce agent_state_source @ W, and a state feature
    the fold cannot express (not affine in the state, sine and cosine) is refused, not mis-folded."""
    w = torch.randn(10, 7)
    folded, constant = pillars._fold_state_features(w)
    states = torch.randn(50, NUM_STATE) * 5.0
    heading = states[:, HEADING]
    got = states @ folded[:9] + torch.sin(heading)[:, None] * folded[9] + torch.cos(heading)[:, None] * folded[10]
    torch.testing.assert_close(got + constant, agent_state_source(states) @ w, atol=1e-4, rtol=1e-4)
    monkeypatch.setattr(pillars, "agent_state_source", lambda s: agent_state_source(s) ** 2)
    with pytest.raises(ValueError, match="not affine"):
        pillars._fold_state_features(w)


def test_the_agent_count_compiles_no_new_kernel(scene_maker, model_maker):
    """A closed loop sees a new agent count every step: the pillar kernel takes it as a runtime int
    (RuntimeInt), so one compiled entry point serves every count (a literal compiled one per count,
    seconds each mid-episode)."""
    from stopnet.fast import numba_runtime
    from stopnet.fast.pillars import agent_pillar_max

    def entries() -> int:
        return sum(k[0] is agent_pillar_max for k in numba_runtime._ENTRY_POINTS)

    model = model_maker("stopnet", "tiny", 21)
    fast = optimize_for_inference(model, dtype=None, check_speed=False)
    fast(collate_scenes([scene_maker(4, model.cfg.data, seed=4)]))
    before = entries()
    for agents in (5, 9, 14):
        fast(collate_scenes([scene_maker(agents, model.cfg.data, seed=agents)]))
    assert entries() == before
