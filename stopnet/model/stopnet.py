"""StopNet (Kim, Mahjourian et al.): whole-scene sparse encoder, ResNet backbone, occupancy + MultiPath heads.

    batch ──build_points──> PointSet [P, F]
          ──PillarEncoder──> pillars [B, Cp, M, N]
          ──ResNetBackbone──> scene features [B, D, H, W]  ++ current occupancy [B, C, H, W]
          ├─OccupancyHead──> occupancy logits [B, C, T, H, W]                 (variants O, TO)
          └─AgentPatchEncoder + MultiPathHead──> modes [B, A, K], trajectories [B, A, K, T, 2]  (T, TO)

With ``occupancy_reads_modes`` the trajectory head runs first and the occupancy head also reads its
modes' density (``mode_density``, detached).

``forward(batch, timing)`` records its stages under ``stopnet.prediction``'s keys: ENCODER (points,
pillars), BACKBONE (backbone, current occupancy), OCCUPANCY_HEAD, TRAJECTORY_HEAD (patches, head, decoding).

Dimension letters: B batch, A agents, H history steps, T future steps, K anchors, C occupancy classes,
M x N pillars, H x W occupancy cells, P points, F point features.
"""

from __future__ import annotations

import torch
from torch import nn

from stopnet.batch import SceneBatch
from stopnet.model.backbone import ResNetBackbone
from stopnet.model.config import ModelConfig
from stopnet.model.frames import agent_pose
from stopnet.model.occupancy_head import OccupancyHead
from stopnet.model.output import ModelOutput
from stopnet.model.patches import AgentPatchEncoder
from stopnet.model.pillars import PillarEncoder
from stopnet.model.points import build_points, num_point_features
from stopnet.model.registry import register_model
from stopnet.model.render import current_occupancy, mode_density
from stopnet.model.trajectory_head import MultiPathHead, decode_to_scene
from stopnet.prediction import BACKBONE, ENCODER, OCCUPANCY_HEAD, TRAJECTORY_HEAD, StageClock


@register_model("stopnet")
class StopNet(nn.Module):
    """The StopNet model for one ModelConfig; ``anchors`` [K, T, 2] (agent frame) is a buffer set from training data."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        data = cfg.data
        C, T = data.num_occupancy_classes, data.future_steps
        self.register_buffer("anchors", torch.zeros(cfg.num_anchors, T, 2))
        self.encoder = PillarEncoder(num_point_features(cfg), cfg.pillar_channels, data.pillar_grid)
        self.backbone = ResNetBackbone(
            cfg.pillar_channels,
            cfg.backbone_channels,
            cfg.backbone_blocks,
            cfg.backbone_strides,
            cfg.decoder_channels,
            data.occupancy_size,
        )
        scene_channels = cfg.decoder_channels + C  # features ++ current occupancy
        prior_channels = C * T if cfg.occupancy_reads_modes else 0
        self.occupancy_head = (
            OccupancyHead(scene_channels, cfg.occupancy_hidden, C, T, prior_channels)
            if cfg.predicts_occupancy
            else None
        )
        self.patch_encoder = None
        self.trajectory_head = None
        if cfg.predicts_trajectories:
            self.patch_encoder = AgentPatchEncoder(
                scene_channels,
                cfg.traj_hidden,
                data.occupancy_grid,
                cfg.patch_size,
                cfg.patch_spacing_m,
                cfg.agent_state_in_head,
                data.history_steps if cfg.agent_history_in_head else None,
            )
            self.trajectory_head = MultiPathHead(cfg.traj_hidden, cfg.num_anchors, T, hidden=cfg.traj_hidden)

    def encode(self, batch: SceneBatch) -> torch.Tensor:
        """Batch -> scene features ++ current occupancy [B, D + C, H, W]."""
        points = build_points(batch, self.cfg)  # PointSet, P points
        pillars = self.encoder(points)  # [B, Cp, M, N]
        return self.decode_features(pillars, batch)

    def decode_features(self, pillars: torch.Tensor, batch: SceneBatch) -> torch.Tensor:
        """Pillar map [B, Cp, M, N] -> scene features ++ current occupancy [B, D + C, H, W]."""
        features = self.backbone(pillars)  # [B, D, H, W]
        occ_now = current_occupancy(batch, self.cfg.data).to(features.dtype)  # [B, C, H, W]
        return torch.cat([features, occ_now], 1)  # [B, D + C, H, W]

    def heads(self, scene: torch.Tensor, batch: SceneBatch, clock: StageClock | None = None) -> ModelOutput:
        """Scene features [B, D + C, H, W] -> ModelOutput (scene frame); ``clock`` records each head's stage."""
        clock = clock or StageClock(None)
        out = ModelOutput()
        if self.trajectory_head is not None:
            agent_features = self.patch_encoder(scene, batch)  # [B, A, F]
            logits, deltas, log_std = self.trajectory_head(
                agent_features, self.anchors
            )  # [B, A, K], [B, A, K, T, 2] x2
            origin, heading = agent_pose(batch.agent_history)  # [B, A, 2], [B, A]
            out.anchor_logits = logits
            out.trajectories, out.log_std = decode_to_scene(self.anchors, deltas, log_std, origin, heading)
            clock(TRAJECTORY_HEAD)
        if self.occupancy_head is not None:
            prior = None
            if self.cfg.occupancy_reads_modes:  # [B, C * T, H, W]
                prior = mode_density(out.trajectories.detach(), out.anchor_logits.detach(), batch, self.cfg.data)
            out.occupancy_logits = self.occupancy_head(scene, prior)  # [B, C, T, H, W]
            clock(OCCUPANCY_HEAD)
        return out

    def forward(self, batch: SceneBatch, timing: dict[str, float] | None = None) -> ModelOutput:
        """Batch -> ModelOutput; ``timing``, when given, accumulates the wall time [s] of each stage."""
        clock = StageClock(timing, cuda=batch.agent_history.is_cuda)
        pillars = self.encoder(build_points(batch, self.cfg))  # [B, Cp, M, N]
        clock(ENCODER)
        scene = self.decode_features(pillars, batch)
        clock(BACKBONE)
        return self.heads(scene, batch, clock)
