"""The crowd: hundreds of background agents in numpy arrays, stepped without a loop over agents.

Agents live in fixed-capacity arrays (slot ``k`` is alive or free); each has a type (vehicle,
pedestrian, cyclist), a box and a velocity. Lane agents (vehicles, cyclists) move along map
segments with the Intelligent Driver Model against, at once, the next agent in their lane (also
across the segment end), a red/yellow stop line, and anything in the corridor ahead found by a
k-d tree (pedestrians, the ego, agents on crossing lanes). Pedestrians walk the sidewalk graph
with a social-force model (goal attraction, repulsion from the k nearest pedestrians with a
sidestep to the right, repulsion from the nearest vehicle boxes and the ego), cross at
crosswalks during the walk phase, and a share of jaywalkers cross mid-block. Spawning keeps the
count near the target without overlapping anyone.

Notation: N capacity, n agents of the kind being stepped, k neighbours.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from envs.lights import LightConfig, group_states, walk_allowed
from envs.scene_builder import Snapshot
from envs.urban_map import EDGE_CROSSWALK, UrbanMap
from stopnet.errors import ConfigError
from stopnet.geometry import boxes_overlap
from stopnet.types import AgentType, LightState

VEH, PED, CYC = int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST)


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


@dataclass(frozen=True)
class WorldConfig:
    """The background crowd.

    Attributes:
        agents: target number of background agents.
        pedestrian_share: share of pedestrians in [0, 1].
        cyclist_share: share of cyclists in [0, 1 - pedestrian_share].
        jaywalker_share: share of pedestrians who cross mid-block now and then.
        jaywalk_rate: how often a jaywalker starts crossing while on a sidewalk [1/s].
        straight_prob: probability that a lane agent goes straight at an intersection (else right).
        spawn_per_step: at most this many agents of each kind enter per sim step.
    """

    agents: int = 200
    pedestrian_share: float = 0.4
    cyclist_share: float = 0.05
    jaywalker_share: float = 0.1
    jaywalk_rate: float = 0.05  # [1/s]
    straight_prob: float = 0.75
    spawn_per_step: int = 3
    lights: LightConfig = field(default_factory=LightConfig)
    idm: IDMConfig = field(default_factory=IDMConfig)
    social: SocialForceConfig = field(default_factory=SocialForceConfig)

    def __post_init__(self) -> None:
        if (
            not isinstance(self.agents, (int, np.integer))
            or isinstance(self.agents, bool)
            or not 0 <= self.agents <= 5000
        ):
            raise ConfigError(f"agents must be an integer in [0, 5000], got {self.agents!r}")
        for name in ("pedestrian_share", "cyclist_share", "jaywalker_share", "straight_prob"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ConfigError(f"{name} must be a number in [0, 1], got {v!r}")
        if self.pedestrian_share + self.cyclist_share > 1.0:
            raise ConfigError(
                f"pedestrian_share + cyclist_share must be <= 1, got {self.pedestrian_share} + {self.cyclist_share}"
            )

    def targets(self) -> dict[int, int]:
        """Target count per agent type."""
        n_ped = int(round(self.agents * self.pedestrian_share))
        n_cyc = int(round(self.agents * self.cyclist_share))
        return {PED: n_ped, CYC: n_cyc, VEH: max(0, self.agents - n_ped - n_cyc)}


# Box sizes (length, width) [m] and desired speeds [m/s] per type.
_SIZE = {VEH: ((4.2, 5.2), (1.8, 2.1)), CYC: ((1.7, 1.9), (0.6, 0.8)), PED: ((0.5, 0.5), (0.5, 0.5))}
_V0 = {VEH: (9.0, 13.0), CYC: (4.0, 6.0), PED: (1.0, 1.5)}


CROWD_REACTIONS = ("all", "follow", "none")


@dataclass
class EgoObstacle:
    """The ego as the crowd sees it: a box, a velocity and who reacts to it.

    Attributes:
        box: [5] x, y, heading, length, width.
        velocity: [2].
        reaction: "all": every lane agent with the ego in its corridor brakes for it and
            pedestrians step around it; "follow": only lane agents heading the ego's way (within
            ``IDMConfig.follow_max_heading_diff``, i.e. followers behind it in its lane) keep it as
            an IDM obstacle, while crossing / turning / oncoming vehicles and pedestrians ignore it.
            (The env passes no EgoObstacle at all for "none".)
    """

    box: np.ndarray
    velocity: np.ndarray
    reaction: str = "all"

    def __post_init__(self) -> None:
        if self.reaction not in CROWD_REACTIONS[:2]:
            raise ConfigError(f"EgoObstacle.reaction must be 'all' or 'follow', got {self.reaction!r}")


class CrowdWorld:
    """Background agents on an ``UrbanMap`` (see the module docstring).

    Public arrays (capacity N): ``alive``, ``kind``, ``aid``, ``pos [N, 2]``, ``heading``,
    ``vel [N, 2]``, ``acc [N, 2]``, ``length``, ``width``; ``time`` [s].
    """

    def __init__(self, umap: UrbanMap, config: WorldConfig, seed: int) -> None:
        self.map = umap
        self.config = config
        self.rng = np.random.default_rng(seed)
        N = config.agents + 8
        self.alive = np.zeros(N, bool)
        self.kind = np.zeros(N, np.int8)
        self.aid = np.zeros(N, np.int64)
        self.pos = np.zeros((N, 2))
        self.heading = np.zeros(N)
        self.vel = np.zeros((N, 2))
        self.acc = np.zeros((N, 2))
        self.length = np.ones(N)
        self.width = np.ones(N)
        self.v0 = np.ones(N)
        # Lane agents.
        self.seg = np.zeros(N, np.int64)
        self.s = np.zeros(N)
        self.next_seg = -np.ones(N, np.int64)
        self.speed = np.zeros(N)
        # Pedestrians.
        self.prev_node = np.zeros(N, np.int64)
        self.tgt_node = np.zeros(N, np.int64)
        self.waiting = np.zeros(N, bool)
        self.jaywalker = np.zeros(N, bool)
        self.jay_mode = np.zeros(N, bool)
        self.jay_target = np.zeros((N, 2))
        self.jay_edge = np.zeros(N, np.int64)
        self.budget = np.zeros(N, np.int64)
        self.next_id = 1  # id 0 is the ego
        self.time = 0.0
        self.light_offsets = self.rng.uniform(0, config.lights.cycle_s, len(umap.centers))
        nn = len(umap.node_xy)
        self._edge_of = -np.ones((nn, nn), np.int64)
        be = umap.block_edges
        self._edge_of[be[:, 0], be[:, 1]] = np.arange(len(be))
        self._edge_of[be[:, 1], be[:, 0]] = np.arange(len(be))
        self.despawned = 0
        self._steps = 0
        self._groups_time = None
        self._groups = np.zeros(0, np.int8)

    # ------------------------------------------------------------------ queries
    @property
    def lights(self) -> np.ndarray:
        """int8 [L] LightState of every light point of the map."""
        return self.group_states()[self.map.light_group]

    def group_states(self) -> np.ndarray:
        """int8 [2 * I] LightState of every (intersection, axis) group now (cached per time)."""
        if self._groups_time != self.time:
            self._groups = group_states(self.config.lights, self.time, self.light_offsets)
            self._groups_time = self.time
        return self._groups

    def boxes(self) -> np.ndarray:
        """float64 [N, 5] (x, y, heading, length, width) of every slot."""
        return np.concatenate([self.pos, self.heading[:, None], self.length[:, None], self.width[:, None]], axis=1)

    def snapshot(self) -> Snapshot:
        """The alive agents and the lights now (world frame)."""
        a = np.flatnonzero(self.alive)
        states = np.concatenate(
            [self.pos[a], self.heading[a, None], self.length[a, None], self.width[a, None], self.vel[a], self.acc[a]],
            axis=1,
        )
        return Snapshot(self.aid[a].copy(), self.kind[a].copy(), states.astype(np.float32), self.lights)

    def boxes_kinds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(boxes [n, 5], kinds [n], ids [n], velocities [n, 2]) of the alive agents."""
        a = np.flatnonzero(self.alive)
        return self.boxes()[a], self.kind[a], self.aid[a], self.vel[a]

    def collision_pairs(self) -> np.ndarray:
        """int64 [P, 2] ids of agent pairs whose boxes overlap now (statistics; candidates from a k-d tree)."""
        a = np.flatnonzero(self.alive)
        if a.size < 2:
            return np.zeros((0, 2), np.int64)
        reach = float(np.hypot(self.length[a], self.width[a]).max())
        pairs = cKDTree(self.pos[a]).query_pairs(reach, output_type="ndarray")
        if len(pairs) == 0:
            return np.zeros((0, 2), np.int64)
        b = self.boxes()[a]
        half_diag = np.hypot(b[:, 3], b[:, 4]) / 2
        p, q = pairs[:, 0], pairs[:, 1]
        close = np.hypot(*(b[p, :2] - b[q, :2]).T) < half_diag[p] + half_diag[q]
        pairs = pairs[close]
        hit = boxes_overlap(b[pairs[:, 0]], b[pairs[:, 1]])
        return self.aid[a][pairs[hit]]

    def counts(self) -> dict[int, int]:
        return {t: int((self.alive & (self.kind == t)).sum()) for t in (VEH, PED, CYC)}

    def clone(self) -> CrowdWorld:
        """A deep copy sharing the (read-only) map."""
        m, self.map = self.map, None
        try:
            twin = copy.deepcopy(self)
        finally:
            self.map = m
        twin.map = m
        return twin

    # ------------------------------------------------------------------ population
    def populate(self, keep_clear: EgoObstacle | None = None) -> None:
        """Fill the map with the target number of agents at random free places (the reset)."""
        tg = self.config.targets()
        self._place_lane_agents(VEH, tg[VEH], keep_clear)
        self._place_lane_agents(CYC, tg[CYC], keep_clear)
        self._place_pedestrians(tg[PED], keep_clear)

    def clear_box(self, box: np.ndarray) -> int:
        """Despawn the agents whose boxes overlap ``box`` [5] (the ego's at the start of an episode); how many."""
        a = np.flatnonzero(self.alive)
        hit = a[boxes_overlap(np.broadcast_to(box, (a.size, 5)), self.boxes()[a])] if a.size else a
        self._despawn(hit)
        return int(hit.size)

    def _new_slots(self, n: int) -> np.ndarray:
        free = np.flatnonzero(~self.alive)[:n]
        self.aid[free] = self.next_id + np.arange(free.size)
        self.next_id += free.size
        self.alive[free] = True
        self.acc[free] = 0.0
        return free

    def _sizes(self, kind: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        (l0, l1), (w0, w1) = _SIZE[kind]
        return self.rng.uniform(l0, l1, n), self.rng.uniform(w0, w1, n), self.rng.uniform(*_V0[kind], n)

    def _lane_candidates(self, kind: int) -> np.ndarray:
        m = self.map
        ok = m.seg_kind == 0
        if kind == CYC:
            ok &= m.seg_lane == m.config.lanes - 1
        return np.flatnonzero(ok)

    def _free(self, xy: np.ndarray, clearance: np.ndarray, keep_clear: EgoObstacle | None) -> np.ndarray:
        """bool [n]: no alive agent (nor the ego) within ``clearance`` [n] of ``xy`` [n, 2]."""
        ok = np.ones(len(xy), bool)
        live = np.flatnonzero(self.alive)
        if live.size:
            d = np.linalg.norm(xy[:, None] - self.pos[live][None], axis=-1)
            reach = clearance[:, None] + np.maximum(self.length[live], self.width[live])[None] / 2
            ok &= (d > reach).all(1)
        if keep_clear is not None:
            ok &= np.linalg.norm(xy - keep_clear.box[:2], axis=-1) > clearance + 8.0
        return ok

    def _place_lane_agents(self, kind: int, n: int, keep_clear: EgoObstacle | None) -> None:
        if n <= 0:
            return
        cand = self._lane_candidates(kind)
        # Oversample positions along the candidate lanes; keep a spaced subset greedily per lane.
        placed = 0
        for _ in range(4):
            placed += self._place_lane_round(kind, cand, n - placed, keep_clear)
            if placed >= n:
                break

    def _place_lane_round(self, kind: int, cand: np.ndarray, n: int, keep_clear: EgoObstacle | None) -> int:
        m = self.map
        k = 4 * n + 16
        seg = cand[self.rng.integers(0, cand.size, k)]
        s = self.rng.uniform(3.0, np.minimum(m.seg_len[seg], m.seg_stop_s[seg]) - 3.0)
        order = np.lexsort((s, seg))
        seg, s = seg[order], s[order]
        gap_ok = np.r_[True, (seg[1:] != seg[:-1]) | (np.diff(s) > 12.0)]
        seg, s = seg[gap_ok], s[gap_ok]
        xy, _ = m.segment_pose(seg, s)
        ok = self._free(xy, np.full(len(xy), 4.0), keep_clear)
        pick = np.flatnonzero(ok)
        pick = self.rng.permutation(pick)[:n]
        seg, s = seg[pick], s[pick]
        slots = self._spawn_lane(kind, seg, s, speed_frac=self.rng.uniform(0.3, 1.0, pick.size))
        seg, s = seg[: slots.size], s[: slots.size]
        # Slow enough to stop comfortably at the stop line ahead, whatever the light shows.
        room = np.maximum(m.seg_stop_s[seg] - s - self.length[slots] / 2 - 1.0, 0.0)
        self.speed[slots] = np.minimum(self.speed[slots], np.sqrt(2 * self.config.idm.decel * room))
        return int(pick.size)

    def _spawn_lane(self, kind: int, seg: np.ndarray, s: np.ndarray, speed_frac: np.ndarray) -> np.ndarray:
        slots = self._new_slots(seg.size)
        n = slots.size
        seg, s, speed_frac = seg[:n], s[:n], speed_frac[:n]
        self.kind[slots] = kind
        self.length[slots], self.width[slots], self.v0[slots] = self._sizes(kind, n)
        self.seg[slots], self.s[slots] = seg, s
        self.speed[slots] = self.v0[slots] * speed_frac
        self.next_seg[slots] = self._choose_successor(seg)
        self.pos[slots], self.heading[slots] = self.map.segment_pose(seg, s)
        self.vel[slots] = self.speed[slots, None] * np.stack(
            [np.cos(self.heading[slots]), np.sin(self.heading[slots])], -1
        )
        return slots

    def _choose_successor(self, seg: np.ndarray) -> np.ndarray:
        succ = self.map.seg_succ[seg]  # [n, 2]
        turn = (succ[:, 1] >= 0) & (self.rng.random(seg.size) > self.config.straight_prob)
        return np.where(turn, succ[:, 1], succ[:, 0])

    def _place_pedestrians(self, n: int, keep_clear: EgoObstacle | None) -> None:
        if n <= 0:
            return
        m = self.map
        k = 3 * n + 8
        e = self.rng.integers(0, len(m.block_edges), k)
        p, q = m.block_edges[e, 0], m.block_edges[e, 1]
        flip = self.rng.random(k) < 0.5
        p, q = np.where(flip, q, p), np.where(flip, p, q)
        t = self.rng.uniform(0.05, 0.95, k)
        xy = m.node_xy[p] + t[:, None] * (m.node_xy[q] - m.node_xy[p])
        xy += m.block_normal[e] * self.rng.uniform(-0.9, 0.9, k)[:, None]
        ok = np.flatnonzero(self._free(xy, np.full(k, 1.0), keep_clear))
        # Also keep the new pedestrians apart from each other: drop the later one of every close pair.
        pairs = cKDTree(xy[ok]).query_pairs(1.2, output_type="ndarray") if ok.size > 1 else np.zeros((0, 2), np.int64)
        keep = np.ones(ok.size, bool)
        keep[pairs[:, 1]] = False
        pick = ok[keep][:n]
        slots = self._new_slots(pick.size)
        pick = pick[: slots.size]
        self.kind[slots] = PED
        self.length[slots], self.width[slots], self.v0[slots] = self._sizes(PED, slots.size)
        self.pos[slots] = xy[pick]
        self.prev_node[slots], self.tgt_node[slots] = p[pick], q[pick]
        d = m.node_xy[q[pick]] - xy[pick]
        self.heading[slots] = np.arctan2(d[:, 1], d[:, 0])
        self.vel[slots] = self.v0[slots, None] * np.stack(
            [np.cos(self.heading[slots]), np.sin(self.heading[slots])], -1
        )
        self.waiting[slots] = False
        self.jay_mode[slots] = False
        self.jaywalker[slots] = self.rng.random(slots.size) < self.config.jaywalker_share
        self.budget[slots] = self.rng.integers(4, 20, slots.size)

    def _respawn(self, keep_clear: EgoObstacle | None) -> None:
        tg, have = self.config.targets(), self.counts()
        cap = self.config.spawn_per_step
        for kind in (VEH, CYC):
            need = min(cap, tg[kind] - have[kind], int((~self.alive).sum()))
            if need <= 0:
                continue
            m = self.map
            entries = np.flatnonzero(m.seg_is_entry & ((m.seg_lane == m.config.lanes - 1) | (kind == VEH)))
            seg = self.rng.permutation(entries)[:need]
            xy, _ = m.segment_pose(seg, np.zeros(seg.size))
            ok = self._free(xy, np.full(seg.size, 6.0), keep_clear)
            self._spawn_lane(kind, seg[ok], np.zeros(int(ok.sum())), speed_frac=np.full(int(ok.sum()), 0.8))
        need = min(cap, tg[PED] - have[PED], int((~self.alive).sum()))
        if need > 0:
            self._place_pedestrians(need, keep_clear)

    # ------------------------------------------------------------------ dynamics
    def step(self, dt: float, ego: EgoObstacle | None = None, spawn: bool = True) -> None:
        """Advance every agent by ``dt`` [s]; ``ego`` is an obstacle for those its ``reaction`` names (None: nobody).

        Spawning keeps clear of the ego whenever it is given.
        """
        old_vel = self.vel.copy()
        lane = np.flatnonzero(self.alive & (self.kind != PED))
        peds = np.flatnonzero(self.alive & (self.kind == PED))
        # k-d trees of the positions at the start of the step, shared by both models.
        lane_tree = cKDTree(self.pos[lane]) if lane.size else None
        ped_tree = cKDTree(self.pos[peds]) if peds.size else None
        if lane.size:
            self._step_lane(lane, dt, ego, (lane_tree, lane), (ped_tree, peds))
        if peds.size:
            self._step_pedestrians(peds, dt, ego, ped_tree, (lane_tree, lane))
        self.time += dt
        self.acc = np.where(self.alive[:, None], (self.vel - old_vel) / dt, 0.0)
        self._steps += 1
        if spawn and self._steps % 5 == 0:
            self._respawn(ego)

    def _obstacle(
        self, j: np.ndarray, ego: EgoObstacle | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Boxes [.., 5] and velocities [.., 2] of tree entries ``j`` (slot ids, -1 = ego)."""
        safe = np.maximum(j, 0)
        box = self.boxes()[safe]
        vel = self.vel[safe]
        if ego is not None:
            is_ego = (j == -1)[..., None]
            box = np.where(is_ego, ego.box, box)
            vel = np.where(is_ego, ego.velocity, vel)
        return box, vel, self.kind[safe], j == -1

    def _sees_ego(self, heading: np.ndarray, ego: EgoObstacle | None) -> np.ndarray:
        """bool [n]: lane agents with these headings [n] keep the ego as an obstacle (see ``EgoObstacle.reaction``)."""
        if ego is None:
            return np.zeros(heading.shape, bool)
        if ego.reaction == "all":
            return np.ones(heading.shape, bool)
        dh = np.abs(np.mod(heading - ego.box[2] + np.pi, 2 * np.pi) - np.pi)
        return dh <= self.config.idm.follow_max_heading_diff

    def _near(
        self, tree_slots: tuple[cKDTree | None, np.ndarray], xy: np.ndarray, k: int, reach: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(slots [n, k], found [n, k]) of the k nearest tree entries within ``reach`` of ``xy`` [n, 2]."""
        tree, slots = tree_slots
        n = len(xy)
        if tree is None:
            return np.zeros((n, 0), np.int64), np.zeros((n, 0), bool)
        k = min(k, tree.n)
        dist, nb = tree.query(xy, k=k, distance_upper_bound=reach)
        dist, nb = dist.reshape(n, k), nb.reshape(n, k)
        found = np.isfinite(dist)
        return slots[np.minimum(nb, tree.n - 1)], found

    def _step_lane(self, idx: np.ndarray, dt: float, ego: EgoObstacle | None, lanes: tuple, peds: tuple) -> None:
        m, c = self.map, self.config.idm
        seg, s, v, L = self.seg[idx], self.s[idx], self.speed[idx], self.length[idx]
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
        nxt = self.next_seg[idx]
        fn = np.where(nxt >= 0, first[np.maximum(nxt, 0)], -1)
        use_next = ~has & (fn >= 0)
        fn0 = np.maximum(fn, 0)
        gl = np.where(use_next, m.seg_len[seg] - s + s[fn0] - (L + L[fn0]) / 2, gl)
        lead_any = np.where(has, lead, np.where(use_next, fn, 0))
        gaps.append(gl)
        vleads.append(v[lead_any])
        # 2. Stop lines at red, and at yellow when the agent can still stop comfortably.
        groups = self.group_states()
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
        h = self.heading[idx]
        d = np.stack([np.cos(h), np.sin(h)], -1)
        reach = c.look_ahead / 2
        probe = self.pos[idx] + d * (L[:, None] / 2 + reach)
        jl, fl = self._near(lanes, probe, 5, reach + 3.0)
        jp, fp = self._near(peds, probe, 5, reach + 3.0)
        j = np.concatenate([jl, jp, np.full((n, 1), -1)], axis=1)  # the ego is always a candidate
        found = np.concatenate([fl, fp, self._sees_ego(h, ego)[:, None]], axis=1)
        j = np.where(found, j, idx[:, None])
        box, vel, kind, _ = self._obstacle(j, ego)
        rel = box[..., :2] - self.pos[idx, None]
        lon = np.einsum("nkd,nd->nk", rel, d)
        lat = np.abs(rel[..., 0] * d[:, None, 1] - rel[..., 1] * d[:, None, 0])
        dh = box[..., 2] - h[:, None]
        cdh, sdh = np.abs(np.cos(dh)), np.abs(np.sin(dh))
        half_ext_lon = (cdh * box[..., 3] + sdh * box[..., 4]) / 2
        half_ext_lat = (sdh * box[..., 3] + cdh * box[..., 4]) / 2
        margin = np.where(kind == PED, 0.8, 0.3)
        hit = found & (j != idx[:, None]) & (lon > 0) & (lat < self.width[idx, None] / 2 + half_ext_lat + margin)
        gc = np.where(hit, lon - L[:, None] / 2 - half_ext_lon, np.inf)
        vc = np.einsum("nkd,nd->nk", vel, d)
        gaps.append(gc.T)
        vleads.append(vc.T)
        # IDM with every obstacle at once; the strongest braking wins.
        gap = np.vstack([np.atleast_2d(g) for g in gaps])  # [O, n]
        vl = np.vstack([np.atleast_2d(x) for x in vleads])
        v0 = np.minimum(self.v0[idx], m.seg_vmax[seg])
        nv = m.seg_vmax[np.maximum(nxt, 0)]
        v0 = np.minimum(
            v0, np.where(nxt >= 0, np.sqrt(nv**2 + 2 * c.decel * np.maximum(m.seg_len[seg] - s, 0)), np.inf)
        )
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
            nxt_new[move] = self._choose_successor(seg_new[move])
            nxt_new[move & (m.seg_succ[seg_new, 0] < 0)] = -1
        self.seg[idx], self.s[idx], self.speed[idx], self.next_seg[idx] = seg_new, s_new, v_new, nxt_new
        self.pos[idx], self.heading[idx] = m.segment_pose(seg_new, s_new)
        self.vel[idx] = v_new[:, None] * np.stack([np.cos(self.heading[idx]), np.sin(self.heading[idx])], -1)
        if gone.any():
            self._despawn(idx[gone])

    def _despawn(self, slots: np.ndarray) -> None:
        self.alive[slots] = False
        self.vel[slots] = 0.0
        self.despawned += slots.size

    def _step_pedestrians(
        self, idx: np.ndarray, dt: float, ego: EgoObstacle | None, tree: cKDTree, lanes: tuple
    ) -> None:
        m, sf = self.map, self.config.social
        walk = walk_allowed(self.config.lights, self.time, self.light_offsets)
        pos, vel = self.pos[idx], self.vel[idx]
        n = idx.size
        # Arrivals at the target node: pick the next edge (no U-turn unless at a dead end).
        tgt_xy = np.where(self.jay_mode[idx, None], self.jay_target[idx], m.node_xy[self.tgt_node[idx]])
        arrived = np.linalg.norm(tgt_xy - pos, axis=-1) < 0.7
        jay_done = arrived & self.jay_mode[idx]
        if jay_done.any():
            a = idx[jay_done]
            e = self.jay_edge[a]
            flip = self.rng.random(a.size) < 0.5
            p, q = m.block_edges[e, 0], m.block_edges[e, 1]
            self.prev_node[a], self.tgt_node[a] = np.where(flip, q, p), np.where(flip, p, q)
            self.jay_mode[a] = False
        at_node = arrived & ~jay_done
        leave = at_node & (m.node_is_exit[self.tgt_node[idx]] | (self.budget[idx] <= 0))
        turn = at_node & ~leave
        if turn.any():
            a = idx[turn]
            node = self.tgt_node[a]
            adj = m.node_adj[node]  # [n, 4]
            ok = (adj >= 0) & (adj != self.prev_node[a, None])
            ok = np.where(ok.any(1, keepdims=True), ok, adj >= 0)
            pick = np.argmax(np.where(ok, self.rng.random(ok.shape) + 1.0, 0.0), axis=1)
            self.prev_node[a] = node
            self.tgt_node[a] = adj[np.arange(a.size), pick]
            cross = m.node_edge_kind[node, pick] == EDGE_CROSSWALK
            self.waiting[a] = cross & ~walk[np.maximum(m.node_intersection[node], 0)]
            self.budget[a] -= 1
        # Waiting pedestrians start when the walk phase begins.
        wait = self.waiting[idx]
        if wait.any():
            inter = np.maximum(m.node_intersection[self.prev_node[idx]], 0)
            self.waiting[idx] = wait & ~walk[inter]
        # Jaywalkers sometimes cross straight over the road from a block edge.
        edge = self._edge_of[self.prev_node[idx], self.tgt_node[idx]]
        start_jay = (
            self.jaywalker[idx]
            & ~self.jay_mode[idx]
            & (edge >= 0)
            & (self.rng.random(n) < self.config.jaywalk_rate * dt)
        )
        if start_jay.any():
            a = idx[start_jay]
            e = edge[start_jay]
            self.jay_target[a] = self.pos[a] + m.block_normal[e] * 2 * m.config.walk_offset_m
            self.jay_edge[a] = m.block_opposite[e]
            self.jay_mode[a] = True
        # Social force.
        tgt_xy = np.where(self.jay_mode[idx, None], self.jay_target[idx], m.node_xy[self.tgt_node[idx]])
        to = tgt_xy - pos
        e_dir = to / np.maximum(np.linalg.norm(to, axis=-1, keepdims=True), 1e-6)
        v_des = np.where(self.waiting[idx], 0.0, self.v0[idx])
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
        jv, found = self._near(lanes, pos, 4, 12.0)
        b = self.boxes()[jv]  # [n, kv, 5]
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
        self.vel[idx] = vel
        self.pos[idx] = pos + vel * dt
        moving = sp[:, 0] > 0.2
        self.heading[idx] = np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), self.heading[idx])
        if leave.any():
            self._despawn(idx[leave])
