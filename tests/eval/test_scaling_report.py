"""eval.scaling_report: stage columns in network order whatever the timing keys; the goal ratios."""

from __future__ import annotations

import pytest

from eval.scaling_report import format_table, ordered_stages, paired_ratio, summarize
from stopnet.prediction import BACKBONE, ENCODER, OCCUPANCY_HEAD, TRAJECTORY_HEAD


def _row(model: str, agents: int, p50: float, stages: dict[str, float] | None = None) -> dict:
    row = {"model": model, "agents": agents, "latency_ms_p50": p50, "latency_ms_p99": p50, "flops": 1e9, "params": 10}
    row["latency_ms_rounds"] = [p50, 2 * p50]
    if stages is not None:
        row["stage_ms_p50"] = stages
    return row


def test_ordered_stages_network_order_then_the_rest():
    keys = ["custom", TRAJECTORY_HEAD, ENCODER, "custom", BACKBONE]
    assert ordered_stages(keys) == [ENCODER, BACKBONE, TRAJECTORY_HEAD, "custom"]
    assert ordered_stages(["encoder", "dense", "agents"]) == ["encoder", "dense", "agents"]  # older names


def test_format_table_has_every_rows_stages():
    rows = [
        _row("stopnet", 10, 5.0, {TRAJECTORY_HEAD: 1.0, ENCODER: 2.0}),
        _row("stopnet_occupancy", 10, 4.0, {OCCUPANCY_HEAD: 1.5, ENCODER: 2.0, BACKBONE: 0.5}),
        _row("raster", 10, 9.0),
    ]
    table = format_table(rows).splitlines()
    header = next(line for line in table if line.startswith("| model | agents | encoder"))
    assert header == "| model | agents | encoder | backbone | occupancy_head | trajectory_head |"
    assert "| stopnet | 10 | 2.0 | nan | nan | 1.0 |" in table


def test_summary_ratios():
    rows = [_row("stopnet", 10, 4.0), _row("stopnet", 200, 6.0), _row("raster", 10, 8.0), _row("raster", 200, 8.0)]
    rows.append(_row("stopnet_reference", 200, 15.0))
    summary = summarize(rows, [10, 200])
    assert summary["stopnet_reference_over_fast_p50_at_200"] == pytest.approx(2.5)
    assert "stopnet_reference_over_fast_p50_at_10" not in summary
    assert summary["range"] == [10, 200]
    assert summary["stopnet_latency_ratio_200_vs_10"] == pytest.approx(1.5)
    assert summary["stopnet_latency_ratio_200_vs_10_paired"] == pytest.approx(1.5)
    assert summary["raster_over_stopnet_encoder_flops"] == pytest.approx(1.0)
    assert summary["stopnet_latency_ms_p50_at_200"] == 6.0
    assert paired_ratio(rows, "missing", 200, 10) is None
