import json

import numpy as np
import pytest
import torch
from gymnasium import spaces

from planners.features import OccupancyExtractor
from planners.sb3_policy import ObservationPolicy, SB3Policy
from stopnet.errors import CheckpointError, ConfigError


def test_extractor_shapes_and_bad_space():
    space = spaces.Box(0, 255, (23, 100, 100), np.uint8)
    ext = OccupancyExtractor(space, features_dim=64)
    out = ext(torch.rand(3, 23, 100, 100))
    assert out.shape == (3, 64) and (out >= 0).all()
    with pytest.raises(ConfigError, match="C, H, W"):
        OccupancyExtractor(spaces.Box(0, 1, (10,), np.float32))


def test_train_64_steps_then_drive_it_in_the_harness(tmp_path):
    from eval import closed_loop
    from planners import train_sb3

    run = tmp_path / "sb3"
    args = ["--agents", "10", "--timesteps", "64", "--n-steps", "32", "--batch-size", "16", "--n-epochs", "1"]
    assert (
        train_sb3.main(args + ["--cnn-channels", "8,8,8,8", "--features-dim", "32", "--out", str(run), "--no-progress"])
        == 0
    )
    cfg = json.loads((run / "config.json").read_text())
    assert (
        cfg["algo"] == "ppo" and cfg["predictor"] == "constant_velocity" and cfg["observation"] == "predicted_occupancy"
    )
    assert any((run / "tb").rglob("events.out.tfevents.*"))
    policy = SB3Policy.load(run)
    assert isinstance(policy, ObservationPolicy)
    obs = np.zeros((23, 100, 100), np.uint8)
    a = policy.predict(obs)
    assert a.shape == (2,) and (np.abs(a) <= 1).all()
    out = tmp_path / "cl"
    closed_loop.main(
        [
            "--agents",
            "10",
            "--episodes",
            "1",
            "--max-steps",
            "5",
            "--no-benchmark",
            "--workers",
            "1",
            "--configs",
            f"sb3:{run}",
            "--out",
            str(out),
        ]
    )
    doc = json.loads((out / "results.json").read_text())
    (r,) = doc["runs"]
    assert r["planner"] == f"sb3:{run}" and r["predictor"] == "constant_velocity" and r["episodes"] == 1
    assert r["predictor_latency_ms"]["p50"] > 0 and r["planner_latency_ms"]["p50"] > 0
    with pytest.raises(CheckpointError, match="model.zip"):
        SB3Policy.load(tmp_path)
