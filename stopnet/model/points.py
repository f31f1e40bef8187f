"""The sparse whole-scene input: agent, road and traffic-light points with their features.

Every agent box contributes ``points_per_side x points_per_side`` points uniformly inside it at every
valid history step; road points (resampled along their polylines when
``ModelConfig.road_point_spacing_m`` is set, ``densify_roads``) and light points contribute one point each. Points outside the
FOV are dropped and counted (never moved to a border pillar); padded entries never contribute.

Per-point feature layout (``feature_layout``), in this order:

    xy           2   point position / POSITION_SCALE                      (per point)
    --- the rest depends only on the point's source (one agent step, road point, light step) ---
    state       10   agent centre x, y, sin, cos heading, length, width, vx, vy, ax, ay (scaled)
    agent_class  4   AgentType one-hot
    time         H   history-step one-hot (agents and lights)
    road_type    R   RoadType one-hot
    light_state  L   LightState one-hot
    kind         3   agent / road / light one-hot

Because the first FC of the pillar encoder is linear, ``W @ [xy, source]`` = ``W_xy @ xy + W_src @
source``: the source part can be computed once per agent step and shared by its points (the
inference fast path, ``stopnet.fast``, does this); ``agent_source_features`` etc. are public for that reason.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from stopnet.batch import SceneBatch
from stopnet.model.config import ModelConfig
from stopnet.model.frames import rotate
from stopnet.scene import AX, AY, HEADING, LENGTH, VX, VY, WIDTH, X, Y
from stopnet.types import NUM_LIGHT_STATES, NUM_ROAD_TYPES, AgentType

POSITION_SCALE = 20.0  # [m]
EXTENT_SCALE = 5.0  # [m]
VELOCITY_SCALE = 10.0  # [m/s]
ACCELERATION_SCALE = 5.0  # [m/s^2]
NUM_AGENT_TYPES = len(AgentType)
KIND_AGENT, KIND_ROAD, KIND_LIGHT = 0, 1, 2  # offsets in the "kind" one-hot
_MAX_SAMPLES_PER_SEGMENT = 256


def feature_layout(cfg: ModelConfig) -> dict[str, slice]:
    """Name -> slice of each feature group in a point's feature vector (see the module docstring)."""
    sizes = {
        "xy": 2,
        "state": 10,
        "agent_class": NUM_AGENT_TYPES,
        "time": cfg.data.history_steps,
        "road_type": NUM_ROAD_TYPES,
        "light_state": NUM_LIGHT_STATES,
        "kind": 3,
    }
    out, start = {}, 0
    for name, n in sizes.items():
        out[name] = slice(start, start + n)
        start += n
    return out


def num_point_features(cfg: ModelConfig) -> int:
    return feature_layout(cfg)["kind"].stop


@dataclass
class PointSet:
    """The valid, in-FOV points of a batch, flattened over the batch.

    Attributes:
        xy: float32 [P, 2] scene-frame positions [m].
        features: float32 [P, F] per-point features (``feature_layout``).
        batch_index: int64 [P] scene of each point.
        num_dropped: int64 [B] real points of each scene that fell outside the FOV.
        batch_size: B.
    """

    xy: torch.Tensor
    features: torch.Tensor
    batch_index: torch.Tensor
    num_dropped: torch.Tensor
    batch_size: int


def _source_block(cfg: ModelConfig, n: torch.Size, device: torch.device, kind: int) -> torch.Tensor:
    """Zeros [*n, F - 2] with the kind one-hot set: the source part of a feature vector."""
    lay = feature_layout(cfg)
    out = torch.zeros(*n, num_point_features(cfg) - 2, device=device)
    out[..., lay["kind"].start - 2 + kind] = 1.0
    return out


def _put(block: torch.Tensor, cfg: ModelConfig, name: str, values: torch.Tensor) -> None:
    s = feature_layout(cfg)[name]
    block[..., s.start - 2 : s.stop - 2] = values


def lattice_offsets(n: int, like: torch.Tensor) -> torch.Tensor:
    """[n] offsets in box units, in (-0.5, 0.5), of the n points per side sampled along a box axis."""
    return (torch.arange(n, device=like.device, dtype=like.dtype) + 0.5) / n - 0.5


def agent_box_points(batch: SceneBatch, cfg: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Interior points of every agent box at every history step.

    Returns:
        xy float32 [B, A, H, S, 2] (S = points_per_side^2) and valid bool [B, A, H, S] (observed, real agent).
    """
    n = cfg.points_per_side
    hist = batch.agent_history  # [B, A, H, 9]
    g = lattice_offsets(n, hist)  # [n]
    gu, gv = torch.meshgrid(g, g, indexing="ij")
    unit = torch.stack([gu.reshape(-1), gv.reshape(-1)], -1)  # [S, 2] in box units
    local = unit * hist[..., None, [LENGTH, WIDTH]]  # [B, A, H, S, 2] box frame [m]
    h = hist[..., HEADING, None]  # [B, A, H, 1]
    xy = rotate(local, torch.cos(h), torch.sin(h)) + hist[..., None, [X, Y]]  # [B, A, H, S, 2]
    valid = (batch.agent_history_valid & batch.agent_mask[..., None])[..., None].expand(xy.shape[:-1])
    return xy, valid


def agent_state_source(states: torch.Tensor) -> torch.Tensor:
    """Agent states [..., 9] (``stopnet.scene`` columns) -> their "state" feature group [..., 10] (scaled)."""
    heading = states[..., HEADING]
    return torch.stack(
        [
            states[..., X] / POSITION_SCALE,
            states[..., Y] / POSITION_SCALE,
            torch.sin(heading),
            torch.cos(heading),
            states[..., LENGTH] / EXTENT_SCALE,
            states[..., WIDTH] / EXTENT_SCALE,
            states[..., VX] / VELOCITY_SCALE,
            states[..., VY] / VELOCITY_SCALE,
            states[..., AX] / ACCELERATION_SCALE,
            states[..., AY] / ACCELERATION_SCALE,
        ],
        -1,
    )


def agent_source_features(batch: SceneBatch, cfg: ModelConfig) -> torch.Tensor:
    """float32 [B, A, H, F - 2]: the source part of every agent-step's points."""
    hist = batch.agent_history  # [B, A, H, 9]
    B, A, H, _ = hist.shape
    out = _source_block(cfg, hist.shape[:3], hist.device, KIND_AGENT)
    _put(out, cfg, "state", agent_state_source(hist))
    agent_class = F.one_hot(batch.agent_type.clamp(0, NUM_AGENT_TYPES - 1), NUM_AGENT_TYPES).float()  # [B, A, 4]
    _put(out, cfg, "agent_class", agent_class[:, :, None].expand(B, A, H, -1))
    _put(out, cfg, "time", torch.eye(H, device=hist.device).expand(B, A, H, H))
    return out


def road_source_features(batch: SceneBatch, cfg: ModelConfig) -> torch.Tensor:
    """float32 [B, R, F - 2]: the source part of every road point."""
    out = _source_block(cfg, batch.road_points.shape[:2], batch.road_points.device, KIND_ROAD)
    _put(out, cfg, "road_type", F.one_hot(batch.road_type.clamp(0, NUM_ROAD_TYPES - 1), NUM_ROAD_TYPES).float())
    return out


def light_source_features(batch: SceneBatch, cfg: ModelConfig) -> torch.Tensor:
    """float32 [B, L, H, F - 2]: the source part of every light point at every history step."""
    B, L, H, _ = batch.light_points.shape
    out = _source_block(cfg, batch.light_points.shape[:3], batch.light_points.device, KIND_LIGHT)
    _put(out, cfg, "time", torch.eye(H, device=out.device).expand(B, L, H, H))
    state = F.one_hot(batch.light_state.clamp(0, NUM_LIGHT_STATES - 1), NUM_LIGHT_STATES).float()  # [B, L, H, 4]
    _put(out, cfg, "light_state", state)
    return out


def _flatten(xy: torch.Tensor, valid: torch.Tensor, source: torch.Tensor, cfg: ModelConfig) -> tuple:
    """Keep valid in-FOV points of one kind: xy [B, ..., 2], valid [B, ...], source [B, ..., F-2] broadcastable
    to valid's shape by trailing expansion -> (xy [P, 2], features [P, F], batch_index [P], dropped [B])."""
    inside = cfg.data.pillar_grid.contains(xy)
    keep = valid & inside
    dropped = (valid & ~inside).flatten(1).sum(1)  # [B]
    idx = keep.nonzero(as_tuple=True)  # one index tensor per dim of valid
    src = source[idx[: source.dim() - 1]]  # [P, F-2] gathered from the source's own (coarser) shape
    pxy = xy[idx]  # [P, 2]
    return pxy, torch.cat([pxy / POSITION_SCALE, src], -1), idx[0], dropped


def road_samples(batch: SceneBatch, step_m: float) -> tuple[torch.Tensor, ...]:
    """Points every ``step_m`` (or closer) along each road polyline, batch-major.

    Returns:
        xy [N, 2], road type [N], polyline id [N], batch index [N] (sorted); a polyline's points
        include both its ends, and a lone point stays one point.
    """
    pts, pid, mask = batch.road_points, batch.road_polyline_id, batch.road_mask
    B, R, _ = pts.shape
    if R == 0:
        z = torch.zeros(0, dtype=torch.long, device=pts.device)
        return pts.new_zeros((0, 2)), z, z, z
    b_idx = torch.arange(B, device=pts.device).view(B, 1).expand(B, R)
    # Segment r -> r + 1 when both belong to the same polyline; the last point of a polyline is a 0-length segment.
    same = torch.zeros_like(mask)
    same[:, :-1] = (pid[:, 1:] == pid[:, :-1]) & mask[:, 1:] & mask[:, :-1]
    nxt = torch.cat([pts[:, 1:], pts[:, -1:]], 1)
    seg = torch.where(same[..., None], nxt, pts) - pts
    n = (seg.norm(dim=-1) / step_m).ceil().long().clamp(1, _MAX_SAMPLES_PER_SEGMENT)  # [B, R]
    keep = mask.reshape(-1)
    start, seg, n = pts.reshape(-1, 2)[keep], seg.reshape(-1, 2)[keep], n.reshape(-1)[keep]
    rtype, rpid, bb = batch.road_type.reshape(-1)[keep], pid.reshape(-1)[keep], b_idx.reshape(-1)[keep]
    owner = torch.repeat_interleave(torch.arange(n.numel(), device=pts.device), n)  # [N] segment of each sample
    first = torch.cumsum(n, 0) - n
    frac = (torch.arange(owner.numel(), device=pts.device) - first[owner]).to(pts.dtype) / n[owner].to(pts.dtype)
    return start[owner] + seg[owner] * frac[:, None], rtype[owner], rpid[owner], bb[owner]


def densify_roads(batch: SceneBatch, step_m: float | None) -> SceneBatch:
    """``batch`` with its road points resampled every ``step_m`` along each polyline (``road_samples``),
    re-padded to the largest scene; the batch itself when ``step_m`` is None."""
    if step_m is None or batch.road_points.shape[1] == 0:
        return batch
    xy, rtype, rpid, bb = road_samples(batch, step_m)
    B = batch.batch_size
    counts = torch.bincount(bb, minlength=B)  # [B]
    slot = torch.arange(bb.numel(), device=bb.device) - (torch.cumsum(counts, 0) - counts)[bb]
    R = int(counts.max())
    out = {
        "road_points": xy.new_zeros((B, R, 2)),
        "road_type": rtype.new_zeros((B, R)),
        "road_polyline_id": rpid.new_full((B, R), -1),
        "road_mask": torch.zeros((B, R), dtype=torch.bool, device=bb.device),
    }
    for name, values in zip(out, (xy, rtype, rpid, True)):
        out[name][bb, slot] = values
    return dataclasses.replace(batch, **out)


def build_points(batch: SceneBatch, cfg: ModelConfig) -> PointSet:
    """The whole-scene point set of a batch (agents at every valid step, road points, light points)."""
    batch = densify_roads(batch, cfg.road_point_spacing_m)
    axy, avalid = agent_box_points(batch, cfg)  # [B, A, H, S, 2], [B, A, H, S]
    parts = [
        _flatten(axy, avalid, agent_source_features(batch, cfg), cfg),
        _flatten(batch.road_points, batch.road_mask, road_source_features(batch, cfg), cfg),
        _flatten(batch.light_points, batch.light_valid, light_source_features(batch, cfg), cfg),
    ]
    return PointSet(
        xy=torch.cat([p[0] for p in parts]),
        features=torch.cat([p[1] for p in parts]),
        batch_index=torch.cat([p[2] for p in parts]),
        num_dropped=sum(p[3] for p in parts),
        batch_size=batch.batch_size,
    )
