"""Anchor trajectories: k-means over training futures in the agent frame, and anchor assignment.

Anchors are float32 [K, T, 2] agent-frame waypoints (origin at the agent's t = 0 centre, +x along
its heading); they are fitted once per training set and saved inside the checkpoint.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from stopnet.errors import ConfigError
from stopnet.scene import HEADING, Scene, X, Y

log = logging.getLogger(__name__)


def agent_frame_futures(scenes: list[Scene], agent_types: set[int] | None = None) -> np.ndarray:
    """float32 [N, T, 2] futures of every agent observed at t = 0 with a fully valid future, agent frame.

    Args:
        scenes: scenes in any frame (positions are relative to each agent's own t = 0 pose).
        agent_types: keep only agents of these AgentType ids (None keeps all).
    """
    out = []
    for s in scenes:
        keep = s.current_valid & s.agent_future_valid.all(1)
        if agent_types is not None:
            keep &= np.isin(s.agent_type, list(agent_types))
        if not keep.any():
            continue
        cur = s.agent_history[keep, -1]  # [n, 9]
        d = s.agent_future[keep, :, :2] - cur[:, None, [X, Y]]  # [n, T, 2]
        c, sn = np.cos(cur[:, HEADING])[:, None], np.sin(cur[:, HEADING])[:, None]
        out.append(np.stack([c * d[..., 0] + sn * d[..., 1], -sn * d[..., 0] + c * d[..., 1]], -1))
    if not out:
        return np.zeros((0, scenes[0].future_steps if scenes else 0, 2), np.float32)
    return np.concatenate(out).astype(np.float32)


def fit_anchors(futures: np.ndarray, k: int, seed: int = 0, iterations: int = 50) -> np.ndarray:
    """k-means (k-means++ initialisation, squared L2 over all waypoints) -> float32 [k, T, 2] anchors.

    Args:
        futures: [N, T, 2] agent-frame futures, N >= k.
    """
    N = futures.shape[0]
    if N < k:
        raise ConfigError(f"fit_anchors needs at least k={k} futures, got {N}")
    rng = np.random.default_rng(seed)
    x = futures.reshape(N, -1).astype(np.float64)  # [N, T*2]
    centres = [x[rng.integers(N)]]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(N, 1.0 / N)
        centres.append(x[rng.choice(N, p=p)])
        d2 = np.minimum(d2, ((x - centres[-1]) ** 2).sum(1))
    c = np.stack(centres)  # [k, T*2]
    for _ in range(iterations):
        dist = (x**2).sum(1, keepdims=True) - 2 * x @ c.T + (c**2).sum(1)[None]  # [N, k]
        assign = dist.argmin(1)
        new = np.stack([x[assign == j].mean(0) if (assign == j).any() else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    order = np.argsort(np.linalg.norm(c.reshape(k, -1, 2)[:, -1], axis=-1))  # sort by final displacement
    return c[order].reshape(k, -1, 2).astype(np.float32)


def assign_anchors(gt: torch.Tensor, valid: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """Closest anchor per agent by squared distance over its valid steps.

    Args:
        gt: [B, A, T, 2] agent-frame ground truth; valid: bool [B, A, T]; anchors: [K, T, 2].
    Returns:
        int64 [B, A] anchor index.
    """
    d = ((gt[:, :, None] - anchors[None, None]) ** 2).sum(-1)  # [B, A, K, T]
    d = (d * valid[:, :, None].float()).sum(-1)  # [B, A, K]
    return d.argmin(-1)
