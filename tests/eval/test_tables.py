"""eval.tables on tiny untrained checkpoints: the three tables are written with every column."""

from __future__ import annotations

import json

import pytest
import torch

from eval.scenes import synthetic_scenes
from eval.tables import main, markdown_eth_ucy, published_rows
from stopnet.checkpoint import save_checkpoint
from stopnet.model.config import model_preset
from stopnet.model.registry import build_model
from stopnet.scene_io import save_scenes


def _checkpoint(tmp_path, name: str, model_type: str, preset: str, **overrides) -> str:
    torch.manual_seed(0)
    cfg = model_preset(preset, **overrides)
    anchors = torch.randn(cfg.num_anchors, cfg.data.future_steps, 2)
    model = build_model(model_type, cfg, anchors)
    path = tmp_path / f"{name}.safetensors"
    save_checkpoint(path, model, cfg, anchors, {"trained": "untrained test model", "steps": 7}, model_type=model_type)
    return str(path)


def test_tables_from_tiny_checkpoints(tmp_path, shared_data):
    data = model_preset("tiny").data
    save_scenes(tmp_path / "test" / "shard-00000.npz", synthetic_scenes(1, 2, 12, data))
    runs = {
        "sim_test": {"data_dir": str(tmp_path / "test")},
        "table1": [
            {"label": "M_T (ours)", "checkpoint": _checkpoint(tmp_path, "mt", "stopnet", "tiny", variant="T")},
            {
                "label": "PointNet + MultiPath",
                "checkpoint": _checkpoint(tmp_path, "pn", "pointnet", "tiny", variant="T"),
            },
            {"label": "Constant velocity", "predictor": "constant_velocity"},
        ],
        "table2": [
            {
                "label": "Raster",
                "pillars": None,
                "checkpoint": _checkpoint(tmp_path, "ro", "raster", "tiny", variant="O"),
            },
            {"label": "Sparse", "checkpoint": _checkpoint(tmp_path, "so", "stopnet", "tiny", variant="O")},
        ],
        "eth_ucy": {
            "data_dir": str(shared_data / "eth_ucy"),
            "rows": [
                {
                    "label": "StopNet (untrained)",
                    "folds": {"hotel": _checkpoint(tmp_path, "eth", "stopnet", "eth_ucy")},
                },
                {"label": "Constant velocity", "predictor": "constant_velocity"},
            ],
        },
        "limit": 2,
    }
    (tmp_path / "runs.json").write_text(json.dumps(runs))
    out = tmp_path / "tables.md"
    assert main(["--runs", str(tmp_path / "runs.json"), "--out", str(out), "--config", "small"]) == 0
    text = out.read_text()
    assert "Table I" in text and "Table II" in text and "ETH/UCY" in text
    assert "| M_T (ours) |" in text and "| 40x40 |" in text and "| - |" in text
    assert "Social-STGCNN" in text  # published rows next to ours
    result = json.loads(out.with_suffix(".json").read_text())
    t1 = {r["label"]: r for r in result["table1"]}
    assert (
        t1["Constant velocity"]["minADE"] > 0
        and t1["M_T (ours)"]["num_agents"] == t1["Constant velocity"]["num_agents"]
    )
    assert t1["M_T (ours)"]["steps"] == 7 and t1["Constant velocity"]["steps"] is None  # from the checkpoint
    assert "training steps" in text
    for r in result["table2"]:
        assert r["CE"] > 0 and 0 <= r["vehicle_AUC_3s"] <= 1 and 0 <= r["pedestrian_IoU_6s"] <= 1
    eth = {r["label"]: r for r in result["eth_ucy"]}
    assert list(eth["StopNet (untrained)"]["scenes"]) == ["hotel"]
    assert len(eth["Constant velocity"]["scenes"]) >= 4


def test_missing_checkpoint_is_an_error(tmp_path):
    runs = {
        "sim_test": {"data_dir": str(tmp_path)},
        "table1": [{"label": "x", "checkpoint": str(tmp_path / "no.safetensors")}],
    }
    (tmp_path / "runs.json").write_text(json.dumps(runs))
    assert main(["--runs", str(tmp_path / "runs.json"), "--out", str(tmp_path / "t.md")]) == 2


@pytest.mark.parametrize("n", [1])
def test_published_rows_parse(n, shared_data):
    rows = published_rows(shared_data / "eth_ucy" / "PUBLISHED_RESULTS.md")
    assert any(r[0].startswith("Social-STGCNN") and r[6] == "0.44/0.75" for r in rows)


def test_eth_ucy_same_scene_average(shared_data):
    """The (c) column averages a published row over exactly the scenes our rows cover."""
    ours = [
        {
            "label": "ours",
            "scenes": {s: {"minADE": 0.5, "minFDE": 1.0} for s in ("eth", "hotel")},
            "mean": {"minADE": 0.5, "minFDE": 1.0},
            "mean_over": ["eth", "hotel"],
        }
    ]
    rows = published_rows(shared_data / "eth_ucy" / "PUBLISHED_RESULTS.md")
    table = markdown_eth_ucy(ours, rows).splitlines()
    assert "AVG over ETH/HOTEL (c)" in table[0]
    stgcnn = next(line for line in table if line.startswith("| Social-STGCNN"))
    assert "| 0.56/0.98 |" in stgcnn  # (0.64 + 0.49) / 2 = 0.565 (0.56499.. in binary), (1.11 + 0.85) / 2
    cvm = next(line for line in table if line.startswith("| CVM, deterministic"))
    assert cvm.split("|")[8].strip() == "n/a"  # no per-scene numbers published
