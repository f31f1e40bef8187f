"""Log replay: recorded agents played back around the ego, non-reactive (as nuPlan/Waymax do).

``LogReplay`` is the logged ``envs.background.Background``, on top of a ``stopnet.data.Log``: step
``k`` shows every track valid at source step ``current_index + k``. The logged ego (SDC) is left
out; the env's own ego starts at its logged pose, its logged future path is the route, and the
history before the start is the logged past (there is no warm-up).
"""

from __future__ import annotations

import copy

import numpy as np
from scipy.spatial import cKDTree

from envs.background import EgoObstacle, EgoStart, WarmUp
from envs.route import arc_length
from envs.scene_builder import Snapshot, StaticMap
from stopnet.data.log import Log
from stopnet.errors import ConfigError
from stopnet.geometry import boxes_overlap
from stopnet.scene import HEADING, LENGTH, VX, VY, WIDTH, X, Y
from stopnet.types import RoadType

_TOL = 1e-6
LANE_WIDTH_M = 4.0  # [m] drivable width around a logged lane centre
EXPERT_CORRIDOR_M = 7.0  # [m] drivable width around the logged ego's path (its lane and half of each neighbour)


class LogReplay:
    """Replays ``log`` from its ``current_index``; ``dt`` [s] must equal the log's step."""

    map = None  # a logged map is only points: the renderer draws ``static``

    def __init__(self, log: Log, dt: float) -> None:
        if log.ego_index is None:
            raise ConfigError(f"{log.where}: log replay needs a log with an ego (SDC) track")
        if abs(dt - log.dt) > _TOL:
            raise ConfigError(
                f"{log.where}: replay steps at the log's {log.dt} s; set simulation_frequency={round(1 / log.dt)}"
            )
        self.log = log
        self.source = f"replay-{log.source}"
        self.index = int(log.current_index)
        self.time = 0.0
        others = np.ones(log.num_agents, bool)
        others[log.ego_index] = False
        self._others = np.flatnonzero(others)
        self.static = StaticMap(
            road_points=log.road_points.astype(np.float32),
            road_type=log.road_type.astype(np.int8),
            road_polyline_id=log.road_polyline_id.astype(np.int32),
            light_xy=log.light_points.astype(np.float32),
        )

    @property
    def done(self) -> bool:
        """The log has no further step."""
        return self.index >= self.log.num_steps - 1

    @property
    def lights(self) -> np.ndarray:
        return self.log.light_state[:, self.index]

    def group_states(self) -> np.ndarray:
        """No light groups: a logged route has no stop lines to check."""
        return np.zeros(0, np.int8)

    def drivable_boxes(self) -> np.ndarray:
        """float64 [n, 5] boxes 4 m wide around every lane-centre segment of the logged map, and 7 m
        wide along the logged ego's own path (where the expert drove is drivable, lane centres or
        not: with the lane corridors alone even the oracle's ego left them by 1.8 m on the shared
        WOMD sample, whose map holds no lane centre where the SDC drove)."""
        st = self.static
        pts, pid = st.road_points.astype(np.float64), st.road_polyline_id
        lane = st.road_type == int(RoadType.LANE_CENTER)
        seg = lane[:-1] & lane[1:] & (pid[:-1] == pid[1:])
        e = self.log.ego_index
        path = self.log.states[e][self.log.valid[e]][:, [X, Y]].astype(np.float64)
        p = np.concatenate([pts[:-1][seg], path[:-1]])
        q = np.concatenate([pts[1:][seg], path[1:]])
        d = q - p
        length = np.hypot(*d.T)
        width = np.r_[np.full(int(seg.sum()), LANE_WIDTH_M), np.full(len(path) - 1, EXPERT_CORRIDOR_M)]
        keep = length > 1e-6
        return np.column_stack([(p + q)[keep] / 2, np.arctan2(d[keep, 1], d[keep, 0]), length[keep] + 0.5, width[keep]])

    def ego_start(self, rng: np.random.Generator, goal_distance: float) -> EgoStart:
        """The logged ego's pose and size at the start; its logged path (valid steps) is the route and goal."""
        e = self.log.ego_index
        st = self.log.states[e, self.index]
        ok = self.log.valid[e, self.index :]
        route = self.log.states[e, self.index :][ok][:, [X, Y]].astype(np.float64)
        return EgoStart(
            ego_id=int(self.log.agent_id[e]),
            xy=st[[X, Y]].astype(np.float64),
            heading=float(st[HEADING]),
            speed=float(np.hypot(st[VX], st[VY])),
            route=route,
            route_stops=np.zeros((0, 2)),
            goal_m=float(arc_length(route)[-1]) if len(route) > 1 else 0.0,
            length=max(float(st[LENGTH]), 1.0),
            width=max(float(st[WIDTH]), 0.5),
        )

    def expert_progress_m(self) -> float:
        """How far [m] the logged ego drove along its logged path from the start to now (nuPlan's expert progress)."""
        e, start = self.log.ego_index, int(self.log.current_index)
        ok = self.log.valid[e, start : self.index + 1]
        path = self.log.states[e, start : self.index + 1][ok][:, [X, Y]].astype(np.float64)
        return float(arc_length(path)[-1]) if len(path) > 1 else 0.0

    def warm_up(self, ego: EgoObstacle, ego_id: int, ego_state: np.ndarray, how: WarmUp) -> list[Snapshot]:
        """The logged past, no warm-up steps: every ``how.record_every``-th logged step before the start
        with the logged ego where it is valid, then now with the env's ego ``ego_state``."""
        log, e = self.log, self.log.ego_index
        history = []
        for k in range(how.history_steps - 1, 0, -1):
            i = self.index - k * how.record_every
            if i >= 0 and log.valid[e, i]:
                history.append(self._snapshot_at(i).with_ego(ego_id, log.states[e, i]))
        history.append(self.snapshot().with_ego(ego_id, ego_state))
        return history

    def snapshot(self) -> Snapshot:
        return self._snapshot_at(self.index)

    def _snapshot_at(self, i: int) -> Snapshot:
        a = self._others[self.log.valid[self._others, i]]
        light = np.where(self.log.light_valid[:, i], self.log.light_state[:, i], 0).astype(np.int8)
        return Snapshot(
            self.log.agent_id[a].astype(np.int64),
            self.log.agent_type[a].astype(np.int8),
            self.log.states[a, i],
            light,
        )

    def boxes_kinds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(boxes [n, 5], kinds [n], ids [n], velocities [n, 2]) of the tracks valid now."""
        a = self._others[self.log.valid[self._others, self.index]]
        st = self.log.states[a, self.index]
        return (
            st[:, [X, Y, HEADING, LENGTH, WIDTH]].astype(np.float64),
            self.log.agent_type[a],
            self.log.agent_id[a],
            st[:, [VX, VY]].astype(np.float64),
        )

    def collision_pairs(self) -> np.ndarray:
        """int64 [P, 2] ids of logged agents whose boxes overlap now (log noise, parked cars)."""
        boxes, _, ids, _ = self.boxes_kinds()
        if len(boxes) < 2:
            return np.zeros((0, 2), np.int64)
        pairs = cKDTree(boxes[:, :2]).query_pairs(
            float(np.hypot(boxes[:, 3], boxes[:, 4]).max()), output_type="ndarray"
        )
        if len(pairs) == 0:
            return np.zeros((0, 2), np.int64)
        hit = boxes_overlap(boxes[pairs[:, 0]], boxes[pairs[:, 1]])
        return ids[pairs[hit]]

    def step(self, dt: float, ego: EgoObstacle | None = None, spawn: bool = True) -> None:
        """Show the logged step ``dt`` [s] later (a whole number of log steps; the log does not react to the ego)."""
        self.index = min(self.index + max(1, int(round(dt / self.log.dt))), self.log.num_steps - 1)
        self.time += dt

    def clone(self) -> LogReplay:
        return copy.copy(self)
