"""Mixed datasets: the mix file's errors, weighted sampling, whole-log splits, WOMD refused, identity."""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections import Counter

import pytest
from tiny_stopnet import TINY_DATA, make_scene, tiny_config, write_sim_dir

from stopnet import train
from stopnet.checkpoint import read_header
from stopnet.config import data_preset
from stopnet.errors import ConfigError
from stopnet.scene_io import save_scenes
from stopnet.train_data import load_dataset, sample_indices
from stopnet.train_mix import MixConfig, MixedScenes, read_mix


def _mix_file(tmp_path, sources, name="m.json"):
    p = tmp_path / name
    p.write_text(json.dumps({"name": "test", "sources": sources}))
    return p


def _sharded_sim(directory, shards=4, per_shard=3):
    """A sim dir with ``shards`` shards whose scenes carry their shard's generator seed."""
    directory.mkdir(parents=True)
    entries = []
    for k in range(shards):
        scenes = [make_scene(100 * k + i) for i in range(per_shard)]
        scenes = [s.replace(meta=dataclasses.replace(s.meta, extra={"seed": 1000 + k})) for s in scenes]
        save_scenes(directory / f"shard-{k:05d}.npz", scenes)
        entries.append({"file": f"shard-{k:05d}.npz", "scenes": per_shard, "seed": 1000 + k})
    (directory / "manifest.json").write_text(json.dumps({"data_config": TINY_DATA.to_dict(), "shards": entries}))
    return directory


@pytest.mark.parametrize(
    "mix, match",
    [
        ([], "a mix must be a JSON object"),
        ({"sources": []}, "non-empty list"),
        ({"sources": [{"spec": "sim:x", "weight": 1}], "extra": 1}, "unknown field"),
        ({"sources": [{"spec": "sim:x"}]}, "missing weight"),
        ({"sources": [{"spec": "sim:x", "weight": -1}]}, "weight must be"),
        ({"sources": [{"spec": "sim:x", "weight": "0.5"}]}, "weight must be"),
        ({"sources": [{"spec": "sim:x", "weight": float("nan")}]}, "weight must be"),
        ({"sources": [{"spec": "sim:x", "weight": 0}]}, "every weight is 0"),
        ({"sources": [{"spec": "simx", "weight": 1}]}, "KIND:PATH"),
        ({"sources": [{"spec": "eth_ucy:d:zara1", "weight": 1}]}, "unknown kind"),
        ({"sources": [{"spec": "womd:../shared/data/womd_sample", "weight": 1}]}, "test set"),
        ({"sources": [{"spec": "dut:x", "weight": 1, "held_out": "all"}]}, "held_out must be"),
        ({"sources": [{"spec": "dut:x", "weight": 1, "held_out": "benchmark"}]}, "eth_ucy10 sources only"),
        ({"sources": [{"spec": "dut:x", "weight": 1, "held_out": ["a", "a"]}]}, "twice"),
        (
            {"sources": [{"spec": "dut:x", "weight": 0, "held_out": ["a"]}, {"spec": "sim:y", "weight": 1}]},
            "drop held_out",
        ),
        ({"sources": [{"spec": "dut:x", "weight": 1, "eval_fraction": 1.0}]}, "eval_fraction"),
        ({"sources": [{"spec": "dut:x", "weight": 1, "stride_s": 0}]}, "stride_s"),
        ({"sources": [{"spec": "dut:x", "weight": 1, "min_agents": 0}]}, "min_agents"),
        ({"sources": [{"spec": "dut:x", "weight": 1, "stride_s": 1.0, "eval_stride_s": 1.5}]}, "whole multiple"),
        ({"sources": [{"spec": "sim:x", "weight": 1, "eval_stride_s": 2.0}]}, "logged sources only"),
        ({"sources": [{"spec": "dut:x", "weight": 1, "name": "a/b"}]}, "plain name"),
        ({"sources": [{"spec": "dut:x", "weight": 1}, {"spec": "dut:y", "weight": 1}]}, "appear twice"),
        ({"sources": [{"spec": "dut:x", "weight": 1, "colour": 1}]}, "unknown field"),
        ({"sources": [{"spec": "dut:x", "weight": 1, "pseudo_ego": 1}]}, "pseudo_ego must be true or false"),
        ({"sources": [{"spec": "sim:x", "weight": 1, "pseudo_ego": True}]}, "pseudo_ego is for logged sources"),
    ],
)
def test_malformed_mix_fields_are_config_errors(mix, match):
    with pytest.raises(ConfigError, match=match):
        MixConfig.from_dict(json.loads(json.dumps(mix)))


def test_mix_files_and_named_mixes(tmp_path, monkeypatch):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="invalid JSON"):
        read_mix(str(bad))
    with pytest.raises(ConfigError, match="not a named mix"):
        read_mix("no-such-mix")
    crowd = read_mix("crowd")
    assert {s.kind for s in crowd.sources} == {"sim", "dut", "eth_ucy10", "av2"}
    assert abs(sum(s.weight for s in crowd.sources if s.kind == "sim") - 0.8) < 1e-9
    monkeypatch.delenv("STOPNET_NOT_SET", raising=False)
    p = _mix_file(tmp_path, [{"spec": "sim:${STOPNET_NOT_SET}", "weight": 1}])
    with pytest.raises(ConfigError, match="STOPNET_NOT_SET is not set"):
        load_dataset(f"mix:{p}", TINY_DATA)


def test_weighted_sampling_is_deterministic_and_follows_the_weights():
    parts = [[f"a{i}" for i in range(30)], [f"b{i}" for i in range(4)], [f"c{i}" for i in range(10)]]
    mixed = MixedScenes(parts, [0.5, 0.3, 0.2])
    # One epoch holds every scene of every source, each source in its weight's share of positions.
    assert mixed.slots.sum() == len(mixed) == 60 and mixed.slots.tolist() == [30, 18, 12]
    epoch = [mixed[i] for i in range(len(mixed))]
    assert mixed[28:32] == ["a28", "a29", "b0", "b1"] and mixed[-1] == "c1" and list(mixed) == epoch
    assert set(epoch) == {x for p in parts for x in p}
    counts = Counter(s[0] for s in epoch)
    assert counts == {"a": 30, "b": 18, "c": 12}

    def draws(seed, steps=300, batch=8, pieces=1):
        return [
            mixed[i]
            for step in range(steps)
            for q in range(pieces)
            for i in sample_indices(len(mixed), batch, step, seed, q, pieces)
        ]

    first = draws(3)
    assert first == draws(3)  # a pure function of (seed, step, piece)
    assert sorted(draws(3, pieces=2)) == sorted(first)  # pieces split the same global batches
    assert first != draws(4)
    share = Counter(s[0] for s in first)
    assert {k: v / len(first) for k, v in share.items()} == pytest.approx({"a": 0.5, "b": 0.3, "c": 0.2}, abs=0.01)
    with pytest.raises(ConfigError, match="raise its weight"):
        MixedScenes([list(range(10)), list(range(100_000))], [1.0, 1e-5])


def test_sim_sources_split_by_whole_shard_and_identity_records_the_mix(tmp_path):
    sim = _sharded_sim(tmp_path / "sim")
    other = write_sim_dir(tmp_path / "other", 6)
    p = _mix_file(
        tmp_path,
        [
            {"name": "a", "spec": f"sim:{sim}", "weight": 3, "held_out": ["seed1002"]},
            {"name": "b", "spec": f"sim:{other}", "weight": 1, "eval_fraction": 0.34},
        ],
    )
    data = load_dataset(f"mix:{p}", TINY_DATA, eval_fraction=0.1)
    ident = data.identity
    assert ident["spec"] == f"mix:{p}" and ident["mix"] == "test"
    a, b = ident["sources"]
    assert (a["spec"], a["weight"], a["held_out"], a["train_scenes"], a["eval_scenes"]) == (
        f"sim:{sim}",
        3.0,
        ["seed1002"],
        9,
        3,
    )
    assert {s.meta.extra["seed"] for s in data.eval_sources["a"]} == {1002}
    assert all(s.meta.extra["seed"] != 1002 for s in data.train.parts[0])
    assert b["eval_scenes"] == 2 and len(b["held_out"]) == 2  # 6 one-scene logs, evenly spaced picks
    assert ident["epoch_slots"]["a"] == 3 * ident["epoch_slots"]["b"]
    assert len(data.eval) == 5 and ident["train_scenes"] == 13
    assert json.loads(json.dumps(ident)) == ident
    with pytest.raises(ConfigError, match="not logs of this source"):
        load_dataset(f"mix:{_mix_file(tmp_path, [{'spec': f'sim:{sim}', 'weight': 1, 'held_out': ['x']}])}", TINY_DATA)


def test_training_on_a_mix_records_it_and_resume_checks_it(tmp_path):
    sim, other = _sharded_sim(tmp_path / "sim"), write_sim_dir(tmp_path / "other", 6)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(tiny_config().to_dict()))
    sources = [{"name": "a", "spec": f"sim:{sim}", "weight": 0.7}, {"name": "b", "spec": f"sim:{other}", "weight": 0.3}]
    p = _mix_file(tmp_path, sources)
    out = tmp_path / "run"
    args = ["--config", str(cfg), "--data", f"mix:{p}", "--out", str(out), "--batch-size", "2", "--quiet"]
    assert train.main([*args, "--threads", "1", "--no-eval", "--steps", "2"]) == 0
    meta = read_header(out / "last.safetensors")["meta"]
    assert [(s["name"], s["weight"]) for s in meta["data"]["sources"]] == [("a", 0.7), ("b", 0.3)]
    assert train.main([*args, "--threads", "1", "--no-eval", "--steps", "3", "--resume"]) == 0
    sources[1]["weight"] = 0.5
    _mix_file(tmp_path, sources)
    with pytest.raises(ConfigError, match="--data"):
        train.main([*args, "--threads", "1", "--no-eval", "--steps", "4", "--resume"])


def test_womd_is_refused_by_path_and_by_content(tmp_path, shared_data):
    womd = shared_data / "womd_sample"
    p = _mix_file(tmp_path, [{"spec": f"av2:{womd}", "weight": 1}])
    with pytest.raises(ConfigError, match="test set"):
        load_dataset(f"mix:{p}", data_preset("small"))
    hidden = tmp_path / "logs"
    hidden.mkdir()
    shutil.copy(womd / "motion_data_one_scenario.tfrecord", hidden / "a.tfrecord")
    p = _mix_file(tmp_path, [{"spec": f"av2:{hidden}", "weight": 1, "held_out": []}])
    with pytest.raises(ConfigError, match="test set"):
        load_dataset(f"mix:{p}", data_preset("small"))


def test_real_sources_hold_out_whole_logs(tmp_path, shared_data):
    p = _mix_file(
        tmp_path,
        [
            {"spec": f"dut:{shared_data / 'dut_vci'}", "weight": 0.5, "eval_fraction": 0.2},
            {"spec": f"eth_ucy10:{shared_data / 'eth_ucy'}", "weight": 0.5, "stride_s": 2.0, "eval_stride_s": 4.0},
            {"spec": f"av2:{shared_data / 'av2_sample' / 'motion_forecasting'}", "weight": 0},
        ],
    )
    data = load_dataset(f"mix:{p}", data_preset("small"), eval_fraction=0.1)
    dut, eth, av2 = data.identity["sources"]
    assert len(dut["held_out"]) == 4 and dut["train_logs"] + dut["logs_without_windows"] == 22  # 20% of 20 with windows
    assert eth["held_out"] == ["biwi_eth", "biwi_hotel", "crowds_zara01", "students001", "students003"]
    assert av2["train_scenes"] == 0 and av2["eval_scenes"] == 4  # evaluation only
    for k, src in enumerate(s for s in data.identity["sources"] if s["weight"] > 0):
        train_logs = {s.meta.extra["log_id"] for s in data.train.parts[k]}
        eval_logs = {s.meta.extra["log_id"] for s in data.eval_sources[src["name"]]}
        assert not train_logs & eval_logs and eval_logs == set(src["held_out"])
    # Held-out ETH/UCY windows every 4 s (t = 0 at steps 10, 50, 90, ...), training ones every 2 s.
    assert {(s.meta.extra["current_index"] - 10) % 40 for s in data.eval_sources["eth_ucy10"]} == {0}
    assert {(s.meta.extra["current_index"] - 10) % 40 for s in data.train.parts[1]} == {0, 20}
    assert dut["train_agents_t0"]["vehicle"] > 0 and eth["train_agents_t0"]["vehicle"] == 0
    assert all(s.meta.frame == "scene" for s in data.eval)
    # One-log source with a weight: it cannot be split by log, and says what to do.
    p = _mix_file(tmp_path, [{"spec": f"av2:{shared_data / 'av2_sample' / 'motion_forecasting'}", "weight": 1}])
    with pytest.raises(ConfigError, match="cannot be split by log"):
        load_dataset(f"mix:{p}", data_preset("small"))


def test_pseudo_ego_gives_every_logged_window_an_ego_and_is_recorded(tmp_path, shared_data):
    dut = {"spec": f"dut:{shared_data / 'dut_vci'}", "weight": 1, "eval_fraction": 0.2}
    plain = load_dataset(f"mix:{_mix_file(tmp_path, [dut])}", data_preset("small"))
    marked = load_dataset(f"mix:{_mix_file(tmp_path, [{**dut, 'pseudo_ego': True}], 'p.json')}", data_preset("small"))
    assert not any(s.meta.has_ego for s in plain.train.parts[0])
    assert all(s.meta.has_ego and s.agent_is_ego.sum() == 1 for s in marked.train.parts[0] + marked.eval)
    ego = [s.agent_type[s.ego_index] for s in marked.train.parts[0]]
    assert ego.count(0) > len(ego) / 2  # a vehicle wherever one is seen throughout (most DUT windows)
    assert "pseudo_ego" not in plain.identity["sources"][0] and marked.identity["sources"][0]["pseudo_ego"] is True
    assert [s.meta.scene_id for s in marked.train.parts[0]] == [s.meta.scene_id for s in plain.train.parts[0]]
