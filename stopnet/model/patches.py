"""Per-agent features for the trajectory decoder: an 11 x 11 patch of the scene features per agent.

The patch is sampled bilinearly (``grid_sample``) on a square of ``patch_size`` x ``patch_size``
points ``spacing_m`` apart, centred on the agent's t = 0 position and rotated to its heading, then
reduced by two strided convs (no BatchNorm, so agents never interact) and a Linear. The agent's
current state in its own frame is concatenated (``agent_state_features``), and optionally an
embedding of its whole history in its own frame (``ModelConfig.agent_history_in_head``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stopnet.baselines import agent_frame
from stopnet.baselines.decoder import StateEmbedding
from stopnet.batch import SceneBatch
from stopnet.grid import Grid
from stopnet.model.frames import agent_pose, rotate
from stopnet.model.points import EXTENT_SCALE, NUM_AGENT_TYPES, VELOCITY_SCALE
from stopnet.scene import AX, AY, HEADING, LENGTH, VX, VY, WIDTH

NUM_AGENT_STATE = 6 + NUM_AGENT_TYPES


def agent_state_features(batch: SceneBatch) -> torch.Tensor:
    """[B, A, 10]: t = 0 velocity and acceleration in the agent frame, length, width (scaled), class one-hot."""
    cur = batch.agent_history[:, :, -1]  # [B, A, 9]
    c, s = torch.cos(cur[..., HEADING]), torch.sin(cur[..., HEADING])
    v = rotate(cur[..., [VX, VY]], c, -s) / VELOCITY_SCALE  # [B, A, 2]
    a = rotate(cur[..., [AX, AY]], c, -s) / VELOCITY_SCALE
    ext = cur[..., [LENGTH, WIDTH]] / EXTENT_SCALE
    cls = F.one_hot(batch.agent_type.clamp(0, NUM_AGENT_TYPES - 1), NUM_AGENT_TYPES).float()
    out = torch.cat([v, a, ext, cls], -1)
    return out * batch.agent_history_valid[:, :, -1, None]


def patch_offsets(size: int, spacing_m: float, like: torch.Tensor) -> torch.Tensor:
    """[size] offsets [m] of a patch's rows and columns from its centre, ``spacing_m`` apart (dtype/device of ``like``)."""
    return (torch.arange(size, device=like.device, dtype=like.dtype) - (size - 1) / 2) * spacing_m


def sample_patches(
    features: torch.Tensor, grid: Grid, origin: torch.Tensor, heading: torch.Tensor, size: int, spacing_m: float
) -> torch.Tensor:
    """Bilinear patches [B, A, D, size, size] of features [B, D, H, W] around agents (origin [B, A, 2], heading [B, A]).

    Patch row r runs along the agent's left (+y of its frame), column c along its heading.

    ATen's CPU ``grid_sample`` parallelises over the batch only, so for a single scene on the CPU the
    agents are split into one chunk per thread, every chunk reading the same map through a stride-0
    ``expand`` (no copy; the same values).
    """
    B, D, _, _ = features.shape
    A = origin.shape[1]
    g = patch_offsets(size, spacing_m, features)
    gy, gx = torch.meshgrid(g, g, indexing="ij")
    local = torch.stack([gx, gy], -1)  # [size, size, 2] agent frame [m]
    c, s = torch.cos(heading)[..., None, None], torch.sin(heading)[..., None, None]  # [B, A, 1, 1]
    xy = rotate(local, c, s) + origin[:, :, None, None]  # [B, A, size, size, 2] scene frame
    norm = grid.normalized(xy)  # [B, A, size, size, 2] grid_sample's coordinates
    chunks = torch.get_num_threads() if (B == 1 and features.device.type == "cpu") else 1
    chunks = max(1, min(chunks, A))
    per = -(-A // chunks)  # agents per chunk (the last one padded)
    norm = F.pad(norm, (0, 0, 0, 0, 0, 0, 0, per * chunks - A)).reshape(B * chunks, per * size, size, 2)
    out = F.grid_sample(
        features.expand(B * chunks, -1, -1, -1), norm, mode="bilinear", padding_mode="zeros", align_corners=False
    )  # [B * chunks, D, per * size, size]
    out = out.view(B * chunks, D, per, size, size).transpose(1, 2)  # [B * chunks, per, D, size, size]
    if chunks == 1:
        return out  # a view
    return out.reshape(B, chunks * per, D, size, size)[:, :A]


class AgentPatchEncoder(nn.Module):
    """Scene features [B, D, H, W] -> per-agent features [B, A, out_features].

    The FC's input is [conv output (ch * p * p), t = 0 state (NUM_AGENT_STATE, if ``with_state``),
    history embedding (out_features, if ``history_steps``)], in that order.
    """

    def __init__(
        self,
        in_channels: int,
        out_features: int,
        grid: Grid,
        size: int,
        spacing_m: float,
        with_state: bool,
        history_steps: int | None = None,
    ) -> None:
        super().__init__()
        self.grid, self.size, self.spacing_m, self.with_state = grid, size, spacing_m, with_state
        ch = 32
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, ch, 3, stride=2, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(ch, ch, 3, stride=2, padding=1),
            nn.ReLU(inplace=True),
        )
        reduced = (size + 1) // 2
        reduced = (reduced + 1) // 2
        extra = NUM_AGENT_STATE if with_state else 0
        self.history = None if history_steps is None else StateEmbedding(history_steps, out_features)
        extra += 0 if self.history is None else out_features
        self.fc = nn.Sequential(nn.Linear(ch * reduced * reduced + extra, out_features), nn.ReLU(inplace=True))
        self.out_features = out_features

    def forward(self, features: torch.Tensor, batch: SceneBatch) -> torch.Tensor:
        B, A = batch.agent_mask.shape
        origin, heading = agent_pose(batch.agent_history)
        patches = sample_patches(features, self.grid, origin, heading, self.size, self.spacing_m)  # [B, A, D, P, P]
        x = self.convs(patches.flatten(0, 1))  # [B * A, ch, p, p]
        x = x.reshape(B, A, -1)  # [B, A, ch * p * p]
        if self.with_state:
            x = torch.cat([x, agent_state_features(batch)], -1)
        if self.history is not None:
            x = torch.cat([x, self.history_features(batch).to(x.dtype)], -1)
        return self.fc(x)  # [B, A, out_features]

    def history_features(self, batch: SceneBatch) -> torch.Tensor:
        """[B, A, out_features]: the embedding of each agent's history in its own t = 0 frame."""
        return self.history(batch, agent_frame.agent_pose(batch))  # [B, A, out_features]
