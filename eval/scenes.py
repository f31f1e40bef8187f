"""Benchmark scenes: the simulator's crowds with exactly A agents in the FOV, or synthetic lane grids without it."""

from __future__ import annotations

import numpy as np

from stopnet.config import DataConfig
from stopnet.errors import ConfigError
from stopnet.scene import Scene, SceneMeta
from stopnet.types import AgentType


def synthetic_scenes(seed: int, num_scenes: int, agents: int, config: DataConfig) -> list[Scene]:
    """Scene-frame test scenes without the simulator: a lane grid, vehicles on lanes, pedestrians beside them.

    Only for tests and for developing without ``envs``; the benchmark's default is the simulator.
    """
    rng = np.random.default_rng(seed)
    H, T, half = config.history_steps, config.future_steps, config.fov_m / 2
    lanes = np.arange(-half + 5.0, half - 5.0, 10.0)  # [m] lane offsets, both axes
    s = np.arange(-half, half, 2.0)  # [m] points every 2 m along each lane
    road, road_id, road_type = [], [], []
    for k, c in enumerate(lanes):
        road += [np.stack([s, np.full_like(s, c)], -1), np.stack([np.full_like(s, c), s], -1)]
        road_id += [np.full(s.size, 2 * k), np.full(s.size, 2 * k + 1)]
        road_type += [np.zeros(s.size), np.zeros(s.size)]
    road_pts = np.concatenate(road).astype(np.float32)
    out = []
    for n in range(num_scenes):
        A = agents
        ped = rng.random(A) < 0.4
        ped[0] = False
        horizontal = rng.random(A) < 0.5
        lane = rng.choice(lanes, A) + np.where(ped, rng.choice([-2.5, 2.5], A), 0.0)
        along = rng.uniform(-half * 0.9, half * 0.9, A)
        along[0], lane[0], horizontal[0] = 0.0, lanes[np.argmin(np.abs(lanes))], True
        direction = rng.choice([-1.0, 1.0], A)
        direction[0] = 1.0
        speed = np.where(ped, rng.uniform(0.5, 1.8, A), rng.uniform(2.0, 12.0, A)) * direction
        heading = np.where(
            horizontal, np.where(direction > 0, 0.0, np.pi), np.where(direction > 0, np.pi / 2, -np.pi / 2)
        )
        pos = np.where(horizontal[:, None], np.stack([along, lane], -1), np.stack([lane, along], -1))
        pos = pos - pos[0]  # the ego at the origin
        vel = np.stack([np.cos(heading), np.sin(heading)], -1) * np.abs(speed)[:, None]
        t_hist = (np.arange(H) - (H - 1)) * config.history_dt
        hist = np.zeros((A, H, 9), np.float32)
        hist[..., :2] = pos[:, None] + vel[:, None] * t_hist[None, :, None]
        hist[..., 2] = heading[:, None]
        hist[..., 3] = np.where(ped, 0.7, 4.6)[:, None]
        hist[..., 4] = np.where(ped, 0.7, 1.9)[:, None]
        hist[..., 5:7] = vel[:, None]
        fut = np.zeros((A, T, 3), np.float32)
        fut[..., :2] = pos[:, None] + vel[:, None] * np.asarray(config.future_times)[None, :, None]
        fut[..., 2] = heading[:, None]
        ego = np.zeros(A, bool)
        ego[0] = True
        out.append(
            Scene(
                agent_history=hist,
                agent_history_valid=np.ones((A, H), bool),
                agent_future=fut,
                agent_future_valid=np.ones((A, T), bool),
                agent_type=np.where(ped, AgentType.PEDESTRIAN, AgentType.VEHICLE).astype(np.int8),
                agent_is_ego=ego,
                agent_id=np.arange(A, dtype=np.int64),
                road_points=road_pts,
                road_type=np.concatenate(road_type).astype(np.int8),
                road_polyline_id=np.concatenate(road_id).astype(np.int32),
                light_points=np.zeros((0, H, 2), np.float32),
                light_state=np.zeros((0, H), np.int8),
                light_valid=np.zeros((0, H), bool),
                meta=SceneMeta(
                    f"synthetic-{seed}-{n}", "synthetic", config.history_dt, config.future_times, frame="scene"
                ),
            ).validate()
        )
    return out


def env_scenes(seed: int, num_scenes: int, agents: int, config: DataConfig, warmup_s: float = 3.0) -> list[Scene]:
    """Simulator scenes whose FOV holds exactly ``agents`` agents (the ego and its nearest others).

    The simulator (``envs``) caps its crowd at an urban density of a few hundred agents per FOV, so
    for denser scenes independent crowds are simulated on the same map in lockstep and overlaid
    (agents of one crowd may overlap those of another; every agent still moves on the map's lanes
    and sidewalks with the simulator's own dynamics). Scenes have no future ground truth.
    """
    from envs.scene_builder import Snapshot, StaticMap, assemble_scene
    from envs.sim_dataset import SIM_DT
    from envs.urban_map import MapConfig, build_map
    from envs.world import VEH, CrowdWorld, WorldConfig

    umap = build_map(MapConfig(grid=(2, 2)))
    static = StaticMap(umap.road_points, umap.road_type, umap.road_polyline_id, umap.light_xy.astype(np.float32))
    every = max(1, round(config.history_dt / SIM_DT))
    rng = np.random.default_rng(seed)
    out: list[Scene] = []
    for n in range(num_scenes):
        worlds: list[CrowdWorld] = []
        scene = None
        while scene is None or scene.num_agents < agents:
            if len(worlds) >= 16:
                raise ConfigError(f"env_scenes: could not fit {agents} agents in a {config.fov_m} m FOV")
            w = CrowdWorld(umap, WorldConfig(agents=1000), int(rng.integers(2**31)))
            w.populate()
            worlds.append(w)
            for w in worlds:  # restart every crowd's clock together: warm up, then record the history
                for _ in range(round(warmup_s / SIM_DT)):
                    w.step(SIM_DT)
            hist = []
            for h in range(config.history_steps):
                snaps = [w.snapshot() for w in worlds]
                hist.append(
                    Snapshot(
                        ids=np.concatenate([s.ids + k * 10_000_000 for k, s in enumerate(snaps)]),
                        kinds=np.concatenate([s.kinds for s in snaps]),
                        states=np.concatenate([s.states for s in snaps]),
                        light_state=snaps[0].light_state,
                    )
                )
                if h < config.history_steps - 1:
                    for w in worlds:
                        for _ in range(every):
                            w.step(SIM_DT)
            now = hist[-1]
            vehicles = now.ids[(now.kinds == VEH) & (np.abs(now.states[:, :2]).max(1) < 40.0)]  # an ego near the centre
            ego = int(rng.choice(vehicles if vehicles.size else now.ids))
            scene = assemble_scene(hist, None, ego, config, static, f"scaling-s{seed}-{n}", "sim")
        d = np.linalg.norm(scene.agent_history[:, -1, :2], axis=1)
        d[~scene.current_valid] = np.inf
        d[scene.agent_is_ego] = -1.0
        out.append(scene.select_agents(np.sort(np.argsort(d, kind="stable")[:agents])).validate())
    return out


def make_scenes(source: str, seed: int, num_scenes: int, agents: int, config: DataConfig) -> list[Scene]:
    """Benchmark scenes from the simulator ("env", ``env_scenes``) or ``synthetic_scenes`` ("synthetic")."""
    if source == "synthetic":
        return synthetic_scenes(seed, num_scenes, agents, config)
    try:
        import envs  # noqa: F401
    except ImportError as e:
        raise ConfigError(f"--scenes env needs the simulator package envs ({e}); use --scenes synthetic") from e
    return env_scenes(seed, num_scenes, agents, config)
