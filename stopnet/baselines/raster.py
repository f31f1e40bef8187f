"""Raster (BEV image) whole-scene baseline: render, CNN, MultiPath trajectories and occupancy.

The scene is rendered at the occupancy resolution (paper: 400 x 400; ``stopnet.baselines.render``)
and fed to a MultiPath-style ResNet: a stride-2 stem, then the same ResNet stages as StopNet's
backbone (``cfg.backbone_*``). Stage outputs are upsampled to the stem resolution, fused, and
upsampled to the occupancy grid. The trajectory decoder samples an 11 x 11 patch per agent
(rotated to its heading) from that map and feeds it with the agent's state embedding to the same
``MultiPathHead``; the occupancy head predicts every future step's per-class logits. Rendering is
part of ``forward`` (so it is part of any latency measured on the model).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stopnet.baselines.agent_frame import AgentPose, agent_pose
from stopnet.baselines.decoder import AgentDecoder, StateEmbedding, mlp
from stopnet.baselines.render import raster_channels, render_batch
from stopnet.batch import SceneBatch
from stopnet.model.config import ModelConfig
from stopnet.model.output import ModelOutput
from stopnet.model.registry import register_model


def conv_bn(cin: int, cout: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False), nn.BatchNorm2d(cout))


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock: two 3x3 conv-BN, identity (or 1x1 projection) shortcut."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1, self.conv2 = conv_bn(cin, cout, 3, stride), conv_bn(cout, cout, 3)
        self.short = conv_bn(cin, cout, 1, stride) if (stride != 1 or cin != cout) else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv2(F.relu(self.conv1(x))) + self.short(x))


class RasterBackbone(nn.Module):
    """Image [B, C_in, S, S] -> feature map [B, D, S, S] (D = cfg.decoder_channels)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c0 = cfg.backbone_channels[0]
        self.stem = nn.Sequential(conv_bn(raster_channels(cfg.data), c0, 3, 2), nn.ReLU(inplace=True))
        stages, cin = [], c0
        for cout, blocks, stride in zip(cfg.backbone_channels, cfg.backbone_blocks, cfg.backbone_strides):
            stages.append(
                nn.Sequential(
                    *[BasicBlock(cin if i == 0 else cout, cout, stride if i == 0 else 1) for i in range(blocks)]
                )
            )
            cin = cout
        self.stages = nn.ModuleList(stages)
        self.fuse = nn.Sequential(conv_bn(sum(cfg.backbone_channels), cfg.decoder_channels, 1), nn.ReLU(inplace=True))
        self.refine = nn.Sequential(conv_bn(cfg.decoder_channels, cfg.decoder_channels, 3), nn.ReLU(inplace=True))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        S = image.shape[-1]
        x = self.stem(image)  # [B, c0, S/2, S/2]
        size = x.shape[-2:]
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(
                F.interpolate(x, size=size, mode="bilinear", align_corners=False) if x.shape[-2:] != size else x
            )
        x = self.fuse(torch.cat(feats, 1))  # [B, D, S/2, S/2]
        x = F.interpolate(x, size=(S, S), mode="bilinear", align_corners=False)
        return self.refine(x)  # [B, D, S, S]


def agent_patches(features: torch.Tensor, pose: AgentPose, size: int, spacing_m: float, fov_m: float) -> torch.Tensor:
    """Bilinear size x size patches around every agent, rotated to its heading.

    Args:
        features: [B, D, S, S] scene-frame map (row i along +y, col j along +x, ``stopnet.grid``).
    Returns:
        [B, A, D * size * size].
    """
    B, D = features.shape[:2]
    A = pose.xy.shape[1]
    r = (torch.arange(size, dtype=features.dtype, device=features.device) - (size - 1) / 2) * spacing_m
    gx, gy = torch.meshgrid(r, r, indexing="xy")  # agent frame offsets [size, size]
    c, s = pose.cos[..., None, None], pose.sin[..., None, None]
    x = pose.xy[..., 0, None, None] + c * gx - s * gy  # [B, A, size, size] scene frame
    y = pose.xy[..., 1, None, None] + s * gx + c * gy
    half = fov_m / 2
    grid = torch.stack([x / half, y / half], -1).view(
        B, A * size, size, 2
    )  # grid_sample: x -> width (cols), y -> height (rows)
    out = F.grid_sample(
        features, grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )  # [B, D, A*size, size]
    return out.view(B, D, A, size, size).permute(0, 2, 1, 3, 4).reshape(B, A, D * size * size)


@register_model("raster")
class RasterModel(nn.Module):
    """MultiPath-style raster baseline with trajectory and occupancy heads (as ``cfg.variant`` asks)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.data
        D = cfg.decoder_channels
        self.backbone = RasterBackbone(cfg)
        self.occupancy_head = nn.Sequential(
            nn.Conv2d(D, cfg.occupancy_hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(cfg.occupancy_hidden, d.num_occupancy_classes * d.future_steps, 1),
        )
        self.patch = mlp([D * cfg.patch_size**2, cfg.traj_hidden], final_activation=True)
        self.state = StateEmbedding(d.history_steps, cfg.traj_hidden)
        self.decoder = AgentDecoder(2 * cfg.traj_hidden, cfg)
        self.register_buffer("anchors", self.decoder.default_anchors())

    def features(self, batch: SceneBatch) -> torch.Tensor:
        """Render and encode: [B, D, S, S]."""
        return self.backbone(render_batch(batch, self.cfg.data).to(batch.agent_history.device))

    def forward(self, batch: SceneBatch) -> ModelOutput:
        cfg, d = self.cfg, self.cfg.data
        fmap = self.features(batch)
        out = ModelOutput()
        if cfg.predicts_occupancy:
            B, _, S, _ = fmap.shape
            out.occupancy_logits = self.occupancy_head(fmap).view(B, d.num_occupancy_classes, d.future_steps, S, S)
        if cfg.predicts_trajectories:
            pose = agent_pose(batch)
            patch = self.patch(agent_patches(fmap, pose, cfg.patch_size, cfg.patch_spacing_m, d.fov_m))
            traj = self.decoder(torch.cat([patch, self.state(batch, pose)], -1), pose, self.anchors)
            out.anchor_logits, out.trajectories, out.log_std = traj.anchor_logits, traj.trajectories, traj.log_std
        return out
