"""Agent-centric re-encoding of a SceneBatch: every agent's own view of the scene, batched.

This is what makes agent-centric models cost O(A): for each of the A target agents the road,
light and neighbour inputs are gathered and transformed into that agent's frame (origin at its
position at t = 0, +x along its heading), as VectorNet and CBP do. All of
it is tensor code over ``[B, A, ...]``: no Python loop over agents.

Dimension letters: B batch, A target agents, N neighbours per target, R road points, P road
polylines (chunks), V points per polyline chunk, L lights, H history steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from stopnet.batch import SceneBatch
from stopnet.scene import AX, AY, HEADING, LENGTH, VX, VY, WIDTH, X, Y
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES, AgentType

NUM_AGENT_TYPES = len(AgentType)


@dataclass
class AgentPose:
    """Each agent's reference pose (at t = 0).

    Attributes:
        xy: float [B, A, 2] position [m] in the scene frame.
        cos, sin: float [B, A] of the heading.
        valid: bool [B, A] a real agent observed at t = 0.
    """

    xy: torch.Tensor
    cos: torch.Tensor
    sin: torch.Tensor
    valid: torch.Tensor

    @property
    def heading(self) -> torch.Tensor:
        return torch.atan2(self.sin, self.cos)


def agent_pose(batch: SceneBatch) -> AgentPose:
    """Every agent's pose at t = 0 (the last history step), the frame the MultiPath decoder and the
    losses use (``stopnet.model.frames.agent_pose``); agents not observed at t = 0 are not valid."""
    cur = batch.agent_history[:, :, -1]  # [B, A, 9]
    ok = batch.agent_history_valid[:, :, -1] & batch.agent_mask
    heading = torch.where(ok, cur[..., HEADING], torch.zeros_like(cur[..., HEADING]))
    xy = torch.where(ok[..., None], cur[..., [X, Y]], torch.zeros_like(cur[..., [X, Y]]))
    return AgentPose(xy=xy, cos=torch.cos(heading), sin=torch.sin(heading), valid=ok)


def to_agent_frame(xy: torch.Tensor, pose: AgentPose) -> torch.Tensor:
    """Positions [B, A, *S, 2] (scene frame, one set per target) -> the same in each target's frame."""
    extra = xy.dim() - 3
    shape = pose.xy.shape[:2] + (1,) * extra
    d = xy - pose.xy.view(*shape, 2)
    c, s = pose.cos.view(shape), pose.sin.view(shape)
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def rotate_to_agent(v: torch.Tensor, pose: AgentPose) -> torch.Tensor:
    """Vectors [B, A, *S, 2] (velocities, offsets) rotated into each target's frame (no shift)."""
    extra = v.dim() - 3
    shape = pose.xy.shape[:2] + (1,) * extra
    c, s = pose.cos.view(shape), pose.sin.view(shape)
    return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], dim=-1)


def agent_to_scene(xy: torch.Tensor, pose: AgentPose) -> torch.Tensor:
    """Inverse of ``to_agent_frame``: [B, A, *S, 2] agent-frame positions -> scene frame."""
    extra = xy.dim() - 3
    shape = pose.xy.shape[:2] + (1,) * extra
    c, s = pose.cos.view(shape), pose.sin.view(shape)
    x, y = xy[..., 0], xy[..., 1]
    out = torch.stack([c * x - s * y, s * x + c * y], dim=-1)
    return out + pose.xy.view(*shape, 2)


def nearest(
    query: torch.Tensor, keys: torch.Tensor, key_mask: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest valid keys of every query.

    Args:
        query: [B, A, 2]; keys: [B, N, 2]; key_mask: bool [B, N].

    Returns:
        idx int64 [B, A, k'] (k' = min(k, N)), mask bool [B, A, k'] (False where fewer valid keys exist).
    """
    B, A, _ = query.shape
    N = keys.shape[1]
    kk = min(k, N)
    if kk == 0:
        return query.new_zeros((B, A, 0), dtype=torch.long), torch.zeros(
            (B, A, 0), dtype=torch.bool, device=query.device
        )
    d2 = (query[:, :, None, :] - keys[:, None, :, :]).square().sum(-1)  # [B, A, N]
    d2 = d2.masked_fill(~key_mask[:, None, :], float("inf"))
    dist, idx = torch.topk(d2, kk, dim=-1, largest=False, sorted=True)
    return idx, torch.isfinite(dist)


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x [B, N, *F], idx [B, A, k] -> [B, A, k, *F]."""
    B, A, k = idx.shape
    tail = x.shape[2:]
    flat = idx.reshape(B, A * k)
    out = x.gather(1, flat.view(B, A * k, *([1] * len(tail))).expand(B, A * k, *tail))
    return out.view(B, A, k, *tail)


def agent_state_features(
    history: torch.Tensor, valid: torch.Tensor, agent_type: torch.Tensor, pose: AgentPose
) -> torch.Tensor:
    """Per-step features of agents' histories in target frames.

    Args:
        history: [B, A, N, H, 9] states of each target's N chosen agents (scene frame).
        valid: bool [B, A, N, H]; agent_type: int64 [B, A, N].

    Returns:
        [B, A, N, H, 14 + H]: x, y, cos/sin relative heading, length, width, vx, vy, ax, ay
        (target frame), agent-type one-hot (4), time one-hot (H). Invalid steps are zeros.
    """
    H = history.shape[-2]
    xy = to_agent_frame(history[..., [X, Y]], pose)
    vel = rotate_to_agent(history[..., [VX, VY]], pose)
    acc = rotate_to_agent(history[..., [AX, AY]], pose)
    rel = history[..., HEADING] - pose.heading.view(*pose.xy.shape[:2], 1, 1)
    type_1h = F.one_hot(agent_type.clamp(0, NUM_AGENT_TYPES - 1), NUM_AGENT_TYPES).to(history.dtype)
    time_1h = torch.eye(H, dtype=history.dtype, device=history.device)
    feats = torch.cat(
        [
            xy,
            torch.cos(rel)[..., None],
            torch.sin(rel)[..., None],
            history[..., [LENGTH, WIDTH]],
            vel,
            acc,
            type_1h[:, :, :, None, :].expand(*valid.shape, NUM_AGENT_TYPES),
            time_1h.expand(*valid.shape, H),
        ],
        dim=-1,
    )
    return feats * valid[..., None]


def road_type_one_hot(road_type: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return F.one_hot(road_type.clamp(0, NUM_ROAD_TYPES - 1), NUM_ROAD_TYPES).to(dtype)


def light_state_one_hot(state: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return F.one_hot(state.clamp(0, NUM_LIGHT_STATES - 1), NUM_LIGHT_STATES).to(dtype)


def current_lights(batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lights at t = 0: positions [B, L, 2], state int64 [B, L], valid bool [B, L]."""
    return batch.light_points[:, :, -1], batch.light_state[:, :, -1], batch.light_valid[:, :, -1]


def masked_max(x: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Max of x [..., N, F] over N (``dim`` = -2) counting only mask [..., N]; 0 where none is valid."""
    filled = x.masked_fill(~mask[..., None], float("-inf"))
    out = filled.amax(dim=dim)
    return torch.where(torch.isfinite(out), out, torch.zeros_like(out))


def neighbours(pose: AgentPose, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each target itself followed by its k - 1 nearest other valid agents (at their reference poses).

    Returns:
        idx int64 [B, A, k'] with idx[..., 0] the target itself, mask bool [B, A, k'].
    """
    B, A, _ = pose.xy.shape
    eye = torch.eye(A, dtype=torch.bool, device=pose.xy.device)
    d2 = (pose.xy[:, :, None, :] - pose.xy[:, None, :, :]).square().sum(-1)  # [B, A, A]
    d2 = d2.masked_fill(~pose.valid[:, None, :] | eye, float("inf"))
    kk = min(k - 1, A - 1)
    dist, idx = torch.topk(d2, kk, dim=-1, largest=False, sorted=True)
    self_idx = torch.arange(A, device=pose.xy.device).expand(B, A)[..., None]
    return torch.cat([self_idx, idx], -1), torch.cat([pose.valid[..., None], torch.isfinite(dist)], -1)


def neighbour_history_features(
    batch: SceneBatch, pose: AgentPose, k: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """History features of each target and its k - 1 nearest agents, in the target's frame.

    Returns:
        feats [B, A, N, H, 14 + H] (``agent_state_features``), valid bool [B, A, N, H],
        neighbour mask bool [B, A, N].
    """
    nb_idx, nb_mask = neighbours(pose, k)  # [B, A, N]
    hist = gather_rows(batch.agent_history, nb_idx)  # [B, A, N, H, 9]
    hvalid = gather_rows(batch.agent_history_valid, nb_idx) & nb_mask[..., None]  # [B, A, N, H]
    feats = agent_state_features(hist, hvalid, gather_rows(batch.agent_type, nb_idx), pose)
    return feats, hvalid, nb_mask


@dataclass
class PolylineChunks:
    """Road polylines cut into chunks of at most V points (scene frame, once per batch).

    Attributes:
        start, end: float [B, P, V, 2] each point and the next point of its polyline (itself at the end).
        road_type: int64 [B, P, V].
        mask: bool [B, P, V] a real point.
        centre: float [B, P, 2] mean of the chunk's points.
        chunk_mask: bool [B, P] the chunk has points.
    """

    start: torch.Tensor
    end: torch.Tensor
    road_type: torch.Tensor
    mask: torch.Tensor
    centre: torch.Tensor
    chunk_mask: torch.Tensor


def polyline_chunks(batch: SceneBatch, max_points: int) -> PolylineChunks:
    """Cut every road polyline (consecutive points sharing ``road_polyline_id``) into chunks of ``max_points``."""
    pts, pid, mask = batch.road_points, batch.road_polyline_id, batch.road_mask  # [B, R, 2], [B, R], [B, R]
    B, R, _ = pts.shape
    V = max_points
    dev = pts.device
    if R == 0:
        z = pts.new_zeros((B, 0, V, 2))
        return PolylineChunks(
            z, z, pid.new_zeros((B, 0, V)), mask.new_zeros((B, 0, V)), pts.new_zeros((B, 0, 2)), mask.new_zeros((B, 0))
        )
    same_next = torch.zeros_like(mask)
    same_next[:, :-1] = (pid[:, 1:] == pid[:, :-1]) & mask[:, 1:] & mask[:, :-1]
    nxt = torch.cat([pts[:, 1:], pts[:, -1:]], 1)
    end = torch.where(same_next[..., None], nxt, pts)
    first = torch.ones_like(mask)
    first[:, 1:] = ~((pid[:, 1:] == pid[:, :-1]) & mask[:, :-1])
    r = torch.arange(R, device=dev).expand(B, R)
    start_pos = torch.where(first, r, torch.zeros_like(r)).cummax(1).values
    pos_in = r - start_pos  # index of the point within its polyline
    chunk_start = (first | (pos_in % V == 0)) & mask
    chunk = chunk_start.long().cumsum(1) - 1  # [B, R]
    P = max(int(chunk.max()) + 1, 1)
    slot = pos_in % V
    flat = (torch.arange(B, device=dev)[:, None] * P + chunk.clamp(min=0)) * V + slot  # [B, R]
    flat = torch.where(mask, flat, torch.full_like(flat, B * P * V))  # padding -> a dump slot

    def scatter(values: torch.Tensor, fill: float | int | bool) -> torch.Tensor:
        tail = values.shape[2:]
        out = values.new_full((B * P * V + 1, *tail), fill)
        out[flat.reshape(-1)] = values.reshape(B * R, *tail)
        return out[:-1].view(B, P, V, *tail)

    start = scatter(pts, 0.0)
    end_c = scatter(end, 0.0)
    rtype = scatter(batch.road_type, 0)
    pmask = scatter(mask, False)
    n = pmask.sum(-1)  # [B, P]
    centre = (start * pmask[..., None]).sum(2) / n.clamp(min=1)[..., None]
    return PolylineChunks(start, end_c, rtype, pmask, centre, n > 0)
