"""Pieces shared by the baselines: small MLPs, the per-agent state embedding and the MultiPath decoder.

Every baseline ends in the same ``MultiPathHead`` as StopNet (the paper couples each encoder with
the same trajectory decoder), so the comparison is about the encoders only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from stopnet.baselines.agent_frame import AgentPose, agent_pose, agent_state_features
from stopnet.batch import SceneBatch
from stopnet.model.config import ModelConfig
from stopnet.model.output import ModelOutput
from stopnet.model.trajectory_head import MultiPathHead, decode_to_scene
from stopnet.prediction import ENCODER, TRAJECTORY_HEAD, StageClock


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


@dataclass(frozen=True)
class AgentCentricConfig:
    """Sizes of the agent-centric inputs (shared by the PointNet and VectorNet baselines).

    Attributes:
        num_neighbours: agents per target, the target itself included.
        num_road_points: nearest road points per target (PointNet).
        num_polylines: nearest road polyline chunks per target (VectorNet).
        polyline_points: points per road polyline chunk (VectorNet).
        num_lights: nearest traffic lights per target.
        hidden: width of the point / vector MLPs.
    """

    num_neighbours: int = 32
    num_road_points: int = 256
    num_polylines: int = 48
    polyline_points: int = 16
    num_lights: int = 8
    hidden: int = 64


class AgentCentricModel(nn.Module):
    """An agent-centric encoder (``encoder_cls``) + own-state embedding + the MultiPath decoder.

    Subclasses set ``encoder_cls``: a module built as ``encoder_cls(H, ac, width)`` whose
    ``forward(batch, pose)`` gives per-agent world features [B, A, width].
    """

    encoder_cls: type[nn.Module]

    def __init__(self, cfg: ModelConfig, ac: AgentCentricConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.ac = ac or AgentCentricConfig()
        H = cfg.data.history_steps
        self.encoder = self.encoder_cls(H, self.ac, cfg.traj_hidden)
        self.state = StateEmbedding(H, cfg.traj_hidden)
        self.decoder = AgentDecoder(2 * cfg.traj_hidden, cfg)
        self.register_buffer("anchors", self.decoder.default_anchors())

    def encode(self, batch: SceneBatch) -> tuple[torch.Tensor, AgentPose]:
        """Per-agent features [B, A, 2F] (world embedding, own state embedding) and the agents' poses."""
        pose = agent_pose(batch)
        return torch.cat([self.encoder(batch, pose), self.state(batch, pose)], -1), pose

    def forward(self, batch: SceneBatch, timing: dict[str, float] | None = None) -> ModelOutput:
        """Batch -> ModelOutput (trajectories only); ``timing``, when given, accumulates ENCODER (the
        agent-centric scene encoder) and TRAJECTORY_HEAD [s]."""
        clock = StageClock(timing, cuda=batch.agent_history.is_cuda)
        feats, pose = self.encode(batch)
        clock(ENCODER)
        out = self.decoder(feats, pose, self.anchors)
        clock(TRAJECTORY_HEAD)
        return out
