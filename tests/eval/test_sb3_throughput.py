"""eval.sb3_throughput: every (N, VecEnv kind) row measured and written; bad kinds refused."""

import json

import pytest

from eval import sb3_throughput


def test_rows_for_each_n_and_vec_kind(tmp_path):
    argv = ["--agents", "10", "--predictors", "constant_velocity", "--n-envs", "1,2", "--vec", "workers,subproc"]
    assert sb3_throughput.main([*argv, "--no-ppo", "--rollout-steps", "4", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "sb3_throughput.json").read_text())
    assert [(r["n_envs"], r["vec"]) for r in doc["rows"]] == [(1, "dummy"), (2, "workers"), (2, "subproc")]
    for r in doc["rows"]:
        assert r["rollout_steps_per_s"] > 0 and r["predict_ms_per_env_step"] > 0 and r["rollout_env_steps"] >= 4
    assert "| 10 | constant_velocity | 2 | workers |" in (tmp_path / "sb3_throughput.md").read_text()


def test_unknown_vec_kind_is_refused(capsys):
    with pytest.raises(SystemExit):
        sb3_throughput.build_parser().parse_args(["--vec", "workers,ray"])
    assert "must be VecEnv kinds among workers, subproc, dummy" in capsys.readouterr().err
