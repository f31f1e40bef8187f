"""Simulated scenes, the generate CLI (resumable, deterministic) and WOMD log replay."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the env)
from envs import generate as gen_mod
from envs.sim_dataset import generate_scenes
from stopnet.config import data_preset
from stopnet.errors import ConfigError
from stopnet.scene_io import load_scenes

WOMD = "womd_sample/womd_scenario_input.tfrecord"


def test_generate_scenes_is_deterministic_and_has_future():
    cfg = data_preset("small")
    a = generate_scenes(5, 3, (30, 60), cfg)
    b = generate_scenes(5, 3, (30, 60), cfg)
    assert len(a) == 3
    for s, t in zip(a, b):
        s.validate()
        assert s.meta.frame == "scene" and s.meta.source == "sim"
        np.testing.assert_array_equal(s.agent_history, t.agent_history)
        np.testing.assert_array_equal(s.agent_future, t.agent_future)
        assert s.agent_future_valid[s.ego_index].all()
    assert not np.array_equal(generate_scenes(6, 1, (30, 60), cfg)[0].agent_history, a[0].agent_history)
    with pytest.raises(ConfigError):
        generate_scenes(0, 1, 0, cfg)


def test_generate_cli_writes_manifest_and_resumes(tmp_path, monkeypatch):
    out = tmp_path / "sim"
    args = [
        "--agents",
        "20:40",
        "--scenes",
        "5",
        "--scenes-per-shard",
        "2",
        "--seed",
        "7",
        "--out",
        str(out),
        "--quiet",
    ]
    assert gen_mod.main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and [s["scenes"] for s in manifest["shards"]] == [2, 2, 1]
    assert manifest["data_config"] == json.loads(json.dumps(data_preset("small").to_dict()))
    first = load_scenes(out / "shard-00000.npz")
    assert len(first) == 2
    # A re-run generates nothing; a missing shard is regenerated identically.
    calls = []
    real = gen_mod.generate_scenes
    monkeypatch.setattr(gen_mod, "generate_scenes", lambda *a, **k: calls.append(a) or real(*a, **k))
    assert gen_mod.main(args) == 0
    assert calls == []
    (out / "shard-00000.npz").unlink()
    assert gen_mod.main(args) == 0
    assert len(calls) == 1
    again = load_scenes(out / "shard-00000.npz")
    np.testing.assert_array_equal(again[1].agent_future, first[1].agent_future)
    with pytest.raises(SystemExit):  # other settings into the same folder
        gen_mod.main(["--agents", "20:40", "--scenes", "6", "--seed", "7", "--out", str(out), "--quiet"])


def test_generate_rerun_regenerates_corrupt_shards(tmp_path, monkeypatch, caplog):
    """A truncated shard used to count as done on a re-run (it exists); now its checksum is checked."""
    out = tmp_path / "sim"
    args = ["--agents", "10", "--scenes", "3", "--scenes-per-shard", "1", "--seed", "3", "--out", str(out), "--quiet"]
    assert gen_mod.main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert all(len(s["sha256"]) == 64 for s in manifest["shards"])
    first = load_scenes(out / "shard-00001.npz")
    calls = []
    real = gen_mod.generate_scenes
    monkeypatch.setattr(gen_mod, "generate_scenes", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    raw = (out / "shard-00001.npz").read_bytes()
    (out / "shard-00001.npz").write_bytes(raw[: len(raw) // 2])  # truncated
    with caplog.at_level("WARNING"):
        assert gen_mod.main(args) == 0
    assert calls == [manifest["shards"][1]["seed"]]
    assert (
        "shard-00001.npz does not match its manifest checksum (truncated or modified); regenerating it" in caplog.text
    )
    np.testing.assert_array_equal(load_scenes(out / "shard-00001.npz")[0].agent_future, first[0].agent_future)
    # A manifest without checksums (an older run): each shard must read back; the bad one is regenerated.
    manifest = json.loads((out / "manifest.json").read_text())
    for shard in manifest["shards"]:
        del shard["sha256"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / "shard-00002.npz").write_bytes(b"PK\x03\x04 not a zip")
    calls.clear()
    assert gen_mod.main(args) == 0
    assert calls == [manifest["shards"][2]["seed"]] and len(load_scenes(out / "shard-00002.npz")) == 1
    assert all(len(s["sha256"]) == 64 for s in json.loads((out / "manifest.json").read_text())["shards"])


def test_training_data_refuses_a_shard_that_does_not_match_its_checksum(tmp_path):
    from stopnet.errors import DataFormatError
    from stopnet.train_data import load_dataset

    out = tmp_path / "sim"
    gen_mod.main(["--agents", "10", "--scenes", "2", "--scenes-per-shard", "1", "--out", str(out), "--quiet"])
    assert len(load_dataset(f"sim:{out}", data_preset("small"), eval_fraction=0.5).train) == 1
    scenes = load_scenes(out / "shard-00000.npz")
    from stopnet.scene_io import save_scenes

    save_scenes(out / "shard-00000.npz", [scenes[0].replace(agent_future=scenes[0].agent_future + 1.0)])
    with pytest.raises(DataFormatError, match=r"shard-00000\.npz: does not match the checksum in manifest\.json"):
        load_dataset(f"sim:{out}", data_preset("small"))


@pytest.mark.parametrize("flag, value", [("--pedestrian-share", "1.5"), ("--seed", "-1"), ("--stride", "nan")])
def test_generate_refuses_bad_numbers_naming_the_option(tmp_path, capsys, flag, value):
    with pytest.raises(SystemExit) as e:
        gen_mod.main(["--agents", "5", "--scenes", "1", "--out", str(tmp_path / "sim"), "--quiet", f"{flag}={value}"])
    assert e.value.code == 2 and f"argument {flag}: " in capsys.readouterr().err
    assert not (tmp_path / "sim").exists()


def test_womd_replay_runs_through_the_real_scene(shared_data):
    path = shared_data / WOMD
    if not path.exists():
        pytest.skip(f"{path} missing")
    env = gym.make("StopNetCrowd-v0", scenario=str(path), observation="occupancy")
    obs, info = env.reset(seed=0)
    u = env.unwrapped
    assert u.background.log.num_agents == 257 and u.background.source == "replay-womd"
    scene = u.current_scene()
    scene.validate()
    assert scene.agent_history_valid[scene.ego_index].all()
    assert scene.num_agents > 20 and scene.road_points.shape[0] > 100
    for _ in range(20):
        obs, r, terminated, truncated, info = env.step(u.control_to_action(0.0, 0.0))
        assert env.observation_space.contains(obs)
        if terminated or truncated:
            break
    oracle = u.oracle_scene()
    assert oracle.agent_future_valid.any()


def test_replay_rejects_a_simulation_frequency_other_than_the_logs(shared_data):
    path = shared_data / WOMD
    if not path.exists():
        pytest.skip(f"{path} missing")
    with pytest.raises(ConfigError, match="simulation_frequency=10"):
        gym.make("StopNetCrowd-v0", scenario=str(path), simulation_frequency=20)


def test_log_replay_implements_the_background_protocol(shared_data):
    from envs.background import Background, WarmUp
    from envs.replay import LogReplay
    from stopnet.data import load_logs

    path = shared_data / WOMD
    if not path.exists():
        pytest.skip(f"{path} missing")
    bg = LogReplay(load_logs(path)[0], 0.1)
    members = {n for n in vars(Background) if not n.startswith("_")} | set(Background.__annotations__)
    assert sorted(n for n in members if not hasattr(bg, n)) == []
    start = bg.ego_start(np.random.default_rng(0), 100.0)
    assert start.network is None and len(start.route) > 1 and start.route_stops.shape == (0, 2)
    history = bg.warm_up(None, start.ego_id, np.zeros(9, np.float32), WarmUp(0.1, 30, 1, 11))
    assert len(history) == 11 and all(start.ego_id in snap.ids for snap in history)
    np.testing.assert_array_equal(history[-1].states[-1], 0.0)  # now: the env's ego state
    twin = bg.clone()
    twin.step(0.1)
    assert twin.index == bg.index + 1 and bg.group_states().size == 0


def test_log_replay_steps_whole_log_steps_and_knows_the_experts_progress(shared_data):
    from envs.replay import LogReplay
    from eval.nuplan_metrics import drivable_excess
    from stopnet.data import load_logs

    path = shared_data / WOMD
    if not path.exists():
        pytest.skip(f"{path} missing")
    log = load_logs(path)[0]
    bg = LogReplay(log, 0.1)
    start = bg.ego_start(np.random.default_rng(0), 100.0)
    # Where the logged ego drove is drivable (the map's lane corridors alone miss part of it).
    assert drivable_excess(start.route, bg.drivable_boxes()).max() == 0.0
    assert bg.expert_progress_m() == 0.0
    twin = bg.clone()
    twin.step(0.2)  # the oracle's stride: two log steps at once
    assert twin.index == bg.index + 2 and twin.expert_progress_m() > 0.0
