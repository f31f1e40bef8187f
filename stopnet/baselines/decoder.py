"""Pieces shared by the baselines: small MLPs, the per-agent state embedding and the MultiPath decoder.

Every baseline ends in the same ``MultiPathHead`` as StopNet (the paper couples each encoder with
the same trajectory decoder), so the comparison is about the encoders only.
"""

from __future__ import annotations

import torch
from torch import nn

from stopnet.baselines.agent_frame import AgentPose, agent_state_features
from stopnet.batch import SceneBatch
from stopnet.model.config import ModelConfig
from stopnet.model.output import ModelOutput
from stopnet.model.trajectory_head import MultiPathHead, decode_to_scene


def mlp(widths: list[int], final_activation: bool = False) -> nn.Sequential:
    """Linear -> LayerNorm -> ReLU stacks over ``widths`` (last layer plain unless ``final_activation``)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2 or final_activation:
            layers += [nn.LayerNorm(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class StateEmbedding(nn.Module):
    """The target's own history in its own frame, flattened -> [B, A, F] (the per-agent state embedding)."""

    def __init__(self, history_steps: int, out_features: int) -> None:
        super().__init__()
        self.net = mlp([history_steps * (15 + history_steps), out_features, out_features], final_activation=True)

    def forward(self, batch: SceneBatch, pose: AgentPose) -> torch.Tensor:
        valid = batch.agent_history_valid & batch.agent_mask[..., None]  # [B, A, H]
        feats = agent_state_features(
            batch.agent_history[:, :, None], valid[:, :, None], batch.agent_type[:, :, None], pose
        )
        feats = torch.cat([feats[:, :, 0], valid[..., None].to(feats.dtype)], -1)  # [B, A, H, 15 + H]
        return self.net(feats.flatten(2))  # [B, A, F]


class AgentDecoder(nn.Module):
    """Per-agent features -> ModelOutput trajectories via ``MultiPathHead`` (agent frame -> scene frame)."""

    def __init__(self, in_features: int, cfg: ModelConfig) -> None:
        super().__init__()
        self.num_anchors, self.future_steps = cfg.num_anchors, cfg.data.future_steps
        self.head = MultiPathHead(in_features, cfg.num_anchors, cfg.data.future_steps, hidden=cfg.traj_hidden)

    def default_anchors(self) -> torch.Tensor:
        """Zero anchors [K, T, 2]; training replaces them with k-means anchors (``build_model(..., anchors)``)."""
        return torch.zeros(self.num_anchors, self.future_steps, 2)

    def forward(self, features: torch.Tensor, pose: AgentPose, anchors: torch.Tensor) -> ModelOutput:
        """features [B, A, F] -> ModelOutput with anchor_logits [B, A, K], trajectories / log_std [B, A, K, T, 2]."""
        logits, deltas, log_std = self.head(features, anchors)
        traj, log_std = decode_to_scene(anchors, deltas, log_std, pose.xy, pose.heading)
        return ModelOutput(anchor_logits=logits, trajectories=traj, log_std=log_std)
