"""Scaling benchmark: latency vs number of agents, FLOPs and parameters per encoder (the paper's Figs. 5, 6).

    python -m eval.scaling --agents 10,50,100,200,500,1000 --json eval/results/scaling.json

Measured side by side in one process (every timed round calls every model once at every agent count,
so load changes hit all models alike; a model's calls follow each other within a round, after an
untimed one: ``round_calls``), batch 1, after warm-up: the end-to-end latency from a Scene to a ModelOutput
(collation, point building or rendering, encoder, backbone, heads) of

* ``stopnet`` / ``stopnet_small``: StopNet (M_TO) at the ``paper`` / ``small`` presets, the inference
  fast path (``stopnet.fast.optimize_for_inference``); rows ``*_reference`` are the plain fp32 model;
* ``stopnet_occupancy``: M_O at the ``paper`` preset, the whole-scene part alone (pillar encoder,
  backbone, occupancy head; no per-agent trajectory decoder), fast path;
* ``agent_centric_pointnet`` / ``agent_centric_vectornet``: the agent-centric baselines (same
  decoder; bf16 autocast where the fast path runs bf16, for fairness);
* ``raster``: the raster baseline, rendering included, with the same fast-path treatment as StopNet.

Baselines use the ``paper`` preset (same FOV and grids as ``stopnet``). FLOPs come from
``torch.utils.flop_counter.FlopCounterMode`` on the fp32 reference models; ``flops`` / ``params`` are
the encoder's (StopNet: pillar encoder + ResNet backbone; raster: stem + the same backbone;
agent-centric: the per-agent scene encoder + state embedding), ``total_flops`` the whole forward.
The dtype of the fast path (``--dtype auto``) is chosen from this CPU (``stopnet.fast.hardware``: bf16 where
its GEMMs run >= 1.5x faster than fp32); the JSON's ``hardware`` records the CPU, the measured GEMM peaks and
that choice, and ``backbone`` the fraction of the peak the backbone reaches. ``--quick``: the paper model,
its reference and the agent-centric rows at 10 / 200 / 500 agents, a few minutes on either kind of CPU.
Scenes come from the simulator (``env_scenes``: its crowds on its map, exactly A agents in each preset's FOV).
"""

from __future__ import annotations

from eval._threads import OMP_WAIT_POLICY  # first: it sets OMP_WAIT_POLICY before torch loads OpenMP

# isort: split
import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from eval.model_zoo import (
    MODELS,
    Bench,
    backbone_throughput,
    build_benches,
    encoder_cost,
    preset_name,
    stopnet_configs,
)
from eval.scaling_report import format_table, ordered_stages, plot, summarize
from eval.scenes import make_scenes
from stopnet.batch import collate_scenes
from stopnet.cli import run_main
from stopnet.config import DataConfig
from stopnet.errors import ConfigError
from stopnet.fast import InferenceStopNet, tune_malloc
from stopnet.fast.hardware import dtype_name, fast_path_dtype, gemm_peak, hardware_record
from stopnet.scene import Scene
from stopnet.scene_io import atomic_write_bytes, atomic_write_text, output_dir, output_file

log = logging.getLogger("eval.scaling")

DEFAULT_AGENTS = (10, 50, 100, 200, 500, 1000)
QUICK_AGENTS = (10, 200, 500)
QUICK_MODELS = ("stopnet", "agent_centric_pointnet", "agent_centric_vectornet")
DTYPES = {"bf16": torch.bfloat16, "fp32": None}


def loadavg() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (Linux), or None."""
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
      other models, whose data has evicted the model's weights and buffers from the caches
      (``python -m eval.cache_flush`` measures what that costs).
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
    p.add_argument(
        "--models",
        default=None,
        help=f"comma-separated subset of {','.join(MODELS)} (default: all; with --quick {','.join(QUICK_MODELS)})",
    )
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
        choices=("auto", *DTYPES),
        default="auto",
        help="dense-part dtype of the fast path and the agent-centric autocast (default %(default)s: bf16 where "
        "this CPU runs it >= 1.5x faster than fp32, stopnet.fast.hardware)",
    )
    p.add_argument("--no-reference", action="store_true", help="skip the fp32 reference rows of StopNet")
    p.add_argument("--compile", action="store_true", help="torch.compile the dense part (slow first call)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default %(default)s)")
    p.add_argument(
        "--gemm-size",
        type=int,
        default=2048,
        help="largest n of the n x n x n GEMM peak probe (it stops growing n once a call takes 0.1 s; "
        "default %(default)s)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"short run: models {','.join(QUICK_MODELS)} (+ reference), agents {QUICK_AGENTS}, 1 warm-up, "
        "5 repeats, 1 scene",
    )
    return p


def agent_counts(args: argparse.Namespace) -> list[int]:
    """The agent counts of ``--agents`` (``--quick`` without ``--agents``: ``QUICK_AGENTS``); ``--quick`` also
    shortens the run (sets ``args``)."""
    agents = [int(a) for a in args.agents.split(",") if a.strip()]
    if args.quick:
        if args.agents == ",".join(map(str, DEFAULT_AGENTS)):
            agents = list(QUICK_AGENTS)
        args.warmup, args.repeats, args.num_scenes, args.gemm_size = 1, 5, 1, 1024
    if not agents or min(agents) < 1:
        raise ConfigError(f"--agents needs positive counts, got {args.agents!r}")
    return agents


def result_row(
    bench: Bench,
    agents: int,
    scene: Scene,
    times: tuple[list[float], list[float]],
    stages: dict[str, list[float]] | None,
) -> dict:
    """One JSON row: latency percentiles [ms] from ``times`` (wall, CPU [s]), the stage p50s, FLOPs and parameters."""
    t, cpu = np.asarray(times[0]) * 1000, np.asarray(times[1]) * 1000
    row = {
        "model": bench.name,
        "agents": agents,
        "agents_in_scene": int(scene.num_agents),
        "latency_ms_p50": float(np.percentile(t, 50)),
        "latency_ms_p99": float(np.percentile(t, 99)),
        "latency_ms_mean": float(t.mean()),
        "cpu_ms_p50": float(np.percentile(cpu, 50)),
        "latency_ms_rounds": [round(float(v), 3) for v in t],  # one per round, in round order
        "repeats": int(t.size),
        "path": bench.path,
        "preset": preset_name(bench.cfg),
    }
    if stages is not None:
        row["stage_ms_p50"] = {k: 1000 * float(np.median(stages[k])) for k in ordered_stages(stages)}
    row.update(encoder_cost(bench, collate_scenes([scene])))
    return row


def backbone_record(
    benches: list[Bench], scenes: dict[DataConfig, list[Scene]], repeats: int, peaks: dict[str, float], bf16: bool
) -> dict:
    """The ``stopnet`` fast path's backbone alone on the first scene: time, GFLOP/s and fraction of the GEMM peaks."""
    for b in benches:
        if b.name == "stopnet" and b.path == "optimized":
            backbone = backbone_throughput(b, collate_scenes([scenes[b.cfg.data][0]]), repeats)
            if bf16:
                backbone["fraction_of_bf16_peak"] = backbone["backbone_gflops_per_s"] / peaks["bf16_gflops_per_s"]
            backbone["fraction_of_fp32_peak"] = backbone["backbone_gflops_per_s"] / peaks["fp32_gflops_per_s"]
            return backbone
    return {}


def machine_facts() -> dict:
    """Platform, processor, CPU count and torch version of this machine."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
    }


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    output_file(args.json, "--json")
    output_file(args.json.with_suffix(".md"), "--json (its .md table)")
    output_dir(args.plot_dir or args.json.parent, "--plot-dir")
    tune_malloc()
    agents = agent_counts(args)
    names = args.models or ",".join(QUICK_MODELS if args.quick else MODELS)
    models = [m.strip() for m in names.split(",") if m.strip()]
    threads = args.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    dtype = fast_path_dtype() if args.dtype == "auto" else DTYPES[args.dtype]
    load_before = loadavg()
    configs = stopnet_configs(args.stopnet_preset, args.small_preset)
    benches = build_benches(configs, args.baseline_preset, models, dtype, not args.no_reference, args.compile)
    peaks = {
        "fp32_gflops_per_s": gemm_peak(torch.float32, budget_s=0.4, max_n=args.gemm_size, repeats=5),
        "bf16_gflops_per_s": gemm_peak(torch.bfloat16, budget_s=0.4, max_n=args.gemm_size, repeats=5),
    }
    log.info("GEMM peak: %s", peaks)
    data_configs = {b.cfg.data for b in benches}
    scenes = {
        A: {c: make_scenes(args.scenes, args.seed + A, args.num_scenes, A, c) for c in data_configs}
        for A in tqdm(agents, desc="scenes")
    }
    times, stage_times = measure(benches, scenes, args.warmup, args.repeats, args.order)
    rows = [
        result_row(b, A, by_config[b.cfg.data][0], times[b.name, A], stage_times.get((b.name, A)))
        for A, by_config in scenes.items()
        for b in benches
    ]
    backbone = backbone_record(benches, scenes[min(agents)], max(3, args.repeats // 2), peaks, dtype is not None)
    result = {
        "command": "python -m eval.scaling " + " ".join(argv if argv is not None else sys.argv[1:]),
        "threads": threads,
        "omp_wait_policy": OMP_WAIT_POLICY,
        "order": args.order,
        "dtype": dtype_name(dtype),
        "hardware": {**hardware_record(), "fast_path_dtype": dtype_name(dtype)},
        "scenes": args.scenes,
        "loadavg_before": load_before,
        "loadavg_after": loadavg(),
        "machine": machine_facts(),
        "gemm_peak": peaks,
        "backbone": backbone,
        "rows": rows,
        "summary": summarize(rows, agents),
    }
    atomic_write_text(args.json, json.dumps(result, indent=2))
    pngs = plot(rows, args.plot_dir or args.json.parent)
    table = format_table(rows)
    atomic_write_bytes(args.json.with_suffix(".md"), (table + "\n").encode())
    print(table)
    print(json.dumps(result["summary"], indent=2))
    log.info("wrote %s, %s", args.json, ", ".join(map(str, pngs)))
    return 0


if __name__ == "__main__":
    run_main(main)
