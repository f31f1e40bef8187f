"""Bootstrap intervals, paired differences and the gap closed, on episodes with known rates."""

from __future__ import annotations

import numpy as np
import pytest

from eval import closed_loop_stats as st
from eval.closed_loop_report import family_table, indistinguishable, summary, table


def ep(planner: str, predictor: str, seed: int, collision: bool, family: str | None = "jaywalker", **kw) -> dict:
    return {
        "status": "ok",
        "planner": planner,
        "predictor": predictor,
        "agents": kw.pop("agents", 200),
        "seed": seed,
        "family": family,
        "collision": collision,
        # the rest of an episode row (eval.closed_loop_episode), at neutral values
        "collision_pedestrian": False,
        "at_fault": collision,
        "progress_m": 50.0,
        "success": not collision,
        "min_distance_m": 1.0,
        "min_ttc_s": 3.0,
        "ttc_below_1_5s_frac": 0.0,
        "rms_jerk": 0.5,
        "red_light_violations": 0,
        "scene_agents_mean": 30.0,
        "planner_samples_ms": [1.0, 2.0],
        "predictor_samples_ms": [],
    } | kw


def config_eps(name: str, collisions: list[bool], family: str | None = "jaywalker", **kw) -> list[dict]:
    planner, _, predictor = name.partition("+")
    return [ep(planner, predictor or "none", i, c, family, **kw) for i, c in enumerate(collisions)]


def test_ci_contains_the_mean_and_shrinks_with_n():
    rng = np.random.default_rng(1)
    small, large = rng.random(20) < 0.3, rng.random(2000) < 0.3
    for v in (small, large):
        lo, hi = st.ci95(v)
        assert lo <= v.mean() <= hi
    assert np.diff(st.ci95(large))[0] < np.diff(st.ci95(small))[0] / 5  # ~ 1 / sqrt(100) as wide
    assert st.ci95(large) == st.ci95(large)  # seeded: reproducible
    assert st.ci95([]) is None
    assert st.ci95([0.0] * 10) == [0.0, 0.0]


def test_ci_of_continuous_values_matches_the_normal_approximation():
    v = np.random.default_rng(2).normal(0.6, 0.2, 400)
    lo, hi = st.ci95(v)
    half = 1.96 * v.std(ddof=1) / np.sqrt(v.size)
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.15)
    assert lo <= v.mean() <= hi


def test_the_multinomial_shortcut_draws_the_same_bootstrap(monkeypatch):
    v = (np.random.default_rng(3).random(300) < 0.2).astype(float)
    fast = st.ci95(v)
    monkeypatch.setattr(st, "DISCRETE_MAX", 0)  # force resampling by index
    slow = st.ci95(v)
    assert fast == pytest.approx(slow, abs=0.02)


def test_paired_differences():
    a = config_eps("no_prediction", [True] * 10 + [False] * 10)
    b = config_eps("occupancy+oracle", [False] * 20)
    d = st.paired_difference(a, b)
    assert d["pairs"] == 20 and d["diff"] == pytest.approx(0.5) and d["distinguishable"]
    lo, hi = d["ci95"]
    assert 0 < lo <= 0.5 <= hi
    same = st.paired_difference(a, a)
    assert same["diff"] == 0.0 and same["ci95"] == [0.0, 0.0] and not same["distinguishable"]
    # One collision in 20 pairs: the interval still holds 0.
    c = config_eps("occupancy+stopnet", [True] + [False] * 19)
    assert not st.paired_difference(c, b)["distinguishable"]
    # Only common keys pair up; none in common: nothing to say.
    assert st.paired_difference(a[:5], b[3:])["pairs"] == 2
    none = st.paired_difference(a[:5], b[10:])
    assert none["pairs"] == 0 and none["diff"] is None and not none["distinguishable"]


def test_pairing_removes_the_scenario_noise():
    """X collides on the same hard seeds as no_prediction, minus two: unpaired intervals overlap, paired do not."""
    hard = [i % 2 == 0 for i in range(40)]  # half of the seeds are hard
    a = config_eps("no_prediction", hard)
    x = config_eps("occupancy+stopnet", [h and i not in (0, 2, 4, 6) for i, h in enumerate(hard)])
    ca, cx = st.ci95([e["collision"] for e in a]), st.ci95([e["collision"] for e in x])
    assert ca[0] < cx[1]  # unpaired: the intervals overlap
    assert st.paired_difference(a, x)["distinguishable"]


def test_gap_closed_known_values_and_null_cases():
    none = config_eps("no_prediction", [True] * 8 + [False] * 12)  # 0.4
    oracle = config_eps("occupancy+oracle", [False] * 20)  # 0.0
    x = config_eps("occupancy+stopnet", [True] * 2 + [False] * 18)  # 0.1: closes 75% of the gap
    g = st.gap_closed(x, none, oracle)
    assert g["gap_closed"] == pytest.approx(0.75) and g["pairs"] == 20 and g["reason"] is None
    lo, hi = g["ci95"]
    assert lo <= 0.75 <= hi and hi <= 1.0 + 1e-9
    assert st.gap_closed(none, none, oracle)["gap_closed"] == 0.0
    assert st.gap_closed(oracle, none, oracle)["gap_closed"] == 1.0
    worse = config_eps("occupancy+constant_velocity", [True] * 12 + [False] * 8)  # 0.6: negative gap
    assert st.gap_closed(worse, none, oracle)["gap_closed"] == pytest.approx(-0.5)
    flat = st.gap_closed(x, oracle, oracle)  # no_prediction no worse than the oracle
    assert flat["gap_closed"] is None and "not above" in flat["reason"]
    assert st.gap_closed(x, none, [])["reason"].startswith("no scenario")


def test_summary_rows_carry_intervals_gap_and_family_rates():
    eps = []
    rates = {"no_prediction": (6, 2), "occupancy+constant_velocity": (4, 2), "occupancy+oracle": (0, 0)}
    for name, (jay, cut) in rates.items():
        eps += config_eps(name, [i < jay for i in range(10)], "jaywalker", suite="hard")
        eps += [
            e | {"seed": e["seed"] + 10} for e in config_eps(name, [i < cut for i in range(10)], "cut_in", suite="hard")
        ]
    rep = summary(eps)
    runs = {r["config"]: r for r in rep["runs"]}
    assert set(runs) == set(rates)
    for r in runs.values():
        assert r["suite"] == "hard" and r["episodes"] == 20
        lo, hi = r["collision_rate_ci95"]
        assert lo <= r["collision_rate"] <= hi
    cv = runs["occupancy+constant_velocity"]
    assert cv["collision_rate"] == pytest.approx(0.3)
    assert cv["family_rates"] == {"jaywalker": 0.4, "cut_in": 0.2}
    assert cv["gap_closed"] == pytest.approx((0.4 - 0.3) / 0.4)
    assert cv["family_gap_closed"]["jaywalker"] == pytest.approx(2 / 6)
    assert cv["family_gap_closed"]["cut_in"] == pytest.approx(0.0)
    for ref in ("no_prediction", "occupancy+oracle"):
        assert runs[ref]["gap_closed"] is None and "reference" in runs[ref]["gap_closed_reason"]
    # Rows predating the nuPlan fields have no score, and say so.
    assert cv["score"] is None and cv["score_ci95"] is None
    pairs = rep["pairwise"]
    assert len(pairs) == 3 * 2 and {p["metric"] for p in pairs} == {"collision_rate", "score"}
    text = table(rep["runs"])
    assert "0.30 [" in text and "0.25 [" in text
    lines = indistinguishable(pairs)
    assert "no_prediction vs occupancy+constant_velocity" in lines.splitlines()[0]
    md = family_table(rep["runs"])
    assert md.splitlines()[2].startswith("| jaywalker | 0.60 | 0.40 | 0.00 | 0.33 |")
    assert md.splitlines()[-1].startswith("| **all** | 0.40 [")


def test_gap_needs_both_references_at_the_same_agent_count():
    eps = config_eps("no_prediction", [True] * 5, agents=10) + config_eps("occupancy+stopnet", [False] * 5, agents=10)
    eps += config_eps("occupancy+oracle", [False] * 5, agents=50)
    runs = {(r["config"], r["agents"]): r for r in summary(eps)["runs"]}
    row = runs[("occupancy+stopnet", 10)]
    assert row["gap_closed"] is None and row["gap_closed_reason"] == "no occupancy+oracle run at 10 agents"
    assert summary(eps)["pairwise"][0]["agents"] == 10 and len(summary(eps)["pairwise"]) == 2  # 10 agents only


def test_episodes_without_family_pool_under_none():
    r = summary(config_eps("no_prediction", [True, False], family=None))["runs"][0]
    assert r["family_rates"] == {st.FAMILY_NONE: 0.5} and r["suite"] is None
