"""eval.scaling: the quick run writes the JSON rows and plots; the call orders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval.model_zoo import MODELS
from eval.scaling import main, round_calls
from stopnet.errors import ConfigError
from stopnet.prediction import NETWORK_STAGES


def test_quick_run_writes_json(tmp_path):
    out = tmp_path / "scaling.json"
    rc = main(
        [
            "--quick",
            "--scenes",
            "synthetic",
            "--agents",
            "4,12",
            "--stopnet-preset",
            "tiny",
            "--small-preset",
            "tiny",
            "--baseline-preset",
            "tiny",
            "--no-reference",
            "--models",
            ",".join(MODELS),
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    result = json.loads(out.read_text())
    assert result["hardware"]["fast_path_dtype"] in ("bf16", "fp32") and result["hardware"]["cpu_capability"]
    assert result["order"] == "model"
    assert result["threads"] >= 1 and len(result["loadavg_before"]) == 3
    assert result["gemm_peak"]["fp32_gflops_per_s"] > 0 and result["gemm_peak"]["bf16_gflops_per_s"] > 0
    rows = result["rows"]
    assert {r["model"] for r in rows} >= set(MODELS)
    for r in rows:
        for key in ("model", "agents", "latency_ms_p50", "latency_ms_p99", "flops", "params"):
            assert key in r
        assert r["latency_ms_p99"] >= r["latency_ms_p50"] > 0 and r["flops"] > 0 and r["params"] > 0
    by = {(r["model"], r["agents"]): r for r in rows}
    # Agent-centric encoder FLOPs grow with the agent count, the raster encoder's do not.
    assert by[("agent_centric_pointnet", 12)]["flops"] > 2 * by[("agent_centric_pointnet", 4)]["flops"]
    assert by[("raster", 12)]["flops"] == by[("raster", 4)]["flops"]
    assert result["backbone"]["backbone_gflops_per_s"] > 0
    # The fast-path rows (only they) carry their stage times.
    stages = by[("stopnet", 12)]["stage_ms_p50"]
    assert stages and all(v > 0 for v in stages.values())
    network = [k for k in NETWORK_STAGES if k in stages]  # stopnet.prediction's names, in network order
    assert list(stages)[: len(network)] == network
    # M_O: the whole-scene part alone, at the same preset (its FLOPs are the same encoder's).
    assert by[("stopnet_occupancy", 12)]["preset"] == "tiny" and "stage_ms_p50" in by[("stopnet_occupancy", 12)]
    assert by[("stopnet_occupancy", 12)]["flops"] == by[("stopnet", 12)]["flops"]
    assert "agent_centric_pointnet" not in {r["model"] for r in rows if "stage_ms_p50" in r}
    # Per-round latencies (every agent count in every round) and the paired ratio computed from them.
    rounds = {a: by[("stopnet", a)]["latency_ms_rounds"] for a in (4, 12)}
    assert len(rounds[4]) == len(rounds[12]) == by[("stopnet", 4)]["repeats"]
    paired = result["summary"]["stopnet_latency_ratio_12_vs_4_paired"]
    assert paired == pytest.approx(float(np.median(np.array(rounds[12]) / np.array(rounds[4]))), rel=1e-6)
    assert "Fast-path stages" in out.with_suffix(".md").read_text()
    assert (tmp_path / "scaling_latency.png").stat().st_size > 0
    assert (tmp_path / "scaling_flops_params.png").stat().st_size > 0


def test_round_calls_orders():
    """Model order: each model's timed calls at every count follow an untimed call of that model;
    agents order: every model at one count, then the next; each (model, count) timed once either way."""
    a, b = object(), object()
    calls = round_calls([a, b], [10, 200], "model")
    assert calls == [(a, 10, False), (a, 10, True), (a, 200, True), (b, 10, False), (b, 10, True), (b, 200, True)]
    assert round_calls([a, b], [10, 200], "agents") == [(a, 10, True), (b, 10, True), (a, 200, True), (b, 200, True)]
    with pytest.raises(ConfigError, match="order"):
        round_calls([a], [10], "random")
