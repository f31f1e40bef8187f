"""Summaries, CSV, terminal table and PNG plots of a closed-loop sweep.

A *run* is one (planner, predictor, agents) configuration; its row pools every finished
episode: rates are means over episodes, latencies are percentiles over every step. Episodes are
scored first (``eval.nuplan_metrics.score_episodes``: progress against the oracle, CLS-like
``score``); rows then get 95% bootstrap intervals, the gap closed and the per-family rates
(``eval.closed_loop_stats``), and ``summary`` adds the paired comparisons of every two rows.
"""

from __future__ import annotations

import csv
import io
from collections import defaultdict
from pathlib import Path

import numpy as np

from eval.closed_loop_stats import FAMILY_NONE, REFERENCE_CONFIGS, annotate_runs, pairwise
from eval.nuplan_metrics import COLLISION_TYPES, score_episodes
from stopnet.scene_io import atomic_write_bytes, atomic_write_text

# nuPlan-named per-episode metrics whose mean every row carries (eval.nuplan_metrics).
NUPLAN_MEANS = (
    "score",
    "no_ego_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_is_making_progress",
    "ego_progress_ratio",
    "time_to_collision_within_bound",
    "speed_limit_compliance",
    "ego_is_comfortable",
)

CSV_FIELDS = [
    "planner",
    "predictor",
    "agents",
    "suite",
    "episodes",
    "errors",
    "collision_rate",
    "collision_rate_ci95_lo",
    "collision_rate_ci95_hi",
    "score_ci95_lo",
    "score_ci95_hi",
    "gap_closed",
    "gap_closed_ci95_lo",
    "gap_closed_ci95_hi",
    *NUPLAN_MEANS,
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


def _suite(rows: list[dict]) -> str | None:
    names = sorted({str(e["suite"]) for e in rows if e.get("suite") is not None})
    return ",".join(names) if names else None


def summary(episodes: list[dict]) -> dict:
    """{"runs": one row per (planner, predictor, agents), "pairwise": paired comparisons, "episodes": scored rows}."""
    scored = score_episodes(episodes)
    groups: dict[tuple, list[dict]] = defaultdict(list)
    order: list[tuple] = []
    for e in scored:
        k = (e["planner"], e["predictor"], e["agents"])
        if k not in groups:
            order.append(k)
        groups[k].append(e)
    ok_groups = {k: [e for e in rows if e["status"] == "ok"] for k, rows in groups.items()}
    runs = [_row(k, groups[k], ok_groups[k]) for k in order]
    annotate_runs(runs, ok_groups)
    return {"runs": runs, "pairwise": pairwise(runs, ok_groups), "episodes": scored}


def summarise(episodes: list[dict]) -> list[dict]:
    """One row per (planner, predictor, agents) over its finished ("ok") episodes (``summary``'s runs)."""
    return summary(episodes)["runs"]


def _row(k: tuple, rows: list[dict], ok: list[dict]) -> dict:
    """The summary row of one (planner, predictor, agents) key: ``rows`` all its episodes, ``ok`` the finished ones."""
    pred = [x for e in ok for x in e.get("predictor_samples_ms", [])]
    plan = [x for e in ok for x in e.get("planner_samples_ms", [])]
    both = [
        p + q
        for e in ok
        for p, q in zip(e.get("predictor_samples_ms") or [0.0] * len(e["planner_samples_ms"]), e["planner_samples_ms"])
    ]
    return {
        "config": config_name(k[0], k[1]),
        "planner": k[0],
        "predictor": k[1],
        "agents": k[2],
        "suite": _suite(ok),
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
        **{m: _mean([e.get(m) for e in ok]) for m in NUPLAN_MEANS},
        "collision_types": {t: n for t in COLLISION_TYPES if (n := sum(e.get("collision_type") == t for e in ok))},
    }


def _flat(run: dict) -> dict:
    out = {k: run.get(k) for k in CSV_FIELDS if k in run}
    for name in ("collision_rate_ci95", "score_ci95", "gap_closed_ci95"):
        ci = run.get(name) or [None, None]
        out[f"{name}_lo"], out[f"{name}_hi"] = ci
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


def _ci(ci: list[float] | None, digits: int = 2) -> str:
    return "" if not ci else f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def table(runs: list[dict]) -> str:
    """A fixed-width text table of the runs: rates and score with their 95% intervals, the gap closed."""
    head = [
        "config",
        "agents",
        "eps",
        "coll [95% CI]",
        "ped",
        "fault",
        "score [95% CI]",
        "gap closed",
        "prog m",
        "succ",
        "TTC<1.5",
        "pred p50/p99",
        "plan p50/p99",
        "p+p p99",
    ]
    lines = []
    for r in runs:
        gap = r.get("gap_closed")
        lines.append(
            [
                r["config"],
                str(r["agents"]),
                f"{r['episodes']}" + (f"(+{r['errors']} err)" if r["errors"] else ""),
                _fmt(r["collision_rate"]) + _ci(r.get("collision_rate_ci95")),
                _fmt(r["pedestrian_collision_rate"]),
                _fmt(r["at_fault_collision_rate"]),
                _fmt(r.get("score")) + _ci(r.get("score_ci95")),
                "-" if gap is None else f"{gap:.2f}" + _ci(r.get("gap_closed_ci95")),
                _fmt(r["progress_m"], 1),
                _fmt(r["success_rate"]),
                _fmt(r["ttc_below_1_5s_frac"]),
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


def indistinguishable(pairs: list[dict], metrics: tuple[str, ...] = ("collision_rate", "score")) -> str:
    """Lines naming the pairs of configurations whose paired 95% interval of a difference holds 0."""
    out = []
    for m in metrics:
        same = [p for p in pairs if p["metric"] == m and not p["distinguishable"]]
        if same:
            names = "; ".join(f"{p['a']} vs {p['b']} ({p['agents']} agents, {p['pairs']} pairs)" for p in same)
            out.append(f"not distinguishable on {m} (paired 95% interval of the difference holds 0): {names}")
    return "\n".join(out) if out else "every pair of configurations is distinguishable on collision rate and score"


def family_table(runs: list[dict], agents: int | None = None) -> str:
    """Markdown: a row per family (and "all"), the collision rate of each configuration, then the gap closed.

    ``agents`` picks one agent count (default: the largest that ran).
    """
    if not runs:
        return ""
    agents = max(r["agents"] for r in runs) if agents is None else agents
    rows = [r for r in runs if r["agents"] == agents]
    fams = list(dict.fromkeys(f for r in rows for f in r.get("family_rates") or {}))
    gaps = [r for r in rows if r["config"] not in REFERENCE_CONFIGS]
    head = ["family", *(r["config"] for r in rows), *(f"gap closed {r['config']}" for r in gaps)]
    out = ["| " + " | ".join(head) + " |", "| --- |" + " ---: |" * (len(head) - 1)]
    for fam in fams:
        cells = [_fmt((r.get("family_rates") or {}).get(fam)) for r in rows]
        cells += [_fmt((r.get("family_gap_closed") or {}).get(fam)) for r in gaps]
        out.append("| " + " | ".join([fam if fam != FAMILY_NONE else "(no family)", *cells]) + " |")
    pooled = [_fmt(r["collision_rate"]) + _ci(r.get("collision_rate_ci95")) for r in rows]
    pooled += [_fmt(r.get("gap_closed")) + _ci(r.get("gap_closed_ci95")) for r in gaps]
    out.append("| **all** | " + " | ".join(pooled) + " |")
    return "\n".join(out)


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


def _yerr(vals: list[float], cis: list) -> np.ndarray:
    """float [2, N] error bar lengths (below, above) of values with [lo, hi] intervals (0 where none)."""
    lo = [v - ci[0] if ci else 0.0 for v, ci in zip(vals, cis)]
    hi = [ci[1] - v if ci else 0.0 for v, ci in zip(vals, cis)]
    return np.maximum(np.array([lo, hi], np.float64), 0.0)


def _rate_axis(ax, tops: list[float], counts: list[tuple[float, float, int]]) -> None:
    """A y range that never collapses: [0, 1.15 x the highest bar or interval], at least [0, 0.1];
    bars at 0 are labelled "0 of N"."""
    ax.set_ylim(0.0, max(0.1, 1.15 * max(tops, default=0.0)))
    for x, v, n in counts:
        if v == 0.0 and n:
            ax.annotate(f"0 of {n}", (x, 0.0), xytext=(0, 3), textcoords="offset points", ha="center", fontsize=7)


def plot_outcomes(path: Path, runs: list[dict]) -> None:
    """Collision rate and score with 95% intervals, and progress, per configuration (bars grouped by agent count)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    configs = list(dict.fromkeys(r["config"] for r in runs))
    agents = sorted({r["agents"] for r in runs})
    by = {(r["config"], r["agents"]): r for r in runs}
    panels = (
        ("collision_rate", "collision_rate_ci95", "collision rate (95% CI)"),
        ("score", "score_ci95", "score, nuPlan CLS-like (95% CI)"),
        ("progress_m", None, "progress [m]"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(max(12, 2.2 * len(configs) * len(agents)), 4))
    width = 0.8 / max(len(agents), 1)
    for ax, (key, ci_key, label) in zip(axes, panels):
        tops, counts = [], []
        for j, a in enumerate(agents):
            rows = [by.get((c, a), {}) for c in configs]
            vals = [float(r.get(key) or 0.0) for r in rows]
            cis = [r.get(ci_key) if ci_key else None for r in rows]
            x = np.arange(len(configs)) + j * width
            yerr = _yerr(vals, cis) if ci_key else None
            ax.bar(x, vals, width, yerr=yerr, capsize=3, label=f"{a} agents")
            tops += list(np.array(vals) + (yerr[1] if yerr is not None else 0.0))
            counts += [(xi, v, int(r.get("episodes") or 0)) for xi, v, r in zip(x, vals, rows)]
        if key != "progress_m":
            _rate_axis(ax, tops, counts)
        ax.set_xticks(np.arange(len(configs)) + width * (len(agents) - 1) / 2)
        ax.set_xticklabels(configs, rotation=25, ha="right")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("closed loop: outcome per configuration (bars: 95% bootstrap intervals over episodes)")
    _save(fig, path)
    plt.close(fig)


def plot_collisions_vs_agents(path: Path, runs: list[dict]) -> None:
    """Collision rate (left) and score (right) with 95% intervals vs agent count, one line per configuration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, label in ((axes[0], "collision_rate", "collision rate"), (axes[1], "score", "score (CLS-like)")):
        tops = []
        for c in dict.fromkeys(r["config"] for r in runs):
            rows = sorted((r for r in runs if r["config"] == c and r.get(key) is not None), key=lambda r: r["agents"])
            if not rows:
                continue
            x = np.array([r["agents"] for r in rows], np.float64)
            v = [float(r[key]) for r in rows]
            yerr = _yerr(v, [r.get(f"{key}_ci95") for r in rows])
            ax.errorbar(x, v, yerr=yerr, marker="o", capsize=3, label=c)
            tops += list(np.array(v) + yerr[1])
        ax.set_ylim(0.0, max(0.1, 1.15 * max(tops, default=0.0)) if key == "collision_rate" else 1.05)
        ax.set_xlabel("background agents")
        ax.set_ylabel(f"{label} (95% CI)")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle("closed loop: collisions and score vs agent count")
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
