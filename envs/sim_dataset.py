"""Simulated scenes with ground-truth futures, cut from long crowd rollouts (the ``sim`` dataset).

One rollout warms the crowd up, then records a snapshot every 0.1 s; scenes are cut from it every
``stride_s`` seconds (history before the cut, future at ``config.future_times`` after it), so the
warm-up is paid once per rollout, not per scene. Each scene's ego is a background vehicle present
over the whole window, chosen at random; it is driven by the crowd's own IDM along its lane route.
Everything is deterministic per seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs.scene_builder import Snapshot, StaticMap, assemble_scene
from envs.urban_map import MapConfig, auto_grid, build_map
from envs.world import VEH, CrowdWorld, WorldConfig
from stopnet.config import DataConfig
from stopnet.errors import ConfigError
from stopnet.scene import Scene

SIM_DT = 0.1  # [s]


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """How scenes are cut from rollouts.

    Attributes:
        warmup_s: simulated time before the first recorded snapshot [s].
        stride_s: time between consecutive scene cuts of one rollout [s].
        scenes_per_rollout: scenes cut from one rollout before a new crowd is drawn.
        pedestrian_share: share of pedestrians in each rollout's crowd.
    """

    warmup_s: float = 5.0  # [s]
    stride_s: float = 2.0  # [s]
    scenes_per_rollout: int = 8
    pedestrian_share: float = 0.4

    def __post_init__(self) -> None:
        if self.warmup_s < 0 or self.stride_s <= 0 or self.scenes_per_rollout < 1:
            raise ConfigError(f"GeneratorConfig needs warmup_s >= 0, stride_s > 0, scenes_per_rollout >= 1, got {self}")


def _steps(t: float, name: str) -> int:
    k = t / SIM_DT
    if abs(k - round(k)) > 1e-6 or round(k) < 1:
        raise ConfigError(f"{name} value {t} s is not a whole multiple of the simulator step {SIM_DT} s")
    return int(round(k))


def parse_agents(agents: int | tuple[int, int]) -> tuple[int, int]:
    """(low, high) inclusive agent-count range from an int or a pair; ConfigError when out of range."""
    lo, hi = (agents, agents) if isinstance(agents, (int, np.integer)) else tuple(agents)
    if not (1 <= lo <= hi <= 5000):
        raise ConfigError(f"agents must be in [1, 5000] with low <= high, got {agents!r}")
    return int(lo), int(hi)


def generate_scenes(
    seed: int,
    num_scenes: int,
    agents: int | tuple[int, int],
    config: DataConfig,
    generator: GeneratorConfig | None = None,
) -> list[Scene]:
    """``num_scenes`` scene-frame Scenes with future ground truth, deterministic per ``seed``.

    Args:
        seed: the random seed (the same seed gives the same scenes).
        num_scenes: how many scenes.
        agents: background agents per rollout, or an inclusive (low, high) range drawn per rollout.
        config: history steps/dt, future times and FOV of the scenes.
        generator: cutting parameters (default ``GeneratorConfig()``).
    """
    gen = generator or GeneratorConfig()
    lo, hi = parse_agents(agents)
    if num_scenes < 0:
        raise ConfigError(f"num_scenes must be >= 0, got {num_scenes}")
    hist_every = _steps(config.history_dt, "config.history_dt")
    fut_idx = [_steps(t, "config.future_times") for t in config.future_times]
    stride = _steps(gen.stride_s, "stride_s")
    back = (config.history_steps - 1) * hist_every
    rng = np.random.default_rng(seed)
    maps: dict[tuple[int, int], object] = {}
    scenes: list[Scene] = []
    rollout = 0
    while len(scenes) < num_scenes:
        n_agents = int(rng.integers(lo, hi + 1))
        grid = auto_grid(n_agents)
        if grid not in maps:
            maps[grid] = build_map(MapConfig(grid=grid))
        umap = maps[grid]
        static = StaticMap(umap.road_points, umap.road_type, umap.road_polyline_id, umap.light_xy.astype(np.float32))
        world = CrowdWorld(
            umap, WorldConfig(agents=n_agents, pedestrian_share=gen.pedestrian_share), int(rng.integers(2**31))
        )
        world.populate()
        for _ in range(int(round(gen.warmup_s / SIM_DT))):
            world.step(SIM_DT)
        want = min(gen.scenes_per_rollout, num_scenes - len(scenes))
        total = back + (want - 1) * stride + max(fut_idx) + 1
        snaps: list[Snapshot] = []
        for _ in range(total):
            snaps.append(world.snapshot())
            world.step(SIM_DT)
        for k in range(want):
            t0 = back + k * stride
            hist = [snaps[t0 - (config.history_steps - 1 - h) * hist_every] for h in range(config.history_steps)]
            fut = [snaps[t0 + i] for i in fut_idx]
            ego = _pick_ego(hist, fut, rng)
            if ego is None:
                continue
            scene = assemble_scene(hist, fut, ego, config, static, f"sim-s{seed}-r{rollout}-k{k}", "sim")
            extra = {"agents": n_agents, "seed": int(seed), "rollout": rollout}
            scenes.append(scene.replace(meta=dataclasses.replace(scene.meta, extra=extra)))
        rollout += 1
    return scenes


def _pick_ego(hist: list[Snapshot], fut: list[Snapshot], rng: np.random.Generator) -> int | None:
    """A random vehicle present in every snapshot of the window (else any agent at t = 0)."""
    now = hist[-1]
    cand = now.ids[now.kinds == VEH]
    for snap in hist + fut:
        cand = cand[np.isin(cand, snap.ids)]
    if cand.size:
        return int(rng.choice(cand))
    if now.ids.size:
        return int(rng.choice(now.ids))
    return None
