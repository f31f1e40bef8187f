"""Anchors: agent-frame futures, k-means, assignment."""

from __future__ import annotations

import numpy as np
import torch
from tiny_stopnet import make_scene

from stopnet.model.anchors import agent_frame_futures, assign_anchors, fit_anchors


def test_agent_frame_futures_are_straight_ahead_for_constant_velocity():
    s = make_scene(0, num_agents=6)
    fut = agent_frame_futures([s])
    assert fut.shape == (6, s.future_steps, 2)
    speed = np.linalg.norm(s.agent_history[:, -1, 5:7], axis=-1)
    np.testing.assert_allclose(fut[..., 1], 0.0, atol=1e-4)  # no lateral motion in the agent frame
    np.testing.assert_allclose(fut[..., 0], speed[:, None] * np.asarray(s.meta.future_times)[None], rtol=1e-4)


def test_kmeans_recovers_separated_clusters_and_assignment():
    rng = np.random.default_rng(0)
    centres = np.array([[[0, 0], [0, 0]], [[5, 0], [10, 0]], [[3, 3], [6, 6]]], np.float32)  # [3, T=2, 2]
    x = np.concatenate([c[None] + rng.normal(0, 0.05, (50, 2, 2)) for c in centres]).astype(np.float32)
    anchors = fit_anchors(x, 3, seed=1)
    order = np.argsort(np.linalg.norm(centres[:, -1], axis=-1))
    np.testing.assert_allclose(anchors, centres[order], atol=0.05)
    gt = torch.from_numpy(centres[None])  # [1, 3, 2, 2]
    idx = assign_anchors(gt, torch.ones(1, 3, 2, dtype=torch.bool), torch.from_numpy(anchors))
    torch.testing.assert_close(torch.from_numpy(anchors)[idx[0]], torch.from_numpy(centres), atol=0.05, rtol=0)
