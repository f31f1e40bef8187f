"""The ego's route on a synthetic ``UrbanMap``: a random lane route, its polyline and stop lines.

Shapes: P polyline points, S stop lines on the route; world frame, metres.
"""

from __future__ import annotations

import numpy as np

from envs.urban_map import SEG_RIGHT, SEG_ROAD, UrbanMap

ROUTE_MARGIN_M = 20.0  # [m] route length planned beyond the goal
RIGHT_TURN_RADIUS_M = 6.5  # [m] the ego's right turns (``wide_right_turn``)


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

    A stop line is (arc length from the start [m], light group id). Right turns are drawn wider
    than the map's curb-lane connector (``wide_right_turn``): that one is tighter than the ego can
    steer.
    """
    parts = [umap.seg_xy[k, : umap.seg_npts[k]] for k in segs]
    stops, base = [], 0.0
    for i, seg in enumerate(segs):
        if umap.seg_light[seg] >= 0:
            stops.append((base + umap.seg_stop_s[seg] - s0, umap.seg_light[seg]))
        if umap.seg_kind[seg] == SEG_RIGHT and 0 < i < len(segs) - 1:
            before = arc_length(np.vstack([parts[i - 1], parts[i][1:], parts[i + 1][1:]]))[-1]
            parts[i - 1], parts[i], parts[i + 1] = wide_right_turn(parts[i - 1], parts[i], parts[i + 1])
            after = arc_length(np.vstack([parts[i - 1], parts[i], parts[i + 1]]))[-1]
            base += after - before  # what the wider turn adds to the route up to here
        base += umap.seg_len[seg]
    full = np.concatenate(
        [parts[0]] + [p[1:] if len(p) and np.allclose(p[0], q[-1]) else p for q, p in zip(parts, parts[1:])]
    )
    cum = arc_length(full)
    start = int(np.searchsorted(cum, s0))
    return full[start:], np.array(stops, np.float64).reshape(-1, 2)


def wide_right_turn(
    before: np.ndarray, turn: np.ndarray, after: np.ndarray, radius: float = RIGHT_TURN_RADIUS_M
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The polylines [.., 2] before, of and after a right-turn connector, redrawn with an arc of ``radius`` [m].

    The map's curb-lane right turn (radius 4.75 m on the default map) is tighter than the ego can
    steer (highway-env's bicycle at 45 degrees with a 4.8 m length turns no tighter than about
    5.4 m), so the ego's route starts its turn a little before the box and ends it a little after,
    as drivers do; the crowd keeps the map's connector. Both arcs are tangent to the same two lane
    lines.
    """
    p0, p1 = turn[0], turn[-1]
    u = (before[-1] - before[-2]) / np.linalg.norm(before[-1] - before[-2])  # incoming direction (a straight lane)
    r = (after[1] - after[0]) / np.linalg.norm(after[1] - after[0])  # outgoing direction
    right = np.array([u[1], -u[0]])
    r0 = abs(float((p1 - p0) @ right))  # the connector's own radius
    grow = max(radius - r0, 0.0)
    centre = p0 + right * r0 + grow * (right - u)
    phi = np.linspace(0.0, np.pi / 2, 24)[:, None]
    arc = centre - right * radius * np.cos(phi) + u * radius * np.sin(phi)
    keep_before = before[(before - p0) @ u <= -grow - 1e-9]
    keep_after = after[(after - p1) @ r >= grow + 1e-9]
    return keep_before, arc, keep_after


def arc_length(line: np.ndarray) -> np.ndarray:
    """float64 [P] cumulative length [m] along a polyline [P, 2] ([1] zero for an empty one)."""
    if len(line) == 0:
        return np.zeros(1)
    return np.r_[0.0, np.cumsum(np.hypot(*np.diff(line, axis=0).T))]
