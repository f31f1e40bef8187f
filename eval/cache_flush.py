"""What cold caches cost StopNet's fast path: calls right after another call vs after a big write.

    python -m eval.cache_flush --agents 10,200,500 --flush-mb 600 --repeats 30 \\
        --json eval/results/bench/cache_flush.json

``eval.scaling``'s "agents" order runs every other model between two calls of a model, whose data
evicts its weights and buffers from the caches; its default "model" order (``round_calls``) runs a
model's calls back to back, as a predictor's control loop does. This command times the `paper` model
both ways, alternating, on the same scenes: "warm" right after a call of the same model, "flushed"
right after writing ``--flush-mb`` MB. Prints and writes (``--json``) the p50 wall time [ms] of each
stage per agent count.
"""

from __future__ import annotations

from eval._threads import OMP_WAIT_POLICY  # first: it sets OMP_WAIT_POLICY before torch loads OpenMP

# isort: split
import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from eval.model_zoo import random_init
from eval.scaling_report import ordered_stages
from eval.scenes import env_scenes
from stopnet.batch import collate_scenes
from stopnet.cli import run_main
from stopnet.fast import hardware_record, optimize_for_inference, tune_malloc
from stopnet.model.config import model_preset
from stopnet.model.registry import build_model
from stopnet.prediction import TOTAL
from stopnet.scene_io import atomic_write_text

MODES = ("warm", "flushed")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.cache_flush", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--agents", default="10,200,500", help="comma-separated agent counts (default %(default)s)")
    p.add_argument("--flush-mb", type=int, default=600, help="MB written before a 'flushed' call (default %(default)s)")
    p.add_argument("--repeats", type=int, default=30, help="timed calls per mode and agent count (default %(default)s)")
    p.add_argument("--json", type=Path, default=None, help="write the results here (default: print only)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    tune_malloc()
    torch.set_num_threads(2)
    cfg = model_preset("paper")
    model = optimize_for_inference(random_init(build_model("stopnet", cfg), 0), check_speed=False)
    junk = torch.empty(args.flush_mb * 2**20 // 4)
    result: dict = {
        "flush_mb": args.flush_mb,
        "repeats": args.repeats,
        "omp_wait_policy": OMP_WAIT_POLICY,
        "hardware": hardware_record(),
        "p50_ms": {},
    }
    with torch.inference_mode():
        for A in [int(a) for a in args.agents.split(",")]:
            scenes = env_scenes(0, 1, A, cfg.data)
            for _ in range(3):
                model(collate_scenes(scenes))
            times: dict[str, list[dict[str, float]]] = {m: [] for m in MODES}
            for r in range(args.repeats):
                for mode in MODES if r % 2 else MODES[::-1]:
                    if mode == "flushed":
                        junk.fill_(r)
                    else:
                        model(collate_scenes(scenes))
                    timing: dict[str, float] = {}
                    t0 = time.perf_counter()
                    model(collate_scenes(scenes), timing=timing)
                    times[mode].append({TOTAL: time.perf_counter() - t0, **timing})
            stages = [TOTAL] + [s for s in ordered_stages(times["warm"][0]) if s != TOTAL]
            p50 = {m: {k: 1000 * float(np.median([t[k] for t in ts])) for k in stages} for m, ts in times.items()}
            result["p50_ms"][A] = p50
            print(
                f"{A:>5} agents, p50 warm / flushed [ms]: "
                + "  ".join(f"{k} {p50['warm'][k]:.1f} / {p50['flushed'][k]:.1f}" for k in stages)
            )
    if args.json:
        atomic_write_text(args.json, json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    run_main(main)
