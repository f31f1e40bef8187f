"""Pedestrians: a walk over the sidewalk graph with a social-force model.

Pedestrians walk from node to node of the sidewalk graph, cross at crosswalks during the walk
phase, and a share of jaywalkers cross mid-block now and then. Their motion is a social force:
goal attraction, repulsion from the k nearest pedestrians with a sidestep to the right, and
repulsion from the nearest vehicle boxes and the ego. Notation: n pedestrians, k neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from envs.background import EgoObstacle
from envs.lights import walk_allowed
from envs.urban_map import EDGE_CROSSWALK

if TYPE_CHECKING:
    from envs.world import CrowdWorld


@dataclass(frozen=True)
class SocialForceConfig:
    """Social-force pedestrian model parameters (Helbing & Molnar 1995)."""

    tau: float = 0.5  # [s] relaxation time
    radius: float = 0.3  # [m] body radius
    ped_strength: float = 3.0  # [m/s^2]
    ped_range: float = 0.3  # [m]
    sidestep: float = 1.5  # [m/s^2] step to the right when someone is ahead (anticipation)
    sidestep_range: float = 1.0  # [m] decay of the sidestep with distance
    vehicle_strength: float = 8.0  # [m/s^2]
    vehicle_range: float = 0.5  # [m]
    neighbours: int = 8
    reach: float = 4.0  # [m] neighbour search radius
    max_force: float = 15.0  # [m/s^2]
    max_speed: float = 2.2  # [m/s]


def step_pedestrians(
    w: CrowdWorld, idx: np.ndarray, dt: float, ego: EgoObstacle | None, tree: cKDTree, lanes: tuple
) -> None:
    """Advance the pedestrians in slots ``idx`` [n] of ``w`` by ``dt`` [s] (walk the sidewalk graph, social force).

    Args:
        tree: k-d tree of the pedestrians' positions at the start of the step (entries in ``idx`` order).
        lanes: (k-d tree, slots) of the lane agents at the start of the step.
    """
    m, sf = w.map, w.config.social
    walk = walk_allowed(w.config.lights, w.time, w.light_offsets)
    pos, vel = w.pos[idx], w.vel[idx]
    n = idx.size
    # Arrivals at the target node: pick the next edge (no U-turn unless at a dead end).
    tgt_xy = np.where(w.jay_mode[idx, None], w.jay_target[idx], m.node_xy[w.tgt_node[idx]])
    arrived = np.linalg.norm(tgt_xy - pos, axis=-1) < 0.7
    jay_done = arrived & w.jay_mode[idx]
    if jay_done.any():
        a = idx[jay_done]
        e = w.jay_edge[a]
        flip = w.rng.random(a.size) < 0.5
        p, q = m.block_edges[e, 0], m.block_edges[e, 1]
        w.prev_node[a], w.tgt_node[a] = np.where(flip, q, p), np.where(flip, p, q)
        w.jay_mode[a] = False
    at_node = arrived & ~jay_done
    leave = at_node & (m.node_is_exit[w.tgt_node[idx]] | (w.budget[idx] <= 0))
    turn = at_node & ~leave
    if turn.any():
        a = idx[turn]
        node = w.tgt_node[a]
        adj = m.node_adj[node]  # [n, 4]
        ok = (adj >= 0) & (adj != w.prev_node[a, None])
        ok = np.where(ok.any(1, keepdims=True), ok, adj >= 0)
        pick = np.argmax(np.where(ok, w.rng.random(ok.shape) + 1.0, 0.0), axis=1)
        w.prev_node[a] = node
        w.tgt_node[a] = adj[np.arange(a.size), pick]
        cross = m.node_edge_kind[node, pick] == EDGE_CROSSWALK
        w.waiting[a] = cross & ~walk[np.maximum(m.node_intersection[node], 0)]
        w.budget[a] -= 1
    # Waiting pedestrians start when the walk phase begins.
    wait = w.waiting[idx]
    if wait.any():
        inter = np.maximum(m.node_intersection[w.prev_node[idx]], 0)
        w.waiting[idx] = wait & ~walk[inter]
    # Jaywalkers sometimes cross straight over the road from a block edge.
    edge = w.edge_of[w.prev_node[idx], w.tgt_node[idx]]
    start_jay = w.jaywalker[idx] & ~w.jay_mode[idx] & (edge >= 0) & (w.rng.random(n) < w.config.jaywalk_rate * dt)
    if start_jay.any():
        a = idx[start_jay]
        e = edge[start_jay]
        w.jay_target[a] = w.pos[a] + m.block_normal[e] * 2 * m.config.walk_offset_m
        w.jay_edge[a] = m.block_opposite[e]
        w.jay_mode[a] = True
    # Social force.
    tgt_xy = np.where(w.jay_mode[idx, None], w.jay_target[idx], m.node_xy[w.tgt_node[idx]])
    to = tgt_xy - pos
    e_dir = to / np.maximum(np.linalg.norm(to, axis=-1, keepdims=True), 1e-6)
    v_des = np.where(w.waiting[idx], 0.0, w.v0[idx])
    force = (v_des[:, None] * e_dir - vel) / sf.tau
    k = min(sf.neighbours + 1, n)
    if k > 1:
        dist, nb = tree.query(pos, k=k, distance_upper_bound=sf.reach)
        dist, nb = dist[:, 1:], nb[:, 1:]  # drop self
        found = np.isfinite(dist)
        nbs = np.minimum(nb, n - 1)
        diff = pos[:, None] - pos[nbs]  # [n, k, 2]
        dd = np.maximum(np.linalg.norm(diff, axis=-1), 1e-3)
        nij = diff / dd[..., None]
        mag = np.where(found, sf.ped_strength * np.exp((2 * sf.radius - dd) / sf.ped_range), 0.0)
        ahead = (-(nij * e_dir[:, None]).sum(-1)) > 0.3
        right = np.stack([e_dir[:, 1], -e_dir[:, 0]], -1)
        force += (mag[..., None] * nij).sum(1)
        side = np.where(found & ahead, sf.sidestep * np.exp((2 * sf.radius - dd) / sf.sidestep_range), 0.0)
        force += side.sum(1)[:, None] * right
    # Repulsion from the nearest vehicle boxes and the ego (closest point of each box).
    jv, found = w.near(lanes, pos, 4, 12.0)
    b = w.boxes()[jv]  # [n, kv, 5]
    if ego is not None and ego.reaction == "all":
        b = np.concatenate([b, np.broadcast_to(ego.box, (n, 1, 5))], axis=1)
        found = np.concatenate([found, np.ones((n, 1), bool)], axis=1)
    if b.shape[1]:
        c, s_ = np.cos(b[..., 2]), np.sin(b[..., 2])
        rel = pos[:, None] - b[..., :2]
        lx = rel[..., 0] * c + rel[..., 1] * s_
        ly = -rel[..., 0] * s_ + rel[..., 1] * c
        qx = np.clip(lx, -b[..., 3] / 2, b[..., 3] / 2)
        qy = np.clip(ly, -b[..., 4] / 2, b[..., 4] / 2)
        ox, oy = lx - qx, ly - qy
        dd = np.maximum(np.hypot(ox, oy), 1e-3)
        nx_, ny_ = (ox * c - oy * s_) / dd, (ox * s_ + oy * c) / dd
        mag = np.where(found, sf.vehicle_strength * np.exp((sf.radius - dd) / sf.vehicle_range), 0.0)
        force += np.stack([(mag * nx_).sum(1), (mag * ny_).sum(1)], -1)
    fn = np.linalg.norm(force, axis=-1, keepdims=True)
    force *= np.minimum(1.0, sf.max_force / np.maximum(fn, 1e-9))
    vel = vel + force * dt
    sp = np.linalg.norm(vel, axis=-1, keepdims=True)
    vel *= np.minimum(1.0, sf.max_speed / np.maximum(sp, 1e-9))
    w.vel[idx] = vel
    w.pos[idx] = pos + vel * dt
    moving = sp[:, 0] > 0.2
    w.heading[idx] = np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), w.heading[idx])
    if leave.any():
        w.despawn(idx[leave])
