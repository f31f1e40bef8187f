"""Raster (BEV image) whole-scene baseline: render, CNN, then StopNet's own heads.

The scene is rendered at the occupancy resolution (paper: 400 x 400; ``stopnet.baselines.render``)
and fed to a MultiPath-style CNN: a stride-2 conv stem, then the same ResNet backbone, occupancy head,
per-agent 11 x 11 patch encoder and ``MultiPathHead`` as StopNet (``RasterModel`` reuses StopNet's
modules and methods and replaces only its input encoder). So Table II's raster-vs-sparse comparison is about
the input representation alone. Rendering is part of ``forward`` (its ENCODER stage, with the stem).
"""

from __future__ import annotations

import torch
from torch import nn

from stopnet.baselines.render import raster_channels, render_batch
from stopnet.batch import SceneBatch
from stopnet.model.backbone import ResNetBackbone
from stopnet.model.config import ModelConfig
from stopnet.model.output import ModelOutput
from stopnet.model.registry import register_model
from stopnet.model.stopnet import StopNet
from stopnet.prediction import BACKBONE, ENCODER, StageClock


class RasterStem(nn.Module):
    """Rendered image [B, C_in, S, S] -> [B, c0, S/2, S/2] (3 x 3 stride-2 conv, BatchNorm, ReLU)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c0 = cfg.backbone_channels[0]
        self.conv = nn.Conv2d(raster_channels(cfg.data), c0, 3, stride=2, padding=1, bias=False)
        self.norm = nn.BatchNorm2d(c0)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.norm(self.conv(image)))


@register_model("raster")
class RasterModel(nn.Module):
    """MultiPath-style raster baseline: StopNet's backbone and heads behind the rendered-image encoder.

    It borrows StopNet's ``decode_features`` and ``heads`` (and its head modules) rather than
    subclassing it, so code that special-cases ``StopNet`` (points + pillars) never sees a raster model.
    """

    decode_features = StopNet.decode_features
    heads = StopNet.heads

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        donor = StopNet(cfg)  # the heads, built exactly as StopNet builds them
        self.register_buffer("anchors", donor.anchors.clone())
        self.encoder = RasterStem(cfg)
        self.backbone = ResNetBackbone(
            cfg.backbone_channels[0],
            cfg.backbone_channels,
            cfg.backbone_blocks,
            cfg.backbone_strides,
            cfg.decoder_channels,
            cfg.data.occupancy_size,
        )
        self.occupancy_head = donor.occupancy_head
        self.patch_encoder = donor.patch_encoder
        self.trajectory_head = donor.trajectory_head

    def render(self, batch: SceneBatch) -> torch.Tensor:
        """[B, C_in, S, S] input image (``stopnet.baselines.render.render_batch``)."""
        return render_batch(batch, self.cfg.data).to(batch.agent_history.device)

    def encode(self, batch: SceneBatch) -> torch.Tensor:
        """Batch -> scene features ++ current occupancy [B, D + C, H, W]."""
        return self.decode_features(self.encoder(self.render(batch)), batch)

    def forward(self, batch: SceneBatch, timing: dict[str, float] | None = None) -> ModelOutput:
        """Batch -> ModelOutput; ``timing``, when given, accumulates the wall time [s] of each stage."""
        clock = StageClock(timing, cuda=batch.agent_history.is_cuda)
        x = self.encoder(self.render(batch))  # [B, c0, S/2, S/2]
        clock(ENCODER)
        scene = self.decode_features(x, batch)
        clock(BACKBONE)
        return self.heads(scene, batch, clock)
