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


def from_agent_frame(xy: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Agent-frame points [B, A, ..., 2] -> scene frame; origin [B, A, 2], heading [B, A]."""
    extra = xy.dim() - 3
    o = origin.reshape(*origin.shape[:2], *([1] * extra), 2)
    h = heading.reshape(*heading.shape[:2], *([1] * extra))
    return rotate(xy, torch.cos(h), torch.sin(h)) + o


def std_to_scene_frame(log_std: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Agent-frame log stds [B, A, ..., 2] (along, across heading) -> log stds of the scene-frame x/y marginals."""
    extra = log_std.dim() - 3
    h = heading.reshape(*heading.shape[:2], *([1] * extra))
    c2, s2 = torch.cos(h) ** 2, torch.sin(h) ** 2
    var = torch.exp(2 * log_std)
    var_x = c2 * var[..., 0] + s2 * var[..., 1]
    var_y = s2 * var[..., 0] + c2 * var[..., 1]
    return 0.5 * torch.log(torch.stack([var_x, var_y], dim=-1))
