"""The closed-loop harness end to end on tiny settings (constant-velocity predictor, no model needed)."""

from __future__ import annotations

import csv
import json
import re

import pytest

from eval import closed_loop, closed_loop_episode
from stopnet.errors import CheckpointError, ConfigError

TINY = ["--suite", "none", "--agents", "10", "--max-steps", "12", "--no-benchmark", "--workers", "1"]


def _read(out):
    return json.loads((out / "results.json").read_text())


def test_main_writes_results_with_the_required_keys(tmp_path):
    out = tmp_path / "cl"
    args = TINY + ["--configs", "occupancy+constant_velocity,no_prediction", "--out", str(out), "--episodes", "2"]
    assert closed_loop.main(args) == 0
    doc = _read(out)
    assert [(r["planner"], r["predictor"]) for r in doc["runs"]] == [
        ("occupancy", "constant_velocity"),
        ("no_prediction", "none"),
    ]
    for r in doc["runs"]:
        for key in ("planner", "predictor", "agents", "episodes", "collision_rate", "progress_m", "success_rate"):
            assert key in r
        assert r["episodes"] == 2 and r["agents"] == 10
        assert set(r["planner_latency_ms"]) == {"p50", "p99"} and set(r["predictor_latency_ms"]) == {"p50", "p99"}
        assert r["planner_latency_ms"]["p50"] > 0
    occ, idm = doc["runs"]
    assert occ["predictor_latency_ms"]["p99"] >= occ["predictor_latency_ms"]["p50"] > 0
    assert idm["predictor_latency_ms"]["p50"] is None
    eps = doc["episodes"]
    assert len(eps) == 4 and all(e["status"] == "ok" and e["steps"] == 12 for e in eps)
    assert {e["seed"] for e in eps} == {0, 1}
    assert all(len(e["planner_samples_ms"]) == 12 for e in eps)
    assert all(e["progress_m"] > 0 for e in eps)  # the ego starts from rest and drives off
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert len(rows) == 2 and rows[0]["planner"] == "occupancy"
    for png in ("outcomes.png", "latency_vs_agents.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (out / "collisions_vs_agents.png").exists()  # one agent count


def test_results_carry_nuplan_metrics_intervals_and_pairs(tmp_path, capsys):
    out = tmp_path / "cl"
    configs = "no_prediction,occupancy+constant_velocity,occupancy+oracle"
    assert closed_loop.main(TINY + ["--configs", configs, "--out", str(out), "--episodes", "2"]) == 0
    doc = _read(out)
    for e in doc["episodes"]:
        for key in ("collision_type", "at_fault", "drivable_area_compliance", "driving_direction_compliance",
                    "time_to_collision_within_bound", "speed_limit_compliance", "ego_is_comfortable",
                    "ego_progress_ratio", "progress_reference", "score"):  # fmt: skip
            assert key in e, key
        assert 0.0 <= e["score"] <= 1.0 and e["progress_reference"] == "oracle"
    oracle_eps = [e for e in doc["episodes"] if e["predictor"] == "oracle"]
    for e in oracle_eps:  # its own reference (nuPlan's floor: at least 2 m)
        p = e["ego_progress_along_route_m"]
        assert e["progress_reference_m"] == p and e["ego_progress_ratio"] == pytest.approx(min(1.0, p / max(p, 2.0)))
    for r in doc["runs"]:
        for key in ("suite", "collision_rate_ci95", "score", "score_ci95", "gap_closed", "family_rates"):
            assert key in r, key
        lo, hi = r["collision_rate_ci95"]
        assert lo <= r["collision_rate"] <= hi
        assert r["score_ci95"][0] <= r["score"] <= r["score_ci95"][1]
        assert r["family_rates"] == {"none": r["collision_rate"]}
    by = {r["config"]: r for r in doc["runs"]}
    assert by["no_prediction"]["gap_closed"] is None and by["occupancy+oracle"]["gap_closed"] is None
    assert by["occupancy+constant_velocity"]["gap_closed_reason"]  # null with a reason, or a number
    assert len(doc["pairwise"]) == 3 * 2
    assert {(p["a"], p["b"]) for p in doc["pairwise"]} == {
        ("no_prediction", "occupancy+constant_velocity"),
        ("no_prediction", "occupancy+oracle"),
        ("occupancy+constant_velocity", "occupancy+oracle"),
    }
    printed = capsys.readouterr().out
    assert "coll [95% CI]" in printed and ("not distinguishable" in printed or "every pair" in printed)
    header = next(csv.reader((out / "results.csv").open()))
    assert {"collision_rate_ci95_lo", "score", "score_ci95_hi", "gap_closed", "suite"} <= set(header)


def test_an_agent_sweep_plots_collisions_vs_agents(tmp_path):
    out = tmp_path / "cl"
    args = [
        "--suite",
        "none",
        "--agents",
        "10,20",
        "--max-steps",
        "6",
        "--no-benchmark",
        "--workers",
        "1",
        "--configs",
        "no_prediction",
    ]
    assert closed_loop.main(args + ["--out", str(out)]) == 0
    assert [r["agents"] for r in _read(out)["runs"]] == [10, 20]
    assert (out / "collisions_vs_agents.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_zero_rates_never_leave_an_empty_panel():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eval.closed_loop_report import _rate_axis

    fig, ax = plt.subplots()
    ax.bar([0, 1], [0.0, 0.0])
    _rate_axis(ax, [0.0, 0.0], [(0, 0.0, 12), (1, 0.0, 12)])
    assert ax.get_ylim() == (0.0, 0.1)
    assert [t.get_text() for t in ax.texts] == ["0 of 12", "0 of 12"]
    _rate_axis(ax, [0.5], [])
    assert ax.get_ylim()[1] == pytest.approx(0.575)
    plt.close(fig)


def test_resume_skips_finished_episodes(tmp_path, monkeypatch):
    out = tmp_path / "cl"
    args = TINY + ["--configs", "no_prediction", "--out", str(out)]
    closed_loop.main(args + ["--episodes", "1"])
    first = _read(out)["episodes"]
    calls = []
    real = closed_loop_episode.run_episode
    monkeypatch.setattr(closed_loop_episode, "run_episode", lambda spec: calls.append(spec.seed) or real(spec))
    closed_loop.main(args + ["--episodes", "2", "--resume"])  # only seed 1 is new
    assert calls == [1]
    eps = _read(out)["episodes"]
    assert [e["seed"] for e in eps] == [0, 1] and eps[0] == first[0]
    with pytest.raises(ConfigError, match="other settings"):
        closed_loop.main(args + ["--episodes", "2", "--resume", "--max-steps", "13"])


def test_a_crashing_episode_is_reported_and_the_others_kept(tmp_path, monkeypatch, capsys):
    class CrashOnSeed1:
        name = "crash"

        def __init__(self):
            from planners.no_prediction import NoPredictionPlanner

            self.inner = NoPredictionPlanner()

        def plan(self, scene, prediction, route):
            if self.seed == 1:
                raise RuntimeError("planner exploded")
            return self.inner.plan(scene, prediction, route)

    real_run = closed_loop_episode._run

    def run_with_seed(spec):
        CrashOnSeed1.seed = spec.seed
        return real_run(spec)

    monkeypatch.setitem(closed_loop_episode.PLANNER_FACTORIES, "crash", lambda cfg, scoring: CrashOnSeed1())
    monkeypatch.setattr(closed_loop_episode, "_run", run_with_seed)
    out = tmp_path / "cl"
    # Two worker processes (fork inherits the patched factory): seed 1 fails, seeds 0 and 2 finish.
    closed_loop.main(
        [
            "--suite",
            "none",
            "--agents",
            "10",
            "--episodes",
            "3",
            "--max-steps",
            "8",
            "--no-benchmark",
            "--workers",
            "2",
            "--configs",
            "crash+constant_velocity",
            "--out",
            str(out),
        ]
    )
    doc = _read(out)
    by_seed = {e["seed"]: e for e in doc["episodes"]}
    assert by_seed[1]["status"] == "error" and "planner exploded" in by_seed[1]["error"]
    assert by_seed[0]["status"] == by_seed[2]["status"] == "ok"
    assert doc["runs"][0]["episodes"] == 2 and doc["runs"][0]["errors"] == 1
    assert doc["errors"] == [
        {
            "planner": "crash",
            "predictor": "constant_velocity",
            "agents": 10,
            "seed": 1,
            "error": "RuntimeError: planner exploded",
        }
    ]
    assert "FAILED episode planner=crash predictor=constant_velocity agents=10 seed=1" in capsys.readouterr().out


def test_config_parsing_and_errors(tmp_path, monkeypatch):
    parse = lambda *a: closed_loop.parse_configs(closed_loop.build_parser().parse_args(list(a)))  # noqa: E731
    assert parse() == [
        ("occupancy", "stopnet"),
        ("no_prediction", "none"),
        ("occupancy", "constant_velocity"),
        ("occupancy", "oracle"),
    ]
    assert parse("--planner", "occupancy,trajectory,no_prediction", "--predictor", "stopnet,oracle") == [
        ("occupancy", "stopnet"),
        ("occupancy", "oracle"),
        ("trajectory", "stopnet"),
        ("trajectory", "oracle"),
        ("no_prediction", "none"),
    ]
    with pytest.raises(ConfigError, match="unknown planner"):
        parse("--configs", "magic+stopnet")
    with pytest.raises(ConfigError, match="needs a predictor"):
        parse("--configs", "occupancy")
    with pytest.raises(CheckpointError, match="train_sb3"):
        parse("--configs", f"sb3:{tmp_path}")
    # A missing StopNet model is a clear error that names the command that trains it.
    with pytest.raises(CheckpointError, match="stopnet.train"):
        closed_loop.main(TINY + ["--model", "no_such_bundled_model", "--out", str(tmp_path / "x")])


def test_rerun_recording_is_written(tmp_path):
    rrd = tmp_path / "loop.rrd"
    args = TINY + [
        "--agents",
        "80",  # enough that some are in view at once
        "--configs",
        "occupancy+constant_velocity",
        "--episodes",
        "1",
        "--max-steps",
        "4",
        "--out",
        str(tmp_path / "cl"),
    ]
    closed_loop.main(args + ["--rerun", str(rrd)])
    data = rrd.read_bytes()
    assert len(data) > 10_000 and data[:4] == b"RRF2"
    from rrd_contents import read_rrd

    rrd = read_rrd(rrd)
    # The env's whole map, once, in the world frame; the scene frame placed on it at every step.
    assert {"/world/map/lane_center", "/world/map/road_edge", "/world/map/crosswalk"} <= rrd.static
    assert not any(p.startswith("/world/map") for p in rrd.timelines)
    assert rrd.rows["/world/scene"] == 4 and "Transform3D:translation" in rrd.components["/world/scene"]
    boxes = [p for p, c in rrd.components.items() if p.startswith("/world/scene/agents/") and "Boxes2D:half_sizes" in c]
    assert len(boxes) >= 3 and "Boxes2D:half_sizes" in rrd.components["/world/scene/ego"]
    for p in ("/world/scene/plan/candidates", "/world/scene/plan/chosen", "/world/scene/prediction/trajectories"):
        assert rrd.rows[p] == 4, p
    assert any(p.startswith("/world/scene/occupancy/vehicle/t=") for p in rrd.components)
    for p in ("/metrics/ego_speed", "/metrics/plan_risk", "/latency/predictor_ms", "/latency/planner_ms"):
        assert rrd.rows[p] == 4 and "Scalars:scalars" in rrd.components[p], p
    assert {"world", "ego view", "ego and plan", "latency [ms]"} <= set(rrd.views)
    assert not any(p.startswith("/policy") for p in rrd.components)


@pytest.mark.parametrize(
    ("flags", "reaction"),
    [(["--non-reactive"], "none"), (["--crowd-reaction", "follow"], "follow"), ([], "all")],
)
def test_crowd_reaction_reaches_the_env_and_the_results(tmp_path, flags, reaction):
    from eval.closed_loop_episode import EpisodeSpec, make_env
    from stopnet.config import data_preset

    cfg = data_preset("small")
    spec = EpisodeSpec("no_prediction", "none", 30, 0, 10, cfg.to_dict(), crowd_reaction=reaction)
    env = make_env(spec, cfg)
    env.reset(seed=0)
    u = env.unwrapped
    seen = u._ego_seen()  # what the crowd (and the oracle's rolled-forward copy) steps with
    assert seen.reaction == reaction
    assert u.oracle_scene().agent_future_valid.any()
    closed_loop.main(TINY + ["--configs", "no_prediction", "--episodes", "1", *flags, "--out", str(tmp_path / "cl")])
    assert _read(tmp_path / "cl")["settings"]["crowd_reaction"] == reaction


def test_build_predictor_hands_every_predictor_the_data_config():
    from stopnet.config import DataConfig
    from stopnet.prediction import needs_future

    cfg = DataConfig(fov_m=40.0, num_pillars=10, occupancy_size=40, future_times=(1.0, 2.0))
    for name in ("constant_velocity", "oracle"):
        p = closed_loop_episode.build_predictor(name, cfg)
        assert p.data_config == cfg and needs_future(p) == (name == "oracle")
        assert closed_loop_episode.build_predictor(name, cfg) is p  # cached


QUICK = [
    "--suite",
    "none",
    "--agents",
    "10",
    "--max-steps",
    "3",
    "--no-benchmark",
    "--workers",
    "1",
    "--configs",
    "no_prediction",
]


def test_existing_results_are_never_replaced_without_resume_or_overwrite(tmp_path):
    out = tmp_path / "cl"
    assert closed_loop.main(QUICK + ["--episodes", "2", "--out", str(out)]) == 0
    before = (out / "results.json").read_bytes()
    with pytest.raises(ConfigError, match=r"already holds results.*--resume.*--overwrite"):
        closed_loop.main(QUICK + ["--episodes", "1", "--out", str(out)])
    assert (out / "results.json").read_bytes() == before  # nothing lost
    with pytest.raises(ConfigError, match="not both"):
        closed_loop.main(QUICK + ["--episodes", "1", "--out", str(out), "--resume", "--overwrite"])
    assert closed_loop.main(QUICK + ["--episodes", "1", "--out", str(out), "--overwrite"]) == 0
    assert len(_read(out)["episodes"]) == 1


@pytest.mark.parametrize(
    ("flags", "match"),
    [
        (["--configs", "occupancy+stopnett"], r"unknown predictor 'stopnett'.*constant_velocity"),
        (["--planner", "occupancy", "--predictor", "oracle,stopnett"], r"unknown predictor 'stopnett'.*oracle"),
        (["--configs", "occupancyy+stopnet"], r"unknown planner 'occupancyy'.*no_prediction"),
        (["--configs", ","], "no configuration"),
    ],
)
def test_config_names_are_validated_before_any_work(tmp_path, monkeypatch, flags, match):
    monkeypatch.setattr(closed_loop_episode, "run_episode", lambda spec: pytest.fail("an episode ran"))
    out = tmp_path / "cl"
    with pytest.raises(ConfigError, match=match):
        closed_loop.main(TINY + flags + ["--out", str(out)])
    assert not out.exists()  # no empty results, no plots


def test_missing_sb3_folder_is_named_itself(tmp_path):
    missing = tmp_path / "no_such_run"
    with pytest.raises(ConfigError) as e:
        closed_loop.main(TINY + ["--configs", f"sb3:{missing}", "--out", str(tmp_path / "cl")])
    assert f"{missing} does not exist" in str(e.value) and "model.zip" not in str(e.value)


def test_output_options_that_cannot_be_written_are_clear_errors(tmp_path):
    a_file = tmp_path / "f"
    a_file.write_text("mine")
    cases = [
        (["--out", str(a_file)], "exists and is not a folder"),
        (["--out", str(a_file / "sub")], "cannot create the folder"),
        (["--out", "/proc"], "cannot create files in /proc"),
        (["--out", str(tmp_path / "cl"), "--rerun", str(tmp_path)], "is a folder"),
    ]
    for flags, match in cases:
        with pytest.raises(ConfigError, match=match):
            closed_loop.main(QUICK + flags)
    assert a_file.read_text() == "mine"


def test_log_replay_records_the_agents_it_read(tmp_path, shared_data, capsys):
    from stopnet.data import load_logs

    path = shared_data / "womd_sample/womd_scenario_input.tfrecord"
    log = load_logs(path)[0]
    n = log.num_agents - 1  # the tracks around the ego (the SDC is the env's ego)
    assert closed_loop.replay_agents(str(path)) == n != 200
    with pytest.raises(ConfigError, match="--agents does not apply"):
        closed_loop.main(QUICK + ["--scenario", str(path), "--out", str(tmp_path / "x")])
    flags = ["--max-steps", "2", "--no-benchmark", "--workers", "1", "--configs", "no_prediction", "--episodes", "1"]
    assert closed_loop.main(flags + ["--scenario", str(path), "--out", str(tmp_path / "cl")]) == 0
    doc = _read(tmp_path / "cl")
    assert doc["runs"][0]["agents"] == n and doc["episodes"][0]["agents"] == n
    assert f"{n} logged agents" in capsys.readouterr().out


def test_suite_runs_every_family_with_the_contract_keys(tmp_path):
    out = tmp_path / "suite"
    args = [
        "--suite",
        "hard",
        "--agents",
        "20",
        "--max-steps",
        "8",
        "--no-benchmark",
        "--workers",
        "1",
        "--episodes",
        "1",
        "--configs",
        "no_prediction,occupancy+constant_velocity",
        "--out",
        str(out),
    ]
    assert closed_loop.main(args) == 0
    doc = _read(out)
    from envs.scenarios import SUITES

    assert {e["family"] for e in doc["episodes"]} == set(SUITES["hard"])
    assert all(e["suite"] == "hard" and e["status"] == "ok" for e in doc["episodes"])
    for r in doc["runs"]:
        assert r["suite"] == "hard"
        for key in ("collision_rate_ci95", "score", "score_ci95", "gap_closed", "family_rates"):
            assert key in r
        assert set(r["family_rates"]) == set(SUITES["hard"])
    # Resume keys include the family: a second run with --resume has nothing left to do.
    assert closed_loop.main(args[:-2] + ["--out", str(out), "--resume"]) == 0
    assert len(_read(out)["episodes"]) == len(doc["episodes"])


@pytest.mark.parametrize(
    "flags,match",
    [
        (["--suite", "nope"], "unknown suite"),
        (["--family", "jaywalker,nope"], "unknown scenario family"),
        (["--difficulty", "2"], "difficulty"),
        (["--family", "jaywalker", "--scenario", "x.tfrecord"], "cannot be combined"),
    ],
)
def test_unknown_suite_or_family_fails_before_any_episode(tmp_path, flags, match):
    with pytest.raises(ConfigError, match=match):
        closed_loop.main(flags + ["--configs", "no_prediction", "--no-benchmark", "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x" / "results.json").exists()


def test_scoring_overrides_reach_the_planner_and_the_settings(tmp_path, monkeypatch):
    seen = []
    real = closed_loop_episode.build_planner

    def spy(name, cfg, scoring=None):
        planner = real(name, cfg, scoring)
        seen.append(planner.scoring)
        return planner

    monkeypatch.setattr(closed_loop_episode, "build_planner", spy)
    out = tmp_path / "cl"
    flags = ["--configs", "occupancy+constant_velocity", "--episodes", "1", "--out", str(out)]
    assert closed_loop.main(TINY + flags + ["--scoring", "occupancy_floor=0.2, occupancy_full=0.6"]) == 0
    assert [(s.occupancy_floor, s.occupancy_full, s.collision) for s in seen] == [(0.2, 0.6, 40.0)]
    assert _read(out)["settings"]["scoring"] == {"occupancy_floor": 0.2, "occupancy_full": 0.6}
    with pytest.raises(ConfigError, match="other settings"):  # a resume keeps the run's scoring
        closed_loop.main(TINY + flags + ["--resume"])


@pytest.mark.parametrize(
    ("value", "match"),
    [
        ("occupancy_flor=0.3", r"no scalar field 'occupancy_flor'; choose from .*occupancy_floor"),
        ("class_weights=2", "no scalar field 'class_weights'"),
        ("occupancy_floor=0.95", "occupancy_floor < occupancy_full"),
        ("occupancy_floor", "KEY=NUMBER"),
        ("check_stride=1.5", "whole number"),
    ],
)
def test_bad_scoring_overrides_are_named(tmp_path, capsys, value, match):
    with pytest.raises(SystemExit):
        closed_loop.main(TINY + ["--scoring", value, "--out", str(tmp_path / "cl")])
    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "cl").exists()
