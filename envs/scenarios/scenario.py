"""A scenario family's episode: the ego's route to one encounter, the scripted actors, the lights.

A ``Scenario`` is attached to a ``CrowdWorld``; the ordinary crowd is still there at the requested
agent count and keeps its reaction to the ego, while the family's actors (``envs.scenarios.actors``)
are moved by the scenario. The world calls four hooks:

    ego_start(world, rng, goal)  -> EgoStart   the route through the encounter, the actors placed
    before_warm_up(world, how)                 triggers and the ego's light timed for its nominal arrival
    after_warm_up(world)                       crowd vehicles cleared from the ego's way ahead
    step(world, dt, ego)                       the actors moved (on their clock, not by the ego)

Geometry is written in an intersection's *road frame*: ``along`` [m] in the ego's direction of
travel from the intersection centre (negative before it), ``lat`` [m] to the ego's right. A
family (``envs.scenarios.families``) fills ``build`` with actors in that frame and names the
conflict point on the ego's route; everything is reproducible from (family, seed, difficulty).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.background import EgoObstacle, EgoStart, WarmUp
from envs.route import arc_length, route_geometry
from envs.scenarios.actors import Actor, Program, ego_arrival_s
from envs.urban_map import ARMS, UrbanMap
from stopnet.geometry import boxes_overlap
from stopnet.types import AgentType

VEH, PED, CYC = int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST)
ACTOR_SIZE = {VEH: (4.6, 1.9), CYC: (1.8, 0.7), PED: (0.5, 0.5)}  # (length, width) [m]
WARM_UP_S = 3.0  # [s] the env's default warm-up, for placing actors (triggers and syncs absorb the rest)
GOAL_PAST_BOX_M = 10.0  # [m] the goal lies this far past the intersection box on the exit road


def _right(u: np.ndarray) -> np.ndarray:
    return np.array([u[1], -u[0]])


@dataclass(frozen=True)
class RoadFrame:
    """An intersection seen from the ego's approach: centre [2], travel direction ``u`` [2], right ``r`` [2]."""

    center: np.ndarray
    u: np.ndarray
    r: np.ndarray

    def xy(self, along, lat) -> np.ndarray:
        """World points [..., 2] of road-frame coordinates (broadcast)."""
        along, lat = np.asarray(along, np.float64), np.asarray(lat, np.float64)
        return self.center + along[..., None] * self.u + lat[..., None] * self.r

    def heading(self, direction: np.ndarray) -> float:
        """World heading [rad] of a road-frame direction (d_along, d_lat)."""
        d = direction[0] * self.u + direction[1] * self.r
        return float(np.arctan2(d[1], d[0]))


class Scenario:
    """One episode of a family (see the module docstring); subclasses implement ``build``.

    Attributes:
        name: the family name; difficulty: in [0, 1] (harder = later, closer threats).
        actors: the scripted agents; conflict_s: arc length of the conflict point on the ego route [m].
        turn: the ego's movement at the intersection: "straight", "right" or "left".
        lane: the ego's lane (0 inner, 1 curb); green_lead_s: the ego's light turns green this long
            before its nominal arrival at the conflict [s].
    """

    name = "scenario"
    turn = "straight"
    green_lead_s = 5.0
    start_along = -67.0  # [m] the ego's start, in the road frame (just past the previous intersection)

    def __init__(self, difficulty: float = 0.5) -> None:
        self.difficulty = float(difficulty)
        self.actors: list[Actor] = []
        self.conflict_s = 0.0
        self.lane = 1
        self._route = np.zeros((0, 2))
        self._cum = np.zeros(1)
        self._start_time = 0.0
        self._ego_xy: np.ndarray | None = None

    # ------------------------------------------------------------------ to override
    def choose_lane(self, rng: np.random.Generator) -> int:
        """The ego's lane (0 inner, 1 curb); the left turn needs the inner one."""
        return 0 if self.turn == "left" else int(rng.integers(2))

    def build(self, world, frame: RoadFrame, rng: np.random.Generator) -> np.ndarray:
        """Place the actors (``add_actor``); return the conflict point, world xy [2], on the ego's route."""
        raise NotImplementedError

    def arrival_at(self, xy: np.ndarray) -> float:
        """Seconds from the start of the warm-up until a nominal ego reaches the route point nearest ``xy`` [2]."""
        return WARM_UP_S + ego_arrival_s(_arc_of(self._route, np.asarray(xy, np.float64)), 0.0)

    def lerp(self, easy: float, hard: float) -> float:
        """``easy`` at difficulty 0, ``hard`` at 1."""
        return easy + (hard - easy) * self.difficulty

    # ------------------------------------------------------------------ hooks the world calls
    def ego_start(self, world, rng: np.random.Generator, goal_distance: float) -> EgoStart:
        """The ego's start and route through a random intersection; the family's actors placed."""
        m: UrbanMap = world.map
        self.lane = self.choose_lane(rng)
        x, a_in, segs = self._pick_approach(m, rng)
        frame = RoadFrame(m.centers[x], -ARMS[a_in], _right(-ARMS[a_in]))
        self.intersection, self.arm = x, a_in
        approach = segs[0]
        start_xy = frame.xy(self.start_along, (self.lane + 0.5) * m.config.lane_width_m)
        s0 = float(np.clip(_arc_of(m.route_polyline([approach]), start_xy), 1.0, m.seg_len[approach] - 20.0))
        route, stops = route_geometry(m, segs, s0)
        self._route, self._cum = route, arc_length(route)
        conflict = self.build(world, frame, rng)
        self.conflict_s = _arc_of(route, conflict)
        box_exit_s = _arc_of(route, frame.xy(*self._exit_point(m)))
        goal = min(box_exit_s + GOAL_PAST_BOX_M, float(self._cum[-1]) - 5.0)
        xy, h = m.segment_pose(np.array([approach]), np.array([s0]))
        return EgoStart(0, xy[0], float(h[0]), 0.0, route, stops, goal, network=m.network)

    def before_warm_up(self, world, how: WarmUp) -> None:
        """Set the triggers (``Program.lead_s`` before the nominal ego's arrival at the conflict) and
        the ego's light (green ``green_lead_s`` before it)."""
        self._start_time = world.time + how.steps * how.dt
        arrival = self._start_time + ego_arrival_s(self.conflict_s, 0.0)
        for a in self.actors:
            if a.program.lead_s is not None:
                a.program.trigger_at = arrival - a.program.lead_s
        cfg = world.config.lights
        axis = 0 if abs(ARMS[self.arm][0]) > 0.5 else 1
        half = cfg.green_s + cfg.yellow_s + cfg.walk_s
        world.light_offsets[self.intersection] = np.mod(axis * half - (arrival - self.green_lead_s), cfg.cycle_s)
        world._groups_time = None

    def after_warm_up(self, world) -> None:
        """Despawn crowd lane agents standing in the ego's lane between it and 10 m past the conflict."""
        end = min(int(np.searchsorted(self._cum, self.conflict_s + 10.0)), len(self._route) - 1)
        pts = self._route[: end + 1 : 4]
        d = np.diff(pts, axis=0)
        boxes = np.column_stack(
            [(pts[1:] + pts[:-1]) / 2, np.arctan2(d[:, 1], d[:, 0]), np.hypot(*d.T) + 1.0, np.full(len(d), 3.0)]
        )
        live = np.flatnonzero(world.alive & ~world.scripted & (world.kind != PED))
        if live.size == 0 or len(boxes) == 0:
            return
        b = world.boxes()[live]
        hit = boxes_overlap(b[:, None], boxes[None]).any(1)
        world.despawn(live[hit])

    def step(self, world, dt: float, ego: EgoObstacle | None) -> None:
        """Move the actors by ``dt`` [s] after the crowd has moved (``ego`` is only where occlusion looks from)."""
        if ego is not None:
            self._ego_xy = np.asarray(ego.box[:2], np.float64)
        for a in self.actors:
            if not world.alive[a.slot]:
                continue
            a.advance(dt, a.target_speed(world.time))
            self._write(world, a)
            if a.finished:  # it has left (onto a sidewalk, off the map)
                world.despawn(np.array([a.slot]))

    def hidden(self, world) -> np.ndarray:
        """int64 [h] slots of occludable actors that a vehicle box hides from the ego now."""
        if self._ego_xy is None:
            return np.zeros(0, np.int64)
        occ = [a.slot for a in self.actors if a.program.occludable and world.alive[a.slot]]
        if not occ:
            return np.zeros(0, np.int64)
        veh = np.flatnonzero(world.alive & (world.kind == VEH))
        veh = veh[np.hypot(*(world.pos[veh] - self._ego_xy).T) < 60.0]
        if veh.size == 0:
            return np.zeros(0, np.int64)
        boxes = world.boxes()[veh]
        out = [s for s in occ if _segment_hits_boxes(self._ego_xy, world.pos[s], boxes)]
        return np.asarray(out, np.int64)

    # ------------------------------------------------------------------ helpers for families
    def add_actor(
        self, world, kind: int, path: np.ndarray, program: Program, speed: float = 0.0, s: float = 0.0
    ) -> Actor:
        """A scripted agent of ``kind`` at arc length ``s`` [m] of ``path`` (world [P, 2]) doing ``program``."""
        slot = int(world.new_scripted_slot(kind, *ACTOR_SIZE[kind]))
        actor = Actor(slot, path, program, speed=speed)
        actor.s = float(np.clip(s, 0.0, actor.cum[-1]))
        self.actors.append(actor)
        self._write(world, actor)
        return actor

    def _write(self, world, a: Actor) -> None:
        xy, h = a.pose()
        k = a.slot
        world.pos[k], world.heading[k] = xy, h
        world.vel[k] = a.speed * np.array([np.cos(h), np.sin(h)])

    def _pick_approach(self, m: UrbanMap, rng: np.random.Generator) -> tuple[int, int, list[int]]:
        """(intersection, arm the ego arrives on, route segments) with a full-length road before the box."""
        options = []
        for x in range(len(m.centers)):
            for a in range(4):
                nb = m.centers[x] + ARMS[a] * m.config.block_m
                if np.min(np.hypot(*(m.centers - nb).T)) < 1.0:  # a neighbour: a full block before the box
                    options.append((x, a))
        x, a = options[int(rng.integers(len(options)))]
        nb = int(np.argmin(np.hypot(*(m.centers - (m.centers[x] + ARMS[a] * m.config.block_m)).T)))
        k = self.lane
        approach = m.seg_of[("road", nb, (a + 2) % 4, k)]
        connector = m.seg_of[(self.turn, x, a, k)]
        segs = [approach, connector, int(m.seg_succ[connector, 0])]
        while len(segs) < 6 and m.seg_succ[segs[-1], 0] >= 0:
            segs.append(int(m.seg_succ[segs[-1], 0]))  # straight on (room for the goal)
        return x, a, segs

    def _exit_point(self, m: UrbanMap) -> tuple[float, float]:
        """Road-frame (along, lat) where the ego's route leaves the box."""
        b, off = m.config.box_m, (self.lane + 0.5) * m.config.lane_width_m
        return {"straight": (b, off), "right": (-off, b), "left": (off, -b)}[self.turn]


def _arc_of(line: np.ndarray, xy: np.ndarray) -> float:
    """Arc length [m] of the point of polyline ``line`` [P, 2] nearest to ``xy`` [2]."""
    p0, p1 = line[:-1], line[1:]
    d = p1 - p0
    t = np.clip(((xy - p0) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    k = int(np.argmin(np.hypot(*(xy - (p0 + t[:, None] * d)).T)))
    return float(arc_length(line)[k] + t[k] * np.hypot(*d[k]))


def _segment_hits_boxes(a: np.ndarray, b: np.ndarray, boxes: np.ndarray) -> bool:
    """Whether the segment ``a`` -> ``b`` [2] passes through any of ``boxes`` [n, 5] (slab test in each box frame)."""
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])

    def local(p):
        d = p - boxes[:, :2]
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)

    pa, pb = local(a), local(b)
    half = boxes[:, 3:5] / 2
    d = pb - pa
    t0, t1 = np.zeros(len(boxes)), np.ones(len(boxes))
    for ax in range(2):
        dd = np.where(np.abs(d[:, ax]) < 1e-12, 1e-12, d[:, ax])
        ta = (-half[:, ax] - pa[:, ax]) / dd
        tb = (half[:, ax] - pa[:, ax]) / dd
        t0 = np.maximum(t0, np.minimum(ta, tb))
        t1 = np.minimum(t1, np.maximum(ta, tb))
    inside_end = (np.abs(pb) <= half).all(1)  # the occluded agent itself touching a box does not hide it
    return bool(((t0 < t1) & ~inside_end).any())
