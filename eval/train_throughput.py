"""Training throughput: samples per second and per CPU-second of ``stopnet.train``'s step, stage by stage.

    python -m eval.train_throughput --preset tiny --batch-size 8 --threads 1 \
        --json eval/results/bench/train_throughput.json

Times the same work as one step of ``stopnet.train`` (sampling a batch from an in-memory pool, collating
it with its occupancy targets, the forward pass and losses, the backward pass, gradient clipping and the
Adam step) on simulated scenes (``envs.sim_dataset.generate_scenes``, generated once, untimed), after
``--warmup`` untimed steps. Per stage: p50 wall time; per step: samples per wall second and per process
CPU second (the training CPU's cost, whatever its thread count). The JSON records the CPU
(``hardware``) and the settings; the Markdown beside it the table.
"""

from __future__ import annotations

from eval._threads import OMP_WAIT_POLICY  # first: it sets OMP_WAIT_POLICY before torch loads OpenMP

# isort: split

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from envs.generate import parse_agents_arg
from envs.sim_dataset import generate_scenes
from eval.model_zoo import random_init
from stopnet.cli import positive_int, run_main, seed_int
from stopnet.fast import hardware_record
from stopnet.model.anchors import agent_frame_futures, fit_anchors
from stopnet.model.config import model_preset
from stopnet.model.losses import compute_losses
from stopnet.model.registry import build_model
from stopnet.scene_io import atomic_write_text, output_file
from stopnet.train import PRECISIONS, training_dtype
from stopnet.train_data import make_batch, sample_indices

STAGES = ("data", "forward", "backward", "optimizer")  # "forward" includes the losses


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.train_throughput",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", default="tiny", help="model preset (default %(default)s, the bundled crowd model's)")
    p.add_argument("--variant", default="TO", choices=("T", "O", "TO"), help="model variant (default %(default)s)")
    p.add_argument("--batch-size", type=positive_int, default=8, help="scenes per step (default %(default)s)")
    p.add_argument("--agents", default="50:400", help="background agents per rollout, N or LO:HI (default %(default)s)")
    p.add_argument("--scenes", type=positive_int, default=32, help="scenes in the pool (default %(default)s)")
    p.add_argument("--steps", type=positive_int, default=20, help="timed steps (default %(default)s)")
    p.add_argument("--warmup", type=positive_int, default=3, help="untimed steps first (default %(default)s)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default %(default)s, as trained)")
    p.add_argument(
        "--precision",
        default="auto",
        choices=PRECISIONS,
        help="as stopnet.train: bf16 autocast only where this CPU's bf16 is native and fast (default %(default)s)",
    )
    p.add_argument("--seed", type=seed_int, default=0, help="scene and weight seed (default %(default)s)")
    p.add_argument("--json", type=Path, default=None, help="write the record here (and a .md beside it)")
    return p


def measure(args: argparse.Namespace) -> dict:
    """Time ``args.warmup + args.steps`` training steps; the JSON record (see the module docstring)."""
    torch.set_num_threads(args.threads)
    dtype = training_dtype(args.precision)
    cfg = model_preset(args.preset, variant=args.variant)
    t0 = time.perf_counter()
    pool = generate_scenes(args.seed, args.scenes, parse_agents_arg(args.agents), cfg.data)
    generate_s = time.perf_counter() - t0
    anchors = torch.from_numpy(fit_anchors(agent_frame_futures(pool), cfg.num_anchors, seed=args.seed))
    torch.manual_seed(args.seed)
    model = random_init(build_model("stopnet", cfg, anchors), args.seed).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    wall: dict[str, list[float]] = {s: [] for s in STAGES}
    step_wall, step_cpu = [], []
    for step in range(args.warmup + args.steps):
        c0, t0 = time.process_time(), time.perf_counter()
        idx = sample_indices(len(pool), args.batch_size, step, args.seed)
        batch, target = make_batch([pool[i] for i in idx], cfg.data, cfg.predicts_occupancy, None, (args.seed, step))
        t1 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype is not None):
            losses = compute_losses(model(batch), batch, cfg, anchors, target)
        t2 = time.perf_counter()
        losses["total"].backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        t4, c4 = time.perf_counter(), time.process_time()
        if step >= args.warmup:
            for stage, dt in zip(STAGES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                wall[stage].append(dt)
            step_wall.append(t4 - t0)
            step_cpu.append(c4 - c0)
    p50 = {s: 1000 * float(np.median(v)) for s, v in wall.items()}
    return {
        "command": "python -m eval.train_throughput " + " ".join(sys.argv[1:] if args.argv is None else args.argv),
        "hardware": hardware_record(),
        "omp_wait_policy": OMP_WAIT_POLICY,
        "settings": {k: getattr(args, k) for k in ("preset", "variant", "batch_size", "agents", "scenes", "steps")},
        "threads": args.threads,
        "precision": "bf16" if dtype is not None else "fp32",
        "pool_agents_mean": float(np.mean([s.num_agents for s in pool])),
        "pool_generate_s": generate_s,
        "stage_ms_p50": p50,
        "step_ms_p50": 1000 * float(np.median(step_wall)),
        "samples_per_s": args.batch_size / float(np.median(step_wall)),
        "samples_per_cpu_s": args.batch_size / float(np.median(step_cpu)),
    }


def format_table(result: dict) -> str:
    """The record as a Markdown table."""
    hw, s = result["hardware"], result["settings"]
    lines = [
        f"Training step, preset `{s['preset']}` M_{s['variant']}, batch {s['batch_size']}, {result['threads']} "
        f"thread(s), {result.get('precision', 'fp32')}, {result['pool_agents_mean']:.0f} agents per scene on average; {hw['cpu_model']} "
        f"({hw['cpu_capability']}).",
        "",
        "| " + " | ".join(STAGES) + " | step | samples / s | samples / CPU-s |",
        "|" + "---:|" * (len(STAGES) + 3),
        "| "
        + " | ".join(f"{result['stage_ms_p50'][k]:.1f}" for k in STAGES)
        + f" | {result['step_ms_p50']:.1f} | {result['samples_per_s']:.2f} | {result['samples_per_cpu_s']:.2f} |",
        "",
        "Stage and step times are p50 wall [ms].",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = argv
    if args.json is not None:
        output_file(args.json, "--json")
    result = measure(args)
    table = format_table(result)
    print(table)
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(result, indent=2) + "\n")
        atomic_write_text(args.json.with_suffix(".md"), table + "\n")
    return 0


if __name__ == "__main__":
    run_main(main)
