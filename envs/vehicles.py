"""Lane agents (vehicles, cyclists): the Intelligent Driver Model against every obstacle at once.

A lane agent moves along map segments and brakes for, at once, the next agent in its lane (also
across the segment end), a red/yellow stop line (and a full exit lane), and anything in the
corridor ahead found by a k-d tree (pedestrians, the ego, agents on crossing lanes); the strongest
braking wins. Notation: n lane agents being stepped, k neighbours, O obstacles per agent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from envs.background import EgoObstacle
from stopnet.types import AgentType, LightState

if TYPE_CHECKING:
    from envs.world import CrowdWorld

PED = int(AgentType.PEDESTRIAN)


@dataclass(frozen=True)
class IDMConfig:
    """Intelligent Driver Model parameters (Treiber et al. 2000)."""

    accel: float = 1.5  # [m/s^2] maximum acceleration
    decel: float = 2.5  # [m/s^2] comfortable deceleration
    max_brake: float = 8.0  # [m/s^2] physical braking limit
    min_gap: float = 2.0  # [m] jam distance s0
    headway: float = 1.2  # [s] time headway T
    delta: float = 4.0  # acceleration exponent
    look_ahead: float = 20.0  # [m] corridor search reach beyond the front bumper
    follow_max_heading_diff: float = np.pi / 3  # [rad] who follows the ego in "follow" mode (crossing: pi / 2)


def sees_ego(heading: np.ndarray, ego: EgoObstacle | None, idm: IDMConfig) -> np.ndarray:
    """bool [n]: lane agents with these headings [n] keep the ego as an obstacle (see ``EgoObstacle.reaction``)."""
    if ego is None or ego.reaction == "none":
        return np.zeros(heading.shape, bool)
    if ego.reaction == "all":
        return np.ones(heading.shape, bool)
    dh = np.abs(np.mod(heading - ego.box[2] + np.pi, 2 * np.pi) - np.pi)
    return dh <= idm.follow_max_heading_diff


def step_lane_agents(
    w: CrowdWorld, idx: np.ndarray, dt: float, ego: EgoObstacle | None, lanes: tuple, peds: tuple
) -> None:
    """Advance the lane agents in slots ``idx`` [n] of ``w`` by ``dt`` [s] (IDM against every obstacle at once).

    Args:
        lanes, peds: (k-d tree, slots) of the lane agents and of the pedestrians at the start of the step.
    """
    m, c = w.map, w.config.idm
    seg, s, v, L = w.seg[idx], w.s[idx], w.speed[idx], w.length[idx]
    n = idx.size
    gaps, vleads = [], []
    # 1. The agent ahead in the same lane, or the last one entering the next segment.
    order = np.lexsort((s, seg))
    seg_o = seg[order]
    same = np.r_[seg_o[1:] == seg_o[:-1], False]
    lead_o = np.where(same, np.r_[order[1:], 0], -1)
    lead = np.empty(n, np.int64)
    lead[order] = lead_o
    first = -np.ones(len(m.seg_len), np.int64)
    starts = np.r_[True, seg_o[1:] != seg_o[:-1]]
    first[seg_o[starts]] = order[starts]
    has = lead >= 0
    gl = np.where(has, s[np.maximum(lead, 0)] - s - (L + L[np.maximum(lead, 0)]) / 2, np.inf)
    nxt = w.next_seg[idx]
    fn = np.where(nxt >= 0, first[np.maximum(nxt, 0)], -1)
    use_next = ~has & (fn >= 0)
    fn0 = np.maximum(fn, 0)
    gl = np.where(use_next, m.seg_len[seg] - s + s[fn0] - (L + L[fn0]) / 2, gl)
    lead_any = np.where(has, lead, np.where(use_next, fn, 0))
    gaps.append(gl)
    vleads.append(v[lead_any])
    # 2. Stop lines at red, and at yellow when the agent can still stop comfortably.
    groups = w.group_states()
    light = m.seg_light[seg]
    state = np.where(light >= 0, groups[np.maximum(light, 0)], int(LightState.GREEN))
    g_stop = m.seg_stop_s[seg] - s - L / 2
    can_stop = g_stop > v * v / (2 * c.decel)
    stop = (
        (light >= 0)
        & (g_stop > -0.5)
        & ((state == int(LightState.RED)) | ((state == int(LightState.YELLOW)) & can_stop))
    )
    # Do not enter the box when the exit lane has no room (no gridlock inside intersections).
    exit_seg = np.where(nxt >= 0, m.seg_succ[np.maximum(nxt, 0), 0], -1)
    fe = np.where(exit_seg >= 0, first[np.maximum(exit_seg, 0)], -1)
    fe0 = np.maximum(fe, 0)
    room = np.where(fe >= 0, s[fe0] - L[fe0] / 2, np.inf)
    blocked = (room < L + c.min_gap + 1.0) & (v[fe0] < 3.0) & (g_stop > v * v / (2 * c.max_brake))
    stop |= (light >= 0) & (g_stop > -0.5) & blocked
    gaps.append(np.where(stop, g_stop, np.inf))
    vleads.append(np.zeros(n))
    # 3. Anything in the corridor ahead (pedestrians, the ego, agents on crossing lanes).
    h = w.heading[idx]
    d = np.stack([np.cos(h), np.sin(h)], -1)
    reach = c.look_ahead / 2
    probe = w.pos[idx] + d * (L[:, None] / 2 + reach)
    jl, fl = w.near(lanes, probe, 5, reach + 3.0)
    jp, fp = w.near(peds, probe, 5, reach + 3.0)
    j = np.concatenate([jl, jp, np.full((n, 1), -1)], axis=1)  # the ego is always a candidate
    found = np.concatenate([fl, fp, sees_ego(h, ego, c)[:, None]], axis=1)
    j = np.where(found, j, idx[:, None])
    box, vel, kind, _ = w.obstacles(j, ego)
    rel = box[..., :2] - w.pos[idx, None]
    lon = np.einsum("nkd,nd->nk", rel, d)
    lat = np.abs(rel[..., 0] * d[:, None, 1] - rel[..., 1] * d[:, None, 0])
    dh = box[..., 2] - h[:, None]
    cdh, sdh = np.abs(np.cos(dh)), np.abs(np.sin(dh))
    half_ext_lon = (cdh * box[..., 3] + sdh * box[..., 4]) / 2
    half_ext_lat = (sdh * box[..., 3] + cdh * box[..., 4]) / 2
    margin = np.where(kind == PED, 0.8, 0.3)
    hit = found & (j != idx[:, None]) & (lon > 0) & (lat < w.width[idx, None] / 2 + half_ext_lat + margin)
    gc = np.where(hit, lon - L[:, None] / 2 - half_ext_lon, np.inf)
    vc = np.einsum("nkd,nd->nk", vel, d)
    gaps.append(gc.T)
    vleads.append(vc.T)
    # IDM with every obstacle at once; the strongest braking wins.
    gap = np.vstack([np.atleast_2d(g) for g in gaps])  # [O, n]
    vl = np.vstack([np.atleast_2d(x) for x in vleads])
    v0 = np.minimum(w.v0[idx], m.seg_vmax[seg])
    nv = m.seg_vmax[np.maximum(nxt, 0)]
    v0 = np.minimum(v0, np.where(nxt >= 0, np.sqrt(nv**2 + 2 * c.decel * np.maximum(m.seg_len[seg] - s, 0)), np.inf))
    free = c.accel * (1 - (v / np.maximum(v0, 0.1)) ** c.delta)
    s_star = c.min_gap + np.maximum(0.0, v * c.headway + v * (v - vl) / (2 * np.sqrt(c.accel * c.decel)))
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0).max(0)
    acc = np.clip(free - c.accel * inter, -c.max_brake, c.accel)
    v_new = np.maximum(v + acc * dt, 0.0)
    s_new = s + (v + v_new) / 2 * dt
    # Segment transitions (a segment is longer than one step's travel) and exits.
    over = s_new > m.seg_len[seg]
    gone = over & (nxt < 0)
    move = over & (nxt >= 0)
    s_new = np.where(move, s_new - m.seg_len[seg], s_new)
    seg_new = np.where(move, nxt, seg)
    nxt_new = nxt.copy()
    if move.any():
        nxt_new[move] = w.choose_successor(seg_new[move])
        nxt_new[move & (m.seg_succ[seg_new, 0] < 0)] = -1
    w.seg[idx], w.s[idx], w.speed[idx], w.next_seg[idx] = seg_new, s_new, v_new, nxt_new
    w.pos[idx], w.heading[idx] = m.segment_pose(seg_new, s_new)
    w.vel[idx] = v_new[:, None] * np.stack([np.cos(w.heading[idx]), np.sin(w.heading[idx])], -1)
    if gone.any():
        w.despawn(idx[gone])
