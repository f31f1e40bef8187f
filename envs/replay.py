"""Log replay: recorded agents played back around the ego, non-reactive (as nuPlan/Waymax do).

``LogReplay`` offers the part of ``CrowdWorld``'s interface the env uses (``step``, ``snapshot``,
``boxes_kinds``, ``lights``, ``clone``, ``time``) on top of a ``stopnet.data.Log``: step ``k`` shows
every track valid at source step ``current_index + k``. The logged ego (SDC) is left out; the env's
own ego starts at its logged pose and its logged future path is the route.
"""

from __future__ import annotations

import copy

import numpy as np

from envs.scene_builder import Snapshot, StaticMap
from stopnet.errors import ConfigError
from stopnet.geometry import boxes_overlap
from stopnet.scene import HEADING, LENGTH, WIDTH, X, Y

_TOL = 1e-6


class LogReplay:
    """Replays ``log`` from its ``current_index``; ``dt`` must equal the log's step."""

    def __init__(self, log, dt: float) -> None:
        if log.ego_index is None:
            raise ConfigError(f"{log.where}: log replay needs a log with an ego (SDC) track")
        if abs(dt - log.dt) > _TOL:
            raise ConfigError(
                f"{log.where}: replay steps at the log's {log.dt} s; set simulation_frequency={round(1 / log.dt)}"
            )
        self.log = log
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

    def ego_start(self) -> tuple[np.ndarray, float, float, float, float]:
        """(xy [2], heading, speed, length, width) of the logged ego at the start."""
        st = self.log.states[self.log.ego_index, self.index]
        return (
            st[[X, Y]].astype(np.float64),
            float(st[HEADING]),
            float(np.hypot(st[5], st[6])),
            float(st[LENGTH]),
            float(st[WIDTH]),
        )

    def ego_route(self) -> np.ndarray:
        """float64 [P, 2] the logged ego path from the start on (valid steps only)."""
        e = self.log.ego_index
        ok = self.log.valid[e, self.index :]
        return self.log.states[e, self.index :][ok][:, [X, Y]].astype(np.float64)

    @property
    def lights(self) -> np.ndarray:
        return self.log.light_state[:, self.index]

    def boxes_kinds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(boxes [n, 5], kinds [n], ids [n], velocities [n, 2]) of the tracks valid now."""
        a = self._others[self.log.valid[self._others, self.index]]
        st = self.log.states[a, self.index]
        return (
            st[:, [X, Y, HEADING, LENGTH, WIDTH]].astype(np.float64),
            self.log.agent_type[a],
            self.log.agent_id[a],
            st[:, 5:7].astype(np.float64),
        )

    def snapshot(self) -> Snapshot:
        a = self._others[self.log.valid[self._others, self.index]]
        light = np.where(self.log.light_valid[:, self.index], self.log.light_state[:, self.index], 0).astype(np.int8)
        return Snapshot(
            self.log.agent_id[a].astype(np.int64),
            self.log.agent_type[a].astype(np.int8),
            self.log.states[a, self.index],
            light,
        )

    def collision_pairs(self) -> np.ndarray:
        """int64 [P, 2] ids of logged agents whose boxes overlap now (log noise, parked cars)."""
        boxes, _, ids, _ = self.boxes_kinds()
        if len(boxes) < 2:
            return np.zeros((0, 2), np.int64)
        from scipy.spatial import cKDTree

        pairs = cKDTree(boxes[:, :2]).query_pairs(
            float(np.hypot(boxes[:, 3], boxes[:, 4]).max()), output_type="ndarray"
        )
        if len(pairs) == 0:
            return np.zeros((0, 2), np.int64)
        hit = boxes_overlap(boxes[pairs[:, 0]], boxes[pairs[:, 1]])
        return ids[pairs[hit]]

    def step(self, dt: float, ego=None, spawn: bool = True) -> None:
        if not self.done:
            self.index += 1
        self.time += dt

    def clone(self) -> LogReplay:
        twin = copy.copy(self)
        return twin
