"""Paired comparison of one configuration in two closed-loop results files (e.g. two versions of a model).

    python -m eval.closed_loop_compare OLD/results.json NEW/results.json --config occupancy+stopnet
    git show HEAD~1:eval/results/X/results.json > /tmp/old.json   # a committed result as the baseline

Episodes are paired by scenario (``eval.nuplan_metrics.pair_key``: family, seed, agents), as the
harness pairs configurations within one file (``eval.closed_loop_stats``); for each metric the table
gives both means over the pairs, the mean difference NEW - OLD and its 95% paired bootstrap interval,
overall and per family. ``--config-new`` names the configuration in NEW when it differs (e.g. an
``sb3:`` policy against the planner it replaces). Writes the table to stdout and, with ``--out``, to
a markdown file (atomically; an existing file only with ``--overwrite``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from eval.closed_loop_report import config_name
from eval.closed_loop_stats import METRICS, ci95
from eval.nuplan_metrics import pair_key
from stopnet.cli import run_main
from stopnet.errors import ConfigError, DataFormatError
from stopnet.scene_io import atomic_write_text

COLUMNS = {  # column -> its per-episode value, ``eval.closed_loop_stats.METRICS``
    "collision": "collision_rate",
    "success": "success_rate",
    "progress [m]": "progress_m",
    "score": "score",
}


def load_episodes(path: Path, config: str) -> dict[tuple, dict]:
    """pair key -> the "ok" episode of ``config`` in the results file at ``path``."""
    try:
        episodes = json.loads(path.read_text(encoding="utf-8"))["episodes"]
    except FileNotFoundError:
        raise DataFormatError(f"{path}: no such results file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise DataFormatError(f"{path}: not a closed-loop results.json ({e!r})") from None
    out: dict[tuple, dict] = {}
    for e in episodes:
        if config_name(e["planner"], e["predictor"]) == config and e.get("status", "ok") == "ok":
            out.setdefault(pair_key(e), e)
    if not out:
        names = sorted({config_name(e["planner"], e["predictor"]) for e in episodes})
        raise ConfigError(f"{path}: no episodes of {config!r}; it holds {', '.join(names) or 'none'}")
    return out


def compare(old: dict[tuple, dict], new: dict[tuple, dict]) -> list[dict]:
    """Rows {"family", "pairs", and per metric "old", "new", "diff", "ci95"} over the common pair keys:
    one per family in key order, then "all"."""
    keys = sorted(set(old) & set(new), key=repr)
    if not keys:
        raise ConfigError("the two results files share no scenario (family, seed, agents)")
    families = sorted({k[0] or "none" for k in keys})
    rows = []
    for fam in [*families, "all"]:
        ks = [k for k in keys if fam == "all" or (k[0] or "none") == fam]
        row: dict = {"family": fam, "pairs": len(ks)}
        for name, metric in COLUMNS.items():
            value = METRICS[metric]
            pairs = [(value(old[k]), value(new[k])) for k in ks]
            pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
            a = np.array([p[0] for p in pairs])
            b = np.array([p[1] for p in pairs])
            row[name] = {
                "old": float(a.mean()) if pairs else None,
                "new": float(b.mean()) if pairs else None,
                "diff": float((b - a).mean()) if pairs else None,
                "ci95": ci95(b - a) if pairs else None,
            }
        rows.append(row)
    return rows


def _cell(m: dict, digits: int) -> str:
    if m["diff"] is None:
        return "-"
    lo, hi = m["ci95"]
    return (
        f"{m['old']:.{digits}f} -> {m['new']:.{digits}f} ({m['diff']:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}])"
    )


def table(rows: list[dict]) -> str:
    """Markdown: one row per family and "all", each metric as old -> new (diff [95% CI])."""
    head = "| family | pairs | " + " | ".join(COLUMNS) + " |"
    lines = [head, "| --- | ---: |" + " ---: |" * len(COLUMNS)]
    for r in rows:
        fam = f"**{r['family']}**" if r["family"] == "all" else r["family"]
        cells = [_cell(r[name], 1 if "progress" in name else 2) for name in COLUMNS]
        lines.append(f"| {fam} | {r['pairs']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.closed_loop_compare",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("old", type=Path, help="the baseline's results.json")
    p.add_argument("new", type=Path, help="the results.json compared with it")
    p.add_argument("--config", required=True, help="configuration name, e.g. occupancy+stopnet")
    p.add_argument("--config-new", default=None, help="its name in NEW when it differs (default: --config)")
    p.add_argument("--out", type=Path, default=None, help="also write the table to this markdown file")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.out is not None and args.out.exists() and not args.overwrite:
        raise ConfigError(f"--out {args.out} exists; pass --overwrite to replace it")
    rows = compare(load_episodes(args.old, args.config), load_episodes(args.new, args.config_new or args.config))
    text = table(rows)
    print(text)
    if args.out is not None:
        atomic_write_text(args.out, text + "\n")
    return 0


if __name__ == "__main__":
    run_main(main)
