"""VectorNet-style agent-centric encoder + the MultiPath trajectory decoder.

Polylines, re-encoded in each target agent's frame: the history polylines of the target and its
N - 1 nearest neighbours (one vector per history step, from the previous position to this one)
and its P_k nearest road polyline chunks (one vector per point, to the next point). A polyline
subgraph (3 layers of per-vector MLP + max-pool concatenation, as in VectorNet) gives one feature
per polyline; a global self-attention layer over the target's polylines gives the target's world
embedding (the output at the target's own polyline), concatenated with its state embedding and
fed to ``MultiPathHead``. Cost: A x (N x H + P_k x V) vectors plus A attention rows of N + P_k.
"""

from __future__ import annotations

import torch
from torch import nn

from stopnet.baselines.agent_frame import (
    AgentPose,
    gather_rows,
    masked_max,
    nearest,
    neighbour_history_features,
    polyline_chunks,
    road_type_one_hot,
    to_agent_frame,
)
from stopnet.baselines.decoder import AgentCentricConfig, AgentCentricModel, mlp
from stopnet.batch import SceneBatch
from stopnet.model.registry import register_model
from stopnet.types import NUM_ROAD_TYPES


class SubgraphLayer(nn.Module):
    """One VectorNet subgraph layer: per-vector MLP, then concatenate the polyline's max-pool."""

    def __init__(self, in_features: int, hidden: int) -> None:
        super().__init__()
        self.net = mlp([in_features, hidden], final_activation=True)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x [..., V, F_in], mask [..., V] -> [..., V, 2 * hidden]."""
        h = self.net(x)
        pooled = masked_max(h, mask, dim=-2)  # [..., hidden]
        return torch.cat([h, pooled[..., None, :].expand_as(h)], -1)


class VectorNetEncoder(nn.Module):
    """Per-target polyline subgraphs + global attention -> [B, A, F] world embeddings."""

    def __init__(
        self, history_steps: int, ac: AgentCentricConfig, out_features: int, layers: int = 3, heads: int = 4
    ) -> None:
        super().__init__()
        self.ac = ac
        h = ac.hidden
        self.agent_in = nn.Linear(2 + 14 + history_steps, h)  # previous xy + the step's state features
        self.road_in = nn.Linear(4 + NUM_ROAD_TYPES, h)  # start xy, end xy, type
        self.subgraph = nn.ModuleList([SubgraphLayer(h if i == 0 else 2 * h, h) for i in range(layers)])
        self.project = nn.Linear(2 * h, out_features)
        self.attention = nn.MultiheadAttention(out_features, heads, batch_first=True)
        self.norm = nn.LayerNorm(out_features)

    def polylines(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Vectors x [..., V, h], mask [..., V] -> polyline features [..., F]."""
        for layer in self.subgraph:
            x = layer(x, mask)
        return self.project(masked_max(x, mask, dim=-2))

    def forward(self, batch: SceneBatch, pose: AgentPose) -> torch.Tensor:
        B, A, H, _ = batch.agent_history.shape
        ac = self.ac
        # Agent history polylines of the target and its neighbours, target frame.
        feats, hvalid, nb_mask = neighbour_history_features(batch, pose, ac.num_neighbours)  # [B, A, N, H, 14+H]
        prev_ok = torch.cat([hvalid[..., :1], hvalid[..., :-1]], -1)
        prev = torch.cat([feats[..., :1, :2], feats[..., :-1, :2]], -2)  # position one step earlier
        prev = torch.where(prev_ok[..., None], prev, feats[..., :2])
        agent_vec = self.agent_in(torch.cat([prev, feats], -1))  # [B, A, N, H, h]
        agent_poly = self.polylines(agent_vec, hvalid)  # [B, A, N, F]
        # Road polyline chunks nearest to each target, target frame.
        chunks = polyline_chunks(batch, ac.polyline_points)
        p_idx, p_mask = nearest(pose.xy, chunks.centre, chunks.chunk_mask, ac.num_polylines)  # [B, A, Pk]
        start = to_agent_frame(gather_rows(chunks.start, p_idx), pose)  # [B, A, Pk, V, 2]
        end = to_agent_frame(gather_rows(chunks.end, p_idx), pose)
        rtype = road_type_one_hot(gather_rows(chunks.road_type, p_idx), start.dtype)  # [B, A, Pk, V, 8]
        vmask = gather_rows(chunks.mask, p_idx) & p_mask[..., None]  # [B, A, Pk, V]
        road_poly = self.polylines(self.road_in(torch.cat([start, end, rtype], -1)), vmask)  # [B, A, Pk, F]
        # Global graph: the target's own polyline attends over all its polylines.
        nodes = torch.cat([agent_poly, road_poly], 2).flatten(0, 1)  # [B*A, Q, F]
        node_mask = torch.cat([nb_mask, p_mask], 2).flatten(0, 1)  # [B*A, Q]
        node_mask = node_mask | (torch.arange(node_mask.shape[1], device=node_mask.device) == 0)  # keep a key per row
        query = nodes[:, :1]  # the target itself (neighbours()[..., 0])
        out, _ = self.attention(query, nodes, nodes, key_padding_mask=~node_mask, need_weights=False)
        return self.norm(out[:, 0] + query[:, 0]).view(B, A, -1)  # [B, A, F]


@register_model("vectornet")
class VectorNetModel(AgentCentricModel):
    """VectorNet-style agent-centric encoder + per-agent state embedding + MultiPath decoder."""

    encoder_cls = VectorNetEncoder
