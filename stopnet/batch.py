"""Batching Scenes: pad A, R, L to the largest scene and carry masks.

Padded agents have every ``*_valid`` entry False and ``agent_mask`` False; padded road and light
points have ``road_mask`` / ``light_valid`` False. Downstream code must use these masks, and
``tests/test_batch.py`` proves that adding padding changes no result.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from stopnet.errors import SceneError
from stopnet.scene import Scene


@dataclass
class SceneBatch:
    """A padded batch of B scenes as torch tensors.

    Attributes:
        agent_history: float32 [B, A, H, 9]
        agent_history_valid: bool [B, A, H]
        agent_future: float32 [B, A, T, 3]
        agent_future_valid: bool [B, A, T]
        agent_type: int64 [B, A]
        agent_is_ego: bool [B, A]
        agent_mask: bool [B, A] a real (not padded) agent
        road_points: float32 [B, R, 2]
        road_type: int64 [B, R]
        road_polyline_id: int64 [B, R] (-1 for padding)
        road_mask: bool [B, R]
        light_points: float32 [B, L, H, 2]
        light_state: int64 [B, L, H]
        light_valid: bool [B, L, H]
    """

    agent_history: torch.Tensor
    agent_history_valid: torch.Tensor
    agent_future: torch.Tensor
    agent_future_valid: torch.Tensor
    agent_type: torch.Tensor
    agent_is_ego: torch.Tensor
    agent_mask: torch.Tensor
    road_points: torch.Tensor
    road_type: torch.Tensor
    road_polyline_id: torch.Tensor
    road_mask: torch.Tensor
    light_points: torch.Tensor
    light_state: torch.Tensor
    light_valid: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.agent_history.shape[0])

    def to(self, device: torch.device | str) -> SceneBatch:
        return SceneBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


def _pad(arrays: list[np.ndarray], length: int, fill: float | int | bool = 0) -> np.ndarray:
    """Stack arrays [N_b, ...] padded along axis 0 to ``length`` -> [B, length, ...]."""
    tail = arrays[0].shape[1:]
    out = np.full((len(arrays), length, *tail), fill, dtype=arrays[0].dtype)
    for b, a in enumerate(arrays):
        out[b, : a.shape[0]] = a
    return out


def collate_scenes(scenes: list[Scene], min_agents: int = 0, min_road: int = 0, min_lights: int = 0) -> SceneBatch:
    """Pad and stack scenes into a SceneBatch; every scene must share H and T.

    Args:
        scenes: B scenes, all in the same frame convention.
        min_agents, min_road, min_lights: pad to at least this many (tests use it to add padding).
    """
    if not scenes:
        raise SceneError("collate_scenes got an empty list of scenes")
    H, T = scenes[0].history_steps, scenes[0].future_steps
    for s in scenes:
        if (s.history_steps, s.future_steps) != (H, T):
            raise SceneError(
                f"collate_scenes: scene {s.meta.scene_id!r} has H={s.history_steps}, T={s.future_steps}, "
                f"but the first scene has H={H}, T={T}"
            )
    A = max(min_agents, max(s.num_agents for s in scenes))
    R = max(min_road, max(s.road_points.shape[0] for s in scenes))
    L = max(min_lights, max(s.light_points.shape[0] for s in scenes))

    def col(name: str) -> list[np.ndarray]:
        return [getattr(s, name) for s in scenes]

    t = torch.from_numpy
    return SceneBatch(
        agent_history=t(_pad(col("agent_history"), A)),
        agent_history_valid=t(_pad(col("agent_history_valid"), A, False)),
        agent_future=t(_pad(col("agent_future"), A)),
        agent_future_valid=t(_pad(col("agent_future_valid"), A, False)),
        agent_type=t(_pad(col("agent_type"), A).astype(np.int64)),
        agent_is_ego=t(_pad(col("agent_is_ego"), A, False)),
        agent_mask=t(_pad([np.ones(s.num_agents, bool) for s in scenes], A, False)),
        road_points=t(_pad(col("road_points"), R)),
        road_type=t(_pad(col("road_type"), R).astype(np.int64)),
        road_polyline_id=t(_pad(col("road_polyline_id"), R, -1).astype(np.int64)),
        road_mask=t(_pad([np.ones(s.road_points.shape[0], bool) for s in scenes], R, False)),
        light_points=t(_pad(col("light_points"), L)),
        light_state=t(_pad(col("light_state"), L).astype(np.int64)),
        light_valid=t(_pad(col("light_valid"), L, False)),
    )
