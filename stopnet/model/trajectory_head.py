"""MultiPath trajectory head: per-agent features -> anchor logits, per-waypoint deltas, Gaussian log stds.

Shared by StopNet and the baselines. The head works in each agent's frame; ``decode_to_scene``
adds the anchors and maps the result into the scene frame.
"""

from __future__ import annotations

import torch
from torch import nn

from stopnet.model.frames import from_agent_frame, std_to_scene_frame

LOG_STD_MIN, LOG_STD_MAX = -4.0, 4.0  # [log m] clamp of predicted waypoint log stds


class MultiPathHead(nn.Module):
    """Per-agent MLP producing K modes (MultiPath, Chai et al. 2019).

    Args:
        in_features: F, width of the per-agent features.
        num_anchors: K.
        future_steps: T.
        hidden: width of the hidden layer.
    """

    def __init__(self, in_features: int, num_anchors: int, future_steps: int, hidden: int = 128) -> None:
        super().__init__()
        self.num_anchors, self.future_steps = num_anchors, future_steps
        self.mlp = nn.Sequential(
            nn.Linear(in_features, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, num_anchors * (1 + 4 * future_steps)),
        )

    def forward(self, features: torch.Tensor, anchors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Features [B, A, F], anchors [K, T, 2] (agent frame) -> (logits [B, A, K], deltas [B, A, K, T, 2],
        log_std [B, A, K, T, 2]); deltas and log stds in the agent frame."""
        B, A, _ = features.shape
        K, T = self.num_anchors, self.future_steps
        if tuple(anchors.shape) != (K, T, 2):
            raise ValueError(f"MultiPathHead expects anchors [{K}, {T}, 2], got {tuple(anchors.shape)}")
        out = self.mlp(features).reshape(B, A, K, 1 + 4 * T)  # [B, A, K, 1 + 4T]
        logits = out[..., 0]  # [B, A, K]
        wp = out[..., 1:].reshape(B, A, K, T, 4)  # [B, A, K, T, (dx, dy, log_sx, log_sy)]
        deltas = wp[..., :2]
        log_std = wp[..., 2:].clamp(LOG_STD_MIN, LOG_STD_MAX)
        return logits, deltas, log_std


def decode_to_scene(
    anchors: torch.Tensor, deltas: torch.Tensor, log_std: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchors [K, T, 2] + deltas [B, A, K, T, 2] (agent frame) -> trajectories [B, A, K, T, 2] and
    log_std [B, A, K, T, 2] in the scene frame; origin [B, A, 2], heading [B, A] are the agents' t = 0 poses."""
    traj_agent = anchors[None, None] + deltas  # [B, A, K, T, 2]
    return from_agent_frame(traj_agent, origin, heading), std_to_scene_frame(log_std, heading)
