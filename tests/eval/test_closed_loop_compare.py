"""eval.closed_loop_compare: pairs by scenario, differences NEW - OLD, clear errors."""

from __future__ import annotations

import json

import pytest

from eval import closed_loop_compare
from stopnet.errors import ConfigError, DataFormatError


def _ep(seed, family, collision, progress, planner="occupancy", predictor="stopnet", status="ok"):
    return {
        "planner": planner,
        "predictor": predictor,
        "agents": 200,
        "seed": seed,
        "family": family,
        "collision": collision,
        "success": not collision,
        "progress_m": progress,
        "score": 0.5,
        "status": status,
    }


def _write(path, episodes):
    path.write_text(json.dumps({"episodes": episodes}))
    return path


def test_pairs_by_scenario_and_reports_new_minus_old(tmp_path, capsys):
    old = _write(
        tmp_path / "old.json",
        [_ep(0, "a", True, 40.0), _ep(1, "a", True, 50.0), _ep(0, "b", False, 80.0), _ep(2, "b", True, 1.0)]
        + [_ep(0, "a", False, 90.0, "no_prediction", "none")],
    )
    new = _write(
        tmp_path / "new.json",
        [_ep(0, "a", False, 80.0), _ep(1, "a", True, 70.0), _ep(0, "b", False, 86.0)]
        + [_ep(3, "b", False, 9.0), _ep(1, "b", False, 9.0, status="error")],
    )
    rows = closed_loop_compare.compare(
        closed_loop_compare.load_episodes(old, "occupancy+stopnet"),
        closed_loop_compare.load_episodes(new, "occupancy+stopnet"),
    )
    by = {r["family"]: r for r in rows}
    assert [r["family"] for r in rows] == ["a", "b", "all"] and by["all"]["pairs"] == 3  # seeds 2, 3 unpaired
    assert by["a"]["collision"] == {"old": 1.0, "new": 0.5, "diff": -0.5, "ci95": pytest.approx([-1.0, 0.0])}
    assert by["all"]["progress [m]"]["diff"] == pytest.approx((40 + 20 + 6) / 3)
    out = tmp_path / "cmp.md"
    assert closed_loop_compare.main([str(old), str(new), "--config", "occupancy+stopnet", "--out", str(out)]) == 0
    assert "| **all** | 3 |" in out.read_text() and "1.00 -> 0.50 (-0.50" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="exists"):
        closed_loop_compare.main([str(old), str(new), "--config", "occupancy+stopnet", "--out", str(out)])


def test_clear_errors(tmp_path):
    old = _write(tmp_path / "old.json", [_ep(0, "a", True, 40.0)])
    with pytest.raises(ConfigError, match="no episodes of 'sb3:x'.*occupancy\\+stopnet"):
        closed_loop_compare.load_episodes(old, "sb3:x")
    with pytest.raises(DataFormatError, match="no such results file"):
        closed_loop_compare.load_episodes(tmp_path / "none.json", "x")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(DataFormatError, match="not a closed-loop results.json"):
        closed_loop_compare.load_episodes(tmp_path / "bad.json", "x")
    other = _write(tmp_path / "other.json", [_ep(5, "a", True, 40.0)])
    with pytest.raises(ConfigError, match="share no scenario"):
        closed_loop_compare.compare(
            closed_loop_compare.load_episodes(old, "occupancy+stopnet"),
            closed_loop_compare.load_episodes(other, "occupancy+stopnet"),
        )
