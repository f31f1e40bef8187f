"""The scaling benchmark's report: Fig. 5 / Fig. 6 PNGs, the goal ratios (``summarize``) and the Markdown table."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from stopnet.prediction import NETWORK_STAGES


def ordered_stages(keys: Iterable[str]) -> list[str]:
    """Stage names without repeats: ``stopnet.prediction.NETWORK_STAGES`` first (those present), then the rest."""
    keys = list(dict.fromkeys(keys))
    return [s for s in NETWORK_STAGES if s in keys] + [k for k in keys if k not in NETWORK_STAGES]


def plot(rows: list[dict], out_dir: Path) -> list[Path]:
    """Fig. 5 (encoder FLOPs and parameters, log scale) and Fig. 6 (latency vs agents) PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(dict.fromkeys(r["model"] for r in rows))
    paths = []
    fig, (ax_f, ax_p) = plt.subplots(1, 2, figsize=(11, 4))
    for name in names:
        rs = sorted((r for r in rows if r["model"] == name), key=lambda r: r["agents"])
        if name.endswith("_reference"):
            continue
        ax_f.plot([r["agents"] for r in rs], [r["flops"] for r in rs], marker="o", label=name)
    ax_f.set(xscale="log", yscale="log", xlabel="agents", ylabel="encoder FLOPs", title="(a) encoder FLOPs")
    ax_f.grid(True, which="both", alpha=0.3)
    ax_f.legend(fontsize=8)
    enc = [n for n in names if not n.endswith("_reference")]
    params = [next(r["params"] for r in rows if r["model"] == n) for n in enc]
    ax_p.bar(range(len(enc)), params, color="tab:blue")
    ax_p.set_xticks(range(len(enc)), enc, rotation=30, ha="right", fontsize=8)
    ax_p.set(yscale="log", ylabel="encoder parameters", title="(b) encoder parameters")
    fig.tight_layout()
    paths.append(out_dir / "scaling_flops_params.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, (ax, ax_cpu) = plt.subplots(1, 2, figsize=(12, 4.4))
    for name in names:
        rs = sorted((r for r in rows if r["model"] == name), key=lambda r: r["agents"])
        x = [r["agents"] for r in rs]
        style = "--" if name.endswith("_reference") else "-"
        line = ax.plot(x, [r["latency_ms_p50"] for r in rs], style, marker="o", label=name)[0]
        ax.fill_between(
            x, [r["latency_ms_p50"] for r in rs], [r["latency_ms_p99"] for r in rs], color=line.get_color(), alpha=0.15
        )
        ax_cpu.plot(x, [r["cpu_ms_p50"] for r in rs], style, marker="o", color=line.get_color(), label=name)
    for a, ylabel, title in (
        (ax, "wall latency [ms] (p50, band to p99)", "(a) end-to-end latency vs agents (batch 1, CPU)"),
        (ax_cpu, "process CPU time per call [ms] (p50)", "(b) CPU time per call (less sensitive to load)"),
    ):
        a.set(xscale="log", yscale="log", xlabel="agents in the scene", ylabel=ylabel, title=title)
        a.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "scaling_latency.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def ratio(rows: list[dict], model: str, key: str, a_hi: int, a_lo: int) -> float | None:
    by = {r["agents"]: r[key] for r in rows if r["model"] == model}
    if a_hi in by and a_lo in by and by[a_lo]:
        return by[a_hi] / by[a_lo]
    return None


def paired_ratio(rows: list[dict], model: str, a_hi: int, a_lo: int) -> float | None:
    """Median over rounds of latency(a_hi) / latency(a_lo) within one round: the two calls are seconds
    apart, so a slow phase of a shared machine hits both (the ratio of the p50s mixes phases)."""
    by = {r["agents"]: r.get("latency_ms_rounds") for r in rows if r["model"] == model}
    hi, lo = by.get(a_hi), by.get(a_lo)
    if not hi or not lo or len(hi) != len(lo):
        return None
    return float(np.median(np.asarray(hi) / np.asarray(lo)))


def summarize(rows: list[dict], agents: list[int]) -> dict:
    """The issue's goal quantities, measured side by side."""
    lo, hi = min(agents), max(a for a in agents if a <= 500) if any(a <= 500 for a in agents) else max(agents)
    out: dict = {"range": [lo, hi]}
    for name in sorted({r["model"] for r in rows}):
        out[f"{name}_latency_ratio_{hi}_vs_{lo}"] = ratio(rows, name, "latency_ms_p50", hi, lo)
        out[f"{name}_latency_ratio_{hi}_vs_{lo}_paired"] = paired_ratio(rows, name, hi, lo)
        out[f"{name}_flops_ratio_{hi}_vs_{lo}"] = ratio(rows, name, "flops", hi, lo)
    st = {r["agents"]: r for r in rows if r["model"] == "stopnet"}
    ra = {r["agents"]: r for r in rows if r["model"] == "raster"}
    common = sorted(set(st) & set(ra))
    if common:
        a = common[0]
        out["raster_over_stopnet_encoder_flops"] = ra[a]["flops"] / st[a]["flops"]
    if 200 in st:
        out["stopnet_latency_ms_p50_at_200"] = st[200]["latency_ms_p50"]
    ref = {r["agents"]: r for r in rows if r["model"] == "stopnet_reference"}
    for a in sorted(set(st) & set(ref)):  # how much faster the fast path is than the fp32 reference
        out[f"stopnet_reference_over_fast_p50_at_{a}"] = ref[a]["latency_ms_p50"] / st[a]["latency_ms_p50"]
    return out


def format_table(rows: list[dict]) -> str:
    lines = [
        "| model | agents | p50 [ms] | p99 [ms] | encoder GFLOP | encoder params |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['agents']} | {r['latency_ms_p50']:.1f} | {r['latency_ms_p99']:.1f} | "
            f"{r['flops'] / 1e9:.3f} | {r['params']:,} |"
        )
    staged = [r for r in rows if "stage_ms_p50" in r]
    if staged:
        names = ordered_stages(k for r in staged for k in r["stage_ms_p50"])
        lines += ["", "Fast-path stages, p50 wall [ms]:", ""]
        lines += ["| model | agents | " + " | ".join(names) + " |", "|---|---:|" + "---:|" * len(names)]
        for r in staged:
            cells = " | ".join(f"{r['stage_ms_p50'].get(n, float('nan')):.1f}" for n in names)
            lines.append(f"| {r['model']} | {r['agents']} | {cells} |")
    return "\n".join(lines)
