"""Function-preserving growth (stopnet.model.growth): which configs grow from which, and a grown network
computes the same outputs as the one it grew from, in the reference model and on the fast path."""

from __future__ import annotations

import pytest
import torch
from tiny_stopnet import make_scene, tiny_config

from stopnet.batch import collate_scenes
from stopnet.fast.model import optimize_for_inference
from stopnet.model.growth import grow_state, grows_into
from stopnet.model.registry import build_model

BASE = tiny_config(variant="TO")
DEEPER = BASE.replace(backbone_channels=(8, 12, 16), backbone_blocks=(1, 1, 1), backbone_strides=(1, 2, 2))


def test_which_configs_grow_from_which():
    assert grows_into(BASE, BASE.replace(agent_history_in_head=True))
    assert grows_into(BASE, DEEPER)
    assert grows_into(BASE, DEEPER.replace(agent_history_in_head=True))
    assert grows_into(BASE, BASE.replace(occupancy_reads_modes=True))
    assert grows_into(BASE, DEEPER.replace(occupancy_reads_modes=True, agent_history_in_head=True))
    assert not grows_into(BASE.replace(occupancy_reads_modes=True), BASE)  # the modes' input removed
    assert not grows_into(BASE, BASE)  # nothing grown
    assert not grows_into(DEEPER, BASE)  # a stage removed
    assert not grows_into(BASE, DEEPER.replace(backbone_channels=(8, 16, 16)))  # an existing stage changed
    assert not grows_into(BASE, DEEPER.replace(traj_hidden=24))  # a growth and another change
    assert not grows_into(BASE.replace(agent_history_in_head=True), BASE)  # the embedding removed


def _trained_like(cfg, seed):
    """A model of ``cfg`` with random BatchNorm statistics and affine parameters (as after training)."""
    torch.manual_seed(seed)
    model = build_model("stopnet", cfg, torch.randn(cfg.num_anchors, cfg.data.future_steps, 2))
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.5, 0.5)
    return model.eval()


@pytest.mark.parametrize("history, modes", [(False, False), (True, False), (False, True)])
def test_a_grown_network_computes_the_same_function(history, modes):
    small = _trained_like(BASE, seed=0)
    grown_cfg = DEEPER.replace(agent_history_in_head=history, occupancy_reads_modes=modes)
    grown = _trained_like(grown_cfg, seed=1)
    grown.anchors.copy_(small.anchors)
    grown.load_state_dict(grow_state(small.state_dict(), BASE, grown))
    batch = collate_scenes([make_scene(0), make_scene(1, num_agents=4)])
    with torch.no_grad():
        want, got = small(batch), grown(batch)
        fast = optimize_for_inference(grown, dtype=None, check_speed=False)(batch)
    for out in (got, fast):
        torch.testing.assert_close(out.occupancy_logits, want.occupancy_logits, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(out.trajectories, want.trajectories, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(out.anchor_logits, want.anchor_logits, rtol=1e-5, atol=1e-5)
    # The new stage is there and trainable: its lateral's BatchNorm scale gets a gradient.
    grown.train()
    grown(batch).occupancy_logits.sum().backward()
    assert grown.backbone.laterals[2][1].weight.grad.abs().sum() > 0
    if modes:  # and so do the modes' new input columns of the occupancy head
        prior_columns = grown.occupancy_head.shared[0].weight.grad[:, -grown.occupancy_head.prior_channels :]
        assert prior_columns.abs().sum() > 0


def test_grow_state_refuses_a_config_that_is_not_a_growth():
    small = _trained_like(BASE, seed=0)
    other = _trained_like(BASE.replace(traj_hidden=24), seed=1)
    with pytest.raises(ValueError, match="not a growth"):
        grow_state(small.state_dict(), BASE, other)
