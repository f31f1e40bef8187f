"""Statistics of a closed-loop sweep: bootstrap intervals, paired differences and the gap closed.

Every interval is a 95% percentile bootstrap over episodes (``N_RESAMPLES`` = 2,000 resamples,
numpy's default_rng seeded with ``SEED``, so a results file is reproducible). Configurations are
compared *paired*: episodes of two configurations that saw the same scenario (the same
``eval.nuplan_metrics.pair_key`` = (family, seed, agents)) form a pair, and the bootstrap resamples
pairs, so the interval of a difference reflects only what the configurations changed.

* ``ci95(values)``: [lo, hi] of the mean of per-episode values (a rate when they are 0 / 1).
* ``paired_difference(a, b, metric)``: mean of a - b over the pairs, its interval and whether
  the interval excludes 0 (``distinguishable``).
* ``gap_closed(x, none, oracle)`` = (rate(no_prediction) - rate(X)) / (rate(no_prediction) -
  rate(oracle)) over the keys all three ran, with a paired bootstrap interval (resamples whose
  denominator is <= 0 are left out); None with a reason when the denominator is <= 0.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable

import numpy as np

from eval.nuplan_metrics import pair_key

N_RESAMPLES = 2000
SEED = 0
LEVEL = 0.95
NO_PREDICTION = "no_prediction"
ORACLE_CONFIG = "occupancy+oracle"
REFERENCE_CONFIGS = (NO_PREDICTION, ORACLE_CONFIG)
DISCRETE_MAX = 32  # distinct rows up to which boot_means draws multinomial counts
FAMILY_NONE = "none"  # family_rates key of episodes without a scenario family
METRICS = {  # pairwise metric -> per-episode value
    "collision_rate": lambda e: float(bool(e["collision"])),
    "score": lambda e: e.get("score"),
    "success_rate": lambda e: float(bool(e.get("success"))),
    "progress_m": lambda e: float(e["progress_m"]),
}


def boot_means(data: np.ndarray, n_resamples: int = N_RESAMPLES, seed: int = SEED) -> np.ndarray:
    """float64 [B, M]: column means of ``n_resamples`` bootstrap resamples of the rows of data [N, M].

    Rows are resampled with replacement. Where the rows take few distinct values (rates, paired
    differences of rates: at most ``DISCRETE_MAX``) the resample is drawn as multinomial counts of
    the distinct rows, the same distribution at O(B) instead of O(B N) cost.
    """
    data = np.asarray(data, np.float64).reshape(len(data), -1)
    n = len(data)
    rng = np.random.default_rng(seed)
    uniq, inverse = np.unique(data, axis=0, return_inverse=True)
    if len(uniq) <= DISCRETE_MAX:
        freq = np.bincount(inverse.ravel(), minlength=len(uniq)) / n
        counts = rng.multinomial(n, freq, size=n_resamples)  # [B, U]
        return counts @ uniq / n
    return data[rng.integers(0, n, size=(n_resamples, n))].mean(1)


def _interval(stats: np.ndarray, level: float = LEVEL) -> list[float] | None:
    stats = stats[np.isfinite(stats)]
    if stats.size == 0:
        return None
    a = (1.0 - level) / 2 * 100
    lo, hi = np.percentile(stats, [a, 100 - a])
    return [float(lo), float(hi)]


def ci95(values, n_resamples: int = N_RESAMPLES, seed: int = SEED) -> list[float] | None:
    """[lo, hi] 95% percentile-bootstrap interval of the mean of ``values`` [N] (None when empty)."""
    v = np.asarray([float(x) for x in values if x is not None], np.float64)
    if v.size == 0:
        return None
    return _interval(boot_means(v[:, None], n_resamples, seed)[:, 0])


def _by_key(episodes: list[dict], value: Callable[[dict], float | None]) -> dict[tuple, float]:
    """key -> value of the "ok" episodes (the first episode of a key wins)."""
    out: dict[tuple, float] = {}
    for e in episodes:
        if e.get("status", "ok") == "ok":
            v = value(e)
            if v is not None:
                out.setdefault(pair_key(e), float(v))
    return out


def paired_difference(
    a: list[dict], b: list[dict], metric: str = "collision_rate", n_resamples: int = N_RESAMPLES, seed: int = SEED
) -> dict:
    """Mean of metric(a) - metric(b) over the keys both ran, its 95% paired bootstrap interval.

    Returns {"pairs", "diff", "ci95", "distinguishable"}; diff / ci95 None without pairs;
    ``distinguishable`` is True when the interval excludes 0.
    """
    va, vb = _by_key(a, METRICS[metric]), _by_key(b, METRICS[metric])
    keys = sorted(set(va) & set(vb), key=repr)
    if not keys:
        return {"pairs": 0, "diff": None, "ci95": None, "distinguishable": False}
    d = np.array([va[k] - vb[k] for k in keys])
    ci = _interval(boot_means(d[:, None], n_resamples, seed)[:, 0])
    return {
        "pairs": len(keys),
        "diff": float(d.mean()),
        "ci95": ci,
        "distinguishable": bool(ci is not None and (ci[0] > 0 or ci[1] < 0)),
    }


def gap_closed(
    x: list[dict], none: list[dict], oracle: list[dict], n_resamples: int = N_RESAMPLES, seed: int = SEED
) -> dict:
    """Gap closed by X between no_prediction and the oracle, on their common keys.

    Returns {"gap_closed", "ci95", "pairs", "reason"}: gap_closed None with a reason when there
    is no common key or rate(no_prediction) - rate(oracle) <= 0.
    """
    f = METRICS["collision_rate"]
    vx, vn, vo = _by_key(x, f), _by_key(none, f), _by_key(oracle, f)
    keys = sorted(set(vx) & set(vn) & set(vo), key=repr)
    if not keys:
        return {"gap_closed": None, "ci95": None, "pairs": 0, "reason": "no scenario ran in all three configurations"}
    cx, cn, co = (np.array([v[k] for k in keys]) for v in (vx, vn, vo))
    den = cn.mean() - co.mean()
    if den <= 0:
        return {
            "gap_closed": None,
            "ci95": None,
            "pairs": len(keys),
            "reason": f"rate(no_prediction) {cn.mean():.3f} is not above rate(oracle) {co.mean():.3f}",
        }
    m = boot_means(np.stack([cn, cx, co], 1), n_resamples, seed)  # [B, 3] paired resamples of the keys
    num_b, den_b = m[:, 0] - m[:, 1], m[:, 0] - m[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(den_b > 0, num_b / den_b, np.nan)
    return {
        "gap_closed": float((cn.mean() - cx.mean()) / den),
        "ci95": _interval(ratio),
        "pairs": len(keys),
        "reason": None,
    }


def family_of(e: dict) -> str:
    return FAMILY_NONE if e.get("family") is None else str(e["family"])


def family_rates(episodes: list[dict]) -> dict[str, float]:
    """family -> collision rate of the "ok" episodes (families in first-seen order)."""
    groups: dict[str, list[float]] = defaultdict(list)
    for e in episodes:
        if e.get("status", "ok") == "ok":
            groups[family_of(e)].append(float(bool(e["collision"])))
    return {k: float(np.mean(v)) for k, v in groups.items()}


def annotate_runs(runs: list[dict], groups: dict[tuple, list[dict]]) -> list[dict]:
    """Add intervals, gap closed (pooled and per family) and family rates to summary rows.

    Args:
        runs: summary rows with "config", "agents", "planner", "predictor".
        groups: (planner, predictor, agents) -> that row's "ok" episodes (scored).
    Returns the rows, updated in place.
    """
    by_config = {(r["config"], r["agents"]): groups[(r["planner"], r["predictor"], r["agents"])] for r in runs}
    for r in runs:
        eps = by_config[(r["config"], r["agents"])]
        r["collision_rate_ci95"] = ci95([float(bool(e["collision"])) for e in eps])
        r["score_ci95"] = ci95([e.get("score") for e in eps])
        r["family_rates"] = family_rates(eps)
        none, oracle = by_config.get((NO_PREDICTION, r["agents"])), by_config.get((ORACLE_CONFIG, r["agents"]))
        gap: dict = {"gap_closed": None, "ci95": None, "pairs": 0, "reason": None}
        fam_gap: dict[str, float | None] = {}
        if r["config"] in REFERENCE_CONFIGS:
            gap["reason"] = f"{r['config']} is a reference of the gap"
        elif none is None or oracle is None:
            missing = NO_PREDICTION if none is None else ORACLE_CONFIG
            gap["reason"] = f"no {missing} run at {r['agents']} agents"
        else:
            gap = gap_closed(eps, none, oracle)
            for fam in r["family_rates"]:
                sel = [[e for e in g if family_of(e) == fam] for g in (eps, none, oracle)]
                fam_gap[fam] = gap_closed(*sel)["gap_closed"]
        r["gap_closed"] = gap["gap_closed"]
        r["gap_closed_ci95"] = gap["ci95"]
        r["gap_closed_reason"] = gap["reason"]
        r["family_gap_closed"] = fam_gap
    return runs


def pairwise(runs: list[dict], groups: dict[tuple, list[dict]], metrics=("collision_rate", "score")) -> list[dict]:
    """Every pair of configurations at the same agent count, per metric: the paired difference a - b."""
    out = []
    for i, a in enumerate(runs):
        for b in runs[i + 1 :]:
            if a["agents"] != b["agents"]:
                continue
            ea = groups[(a["planner"], a["predictor"], a["agents"])]
            eb = groups[(b["planner"], b["predictor"], b["agents"])]
            for m in metrics:
                out.append(
                    {"a": a["config"], "b": b["config"], "agents": a["agents"], "metric": m}
                    | paired_difference(ea, eb, m)
                )
    return out
