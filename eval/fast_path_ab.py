"""Interleaved A/B of StopNet's inference fast path: this checkout against an earlier commit.

    python -m eval.fast_path_ab --base acce87d --agents 10,200,500 --repeats 25 \\
        --json eval/results/bench/fast_path_ab.json

A shared machine's speed changes within seconds, so runs on different days (or minutes) compare
nothing: this command loads both versions of the ``stopnet`` package into one process (the base
commit's copy, from ``git archive``, renamed to ``stopnet_base`` with its imports rewritten), builds
the same `paper` model with the same weights in both, and calls them alternately on the same
simulator scenes. It prints and writes (``--json``) the p50 / min wall time [ms] of each stage for
both (each version's own stage names), the median over rounds of the within-round ratio new / base,
and the largest difference between their outputs. Only the package is taken from the base commit;
scenes and models come from this checkout (``eval.scenes``, ``eval.model_zoo``). The base's fast
path is ``stopnet.fast`` or, before that package existed, ``stopnet.model.inference``.
"""

from __future__ import annotations

from eval._threads import OMP_WAIT_POLICY  # first: it sets OMP_WAIT_POLICY before torch loads OpenMP

# isort: split
import argparse
import importlib
import json
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

from eval.model_zoo import random_init
from eval.scaling_report import ordered_stages
from eval.scenes import env_scenes
from stopnet.batch import collate_scenes
from stopnet.cli import run_main
from stopnet.fast import fast_path_dtype, hardware_record, optimize_for_inference
from stopnet.model.config import model_preset
from stopnet.model.registry import build_model
from stopnet.prediction import TOTAL
from stopnet.scene_io import atomic_write_bytes

OUTPUTS = ("anchor_logits", "trajectories", "log_std", "occupancy_logits")
BASE_FAST_MODULES = ("stopnet_base.fast", "stopnet_base.model.inference")  # after / before the move to stopnet/fast
REPO = Path(__file__).resolve().parents[1]


def import_base(rev: str, into: Path) -> tuple[ModuleType, ModuleType]:
    """The ``stopnet`` package of commit ``rev`` as ``stopnet_base`` (a renamed copy under ``into``)
    -> (its fast-path module, its model registry)."""
    archive = subprocess.run(["git", "archive", rev, "stopnet"], cwd=REPO, check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    package = into / "stopnet_base"
    (into / "stopnet").rename(package)
    for path in package.rglob("*.py"):  # imports, and the registry's lazy module names
        text = re.sub(r"^(\s*)(import|from) stopnet\b", r"\1\2 stopnet_base", path.read_text(), flags=re.M)
        path.write_text(re.sub(r"\bstopnet\.", "stopnet_base.", text))
    sys.path.insert(0, str(into))
    return _base_fast_module(), importlib.import_module("stopnet_base.model.registry")


def _base_fast_module() -> ModuleType:
    for name in BASE_FAST_MODULES:
        try:
            return importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name:  # the module exists but one of its own imports failed
                raise
    raise ModuleNotFoundError(f"the base commit has none of {BASE_FAST_MODULES}")


def stage_names(timings: list[dict[str, float]]) -> list[str]:
    """The total first, then the stages of one version's timing dicts in network order."""
    return [TOTAL] + [s for s in ordered_stages(k for t in timings for k in t) if s != TOTAL]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.fast_path_ab", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--base", required=True, help="commit to compare against (any git rev)")
    p.add_argument("--agents", default="10,200,500", help="comma-separated agent counts (default %(default)s)")
    p.add_argument(
        "--repeats", type=int, default=25, help="rounds, each calls both at every count (default %(default)s)"
    )
    p.add_argument("--warmup", type=int, default=3, help="rounds not counted (default %(default)s)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default %(default)s)")
    p.add_argument("--json", type=Path, default=None, help="write the results here (default: print only)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    agents = [int(a) for a in args.agents.split(",")]
    cfg = model_preset("paper")
    anchors = torch.randn(cfg.num_anchors, cfg.data.future_steps, 2, generator=torch.Generator().manual_seed(0))
    model = random_init(build_model("stopnet", cfg, anchors), 0).eval()
    with tempfile.TemporaryDirectory() as tmp:
        base_fast, base_registry = import_base(args.base, Path(tmp))
        base_cfg = importlib.import_module("stopnet_base.model.config").model_preset("paper")
        base_model = base_registry.build_model("stopnet", base_cfg, anchors).eval()
        base_model.load_state_dict(model.state_dict())
        dtype = fast_path_dtype()  # both versions in this CPU's dtype (a base may default to bf16 everywhere)
        versions = {
            "new": optimize_for_inference(model, dtype=dtype, check_speed=False),
            "base": base_fast.optimize_for_inference(base_model, dtype=dtype),
        }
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
                        timing[TOTAL] = time.perf_counter() - start
                        if round_ >= args.warmup:
                            times.setdefault((name, a), []).append(timing)
    rows = [_row(a, versions, times, differences[a]) for a in agents]
    if args.json is not None:
        result = {
            "base": args.base,
            "head": _head(),
            "repeats": args.repeats,
            "threads": args.threads,
            "omp_wait_policy": OMP_WAIT_POLICY,
            "hardware": hardware_record(),
            "rows": rows,
        }
        atomic_write_bytes(args.json, (json.dumps(result, indent=1) + "\n").encode())
    return 0


def _row(a: int, versions: dict, times: dict[tuple, list[dict]], difference: dict[str, float]) -> dict:
    """One agent count's JSON row (p50 / min per version and stage, paired ratio), printed as it is made."""
    row: dict = {"agents": a, "max_abs_difference": difference}
    stages = {name: stage_names(times[name, a]) for name in versions}
    for name in versions:
        for stage in stages[name]:
            ms = 1e3 * np.array([t.get(stage, np.nan) for t in times[name, a]])
            row[f"{name}_{stage}_ms_p50"], row[f"{name}_{stage}_ms_min"] = float(np.median(ms)), float(ms.min())
    paired = [n[TOTAL] / b[TOTAL] for n, b in zip(times["new", a], times["base", a])]
    row["new_over_base_paired"] = float(np.median(paired))
    if stages["new"] == stages["base"]:
        p50 = "  ".join(f"{s} {row[f'new_{s}_ms_p50']:.1f}/{row[f'base_{s}_ms_p50']:.1f}" for s in stages["new"])
    else:  # the stage names changed between the commits
        p50 = " | ".join(
            name + ": " + "  ".join(f"{s} {row[f'{name}_{s}_ms_p50']:.1f}" for s in stages[name]) for name in versions
        )
    print(f"{a:5d} agents, p50 new/base [ms]: {p50}  paired new/base {row['new_over_base_paired']:.3f}")
    print(f"      max |new - base|: {difference}")
    return row


def _head() -> str:
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
    ).stdout.strip()


if __name__ == "__main__":
    run_main(main)
