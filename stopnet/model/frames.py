"""Torch helpers between the scene frame and each agent's frame (origin at its t = 0 centre, +x along its heading)."""

from __future__ import annotations

import torch

from stopnet.scene import HEADING, X, Y


def agent_pose(agent_history: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[B, A, H, 9] history -> (origin [B, A, 2], heading [B, A]) at the last (t = 0) step."""
    cur = agent_history[:, :, -1]  # [B, A, 9]
    return cur[..., [X, Y]], cur[..., HEADING]


def rotate(xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate [..., 2] vectors by an angle given as cos/sin broadcastable to [...]."""
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


def to_agent_frame(xy: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Scene-frame points [B, A, ..., 2] -> agent frame; origin [B, A, 2], heading [B, A]."""
    extra = xy.dim() - 3  # dims between A and the xy axis
    o = origin.reshape(*origin.shape[:2], *([1] * extra), 2)
    h = heading.reshape(*heading.shape[:2], *([1] * extra))
    return rotate(xy - o, torch.cos(h), -torch.sin(h))


def _per_agent_matmul(values: torch.Tensor, matrix: torch.Tensor) -> torch.Tensor:
    """[B, A, ..., 2] row vectors times a per-agent [B, A, 2, 2] matrix (one batched GEMM, not element-wise ops)."""
    B, A = matrix.shape[:2]
    return torch.matmul(values.reshape(B, A, -1, 2), matrix).reshape(values.shape)


def from_agent_frame(xy: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Agent-frame points [B, A, ..., 2] -> scene frame; origin [B, A, 2], heading [B, A]."""
    c, s = torch.cos(heading), torch.sin(heading)
    rotation = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)  # [B, A, 2, 2]: p @ R
    o = origin.reshape(*origin.shape[:2], *([1] * (xy.dim() - 3)), 2)
    return _per_agent_matmul(xy, rotation) + o


def std_to_scene_frame(log_std: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Agent-frame log stds [B, A, ..., 2] (along, across heading) -> log stds of the scene-frame x/y marginals.

    var_x = c^2 var_along + s^2 var_across, var_y = s^2 var_along + c^2 var_across.
    """
    c2, s2 = torch.cos(heading) ** 2, torch.sin(heading) ** 2
    mix = torch.stack([torch.stack([c2, s2], -1), torch.stack([s2, c2], -1)], -2)  # [B, A, 2, 2]
    return 0.5 * torch.log(_per_agent_matmul(torch.exp(2 * log_std), mix))
