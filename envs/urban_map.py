"""The urban map: a grid of signalised intersections built on highway-env's RoadNetwork.

Every road is two-way with ``lanes`` lanes per direction (right-hand traffic in the math frame:
+x east, +y north, headings counter-clockwise). Intersections are squares of half-side
``box_m``; each arm has a crosswalk just outside the box and a stop line behind it. Lanes are
highway-env ``StraightLane``s (roads and straight connectors) and ``CircularLane``s (right turns),
with highway-env line types so its ``LaneGraphics`` draws the markings.

For the vectorised agents the map is also kept as arrays:

* segments (every lane, Nseg of them): uniformly resampled polylines ``seg_xy [Nseg, P, 2]``,
  ``seg_heading [Nseg, P]``, lengths, a successor table, stop-line positions and light ids, and
  ``seg_of`` to find one by what it is (``("road" | "entry" | "straight" | "right" | "left",
  intersection, arm, lane)``). Left-turn connectors (inner lane to inner lane) exist for routes and
  scripted agents (``envs.scenarios``) only: the crowd never turns left (its successor table has
  straight and right), and the lights give no protected phase for it, so they are not in the road
  points either;
* the pedestrian graph (sidewalk corners, crosswalk ends, map-edge nodes) with adjacency and
  edge kinds (sidewalk / crosswalk), plus the opposite sidewalk of every block edge (jaywalking);
* drawing polygons (asphalt, sidewalks, crosswalks) and road points for the Scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

from stopnet.errors import ConfigError
from stopnet.types import RoadType

# Arm directions of an intersection: east, north, west, south.
ARMS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
ARM_NAMES = ("E", "N", "W", "S")
MAX_MAP_GRID = 10  # intersections per side at most
AGENTS_PER_INTERSECTION = 45.0  # auto_grid's urban density
SEG_ROAD, SEG_STRAIGHT, SEG_RIGHT, SEG_LEFT = 0, 1, 2, 3
EDGE_SIDEWALK, EDGE_CROSSWALK = 0, 1


@dataclass(frozen=True)
class MapConfig:
    """Geometry of the grid map.

    Attributes:
        grid: intersections along x and y.
        block_m: distance between neighbouring intersection centres [m].
        edge_m: length of the roads from the outer intersections to the map edge [m].
        lanes: lanes per direction.
        lane_width_m: lane width [m].
        sidewalk_m: sidewalk width [m].
        box_m: half side of the intersection box [m] (curb corners have radius box - road half width).
        crosswalk_m: crosswalk width [m].
        resample_m: spacing of the segment polylines used by the vectorised agents [m].
    """

    grid: tuple[int, int] = (3, 3)
    block_m: float = 80.0  # [m]
    edge_m: float = 40.0  # [m]
    lanes: int = 2
    lane_width_m: float = 3.5  # [m]
    sidewalk_m: float = 3.0  # [m]
    box_m: float = 10.0  # [m]
    crosswalk_m: float = 3.0  # [m]
    resample_m: float = 0.5  # [m]

    def __post_init__(self) -> None:
        if min(self.grid) < 1 or max(self.grid) > MAX_MAP_GRID:
            raise ConfigError(f"MapConfig.grid must be 1..{MAX_MAP_GRID} intersections per side, got {self.grid}")
        if self.lanes < 1 or self.lanes > 4:
            raise ConfigError(f"MapConfig.lanes must be 1..4, got {self.lanes}")
        if self.box_m < self.road_half_m + 1.0:
            raise ConfigError(
                f"MapConfig.box_m ({self.box_m} m) must exceed the road half width + 1 m ({self.road_half_m + 1} m)"
            )
        if self.block_m < 2 * (self.stop_line_m + 10.0):
            raise ConfigError(f"MapConfig.block_m ({self.block_m} m) is too short for the intersections")

    @property
    def road_half_m(self) -> float:
        return self.lanes * self.lane_width_m

    @property
    def crosswalk_center_m(self) -> float:
        """Distance of the crosswalk centre line from the intersection centre [m]."""
        return self.box_m + 0.5 + self.crosswalk_m / 2

    @property
    def stop_line_m(self) -> float:
        """Distance of the stop line from the intersection centre [m]."""
        return self.box_m + 0.5 + self.crosswalk_m + 1.0

    @property
    def walk_offset_m(self) -> float:
        """Lateral offset of the pedestrian walking line from the road centre [m]."""
        return self.road_half_m + self.sidewalk_m / 2


def auto_grid(agents: int) -> tuple[int, int]:
    """Intersections per side so that the density stays urban (about 45 agents per intersection): 3 x 3 up
    to 405 agents, 5 x 5 at 1,000, 7 x 7 at 2,000, at most MAX_MAP_GRID x MAX_MAP_GRID (4,500 and up)."""
    side = int(np.clip(np.ceil(np.sqrt(max(agents, 1) / AGENTS_PER_INTERSECTION)), 3, MAX_MAP_GRID))
    return (side, side)


def _right(u: np.ndarray) -> np.ndarray:
    return np.array([u[1], -u[0]])


def _left(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


@dataclass
class UrbanMap:
    """The built map (see the module docstring). Build it with ``build_map(config)``."""

    config: MapConfig
    network: RoadNetwork
    centers: np.ndarray  # [I, 2] intersection centres
    # Segments.
    seg_lanes: list[AbstractLane]
    seg_index: list[tuple[str, str, int]]
    seg_xy: np.ndarray  # [Nseg, P, 2]
    seg_heading: np.ndarray  # [Nseg, P]
    seg_len: np.ndarray  # [Nseg]
    seg_ds: np.ndarray  # [Nseg] spacing of the resampled points
    seg_npts: np.ndarray  # [Nseg]
    seg_kind: np.ndarray  # [Nseg] SEG_ROAD / SEG_STRAIGHT / SEG_RIGHT
    seg_lane: np.ndarray  # [Nseg] lane id (0 inner .. lanes-1 curb)
    seg_succ: np.ndarray  # [Nseg, 2] successor segments, -1 padded
    seg_stop_s: np.ndarray  # [Nseg] stop-line position along the segment, inf if none
    seg_light: np.ndarray  # [Nseg] light group (intersection * 2 + axis) at the stop line, -1 if none
    seg_vmax: np.ndarray  # [Nseg] curve speed limit [m/s] (inf on straights)
    seg_is_entry: np.ndarray  # [Nseg] starts at the map edge
    seg_of: dict  # (kind, intersection, arm, lane) -> segment id; kind "road", "entry", "straight", "right", "left"
    # Lights: one stop point per approach lane.
    light_xy: np.ndarray  # [L, 2]
    light_group: np.ndarray  # [L] intersection * 2 + axis
    # Pedestrian graph.
    node_xy: np.ndarray  # [Nn, 2]
    node_adj: np.ndarray  # [Nn, 4] neighbour nodes, -1 padded
    node_edge_kind: np.ndarray  # [Nn, 4] EDGE_SIDEWALK / EDGE_CROSSWALK per neighbour
    node_intersection: np.ndarray  # [Nn] intersection of a node (-1 for map-edge nodes)
    node_is_exit: np.ndarray  # [Nn] map-edge node (pedestrians leave there)
    block_edges: np.ndarray  # [Eb, 2] node pairs of sidewalk edges along roads
    block_opposite: np.ndarray  # [Eb] index of the edge on the other side of the same road
    block_normal: np.ndarray  # [Eb, 2] unit normal of the road, pointing from the edge to the road
    # Drawing and Scene road points (world frame).
    asphalt: list[np.ndarray] = field(default_factory=list)  # polygons [k, 2]
    sidewalks: list[np.ndarray] = field(default_factory=list)
    crosswalks: list[np.ndarray] = field(default_factory=list)
    stop_lines: list[np.ndarray] = field(default_factory=list)  # [2, 2] each
    road_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    road_type: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int8))
    road_polyline_id: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int32))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the map [m]."""
        c = self.config
        ext = c.box_m + c.edge_m
        return (
            float(self.centers[:, 0].min() - ext),
            float(self.centers[:, 0].max() + ext),
            float(self.centers[:, 1].min() - ext),
            float(self.centers[:, 1].max() + ext),
        )

    def segment_pose(self, seg: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions [N, 2] and headings [N] at arc length ``s`` [N] along segments ``seg`` [N]."""
        u = np.clip(s, 0.0, self.seg_len[seg]) / self.seg_ds[seg]
        i0 = np.minimum(np.floor(u).astype(np.int64), self.seg_npts[seg] - 2)
        f = (u - i0)[:, None]
        p0, p1 = self.seg_xy[seg, i0], self.seg_xy[seg, i0 + 1]
        h0, h1 = self.seg_heading[seg, i0], self.seg_heading[seg, i0 + 1]
        dh = np.mod(h1 - h0 + np.pi, 2 * np.pi) - np.pi
        return p0 + f * (p1 - p0), h0 + f[:, 0] * dh

    def route_polyline(self, segs: list[int]) -> np.ndarray:
        """float64 [P, 2] the concatenated centre line of consecutive segments."""
        parts = [self.seg_xy[k, : self.seg_npts[k]] for k in segs]
        return np.concatenate([parts[0]] + [p[1:] for p in parts[1:]], axis=0)


def build_map(config: MapConfig | None = None) -> UrbanMap:
    """Build the road network, segment arrays, lights, pedestrian graph and drawing geometry."""
    cfg = config or MapConfig()
    nx, ny = cfg.grid
    centers = np.array([[i * cfg.block_m, j * cfg.block_m] for j in range(ny) for i in range(nx)], np.float64)
    centers -= centers.mean(0)
    inter_id = {(i, j): j * nx + i for j in range(ny) for i in range(nx)}
    b, lw, L = cfg.box_m, cfg.lane_width_m, cfg.lanes
    offs = [(k + 0.5) * lw for k in range(L)]

    def neighbour(i: int, j: int, a: int) -> tuple[int, int] | None:
        di, dj = int(ARMS[a][0]), int(ARMS[a][1])
        n = (i + di, j + dj)
        return n if n in inter_id else None

    net = RoadNetwork()
    lanes: list[AbstractLane] = []
    index: list[tuple[str, str, int]] = []
    kind: list[int] = []
    lane_id: list[int] = []
    stop_s: list[float] = []
    light: list[int] = []
    entry: list[bool] = []
    by_key: dict[tuple, int] = {}

    def add(
        frm: str,
        to: str,
        k: int,
        lane: AbstractLane,
        knd: int,
        key: tuple,
        stop: float = np.inf,
        grp: int = -1,
        is_entry: bool = False,
    ) -> None:
        net.add_lane(frm, to, lane)
        by_key[key] = len(lanes)
        lanes.append(lane)
        index.append((frm, to, len(net.graph[frm][to]) - 1))
        kind.append(knd)
        lane_id.append(k)
        stop_s.append(stop)
        light.append(grp)
        entry.append(is_entry)

    def line_types(k: int) -> tuple[int, int]:
        right = LineType.CONTINUOUS_LINE if k == L - 1 else LineType.STRIPED
        left = LineType.CONTINUOUS if k == 0 else LineType.NONE
        return (right, left)

    far = b + cfg.edge_m
    # Roads: each directed road leaves intersection X along arm a, towards its neighbour or the map edge.
    # Also the entry roads coming in from the map edge into outer intersections.
    for (i, j), x in inter_id.items():
        c = centers[x]
        for a in range(4):
            d = ARMS[a]
            r = _right(d)
            nb = neighbour(i, j, a)
            for k in range(L):
                start = c + d * b + r * offs[k]
                if nb is not None:
                    y = inter_id[nb]
                    end = centers[y] - d * b + r * offs[k]
                    length = np.linalg.norm(end - start)
                    grp = y * 2 + (0 if a in (0, 2) else 1)
                    add(
                        f"X{x}:{ARM_NAMES[a]}:out",
                        f"X{y}:{ARM_NAMES[(a + 2) % 4]}:in",
                        k,
                        StraightLane(start, end, lw, line_types(k)),
                        SEG_ROAD,
                        ("road", x, a, k),
                        length - (cfg.stop_line_m - b),
                        grp,
                    )
                else:
                    end = c + d * far + r * offs[k]
                    add(
                        f"X{x}:{ARM_NAMES[a]}:out",
                        f"edge{x}{ARM_NAMES[a]}:out",
                        k,
                        StraightLane(start, end, lw, line_types(k)),
                        SEG_ROAD,
                        ("road", x, a, k),
                    )
                    # The entry road on the same arm, travelling towards the intersection.
                    u = -d
                    rr = _right(u)
                    s0 = c + d * far + rr * offs[k]
                    e0 = c + d * b + rr * offs[k]
                    grp = x * 2 + (0 if a in (0, 2) else 1)
                    add(
                        f"edge{x}{ARM_NAMES[a]}:in",
                        f"X{x}:{ARM_NAMES[a]}:in",
                        k,
                        StraightLane(s0, e0, lw, line_types(k)),
                        SEG_ROAD,
                        ("entry", x, a, k),
                        cfg.edge_m - (cfg.stop_line_m - b),
                        grp,
                        True,
                    )
    # Connectors inside each intersection: straight for every lane, right turn from the curb lane.
    for (_i, _j), x in inter_id.items():
        c = centers[x]
        for a in range(4):
            u = -ARMS[a]  # travel direction of traffic arriving on arm a
            r = _right(u)
            for k in range(L):
                p0 = c + ARMS[a] * b + r * offs[k]
                p1 = c - ARMS[a] * b + r * offs[k]
                add(
                    f"X{x}:{ARM_NAMES[a]}:in",
                    f"X{x}:{ARM_NAMES[(a + 2) % 4]}:out",
                    k,
                    StraightLane(p0, p1, lw, (LineType.NONE, LineType.NONE)),
                    SEG_STRAIGHT,
                    ("straight", x, a, k),
                )
            k = L - 1
            a_out = int(np.argmax(ARMS @ r))  # turning right: leave along the arm pointing to the right
            lane = _turn_lane(c, a, a_out, offs[k], b, b - offs[k], lw)
            add(f"X{x}:{ARM_NAMES[a]}:in", f"X{x}:{ARM_NAMES[a_out]}:out", k, lane, SEG_RIGHT, ("right", x, a, k))

    # Left turns from the inner lane (routes and scripted agents only, see the module docstring),
    # added after every other lane so the crowd's segment ids do not depend on them.
    for (_i, _j), x in inter_id.items():
        c = centers[x]
        for a in range(4):
            u = -ARMS[a]
            r = _right(u)
            a_out = int(np.argmax(ARMS @ _left(u)))
            lane = _turn_lane(c, a, a_out, offs[0], b, b + offs[0], lw)
            add(f"X{x}:{ARM_NAMES[a]}:in", f"X{x}:{ARM_NAMES[a_out]}:out", 0, lane, SEG_LEFT, ("left", x, a, 0))

    nseg = len(lanes)
    # Successors: road/entry lane ending at X arm a -> connectors; connector -> outgoing road.
    succ = -np.ones((nseg, 2), np.int64)
    for key, sid in by_key.items():
        knd, x, a, k = key
        if knd in ("road", "entry"):
            if knd == "road":
                nb_int = int(index[sid][1].split(":")[0][1:]) if index[sid][1].startswith("X") else None
                if nb_int is None:
                    continue
                arm_in = (a + 2) % 4
            else:
                nb_int, arm_in = x, a
            nxt = [by_key[("straight", nb_int, arm_in, k)]]
            if ("right", nb_int, arm_in, k) in by_key:
                nxt.append(by_key[("right", nb_int, arm_in, k)])
            succ[sid, : len(nxt)] = nxt
        else:
            u = -ARMS[a]
            turn = {"straight": u, "right": _right(u), "left": _left(u)}[knd]
            a_out = int(np.argmax(ARMS @ turn))
            succ[sid, 0] = by_key[("road", x, a_out, k)]

    # Resample every lane uniformly.
    seg_len = np.array([ln.length for ln in lanes])
    npts = np.maximum(2, np.ceil(seg_len / cfg.resample_m).astype(np.int64) + 1)
    P = int(npts.max())
    seg_xy = np.zeros((nseg, P, 2))
    seg_h = np.zeros((nseg, P))
    for sid, ln in enumerate(lanes):
        ss = np.linspace(0.0, ln.length, npts[sid])
        pts = np.array([ln.position(s, 0.0) for s in ss])
        hs = np.array([ln.heading_at(s) for s in ss])
        seg_xy[sid, : npts[sid]] = pts
        seg_xy[sid, npts[sid] :] = pts[-1]
        seg_h[sid, : npts[sid]] = hs
        seg_h[sid, npts[sid] :] = hs[-1]
    seg_ds = seg_len / (npts - 1)
    kinds = np.array(kind, np.int8)
    vmax = np.full(nseg, np.inf)
    a_lat = 2.0  # [m/s^2] comfortable lateral acceleration in turns
    for sid, ln in enumerate(lanes):
        if isinstance(ln, CircularLane):
            vmax[sid] = np.sqrt(a_lat * ln.radius)

    # Lights: the stop point of every approach lane.
    light_xy, light_group = [], []
    for sid in range(nseg):
        if light[sid] >= 0:
            p, _ = _pose_on(seg_xy[sid], seg_ds[sid], npts[sid], stop_s[sid])
            light_xy.append(p)
            light_group.append(light[sid])

    m = UrbanMap(
        config=cfg,
        network=net,
        centers=centers,
        seg_lanes=lanes,
        seg_index=index,
        seg_xy=seg_xy,
        seg_heading=seg_h,
        seg_len=seg_len,
        seg_ds=seg_ds,
        seg_npts=npts,
        seg_kind=kinds,
        seg_lane=np.array(lane_id, np.int64),
        seg_succ=succ,
        seg_stop_s=np.array(stop_s),
        seg_light=np.array(light, np.int64),
        seg_vmax=vmax,
        seg_is_entry=np.array(entry, bool),
        seg_of=dict(by_key),
        light_xy=np.array(light_xy),
        light_group=np.array(light_group, np.int64),
        **_pedestrian_graph(cfg, centers, inter_id),
    )
    _add_geometry(m, inter_id)
    return m


def _turn_lane(
    c: np.ndarray, arm_in: int, arm_out: int, offset: float, box: float, radius: float, width: float
) -> CircularLane:
    """The arc from the lane ``offset`` [m] right of centre arriving on ``arm_in`` to the one leaving on ``arm_out``.

    Its centre is the box corner between the two arms; ``radius`` is box - offset for a right
    turn, box + offset for a left one.
    """
    p0 = c + ARMS[arm_in] * box + _right(-ARMS[arm_in]) * offset
    p1 = c + ARMS[arm_out] * box + _right(ARMS[arm_out]) * offset
    corner = c + ARMS[arm_in] * box + ARMS[arm_out] * box
    ph0 = np.arctan2(*(p0 - corner)[::-1])
    ph1 = np.arctan2(*(p1 - corner)[::-1])
    dph = float(np.mod(ph1 - ph0 + np.pi, 2 * np.pi) - np.pi)
    return CircularLane(
        corner, radius, ph0, ph0 + dph, clockwise=dph > 0, width=width, line_types=(LineType.NONE, LineType.NONE)
    )


def _pose_on(xy: np.ndarray, ds: float, n: int, s: float) -> tuple[np.ndarray, int]:
    i = int(np.clip(round(s / ds), 0, n - 1))
    return xy[i], i


def _pedestrian_graph(cfg: MapConfig, centers: np.ndarray, inter_id: dict) -> dict:
    """Nodes (corners, crosswalk ends, map-edge ends) and edges of the sidewalk network."""
    w = cfg.walk_offset_m
    cw = cfg.crosswalk_center_m
    far = cfg.box_m + cfg.edge_m
    nodes: list[np.ndarray] = []
    node_int: list[int] = []
    exits: list[bool] = []
    edges: dict[tuple[int, int], int] = {}
    ids: dict[tuple, int] = {}

    def node(key: tuple, xy: np.ndarray, x: int, is_exit: bool = False) -> int:
        if key not in ids:
            ids[key] = len(nodes)
            nodes.append(xy)
            node_int.append(x)
            exits.append(is_exit)
        return ids[key]

    def edge(p: int, q: int, kind: int) -> None:
        edges[(p, q)] = kind
        edges[(q, p)] = kind

    block: list[tuple[int, int, int, int, np.ndarray]] = []  # (p, q, road key, side, normal)
    for (i, j), x in inter_id.items():
        c = centers[x]
        for a in range(4):
            d, lft = ARMS[a], _left(ARMS[a])
            ends = []
            for side in (1, -1):  # left / right of the arm direction
                e = node(("cw", x, a, side), c + d * cw + lft * side * w, x)
                ends.append(e)
                # Corner between arm a and the arm on this side.
                corner_dir = d + lft * side
                q = node(("corner", x, tuple(np.sign(corner_dir).astype(int))), c + corner_dir * w, x)
                edge(e, q, EDGE_SIDEWALK)
                di, dj = int(d[0]), int(d[1])
                nb = inter_id.get((i + di, j + dj))
                if nb is not None:
                    if a in (0, 1):  # each block edge once, from the lower-index side
                        f = node(("cw", nb, (a + 2) % 4, -side), centers[nb] - d * cw + lft * side * w, nb)
                        edge(e, f, EDGE_SIDEWALK)
                        block.append((e, f, (x, a), side, -lft * side))
                else:
                    f = node(("exit", x, a, side), c + d * far + lft * side * w, -1, True)
                    edge(e, f, EDGE_SIDEWALK)
                    block.append((e, f, (x, a), side, -lft * side))
            edge(ends[0], ends[1], EDGE_CROSSWALK)
    nn = len(nodes)
    adj = -np.ones((nn, 4), np.int64)
    kinds = np.zeros((nn, 4), np.int8)
    fill = np.zeros(nn, np.int64)
    for (p, q), k in sorted(edges.items()):
        adj[p, fill[p]] = q
        kinds[p, fill[p]] = k
        fill[p] += 1
    block_edges = np.array([[p, q] for p, q, _, _, _ in block], np.int64)
    opposite = np.zeros(len(block), np.int64)
    for e1, (_, _, road1, side1, _) in enumerate(block):
        for e2, (_, _, road2, side2, _) in enumerate(block):
            if road1 == road2 and side1 == -side2:
                opposite[e1] = e2
    return dict(
        node_xy=np.array(nodes),
        node_adj=adj,
        node_edge_kind=kinds,
        node_intersection=np.array(node_int, np.int64),
        node_is_exit=np.array(exits, bool),
        block_edges=block_edges,
        block_opposite=opposite,
        block_normal=np.array([n for *_, n in block]),
    )


def _rect(p: np.ndarray, q: np.ndarray, half_width: float) -> np.ndarray:
    """[4, 2] rectangle around the segment p -> q with the given half width."""
    d = (q - p) / np.linalg.norm(q - p)
    n = _left(d) * half_width
    return np.array([p + n, q + n, q - n, p - n])


def _add_geometry(m: UrbanMap, inter_id: dict) -> None:
    """Drawing polygons and Scene road points (lane centres, lines, edges, crosswalks, stop lines, sidewalks)."""
    cfg = m.config
    w, sw, b = cfg.road_half_m, cfg.sidewalk_m, cfg.box_m
    far = b + cfg.edge_m
    polylines: list[tuple[np.ndarray, int]] = []
    for (i, j), x in inter_id.items():
        c = m.centers[x]
        m.asphalt.append(np.array([c + (-b, -b), c + (b, -b), c + (b, b), c + (-b, b)]))
        for a in range(4):
            d, lft = ARMS[a], _left(ARMS[a])
            nb = inter_id.get((i + int(d[0]), j + int(d[1])))
            end = (m.centers[nb] - d * b) if nb is not None else c + d * far
            if nb is None or a in (0, 1):
                m.asphalt.append(_rect(c + d * b, end, w))
                for side in (1, -1):
                    mid = lft * side * (w + sw / 2)
                    m.sidewalks.append(_rect(c + d * b + mid, end + mid, sw / 2))
                    polylines.append((np.array([c + d * b + lft * side * w, end + lft * side * w]), RoadType.ROAD_EDGE))
                    polylines.append(
                        (np.array([c + d * b + lft * side * (w + sw), end + lft * side * (w + sw)]), RoadType.SIDEWALK)
                    )
                    for k in range(1, cfg.lanes):
                        off = lft * side * k * cfg.lane_width_m
                        polylines.append((np.array([c + d * b + off, end + off]), RoadType.ROAD_LINE))
                polylines.append((np.array([c + d * b, end]), RoadType.ROAD_LINE))  # centre line
            # Crosswalk across arm a, stop line across its incoming lanes.
            p = c + d * cfg.crosswalk_center_m
            cw = _rect(p - lft * w, p + lft * w, cfg.crosswalk_m / 2)
            m.crosswalks.append(cw)
            polylines.append((np.vstack([cw, cw[:1]]), RoadType.CROSSWALK))
            sl = c + d * cfg.stop_line_m
            m.stop_lines.append(np.array([sl, sl + _right(-d) * w]))
            polylines.append((m.stop_lines[-1], RoadType.STOP_LINE))
            # Sidewalk corner square and curb arc between arm a and the next arm (counter-clockwise).
            nxt = ARMS[(a + 1) % 4]
            m.sidewalks.append(
                np.array([c + d * w + nxt * w, c + d * b + nxt * w, c + d * b + nxt * b, c + d * w + nxt * b])
            )
            corner = c + d * b + nxt * b
            t = np.linspace(0, np.pi / 2, 5)[:, None]
            arc = corner - d * (b - w) * np.sin(t) - nxt * (b - w) * np.cos(t)
            polylines.append((arc, RoadType.ROAD_EDGE))
    for sid in np.flatnonzero(m.seg_kind != SEG_LEFT):
        n = m.seg_npts[sid]
        step = max(1, int(round(2.0 / m.seg_ds[sid])))
        idx = np.unique(np.r_[np.arange(0, n, step), n - 1])
        polylines.append((m.seg_xy[sid, idx], RoadType.LANE_CENTER))
    pts, types, pids = [], [], []
    for pid, (line, rtype) in enumerate(polylines):
        dense = _densify(line, 2.0)
        pts.append(dense)
        types.append(np.full(len(dense), int(rtype), np.int8))
        pids.append(np.full(len(dense), pid, np.int32))
    m.road_points = np.concatenate(pts).astype(np.float32)
    m.road_type = np.concatenate(types)
    m.road_polyline_id = np.concatenate(pids)


def _densify(line: np.ndarray, step: float) -> np.ndarray:
    """Insert points so consecutive points are at most ``step`` apart."""
    out = [line[:1]]
    for p, q in zip(line[:-1], line[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(q - p) / step)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(p + t * (q - p))
    return np.concatenate(out)
