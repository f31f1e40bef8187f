"""The ego's route on a synthetic ``UrbanMap``: a random lane route, its polyline and stop lines.

Shapes: P polyline points, S stop lines on the route; world frame, metres.
"""

from __future__ import annotations

import numpy as np

from envs.urban_map import SEG_ROAD, UrbanMap

ROUTE_MARGIN_M = 20.0  # [m] route length planned beyond the goal


def plan_route(
    umap: UrbanMap, rng: np.random.Generator, goal_m: float, straight_prob: float = 0.6
) -> tuple[list[int], float]:
    """A lane route (segment ids) starting mid-block, long enough for ``goal_m`` [m] plus 20 m, and its start s [m]."""
    roads = np.flatnonzero((umap.seg_kind == SEG_ROAD) & ~umap.seg_is_entry & (umap.seg_light >= 0))
    best: tuple[list[int], float, float] = ([], 0.0, -1.0)
    for _ in range(64):
        seg = int(rng.choice(roads))
        s0 = float(rng.uniform(5.0, max(6.0, umap.seg_len[seg] * 0.5)))
        segs, length = [seg], umap.seg_len[seg] - s0
        while length < goal_m + ROUTE_MARGIN_M:
            succ = umap.seg_succ[segs[-1]]
            if succ[0] < 0:
                break
            nxt = int(succ[1] if succ[1] >= 0 and rng.random() > straight_prob else succ[0])
            segs.append(nxt)
            length += umap.seg_len[nxt]
        if length >= goal_m + ROUTE_MARGIN_M:
            return segs, s0
        if length > best[2]:
            best = (segs, s0, length)
    return best[0], best[1]


def route_geometry(umap: UrbanMap, segs: list[int], s0: float) -> tuple[np.ndarray, np.ndarray]:
    """(route polyline float64 [P, 2] from arc length ``s0`` [m] of ``segs`` on, stop lines [S, 2] along it).

    A stop line is (arc length from the start [m], light group id).
    """
    full = umap.route_polyline(segs)
    cum = arc_length(full)
    start = int(np.searchsorted(cum, s0))
    route = full[start:]
    stops, base = [], 0.0
    for seg in segs:
        if umap.seg_light[seg] >= 0:
            stops.append((base + umap.seg_stop_s[seg] - s0, umap.seg_light[seg]))
        base += umap.seg_len[seg]
    return route, np.array(stops, np.float64).reshape(-1, 2)


def arc_length(line: np.ndarray) -> np.ndarray:
    """float64 [P] cumulative length [m] along a polyline [P, 2] ([1] zero for an empty one)."""
    if len(line) == 0:
        return np.zeros(1)
    return np.r_[0.0, np.cumsum(np.hypot(*np.diff(line, axis=0).T))]
