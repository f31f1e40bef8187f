"""The vectorised crowd: IDM at a red light, pedestrians avoiding each other, density, reaction to the ego."""

from __future__ import annotations

import numpy as np
import pytest

from envs.lights import LightConfig, group_states
from envs.urban_map import SEG_ROAD, MapConfig, build_map
from envs.world import PED, VEH, CrowdWorld, EgoObstacle, WorldConfig
from stopnet.geometry import boxes_overlap
from stopnet.types import LightState


@pytest.fixture(scope="module")
def umap():
    return build_map(MapConfig(grid=(3, 3)))


def test_map_segments_chain_and_lights(umap):
    # Every non-exit segment's successors start where it ends.
    for sid in range(len(umap.seg_lanes)):
        end = umap.seg_xy[sid, umap.seg_npts[sid] - 1]
        for nxt in umap.seg_succ[sid]:
            if nxt >= 0:
                assert np.linalg.norm(umap.seg_xy[nxt, 0] - end) < 1e-6
    assert len(umap.light_xy) == int((umap.seg_light >= 0).sum())
    # Exactly one axis can be green at a time at every intersection.
    cfg = LightConfig()
    for t in np.arange(0, cfg.cycle_s, 0.5):
        st = group_states(cfg, t, np.zeros(len(umap.centers))).reshape(-1, 2)
        assert not ((st == LightState.GREEN).all(1)).any()


def test_idm_stops_at_red_light(umap):
    w = CrowdWorld(umap, WorldConfig(agents=1, pedestrian_share=0.0, cyclist_share=0.0), seed=0)
    seg = int(np.flatnonzero((umap.seg_kind == SEG_ROAD) & (umap.seg_light >= 0) & ~umap.seg_is_entry)[0])
    stop = umap.seg_stop_s[seg]
    w._spawn_lane(VEH, np.array([seg]), np.array([stop - 45.0]), speed_frac=np.array([1.0]))
    # Hold this approach's light red: shift its intersection's cycle into the other axis' green.
    x, axis = divmod(int(umap.seg_light[seg]), 2)
    cfg = w.config.lights
    w.light_offsets[:] = 0.0
    w.light_offsets[x] = (cfg.green_s + cfg.yellow_s + cfg.walk_s) * (1 - axis) + 0.1
    for _ in range(120):  # 12 s, within the red phase
        w.step(0.1, spawn=False)
        assert group_states(cfg, w.time, w.light_offsets)[umap.seg_light[seg]] != LightState.GREEN
    k = int(np.flatnonzero(w.alive)[0])
    assert w.seg[k] == seg
    front = w.s[k] + w.length[k] / 2
    assert stop - 4.0 < front <= stop + 0.01
    assert w.speed[k] < 0.05


def test_pedestrians_walking_head_on_pass_without_overlap(umap):
    w = CrowdWorld(umap, WorldConfig(agents=2, pedestrian_share=1.0, cyclist_share=0.0), seed=0)
    e = 0
    p, q = umap.block_edges[e]
    a, b = umap.node_xy[p], umap.node_xy[q]
    w._place_pedestrians(2, None)
    k = np.flatnonzero(w.alive)
    assert k.size == 2
    mid = (a + b) / 2
    d = (b - a) / np.linalg.norm(b - a)
    w.pos[k[0]], w.pos[k[1]] = mid - 6 * d, mid + 6 * d
    w.prev_node[k], w.tgt_node[k] = [p, q], [q, p]
    w.vel[k[0]], w.vel[k[1]] = 1.2 * d, -1.2 * d
    w.jaywalker[k] = False
    w.budget[k] = 100
    min_dist = np.inf
    for _ in range(150):
        w.step(0.1, spawn=False)
        min_dist = min(min_dist, np.linalg.norm(w.pos[k[0]] - w.pos[k[1]]))
    # Never closer than their body diameters (0.5 m boxes, 2 x 0.3 m radius), and they got past each other.
    assert min_dist > 0.5, min_dist
    assert np.dot(w.pos[k[0]] - w.pos[k[1]], d) > 2.0


def test_count_stays_near_target(umap):
    w = CrowdWorld(umap, WorldConfig(agents=120), seed=1)
    w.populate()
    counts = []
    for _ in range(300):  # 30 s
        w.step(0.1)
        counts.append(int(w.alive.sum()))
    assert w.despawned > 0  # agents did leave
    assert min(counts[100:]) >= 0.85 * 120
    assert max(counts) <= 120
    c = w.counts()
    assert abs(c[PED] - 48) <= 8


def test_jaywalkers_cross_mid_block_and_others_wait_for_the_walk_phase(umap):
    w = CrowdWorld(
        umap,
        WorldConfig(agents=40, pedestrian_share=1.0, cyclist_share=0.0, jaywalker_share=1.0, jaywalk_rate=2.0),
        seed=3,
    )
    w.populate()
    crossed = np.zeros(w.alive.size, bool)
    for _ in range(100):
        w.step(0.1, spawn=False)
        crossed |= w.jay_mode & w.alive
    assert crossed.sum() >= 10  # most pedestrians started a mid-block crossing
    # Nobody jaywalks with jaywalker_share = 0.
    w2 = CrowdWorld(
        umap,
        WorldConfig(agents=40, pedestrian_share=1.0, cyclist_share=0.0, jaywalker_share=0.0, jaywalk_rate=2.0),
        seed=3,
    )
    w2.populate()
    waited = 0
    for _ in range(150):
        w2.step(0.1, spawn=False)
        assert not w2.jay_mode.any()
        # Pedestrians waiting at a crosswalk stay on the sidewalk (off the road): near their node.
        wait = w2.alive & w2.waiting
        waited += int(wait.sum())
        assert (np.linalg.norm(w2.pos[wait] - umap.node_xy[w2.prev_node[wait]], axis=1) < 1.5).all()
    assert waited > 0


def _drive_at_standing_ego(umap, reaction: str | None, ego_heading_offset: float = 0.0) -> bool:
    """One vehicle approaching a standing ego 40 m ahead in its lane; True if it ran into it.

    ``reaction`` None is the non-reactive crowd (no EgoObstacle); ``ego_heading_offset`` turns the
    ego's box across the lane (pi / 2: the ego stands crossing the vehicle's path).
    """
    w = CrowdWorld(umap, WorldConfig(agents=1, pedestrian_share=0.0, cyclist_share=0.0), seed=0)
    seg = int(np.flatnonzero((umap.seg_kind == SEG_ROAD) & (umap.seg_light >= 0) & ~umap.seg_is_entry)[0])
    s_ego = umap.seg_stop_s[seg] - 15.0
    w._spawn_lane(VEH, np.array([seg]), np.array([s_ego - 40.0]), speed_frac=np.array([1.0]))
    xy, h = umap.segment_pose(np.array([seg]), np.array([s_ego]))
    box = np.array([*xy[0], h[0] + ego_heading_offset, 4.8, 2.0])
    ego = None if reaction is None else EgoObstacle(box, np.zeros(2), reaction)
    k = int(np.flatnonzero(w.alive)[0])
    for _ in range(100):  # 10 s
        w.step(0.1, ego, spawn=False)
        if boxes_overlap(box[None], w.boxes()[k][None])[0]:
            return True
    return False


def test_follow_mode_keeps_followers_behind_the_ego_but_nobody_yields_to_it(umap):
    assert _drive_at_standing_ego(umap, None)  # non-reactive: the follower rear-ends the ego
    assert not _drive_at_standing_ego(umap, "follow")  # follow: normal car following
    assert not _drive_at_standing_ego(umap, "all")
    # The ego standing across the lane: "all" brakes for it, "follow" does not (crossing traffic ignores it).
    assert not _drive_at_standing_ego(umap, "all", np.pi / 2)
    assert _drive_at_standing_ego(umap, "follow", np.pi / 2)


def test_follow_mode_pedestrians_ignore_the_ego(umap):
    def walk(reaction: str | None) -> np.ndarray:
        w = CrowdWorld(umap, WorldConfig(agents=30, pedestrian_share=1.0, cyclist_share=0.0), seed=2)
        w.populate()
        peds = np.flatnonzero(w.alive)
        box = np.array([*w.pos[peds[0]] + [1.0, 0.0], 0.0, 4.8, 2.0])  # the ego right next to one of them
        ego = None if reaction is None else EgoObstacle(box, np.zeros(2), reaction)
        for _ in range(20):
            w.step(0.1, ego, spawn=False)
        return w.pos[peds].copy()

    np.testing.assert_array_equal(walk("follow"), walk(None))
    assert not np.allclose(walk("all"), walk(None))
