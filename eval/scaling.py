"""Scaling benchmark: latency vs number of agents, FLOPs and parameters per encoder (the paper's Figs. 5, 6).

    python -m eval.scaling --agents 10,50,100,200,500,1000 --json eval/results/scaling.json

Measured side by side in one process (every timed round calls every model once at every agent count,
so load changes hit all models alike; a model's calls follow each other within a round, after an
untimed one: ``round_calls``), batch 1, after warm-up: the end-to-end latency from a Scene to a ModelOutput
(collation, point building or rendering, encoder, backbone, heads) of

* ``stopnet`` / ``stopnet_small``: StopNet (M_TO) at the ``paper`` / ``small`` presets, the inference
  fast path (``stopnet.model.inference.optimize_for_inference``); rows ``*_reference`` are the plain
  fp32 model; ``stopnet_no_kernels`` is ``stopnet``'s fast path with torch ops in place of the numba
  CPU kernels (``stopnet.model.kernels``);
* ``stopnet_occupancy``: M_O at the ``paper`` preset, the whole-scene part alone (pillar encoder,
  backbone, occupancy head; no per-agent trajectory decoder), fast path;
* ``agent_centric_pointnet`` / ``agent_centric_vectornet``: the agent-centric baselines (same
  decoder, bf16 autocast for fairness);
* ``raster``: the raster baseline, rendering included, with the same fast-path treatment as StopNet.

Baselines use the ``paper`` preset (same FOV and grids as ``stopnet``). FLOPs come from
``torch.utils.flop_counter.FlopCounterMode`` on the fp32 reference models; ``flops`` / ``params`` are
the encoder's (StopNet: pillar encoder + ResNet backbone; raster: stem + the same backbone;
agent-centric: the per-agent scene encoder + state embedding), ``total_flops`` the whole forward.
The run also measures this machine's fp32 and bf16 GEMM peak and the fraction the backbone reaches.
Scenes come from the simulator (``env_scenes``: its crowds on its map, exactly A agents in each preset's FOV).
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: idle threads sleep instead of spinning. On a shared, oversubscribed
# machine spinning makes every parallel op wait a scheduler quantum for its partner thread (measured
# here: 10-30x slower small ops at 2 threads). Set OMP_WAIT_POLICY yourself to override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402
from tqdm import tqdm  # noqa: E402

from stopnet.batch import SceneBatch, collate_scenes  # noqa: E402
from stopnet.cli import run_main
from stopnet.config import DataConfig  # noqa: E402
from stopnet.errors import ConfigError  # noqa: E402
from stopnet.model.config import ModelConfig, model_preset  # noqa: E402
from stopnet.model.inference import InferenceStopNet, optimize_for_inference, tune_malloc  # noqa: E402
from stopnet.model.points import build_points  # noqa: E402
from stopnet.model.registry import build_model  # noqa: E402
from stopnet.scene import Scene, SceneMeta  # noqa: E402
from stopnet.scene_io import atomic_write_bytes, atomic_write_text  # noqa: E402
from stopnet.types import AgentType  # noqa: E402

log = logging.getLogger("eval.scaling")

MODELS = (
    "stopnet",
    "stopnet_no_kernels",
    "stopnet_small",
    "stopnet_occupancy",
    "agent_centric_pointnet",
    "agent_centric_vectornet",
    "raster",
)
DEFAULT_AGENTS = (10, 50, 100, 200, 500, 1000)
QUICK_AGENTS = (10, 50)


@dataclass
class Bench:
    """One benchmarked model: how to build its input and run it."""

    name: str  # row name in the JSON
    kind: str  # registry name of the underlying model
    cfg: ModelConfig
    reference: nn.Module  # fp32 eval model (FLOPs, parameters)
    run: Callable[[SceneBatch], object]  # the timed forward
    path: str  # "optimized" or "reference"


# ---------------------------------------------------------------------- scenes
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


# ---------------------------------------------------------------------- models
class AutocastModel(nn.Module):
    """Eval-mode wrapper running a model under inference mode and (optionally) CPU bf16 autocast."""

    def __init__(self, model: nn.Module, dtype: torch.dtype | None) -> None:
        super().__init__()
        self.model, self.dtype = model.eval(), dtype

    @torch.inference_mode()
    def forward(self, batch: SceneBatch):
        with torch.autocast("cpu", dtype=self.dtype or torch.bfloat16, enabled=self.dtype is not None):
            return self.model(batch)


def random_init(model: nn.Module, seed: int) -> nn.Module:
    """Give BatchNorm layers non-trivial statistics (as after training) so folding is exercised; eval mode."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm1d | nn.BatchNorm2d):
            m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
    return model.eval()


def build_benches(
    stopnet_configs: dict[str, ModelConfig],
    baseline_preset: str,
    models: list[str],
    dtype: torch.dtype | None,
    reference: bool,
    compile: bool,
) -> list[Bench]:
    """The benchmarked models (random weights: latency and FLOPs do not depend on the values)."""
    benches = []
    for i, name in enumerate(models):
        if name in stopnet_configs:
            cfg = stopnet_configs[name]
            ref = random_init(build_model("stopnet", cfg), i)
            benches.append(
                Bench(
                    name,
                    "stopnet",
                    cfg,
                    ref,
                    optimize_for_inference(ref, dtype=dtype, compile=compile, kernels=not name.endswith("_no_kernels")),
                    "optimized",
                )
            )
            if reference and not name.endswith("_no_kernels"):
                benches.append(Bench(f"{name}_reference", "stopnet", cfg, ref, AutocastModel(ref, None), "reference"))
        elif name == "raster":
            cfg = model_preset(baseline_preset)
            ref = random_init(build_model("raster", cfg), i)
            benches.append(
                Bench(name, "raster", cfg, ref, optimize_for_inference(ref, dtype=dtype, compile=compile), "optimized")
            )
        elif name.startswith("agent_centric_"):
            kind = name.removeprefix("agent_centric_")
            cfg = model_preset(baseline_preset)
            ref = random_init(build_model(kind, cfg), i)
            benches.append(Bench(name, kind, cfg, ref, AutocastModel(ref, dtype), "optimized"))
        else:
            raise ConfigError(f"unknown benchmark model {name!r}; choose from {MODELS}")
    return benches


def _params(*modules: nn.Module) -> int:
    return int(sum(p.numel() for m in modules for p in m.parameters()))


def count_flops(fn: Callable, *args) -> int:
    """FLOPs of one call (FlopCounterMode: matmuls and convolutions, 2 per multiply-add)."""
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        fn(*args)
    return int(counter.get_total_flops())


def encoder_cost(bench: Bench, batch: SceneBatch) -> dict[str, int]:
    """FLOPs and parameters of the encoder (and backbone) and of the whole model, fp32 reference."""
    m = bench.reference
    with torch.no_grad():
        if bench.kind == "stopnet":
            points = build_points(batch, bench.cfg)
            enc_flops = count_flops(m.encoder, points)
            bb_flops = count_flops(m.backbone, m.encoder(points))
            enc_params, bb_params = _params(m.encoder), _params(m.backbone)
        elif bench.kind == "raster":
            image = m.render(batch)
            enc_flops = count_flops(m.encoder, image)
            bb_flops = count_flops(m.backbone, m.encoder(image))
            enc_params, bb_params = _params(m.encoder), _params(m.backbone)
        else:
            enc_flops, bb_flops = count_flops(m.encode, batch), 0
            enc_params, bb_params = _params(m.encoder, m.state), 0
        total = count_flops(m, batch)
    return {
        "flops": enc_flops + bb_flops,
        "params": enc_params + bb_params,
        "encoder_flops": enc_flops,
        "backbone_flops": bb_flops,
        "encoder_params": enc_params,
        "backbone_params": bb_params,
        "total_flops": total,
        "total_params": _params(m),
    }


# ---------------------------------------------------------------------- measurement
def gemm_peak(dtype: torch.dtype, n: int = 2048, repeats: int = 5) -> float:
    """Best GFLOP/s of an n x n x n matmul in ``dtype``."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def backbone_throughput(bench: Bench, batch: SceneBatch, repeats: int) -> dict[str, float]:
    """Median time and GFLOP/s of the optimized backbone alone (its dtype, channels_last, BN folded)."""
    fast = bench.run
    with torch.inference_mode():
        x = fast.encode_input(batch)
        if fast.dtype is not None:
            x = x.to(fast.dtype)
        x = x.contiguous(memory_format=torch.channels_last)
        if fast.fast_encoder is None:
            x = fast.model.encoder(x)
        flops = count_flops(bench.reference.backbone, x.float().contiguous())
        fast.backbone(x)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fast.backbone(x)
            times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    return {"backbone_ms": 1000 * t, "backbone_gflops_per_s": flops / t / 1e9, "backbone_flops": flops}


def loadavg() -> list[float] | None:
    try:
        return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return None


ORDERS = ("model", "agents")


def round_calls(benches: list[Bench], agents: list[int], order: str) -> list[tuple[Bench, int, bool]]:
    """One round's calls as (model, agent count, timed), in ``order``:

    * ``"model"`` (the default): each model at every agent count in turn, after one untimed call of
      that model, so that every timed call follows a call of the same model, as in a predictor's
      control loop. Two calls of the same model seconds apart are also the fairest pair for the
      agent-count ratios;
    * ``"agents"``: every model at one agent count, then the next count, so that every call follows
      other models, whose data has evicted the model's weights and buffers from the caches (paper
      preset, 10 / 200 / 500 agents: 1.9 / 1.4 / 3.0 ms slower p50 with 600 MB written between
      calls, ``bench/cache_flush.py``).
    """
    if order == "model":
        return [(b, A, timed) for b in benches for A, timed in [(agents[0], False)] + [(A, True) for A in agents]]
    if order == "agents":
        return [(b, A, True) for A in agents for b in benches]
    raise ConfigError(f"order must be one of {ORDERS}, got {order!r}")


def measure(
    benches: list[Bench],
    scenes: dict[int, dict[DataConfig, list[Scene]]],
    warmup: int,
    repeats: int,
    order: str = "model",
) -> tuple[dict[tuple[str, int], tuple[list[float], list[float]]], dict[tuple[str, int], dict[str, list[float]]]]:
    """Interleaved timing: each round calls every model once at every agent count (``round_calls``), on
    the next scene of that count (``scenes``: agents -> data config -> scenes), so a slow phase of a
    shared machine hits every model and every agent count alike and the ratios between them stay fair.

    Returns:
        (name, agents) -> (wall times [s], process CPU times [s]); CPU time (all threads) is less
        sensitive to other processes competing for the cores than wall time.
        (name, agents) -> stage -> wall times [s], for the fast-path models (``InferenceStopNet`` stages).
    """
    times: dict[tuple[str, int], tuple[list[float], list[float]]] = {
        (b.name, A): ([], []) for b in benches for A in scenes
    }
    stages: dict[tuple[str, int], dict[str, list[float]]] = {}
    calls = round_calls(benches, list(scenes), order)
    for r in tqdm(range(warmup + repeats), desc="rounds"):
        for b, A, timed in calls:
            pool = scenes[A][b.cfg.data]
            scene = pool[r % len(pool)]
            timing: dict[str, float] = {}
            kwargs = {"timing": timing} if isinstance(b.run, InferenceStopNet) else {}
            t0, c0 = time.perf_counter(), time.process_time()
            b.run(collate_scenes([scene]), **kwargs)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if timed and r >= warmup:
                times[b.name, A][0].append(dt)
                times[b.name, A][1].append(dc)
                for stage, t in timing.items():
                    stages.setdefault((b.name, A), {}).setdefault(stage, []).append(t)
    return times, stages


# ---------------------------------------------------------------------- plots
def plot(rows: list[dict], out_dir: Path) -> list[Path]:
    """Fig. 5 (encoder FLOPs and parameters, log scale) and Fig. 6 (latency vs agents) PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(dict.fromkeys(r["model"] for r in rows))
    paths = []
    fig, (ax_f, ax_p) = plt.subplots(1, 2, figsize=(11, 4))
    for name in names:
        rs = sorted((r for r in rows if r["model"] == name), key=lambda r: r["agents"])
        if name.endswith("_reference"):
            continue
        ax_f.plot([r["agents"] for r in rs], [r["flops"] for r in rs], marker="o", label=name)
    ax_f.set(xscale="log", yscale="log", xlabel="agents", ylabel="encoder FLOPs", title="(a) encoder FLOPs")
    ax_f.grid(True, which="both", alpha=0.3)
    ax_f.legend(fontsize=8)
    enc = [n for n in names if not n.endswith("_reference")]
    params = [next(r["params"] for r in rows if r["model"] == n) for n in enc]
    ax_p.bar(range(len(enc)), params, color="tab:blue")
    ax_p.set_xticks(range(len(enc)), enc, rotation=30, ha="right", fontsize=8)
    ax_p.set(yscale="log", ylabel="encoder parameters", title="(b) encoder parameters")
    fig.tight_layout()
    paths.append(out_dir / "scaling_flops_params.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, (ax, ax_cpu) = plt.subplots(1, 2, figsize=(12, 4.4))
    for name in names:
        rs = sorted((r for r in rows if r["model"] == name), key=lambda r: r["agents"])
        x = [r["agents"] for r in rs]
        style = "--" if name.endswith("_reference") else "-"
        line = ax.plot(x, [r["latency_ms_p50"] for r in rs], style, marker="o", label=name)[0]
        ax.fill_between(
            x, [r["latency_ms_p50"] for r in rs], [r["latency_ms_p99"] for r in rs], color=line.get_color(), alpha=0.15
        )
        ax_cpu.plot(x, [r["cpu_ms_p50"] for r in rs], style, marker="o", color=line.get_color(), label=name)
    for a, ylabel, title in (
        (ax, "wall latency [ms] (p50, band to p99)", "(a) end-to-end latency vs agents (batch 1, CPU)"),
        (ax_cpu, "process CPU time per call [ms] (p50)", "(b) CPU time per call (less sensitive to load)"),
    ):
        a.set(xscale="log", yscale="log", xlabel="agents in the scene", ylabel=ylabel, title=title)
        a.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "scaling_latency.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


# ---------------------------------------------------------------------- summary
def ratio(rows: list[dict], model: str, key: str, a_hi: int, a_lo: int) -> float | None:
    by = {r["agents"]: r[key] for r in rows if r["model"] == model}
    if a_hi in by and a_lo in by and by[a_lo]:
        return by[a_hi] / by[a_lo]
    return None


def paired_ratio(rows: list[dict], model: str, a_hi: int, a_lo: int) -> float | None:
    """Median over rounds of latency(a_hi) / latency(a_lo) within one round: the two calls are seconds
    apart, so a slow phase of a shared machine hits both (the ratio of the p50s mixes phases)."""
    by = {r["agents"]: r.get("latency_ms_rounds") for r in rows if r["model"] == model}
    hi, lo = by.get(a_hi), by.get(a_lo)
    if not hi or not lo or len(hi) != len(lo):
        return None
    return float(np.median(np.asarray(hi) / np.asarray(lo)))


def summarize(rows: list[dict], agents: list[int]) -> dict:
    """The issue's goal quantities, measured side by side."""
    lo, hi = min(agents), max(a for a in agents if a <= 500) if any(a <= 500 for a in agents) else max(agents)
    out: dict = {"range": [lo, hi]}
    for name in sorted({r["model"] for r in rows}):
        out[f"{name}_latency_ratio_{hi}_vs_{lo}"] = ratio(rows, name, "latency_ms_p50", hi, lo)
        out[f"{name}_latency_ratio_{hi}_vs_{lo}_paired"] = paired_ratio(rows, name, hi, lo)
        out[f"{name}_flops_ratio_{hi}_vs_{lo}"] = ratio(rows, name, "flops", hi, lo)
    st = {r["agents"]: r for r in rows if r["model"] == "stopnet"}
    ra = {r["agents"]: r for r in rows if r["model"] == "raster"}
    common = sorted(set(st) & set(ra))
    if common:
        a = common[0]
        out["raster_over_stopnet_encoder_flops"] = ra[a]["flops"] / st[a]["flops"]
    if 200 in st:
        out["stopnet_latency_ms_p50_at_200"] = st[200]["latency_ms_p50"]
    return out


def format_table(rows: list[dict]) -> str:
    lines = [
        "| model | agents | p50 [ms] | p99 [ms] | encoder GFLOP | encoder params |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['agents']} | {r['latency_ms_p50']:.1f} | {r['latency_ms_p99']:.1f} | "
            f"{r['flops'] / 1e9:.3f} | {r['params']:,} |"
        )
    staged = [r for r in rows if "stage_ms_p50" in r]
    if staged:
        names = list(staged[0]["stage_ms_p50"])
        lines += ["", "Fast-path stages, p50 wall [ms]:", ""]
        lines += ["| model | agents | " + " | ".join(names) + " |", "|---|---:|" + "---:|" * len(names)]
        for r in staged:
            cells = " | ".join(f"{r['stage_ms_p50'].get(n, float('nan')):.1f}" for n in names)
            lines.append(f"| {r['model']} | {r['agents']} | {cells} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.scaling", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--agents",
        default=",".join(map(str, DEFAULT_AGENTS)),
        help="comma-separated agent counts (default %(default)s)",
    )
    p.add_argument(
        "--json", type=Path, default=Path("eval/results/scaling.json"), help="output JSON (default %(default)s)"
    )
    p.add_argument("--plot-dir", type=Path, default=None, help="folder for the PNGs (default: the JSON's folder)")
    p.add_argument("--models", default=",".join(MODELS), help="comma-separated subset of %(default)s")
    p.add_argument(
        "--stopnet-preset",
        default="paper",
        help="model preset of the 'stopnet' and 'stopnet_occupancy' rows (default %(default)s)",
    )
    p.add_argument(
        "--small-preset", default="small", help="model preset of the 'stopnet_small' row (default %(default)s)"
    )
    p.add_argument("--baseline-preset", default="paper", help="model preset of the baselines (default %(default)s)")
    p.add_argument("--scenes", choices=("env", "synthetic"), default="env", help="scene source (default %(default)s)")
    p.add_argument("--num-scenes", type=int, default=3, help="scenes per agent count, cycled (default %(default)s)")
    p.add_argument("--warmup", type=int, default=3, help="untimed rounds per agent count (default %(default)s)")
    p.add_argument("--repeats", type=int, default=20, help="timed rounds per agent count (default %(default)s)")
    p.add_argument(
        "--order", choices=ORDERS, default="model", help="call order within a round (default %(default)s; round_calls)"
    )
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch.get_num_threads())")
    p.add_argument(
        "--dtype",
        choices=("bf16", "fp32"),
        default="bf16",
        help="dense-part dtype of the fast path (default %(default)s)",
    )
    p.add_argument("--no-reference", action="store_true", help="skip the fp32 reference rows of StopNet")
    p.add_argument("--compile", action="store_true", help="torch.compile the dense part (slow first call)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default %(default)s)")
    p.add_argument(
        "--gemm-size", type=int, default=2048, help="n of the n x n x n GEMM peak probe (default %(default)s)"
    )
    p.add_argument(
        "--quick", action="store_true", help=f"short run: agents {QUICK_AGENTS}, 1 warm-up, 3 repeats, 1 scene"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    tune_malloc()
    agents = [int(a) for a in args.agents.split(",") if a.strip()]
    if args.quick:
        agents = [a for a in agents if a <= max(QUICK_AGENTS)] or list(QUICK_AGENTS)
        args.warmup, args.repeats, args.num_scenes, args.gemm_size = 1, 2, 1, 1024
    if not agents or min(agents) < 1:
        raise ConfigError(f"--agents needs positive counts, got {args.agents!r}")
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    threads = args.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    dtype = torch.bfloat16 if args.dtype == "bf16" else None
    load_before = loadavg()

    stopnet_configs = {
        "stopnet": model_preset(args.stopnet_preset),
        "stopnet_no_kernels": model_preset(args.stopnet_preset),
        "stopnet_small": model_preset(args.small_preset),
        "stopnet_occupancy": model_preset(args.stopnet_preset, variant="O"),
    }
    benches = build_benches(stopnet_configs, args.baseline_preset, models, dtype, not args.no_reference, args.compile)
    configs = {b.cfg.data for b in benches}
    peaks = {
        "fp32_gflops_per_s": gemm_peak(torch.float32, args.gemm_size),
        "bf16_gflops_per_s": gemm_peak(torch.bfloat16, args.gemm_size),
    }
    log.info("GEMM peak: %s", peaks)

    rows: list[dict] = []
    backbone: dict = {}
    scenes_by_agents = {
        A: {c: make_scenes(args.scenes, args.seed + A, args.num_scenes, A, c) for c in configs}
        for A in tqdm(agents, desc="scenes")
    }
    times, stage_times = measure(benches, scenes_by_agents, args.warmup, args.repeats, args.order)
    for A, scenes in scenes_by_agents.items():
        for b in benches:
            scene = scenes[b.cfg.data][0]
            batch = collate_scenes([scene])
            t = np.asarray(times[b.name, A][0]) * 1000
            cpu = np.asarray(times[b.name, A][1]) * 1000
            row = {
                "model": b.name,
                "agents": A,
                "agents_in_scene": int(scene.num_agents),
                "latency_ms_p50": float(np.percentile(t, 50)),
                "latency_ms_p99": float(np.percentile(t, 99)),
                "latency_ms_mean": float(t.mean()),
                "cpu_ms_p50": float(np.percentile(cpu, 50)),
                "latency_ms_rounds": [round(float(v), 3) for v in t],  # one per round, in round order
                "repeats": int(t.size),
                "path": b.path,
                "preset": next(
                    (
                        p
                        for p in ("paper", "small", "tiny", "eth_ucy")
                        if model_preset(p, variant=b.cfg.variant) == b.cfg
                    ),
                    "custom",
                ),
            }
            if (b.name, A) in stage_times:
                row["stage_ms_p50"] = {k: 1000 * float(np.median(v)) for k, v in stage_times[b.name, A].items()}
            row.update(encoder_cost(b, batch))
            rows.append(row)
        if not backbone and A == min(agents):
            for b in benches:
                if b.name == "stopnet" and b.path == "optimized":
                    scene = scenes[b.cfg.data][0]
                    backbone = backbone_throughput(b, collate_scenes([scene]), max(3, args.repeats // 2))
                    if dtype is not None:
                        backbone["fraction_of_bf16_peak"] = (
                            backbone["backbone_gflops_per_s"] / peaks["bf16_gflops_per_s"]
                        )
                    backbone["fraction_of_fp32_peak"] = backbone["backbone_gflops_per_s"] / peaks["fp32_gflops_per_s"]
    result = {
        "command": "python -m eval.scaling " + " ".join(argv if argv is not None else sys.argv[1:]),
        "threads": threads,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "order": args.order,
        "dtype": args.dtype,
        "scenes": args.scenes,
        "loadavg_before": load_before,
        "loadavg_after": loadavg(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
        },
        "gemm_peak": peaks,
        "backbone": backbone,
        "rows": rows,
        "summary": summarize(rows, agents),
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.json, json.dumps(result, indent=2))
    plot_dir = args.plot_dir or args.json.parent
    pngs = plot(rows, plot_dir)
    table = format_table(rows)
    atomic_write_bytes(args.json.with_suffix(".md"), (table + "\n").encode())
    print(table)
    print(json.dumps(result["summary"], indent=2))
    log.info("wrote %s, %s", args.json, ", ".join(map(str, pngs)))
    return 0


if __name__ == "__main__":
    run_main(main)
