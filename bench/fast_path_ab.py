"""Interleaved A/B of StopNet's inference fast path: this checkout against an earlier commit.

    .venv/bin/python bench/fast_path_ab.py --base acce87d --agents 10,200,500 --repeats 25 \
        --json bench/fast_path_ab.json

This machine's speed changes by 2x within seconds, so runs on different days (or minutes) compare
nothing: this script loads both versions of the ``stopnet`` package into one process (the base
commit's copy, from ``git archive``, renamed to ``stopnet_base`` with its imports rewritten), builds
the same `paper` model with the same weights in both, and calls them alternately on the same
simulator scenes. It prints and writes (``--json``) the p50 / min wall time [ms] of each stage for
both, the median over rounds of the within-round ratio new / base, and the largest difference
between their outputs. Only the package is taken from the base commit; scenes and models come from
this checkout (``eval.scaling``).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as eval.scaling sets it, before torch loads OpenMP

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tarfile  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from io import BytesIO  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from eval.scaling import env_scenes, random_init  # noqa: E402
from stopnet.batch import collate_scenes  # noqa: E402
from stopnet.model.config import model_preset  # noqa: E402
from stopnet.model.inference import optimize_for_inference  # noqa: E402
from stopnet.model.registry import build_model  # noqa: E402
from stopnet.scene_io import atomic_write_bytes  # noqa: E402

OUTPUTS = ("anchor_logits", "trajectories", "log_std", "occupancy_logits")
STAGES = ("total", "encoder", "dense", "agents")


def import_base(rev: str, into: Path):
    """The ``stopnet`` package of commit ``rev`` as the module ``stopnet_base`` (a renamed copy)."""
    repo = Path(__file__).resolve().parents[1]
    archive = subprocess.run(["git", "archive", rev, "stopnet"], cwd=repo, check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    package = into / "stopnet_base"
    (into / "stopnet").rename(package)
    for path in package.rglob("*.py"):  # imports, and the registry's lazy module names
        text = path.read_text()
        path.write_text(
            re.sub(
                r"\bstopnet\.",
                "stopnet_base.",
                re.sub(r"^(\s*)import stopnet\b", r"\1import stopnet_base", text, flags=re.M),
            )
        )
    sys.path.insert(0, str(into))
    return importlib.import_module("stopnet_base.model.inference"), importlib.import_module(
        "stopnet_base.model.registry"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", required=True, help="commit to compare against (git rev)")
    parser.add_argument("--agents", default="10,200,500", help="comma-separated agent counts")
    parser.add_argument("--repeats", type=int, default=25, help="rounds (each calls both at every count)")
    parser.add_argument("--warmup", type=int, default=3, help="rounds not counted")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    agents = [int(a) for a in args.agents.split(",")]
    cfg = model_preset("paper")
    anchors = torch.randn(cfg.num_anchors, cfg.data.future_steps, 2, generator=torch.Generator().manual_seed(0))
    model = random_init(build_model("stopnet", cfg, anchors), 0).eval()
    with tempfile.TemporaryDirectory() as tmp:
        base_inference, base_registry = import_base(args.base, Path(tmp))
        base_cfg = importlib.import_module("stopnet_base.model.config").model_preset("paper")
        base_model = base_registry.build_model("stopnet", base_cfg, anchors).eval()
        base_model.load_state_dict(model.state_dict())
        versions = {"new": optimize_for_inference(model), "base": base_inference.optimize_for_inference(base_model)}
        scenes = {a: env_scenes(0, 1, a, cfg.data) for a in agents}
        times: dict[tuple, list[dict]] = {}
        differences = {}
        with torch.inference_mode():
            for a, sc in scenes.items():
                out = {name: fast(collate_scenes(sc)) for name, fast in versions.items()}
                differences[a] = {
                    k: float((getattr(out["new"], k) - getattr(out["base"], k)).abs().max())
                    for k in OUTPUTS
                    if getattr(out["new"], k) is not None
                }
            for round_ in range(args.warmup + args.repeats):
                for a, sc in scenes.items():
                    for name, fast in versions.items():
                        batch, timing = collate_scenes(sc), {}
                        start = time.perf_counter()
                        fast(batch, timing=timing)
                        timing["total"] = time.perf_counter() - start
                        if round_ >= args.warmup:
                            times.setdefault((name, a), []).append(timing)
    rows = []
    for a in agents:
        row = {"agents": a, "max_abs_difference": differences[a]}
        for name in versions:
            for stage in STAGES:
                ms = 1e3 * np.array([t[stage] for t in times[name, a]])
                row[f"{name}_{stage}_ms_p50"], row[f"{name}_{stage}_ms_min"] = float(np.median(ms)), float(ms.min())
        paired = [n["total"] / b["total"] for n, b in zip(times["new", a], times["base", a])]
        row["new_over_base_paired"] = float(np.median(paired))
        rows.append(row)
        stages = "  ".join(f"{s} {row[f'new_{s}_ms_p50']:.1f}/{row[f'base_{s}_ms_p50']:.1f}" for s in STAGES)
        print(f"{a:5d} agents, p50 new/base [ms]: {stages}  paired new/base {row['new_over_base_paired']:.3f}")
        print(f"      max |new - base|: {differences[a]}")
    if args.json is not None:
        result = {"base": args.base, "head": _head(), "repeats": args.repeats, "threads": args.threads, "rows": rows}
        atomic_write_bytes(args.json, (json.dumps(result, indent=1) + "\n").encode())
    return 0


def _head() -> str:
    repo = Path(__file__).resolve().parents[1]
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True
    ).stdout.strip()


if __name__ == "__main__":
    sys.exit(main())
