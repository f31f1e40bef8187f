"""The crowd: hundreds of background agents in numpy arrays, stepped without a loop over agents.

``CrowdWorld`` is the synthetic ``envs.background.Background``. Agents live in fixed-capacity
arrays (slot ``k`` is alive or free); each has a type (vehicle, pedestrian, cyclist), a box and a
velocity. Lane agents (vehicles, cyclists) follow map segments with the Intelligent Driver Model
(``envs.vehicles``); pedestrians walk the sidewalk graph with a social force (``envs.pedestrians``);
lights run fixed cycles (``envs.lights``). This module holds the state, the queries, and the
spawning, which keeps the count near the target without overlapping anyone. With a scenario
(``envs.scenarios``) some slots are *scripted*: the scenario moves them, the crowd's models skip
them but see them (vehicles brake for them, pedestrians step around them), and a scripted agent
that a vehicle hides from the ego is left out of the snapshots (the observations) while hidden.

Notation: N capacity, n agents of the kind being stepped, k neighbours.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from envs.background import EgoObstacle, EgoStart, WarmUp
from envs.lights import LightConfig, group_states
from envs.pedestrians import SocialForceConfig, step_pedestrians
from envs.route import arc_length, plan_route, route_geometry
from envs.scene_builder import Snapshot, StaticMap
from envs.urban_map import UrbanMap
from envs.vehicles import IDMConfig, step_lane_agents

if TYPE_CHECKING:
    from envs.scenarios.scenario import Scenario
from stopnet.errors import ConfigError
from stopnet.geometry import boxes_overlap
from stopnet.types import AgentType

VEH, PED, CYC = int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST)
EGO_ID = 0  # agent ids of the crowd start at 1
MAX_SCRIPTED = 32  # slots a scenario may script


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


class CrowdWorld:
    """Background agents on an ``UrbanMap`` (see the module docstring).

    Public arrays (capacity N): ``alive``, ``kind``, ``aid``, ``pos [N, 2]``, ``heading``,
    ``vel [N, 2]``, ``acc [N, 2]``, ``length``, ``width``; ``time`` [s].
    """

    source = "sim"
    done = False  # a crowd never runs out

    def __init__(self, umap: UrbanMap, config: WorldConfig, seed: int, scenario: Scenario | None = None) -> None:
        self.map = umap
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.scenario = scenario
        self.occlusion = True  # snapshots leave out scripted agents hidden from the ego (clones: False)
        N = config.agents + 8 + (MAX_SCRIPTED if scenario is not None else 0)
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
        self.scripted = np.zeros(N, bool)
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
        self.edge_of = -np.ones((nn, nn), np.int64)  # [nodes, nodes] block edge between two nodes, or -1
        be = umap.block_edges
        self.edge_of[be[:, 0], be[:, 1]] = np.arange(len(be))
        self.edge_of[be[:, 1], be[:, 0]] = np.arange(len(be))
        self.despawned = 0
        self._steps = 0
        self._groups_time = None
        self._groups = np.zeros(0, np.int8)

    # ------------------------------------------------------------------ queries
    @property
    def static(self) -> StaticMap:
        """The map's road points and light positions (world frame)."""
        m = self.map
        return StaticMap(m.road_points, m.road_type, m.road_polyline_id, m.light_xy.astype(np.float32))

    def drivable_boxes(self) -> np.ndarray:
        """float64 [n, 5] boxes of the map's asphalt rectangles (their union is the drivable area)."""
        return _polygon_boxes(self.map.asphalt)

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
        """The alive agents the ego can see and the lights now (world frame)."""
        seen = self.alive
        if self.scenario is not None and self.occlusion:
            seen = self.alive.copy()
            seen[self.scenario.hidden(self)] = False
        a = np.flatnonzero(seen)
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
        """Crowd agents per type (scripted ones not counted: the crowd keeps its own target)."""
        return {t: int((self.alive & ~self.scripted & (self.kind == t)).sum()) for t in (VEH, PED, CYC)}

    def clone(self) -> CrowdWorld:
        """A deep copy sharing the (read-only) map."""
        m, self.map = self.map, None
        try:
            twin = copy.deepcopy(self)
        finally:
            self.map = m
        twin.map = m
        twin.occlusion = False  # the oracle's future is the truth, hidden or not
        return twin

    # ------------------------------------------------------------------ episode start
    def ego_start(self, rng: np.random.Generator, goal_distance: float) -> EgoStart:
        """A standing ego (id 0) mid-block on a random lane route of ``goal_distance`` [m] (less where it ends).

        With a scenario: its route through the encounter, and its actors placed.
        """
        if self.scenario is not None:
            return self.scenario.ego_start(self, rng, goal_distance)
        segs, s0 = plan_route(self.map, rng, goal_distance)
        route, stops = route_geometry(self.map, segs, s0)
        xy, h = self.map.segment_pose(np.array([segs[0]]), np.array([s0]))
        goal = min(goal_distance, float(arc_length(route)[-1]) - 5.0)
        return EgoStart(EGO_ID, xy[0], float(h[0]), 0.0, route, stops, goal, network=self.map.network)

    def warm_up(self, ego: EgoObstacle, ego_id: int, ego_state: np.ndarray, how: WarmUp) -> list[Snapshot]:
        """Populate around the standing ego (``populate``), step ``how.steps`` times with it as an obstacle.

        Returns the last ``how.history_steps`` snapshots recorded every ``how.record_every`` steps, the
        last at the end of the warm-up, each with the ego row (see ``Background.warm_up``).
        """
        if self.scenario is not None:
            self.scenario.before_warm_up(self, how)
        self.populate(keep_clear=ego)
        history: list[Snapshot] = []
        steps = how.steps
        for k in range(steps):
            self.step(how.dt, ego)
            if k == steps - 1:
                # A vehicle turning into the standing ego's lane can end the warm-up inside it: a
                # collision nobody caused at t = 0. It leaves before the last history record.
                self.clear_box(ego.box)
                if self.scenario is not None:
                    self.scenario.after_warm_up(self)
            if (steps - 1 - k) % how.record_every == 0:
                history.append(self.snapshot().with_ego(ego_id, ego_state))
        return history[-how.history_steps :]

    # ------------------------------------------------------------------ population
    def populate(self, keep_clear: EgoObstacle | None = None) -> None:
        """Fill the map with the target number of agents at random free places (the reset)."""
        tg = self.config.targets()
        self._place_lane_agents(VEH, tg[VEH], keep_clear)
        self._place_lane_agents(CYC, tg[CYC], keep_clear)
        self._place_pedestrians(tg[PED], keep_clear)

    def clear_box(self, box: np.ndarray) -> int:
        """Despawn the crowd agents whose boxes overlap ``box`` [5] (the ego's at the start of an episode); how many."""
        a = np.flatnonzero(self.alive & ~self.scripted)
        hit = a[boxes_overlap(np.broadcast_to(box, (a.size, 5)), self.boxes()[a])] if a.size else a
        self.despawn(hit)
        return int(hit.size)

    def _new_slots(self, n: int) -> np.ndarray:
        free = np.flatnonzero(~self.alive)[:n]
        self.aid[free] = self.next_id + np.arange(free.size)
        self.next_id += free.size
        self.alive[free] = True
        self.acc[free] = 0.0
        self.scripted[free] = False
        return free

    def new_scripted_slot(self, kind: int, length: float, width: float) -> int:
        """A slot for a scenario's scripted agent of ``kind`` and box size [m]; the scenario sets its pose."""
        slots = self._new_slots(1)
        if slots.size == 0:
            raise ConfigError(f"no free slot for a scripted agent (at most {MAX_SCRIPTED} per scenario)")
        k = int(slots[0])
        self.scripted[k] = True
        self.kind[k] = kind
        self.length[k], self.width[k] = length, width
        self.v0[k] = 0.0
        self.vel[k] = 0.0
        return k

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
        self.next_seg[slots] = self.choose_successor(seg)
        self.pos[slots], self.heading[slots] = self.map.segment_pose(seg, s)
        self.vel[slots] = self.speed[slots, None] * np.stack(
            [np.cos(self.heading[slots]), np.sin(self.heading[slots])], -1
        )
        return slots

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
        crowd = self.alive & ~self.scripted
        lane_all = np.flatnonzero(self.alive & (self.kind != PED))  # scripted ones too: obstacles
        lane = np.flatnonzero(crowd & (self.kind != PED))
        peds = np.flatnonzero(crowd & (self.kind == PED))
        peds_all = np.flatnonzero(self.alive & (self.kind == PED))
        # k-d trees of the positions at the start of the step, shared by both models.
        lane_tree = cKDTree(self.pos[lane_all]) if lane_all.size else None
        ped_tree = cKDTree(self.pos[peds]) if peds.size else None
        ped_obstacles = (ped_tree, peds) if peds_all.size == peds.size else (cKDTree(self.pos[peds_all]), peds_all)
        if lane.size:
            step_lane_agents(self, lane, dt, ego, (lane_tree, lane_all), ped_obstacles)
        if peds.size:
            step_pedestrians(self, peds, dt, ego, ped_tree, (lane_tree, lane_all))
        if self.scenario is not None:
            self.scenario.step(self, dt, ego)
        self.time += dt
        self.acc = np.where(self.alive[:, None], (self.vel - old_vel) / dt, 0.0)
        self._steps += 1
        if spawn and self._steps % 5 == 0:
            self._respawn(ego if ego is not None and ego.reaction != "none" else None)

    # ------------------------------------------------------------------ helpers of the agent models
    def obstacles(
        self, j: np.ndarray, ego: EgoObstacle | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(boxes [.., 5], velocities [.., 2], kinds [..], is_ego [..]) of tree entries ``j`` (slot ids, -1 = ego)."""
        safe = np.maximum(j, 0)
        box = self.boxes()[safe]
        vel = self.vel[safe]
        if ego is not None:
            is_ego = (j == -1)[..., None]
            box = np.where(is_ego, ego.box, box)
            vel = np.where(is_ego, ego.velocity, vel)
        return box, vel, self.kind[safe], j == -1

    @staticmethod
    def near(
        tree_slots: tuple[cKDTree | None, np.ndarray], xy: np.ndarray, k: int, reach: float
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

    def choose_successor(self, seg: np.ndarray) -> np.ndarray:
        """int64 [n]: the segment after each of ``seg`` [n] (straight, or a right turn with 1 - straight_prob)."""
        succ = self.map.seg_succ[seg]  # [n, 2]
        turn = (succ[:, 1] >= 0) & (self.rng.random(seg.size) > self.config.straight_prob)
        return np.where(turn, succ[:, 1], succ[:, 0])

    def despawn(self, slots: np.ndarray) -> None:
        """Free the slots [n] (the agents leave)."""
        self.alive[slots] = False
        self.vel[slots] = 0.0
        self.despawned += slots.size


def _polygon_boxes(polys: list[np.ndarray]) -> np.ndarray:
    """float64 [n, 5] oriented boxes of rectangles given by their 4 corners [4, 2] in order."""
    out = []
    for p in polys:
        a, b = p[1] - p[0], p[2] - p[1]
        out.append([*p.mean(0), np.arctan2(a[1], a[0]), np.hypot(*a), np.hypot(*b)])
    return np.array(out, np.float64).reshape(-1, 5)
