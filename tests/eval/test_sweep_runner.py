"""eval.sweep_runner: Ray tasks give the episodes a process pool gives, and --resume works with Ray."""

from __future__ import annotations

import json
import os

import pytest

from eval import closed_loop, sweep_runner
from eval.closed_loop_episode import EpisodeSpec
from stopnet.errors import ConfigError

SWEEP = [
    "--suite",
    "none",
    "--agents",
    "10",
    "--max-steps",
    "20",
    "--no-benchmark",
    "--threads",
    "1",
    "--configs",
    "no_prediction,occupancy+constant_velocity",
]
# What differs between two runs of the same episode: where and how fast it ran.
NOT_OUTCOMES = ("pid", "rss_mb_start", "rss_mb_end", "wall_s", "predictor_latency_ms", "planner_latency_ms")


@pytest.fixture(scope="module")
def ray_local(tmp_path_factory):
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=str(tmp_path_factory.mktemp("ray")))
    yield ray
    ray.shutdown()


def _episodes(out) -> dict[tuple, dict]:
    eps = json.loads((out / "results.json").read_text())["episodes"]
    return {(e["planner"], e["predictor"], e["seed"]): e for e in eps}


def _outcome(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in NOT_OUTCOMES and not k.endswith("_samples_ms")}


def test_ray_gives_the_episodes_of_the_process_pool(ray_local, tmp_path):
    assert closed_loop.main(SWEEP + ["--episodes", "2", "--ray", "auto", "--out", str(tmp_path / "ray")]) == 0
    assert closed_loop.main(SWEEP + ["--episodes", "2", "--workers", "2", "--out", str(tmp_path / "pool")]) == 0
    by_ray, by_pool = _episodes(tmp_path / "ray"), _episodes(tmp_path / "pool")
    assert set(by_ray) == set(by_pool) and len(by_ray) == 4
    assert all(e["status"] == "ok" and e["steps"] == 20 for e in by_ray.values())
    for key, row in by_ray.items():
        assert _outcome(row) == _outcome(by_pool[key]), key
    assert any(row["progress_m"] > 0 for row in by_ray.values())  # the comparison compares something
    assert all(row["pid"] != os.getpid() for row in by_ray.values())  # tasks ran in Ray's workers


def test_resume_with_ray_runs_only_the_new_episodes(ray_local, tmp_path):
    out = tmp_path / "cl"
    args = SWEEP + ["--ray", "auto", "--out", str(out)]
    assert closed_loop.main(args + ["--episodes", "1"]) == 0
    first = _episodes(out)
    assert closed_loop.main(args + ["--episodes", "2", "--resume"]) == 0
    second = _episodes(out)
    assert sorted(second) == sorted([*first, *[(p, q, 1) for p, q, _ in first]])
    for key, row in first.items():
        assert second[key] == row  # kept as written (same pid, wall time, RSS): not run again


def test_a_dead_ray_task_becomes_an_error_row(ray_local, monkeypatch):
    def die(spec, threads):  # a local function: Ray ships it by value
        import os

        os._exit(1)  # the worker process dies, as in an OOM kill

    monkeypatch.setattr(sweep_runner, "_ray_episode", die)
    rows = []
    spec = EpisodeSpec("no_prediction", "none", 10, 7, 5, {})
    sweep_runner.run_sweep([spec], rows.append, workers=1, threads=1, ray_address="auto")
    assert len(rows) == 1 and rows[0]["status"] == "error" and rows[0]["seed"] == 7
    assert "ray task died" in rows[0]["error"]


def test_missing_ray_is_a_clear_error(monkeypatch, tmp_path):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ConfigError, match=r"pip install \.\[ray\]"):
        closed_loop.main(SWEEP + ["--episodes", "1", "--ray", "auto", "--out", str(tmp_path / "cl")])
    assert not (tmp_path / "cl").exists()
