"""PointNet-style agent-centric encoder (as CBP uses it) + the MultiPath trajectory decoder.

For every target agent the scene is re-encoded in that agent's frame: the history points of the
agent itself and of its N - 1 nearest neighbours, its R_k nearest road points and L_k nearest
traffic lights. A shared PointNet (per-kind input Linear, then a shared MLP, then max-pool over
all the target's points) gives a per-agent world embedding, concatenated with an embedding of the
target's own state history and fed to ``MultiPathHead``. The point count, hence the cost, is
A x (N x H + R_k + L_k): linear in the number of agents.
"""

from __future__ import annotations

import torch
from torch import nn

from stopnet.baselines.agent_frame import (
    AgentPose,
    current_lights,
    gather_rows,
    light_state_one_hot,
    masked_max,
    nearest,
    neighbour_history_features,
    road_type_one_hot,
    to_agent_frame,
)
from stopnet.baselines.decoder import AgentCentricConfig, AgentCentricModel, mlp
from stopnet.batch import SceneBatch
from stopnet.model.registry import register_model
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES


class PointNetEncoder(nn.Module):
    """Per-target PointNet over the target-frame points: -> [B, A, F] world embeddings."""

    def __init__(self, history_steps: int, ac: AgentCentricConfig, out_features: int) -> None:
        super().__init__()
        self.ac = ac
        h = ac.hidden
        agent_in = 14 + history_steps
        self.agent_in = nn.Linear(agent_in, h)
        self.road_in = nn.Linear(2 + NUM_ROAD_TYPES, h)
        self.light_in = nn.Linear(2 + NUM_LIGHT_STATES, h)
        self.shared = mlp([h, 2 * h, out_features], final_activation=True)

    def forward(self, batch: SceneBatch, pose: AgentPose) -> torch.Tensor:
        B, A, H, _ = batch.agent_history.shape
        ac = self.ac
        # Agents: the target and its neighbours, every history step, in the target frame.
        feats, hvalid, _ = neighbour_history_features(batch, pose, ac.num_neighbours)  # [B, A, N, H, .]
        agent_x = self.agent_in(feats).flatten(2, 3)  # [B, A, N*H, h]
        agent_m = hvalid.flatten(2, 3)
        # Road points nearest to each target.
        r_idx, r_mask = nearest(pose.xy, batch.road_points, batch.road_mask, ac.num_road_points)  # [B, A, Rk]
        r_xy = to_agent_frame(gather_rows(batch.road_points, r_idx), pose)  # [B, A, Rk, 2]
        r_type = road_type_one_hot(gather_rows(batch.road_type, r_idx), r_xy.dtype)
        road_x = self.road_in(torch.cat([r_xy, r_type], -1))  # [B, A, Rk, h]
        # Traffic lights at t = 0.
        l_xy, l_state, l_valid = current_lights(batch)
        l_idx, l_mask = nearest(pose.xy, l_xy, l_valid, ac.num_lights)  # [B, A, Lk]
        l_feat = torch.cat(
            [
                to_agent_frame(gather_rows(l_xy, l_idx), pose),
                light_state_one_hot(gather_rows(l_state, l_idx), l_xy.dtype),
            ],
            -1,
        )
        light_x = self.light_in(l_feat)  # [B, A, Lk, h]
        x = torch.cat([agent_x, road_x, light_x], 2)  # [B, A, P, h], P = N*H + Rk + Lk
        mask = torch.cat([agent_m, r_mask, l_mask], 2)  # [B, A, P]
        return masked_max(self.shared(torch.relu(x)), mask, dim=-2)  # [B, A, F]


@register_model("pointnet")
class PointNetModel(AgentCentricModel):
    """CBP-style agent-centric PointNet encoder + per-agent state embedding + MultiPath decoder."""

    encoder_cls = PointNetEncoder
