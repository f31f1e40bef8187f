"""eval.train_throughput: a tiny run writes every stage's time and the per-CPU-second rate."""

from __future__ import annotations

import json

import pytest

from eval.train_throughput import STAGES, main


def test_tiny_run_writes_stage_times_and_rates(tmp_path):
    out = tmp_path / "tt.json"
    args = ["--scenes", "4", "--agents", "100", "--batch-size", "2", "--steps", "2", "--warmup", "1"]
    assert main([*args, "--json", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert set(rec["stage_ms_p50"]) == set(STAGES) and all(v > 0 for v in rec["stage_ms_p50"].values())
    assert rec["step_ms_p50"] >= max(rec["stage_ms_p50"].values())
    assert rec["samples_per_s"] > 0 and rec["samples_per_cpu_s"] > 0
    assert rec["hardware"]["fast_path_dtype"] in ("fp32", "bf16") and rec["settings"]["batch_size"] == 2
    assert "samples / CPU-s" in out.with_suffix(".md").read_text()


def test_bad_numbers_are_refused_naming_the_option(capsys):
    with pytest.raises(SystemExit):
        main(["--batch-size", "0"])
    assert "--batch-size" in capsys.readouterr().err
