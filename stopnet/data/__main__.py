"""``python -m stopnet.data summarize PATH --json OUT``: what a data file or folder holds.

Per source scene (log): ``agents`` (tracks in the source scene), ``agents_by_type``
({"vehicle": n, "pedestrian": n, "cyclist": n}, plus "unknown" when there are any),
``road_points``, ``light_points`` (traffic lights), ``history_steps`` and ``future_steps`` (of
the source log around its current index: current_index + 1 and steps - current_index - 1),
``scene_id``, ``source``, ``file``. A folder is summarised file by file; a file that fails to
load is reported (table and JSON "errors") and makes the exit status 1.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from stopnet.cli import run_main
from stopnet.data import Log, load_logs, supported_files
from stopnet.errors import DataFormatError
from stopnet.scene_io import atomic_write_text, output_file
from stopnet.types import AGENT_TYPE_NAMES, AgentType


def summarize_log(log: Log) -> dict:
    """The summary record of one log (see the module docstring)."""
    counts = np.bincount(log.agent_type, minlength=len(AgentType))
    by_type = {
        AGENT_TYPE_NAMES[int(t)]: int(counts[t]) for t in (AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST)
    }
    if counts[AgentType.UNKNOWN]:
        by_type["unknown"] = int(counts[AgentType.UNKNOWN])
    return {
        "scene_id": log.scene_id,
        "source": log.source,
        "file": str(log.extra.get("path", "")),
        "agents": log.num_agents,
        "agents_by_type": by_type,
        "road_points": int(len(log.road_points)),
        "light_points": int(len(log.light_points)),
        "history_steps": int(log.current_index + 1),
        "future_steps": int(log.num_steps - log.current_index - 1),
    }


def _table(rows: list[dict], errors: list[dict]) -> str:
    head = f"{'source':<8} {'scene_id':<38} {'agents':>6} {'veh':>5} {'ped':>5} {'cyc':>5} {'unk':>5} {'road':>7} {'lights':>6} {'hist':>4} {'fut':>4}"
    lines = [head, "-" * len(head)]
    for r in rows:
        t = r["agents_by_type"]
        lines.append(
            f"{r['source']:<8} {r['scene_id'][:38]:<38} {r['agents']:>6} {t['vehicle']:>5} {t['pedestrian']:>5} "
            f"{t['cyclist']:>5} {t.get('unknown', 0):>5} {r['road_points']:>7} {r['light_points']:>6} "
            f"{r['history_steps']:>4} {r['future_steps']:>4}"
        )
    lines += [f"ERROR {e['error']}" for e in errors]
    return "\n".join(lines)


def summarize(path: Path) -> tuple[list[dict], list[dict]]:
    """(scene summaries, per-file errors) of a file or folder."""
    if not path.exists():
        raise DataFormatError(f"{path}: no such file or folder")
    is_scenario_dir = path.is_dir() and any(path.glob("scenario_*.parquet"))
    inputs = supported_files(path) if path.is_dir() and not is_scenario_dir else [path]
    if not inputs:
        raise DataFormatError(f"{path}: no supported data files in this folder")
    rows, errors = [], []
    for p in inputs:
        try:
            rows += [summarize_log(log) for log in load_logs(p)]
        except DataFormatError as e:
            errors.append({"file": str(p), "error": str(e)})
    return rows, errors


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stopnet.data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("summarize", help="print and write per-scene counts of a data file or folder")
    s.add_argument(
        "path",
        type=Path,
        help="a WOMD Scenario TFRecord, AV2 scenario folder/parquet, ETH/UCY .txt, or a folder of them",
    )
    s.add_argument("--json", type=Path, default=None, help="write the summary as JSON to this file (default: none)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.json is not None:
        output_file(args.json, "--json")  # a folder, /proc, ...: a ConfigError before the work
    try:
        rows, errors = summarize(args.path)
    except DataFormatError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(_table(rows, errors))
    if args.json is not None:
        atomic_write_text(args.json, json.dumps({"path": str(args.path), "scenes": rows, "errors": errors}, indent=2))
    return 1 if errors else 0


if __name__ == "__main__":
    run_main(main)
