"""What cold caches cost StopNet's fast path: calls right after another call vs after a big write.

    .venv/bin/python bench/cache_flush.py --agents 10,200,500 --flush-mb 600 --repeats 30 \
        --json bench/cache_flush.json

``eval.scaling``'s "agents" order runs nine other models between two calls of a model, whose data
evicts its weights and buffers from the caches (this machine: 4 MiB of L2, an L3 shared with other
guests); its default "model" order (``round_calls``) runs a model's calls back to back, as a
predictor's control loop does. This script times the `paper` model both ways, alternating, on the
same scenes: "warm" right after a call of the same model, "flushed" right after writing
``--flush-mb`` MB. Prints and writes (``--json``) the p50 wall time [ms] of each stage per agent count.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as eval.scaling sets it, before torch loads OpenMP

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from eval.scaling import env_scenes, random_init  # noqa: E402
from stopnet.batch import collate_scenes  # noqa: E402
from stopnet.model.config import model_preset  # noqa: E402
from stopnet.model.inference import optimize_for_inference, tune_malloc  # noqa: E402
from stopnet.model.registry import build_model  # noqa: E402
from stopnet.scene_io import atomic_write_text  # noqa: E402

MODES = ("warm", "flushed")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", default="10,200,500", help="comma-separated agent counts")
    parser.add_argument("--flush-mb", type=int, default=600, help="MB written before a 'flushed' call")
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per mode and agent count")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args(argv)
    tune_malloc()
    torch.set_num_threads(2)
    cfg = model_preset("paper")
    model = optimize_for_inference(random_init(build_model("stopnet", cfg), 0))
    junk = torch.empty(args.flush_mb * 2**20 // 4)
    result: dict = {"flush_mb": args.flush_mb, "repeats": args.repeats, "p50_ms": {}}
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
                    times[mode].append({"total": time.perf_counter() - t0, **timing})
            p50 = {m: {k: 1000 * float(np.median([t[k] for t in ts])) for k in ts[0]} for m, ts in times.items()}
            result["p50_ms"][A] = p50
            print(
                f"{A:>5} agents, p50 warm / flushed [ms]: "
                + "  ".join(f"{k} {p50['warm'][k]:.1f} / {p50['flushed'][k]:.1f}" for k in p50["warm"])
            )
    if args.json:
        atomic_write_text(args.json, json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
