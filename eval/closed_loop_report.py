"""Summaries, CSV, terminal table and PNG plots of a closed-loop sweep.

A *run* is one (planner, predictor, agents) configuration; its row pools every finished
episode: rates are means over episodes, latencies are percentiles over every step.
"""

from __future__ import annotations

import csv
import io
from collections import defaultdict
from pathlib import Path

import numpy as np

from stopnet.scene_io import atomic_write_bytes, atomic_write_text

CSV_FIELDS = [
    "planner",
    "predictor",
    "agents",
    "episodes",
    "errors",
    "collision_rate",
    "pedestrian_collision_rate",
    "at_fault_collision_rate",
    "progress_m",
    "success_rate",
    "min_distance_m",
    "min_ttc_s",
    "ttc_below_1_5s_frac",
    "rms_jerk",
    "red_light_violations",
    "scene_agents_mean",
    "predictor_latency_ms_p50",
    "predictor_latency_ms_p99",
    "planner_latency_ms_p50",
    "planner_latency_ms_p99",
    "predict_plan_ms_p99",
]


def config_name(planner: str, predictor: str) -> str:
    return planner if predictor == "none" else f"{planner}+{predictor}"


def _pct(samples: list[float]) -> dict[str, float | None]:
    if not samples:
        return {"p50": None, "p99": None}
    a = np.asarray(samples, np.float64)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def _mean(values: list) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def summarise(episodes: list[dict]) -> list[dict]:
    """One row per (planner, predictor, agents) over its finished ("ok") episodes."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    order: list[tuple] = []
    for e in episodes:
        k = (e["planner"], e["predictor"], e["agents"])
        if k not in groups:
            order.append(k)
        groups[k].append(e)
    runs = []
    for k in order:
        rows = groups[k]
        ok = [e for e in rows if e["status"] == "ok"]
        pred = [x for e in ok for x in e.get("predictor_samples_ms", [])]
        plan = [x for e in ok for x in e.get("planner_samples_ms", [])]
        both = [
            p + q
            for e in ok
            for p, q in zip(
                e.get("predictor_samples_ms") or [0.0] * len(e["planner_samples_ms"]), e["planner_samples_ms"]
            )
        ]
        runs.append(
            {
                "config": config_name(k[0], k[1]),
                "planner": k[0],
                "predictor": k[1],
                "agents": k[2],
                "episodes": len(ok),
                "errors": len(rows) - len(ok),
                "collision_rate": _mean([e["collision"] for e in ok]),
                "pedestrian_collision_rate": _mean([e["collision_pedestrian"] for e in ok]),
                "at_fault_collision_rate": _mean([bool(e["at_fault"]) for e in ok]),
                "progress_m": _mean([e["progress_m"] for e in ok]),
                "success_rate": _mean([e["success"] for e in ok]),
                "min_distance_m": _mean([e["min_distance_m"] for e in ok]),
                "min_ttc_s": _mean([e["min_ttc_s"] for e in ok]),
                "ttc_below_1_5s_frac": _mean([e["ttc_below_1_5s_frac"] for e in ok]),
                "rms_jerk": _mean([e["rms_jerk"] for e in ok]),
                "red_light_violations": _mean([e["red_light_violations"] for e in ok]),
                "scene_agents_mean": _mean([e["scene_agents_mean"] for e in ok]),
                "predictor_path": sorted({str(e.get("predictor_path")) for e in ok if e.get("predictor_path")}),
                "predictor_latency_ms": _pct(pred),
                "planner_latency_ms": _pct(plan),
                "predict_plan_ms": _pct(both),
            }
        )
    return runs


def _flat(run: dict) -> dict:
    out = {k: run.get(k) for k in CSV_FIELDS if k in run}
    for name in ("predictor_latency_ms", "planner_latency_ms"):
        for p in ("p50", "p99"):
            out[f"{name}_{p}"] = run[name][p]
    out["predict_plan_ms_p99"] = run["predict_plan_ms"]["p99"]
    return out


def write_csv(path: Path, runs: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS)
    w.writeheader()
    for r in runs:
        w.writerow(
            {k: ("" if v is None else (round(v, 4) if isinstance(v, float) else v)) for k, v in _flat(r).items()}
        )
    atomic_write_text(path, buf.getvalue())


def _fmt(v, digits: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def table(runs: list[dict]) -> str:
    """A fixed-width text table of the runs."""
    head = [
        "config",
        "agents",
        "eps",
        "coll",
        "ped",
        "fault",
        "prog m",
        "succ",
        "min d",
        "TTC<1.5",
        "jerk",
        "pred p50/p99",
        "plan p50/p99",
        "p+p p99",
    ]
    lines = []
    for r in runs:
        lines.append(
            [
                r["config"],
                str(r["agents"]),
                f"{r['episodes']}" + (f"(+{r['errors']} err)" if r["errors"] else ""),
                _fmt(r["collision_rate"]),
                _fmt(r["pedestrian_collision_rate"]),
                _fmt(r["at_fault_collision_rate"]),
                _fmt(r["progress_m"], 1),
                _fmt(r["success_rate"]),
                _fmt(r["min_distance_m"]),
                _fmt(r["ttc_below_1_5s_frac"]),
                _fmt(r["rms_jerk"]),
                f"{_fmt(r['predictor_latency_ms']['p50'], 1)}/{_fmt(r['predictor_latency_ms']['p99'], 1)}",
                f"{_fmt(r['planner_latency_ms']['p50'], 1)}/{_fmt(r['planner_latency_ms']['p99'], 1)}",
                _fmt(r["predict_plan_ms"]["p99"], 1),
            ]
        )
    widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join(
        [fmt.format(*head), fmt.format(*("-" * w for w in widths)), *(fmt.format(*line) for line in lines)]
    )


def benchmark_table(rows: list[dict]) -> str:
    """Latency benchmark rows (kind, name, agents, scene agents, p50, p99) as text."""
    out = ["kind       name                        agents  in scene  p50 ms   p99 ms", "-" * 74]
    for r in rows:
        out.append(
            f"{r['kind']:<10} {r['name']:<27} {r['agents']:>6}  {r['scene_agents']:>8.1f}  {r['p50_ms']:>7.2f}  {r['p99_ms']:>7.2f}"
        )
    return "\n".join(out)


def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def plot_outcomes(path: Path, runs: list[dict]) -> None:
    """Collision rate and progress per configuration (one group of bars per agent count)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    configs = list(dict.fromkeys(r["config"] for r in runs))
    agents = sorted({r["agents"] for r in runs})
    by = {(r["config"], r["agents"]): r for r in runs}
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.6 * len(configs) * len(agents)), 4))
    width = 0.8 / max(len(agents), 1)
    for ax, key, label in ((axes[0], "collision_rate", "collision rate"), (axes[1], "progress_m", "progress [m]")):
        for j, a in enumerate(agents):
            vals = [by.get((c, a), {}).get(key) or 0.0 for c in configs]
            ax.bar(np.arange(len(configs)) + j * width, vals, width, label=f"{a} agents")
        ax.set_xticks(np.arange(len(configs)) + width * (len(agents) - 1) / 2)
        ax.set_xticklabels(configs, rotation=25, ha="right")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend()
    fig.suptitle("closed loop: outcome per configuration")
    _save(fig, path)
    plt.close(fig)


def plot_latency(path: Path, runs: list[dict], bench: list[dict]) -> None:
    """Latency vs agent count: predictors (left) and planners (right), p50 with p99 bars.

    Uses the latency benchmark rows when present, else the sweep's own runs.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series: dict[tuple[str, str], list[tuple[float, float, float]]] = defaultdict(list)
    if bench:
        for r in bench:
            series[(r["kind"], r["name"])].append((r["agents"], r["p50_ms"], r["p99_ms"]))
    else:
        for r in runs:
            for kind in ("predictor", "planner"):
                lat = r[f"{kind}_latency_ms"]
                name = r["predictor"] if kind == "predictor" else r["config"]
                if lat["p50"] is not None and not (kind == "predictor" and r["predictor"] == "none"):
                    series[(kind, name)].append((r["agents"], lat["p50"], lat["p99"]))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, kind in zip(axes, ("predictor", "planner")):
        for (k, name), pts in sorted(series.items()):
            if k != kind:
                continue
            pts = sorted(set(pts))
            x, p50, p99 = (np.array(v) for v in zip(*pts))
            ax.errorbar(x, p50, yerr=[np.zeros_like(p50), p99 - p50], marker="o", capsize=3, label=name)
        ax.set_xlabel("background agents")
        ax.set_ylabel("latency [ms] (p50, bar to p99)")
        ax.set_title(f"{kind} latency")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    _save(fig, path)
    plt.close(fig)
