"""The training CLI: a run, resume-after-kill equality, export, data-parallel equality (slow)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tiny_stopnet import tiny_config, write_sim_dir

from stopnet import train
from stopnet.batch import collate_scenes
from stopnet.checkpoint import load_checkpoint, read_header
from stopnet.checkpoint import main as checkpoint_cli
from stopnet.errors import ConfigError, StopNetError
from stopnet.model.growth import grow_state
from stopnet.model.registry import build_model

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def setup(tmp_path):
    data = write_sim_dir(tmp_path / "data", 12)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(tiny_config().to_dict()))
    return data, cfg


def _args(data, cfg, out, *extra):
    return [
        "--config",
        str(cfg),
        "--data",
        f"sim:{data}",
        "--out",
        str(out),
        "--batch-size",
        "2",
        "--quiet",
        "--threads",
        "1",
        *extra,
    ]


def _assert_same_state(a: Path, b: Path):
    ca, cb = load_checkpoint(a), load_checkpoint(b)
    assert ca.train_state["step"] == cb.train_state["step"]
    assert ca.state_dict.keys() == cb.state_dict.keys()
    for k in ca.state_dict:
        torch.testing.assert_close(ca.state_dict[k], cb.state_dict[k], rtol=0, atol=0, msg=k)
    for pid, st in ca.optimizer_state["state"].items():
        for name, v in st.items():
            torch.testing.assert_close(
                torch.as_tensor(v), torch.as_tensor(cb.optimizer_state["state"][pid][name]), rtol=0, atol=0
            )


def test_resume_after_stop_matches_uninterrupted_run(setup, tmp_path):
    data, cfg = setup
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert train.main(_args(data, cfg, full, "--steps", "6", "--ckpt-every", "2", "--no-eval")) == 0
    # Stop after step 5 with the last checkpoint at step 4, as if killed between checkpoints.
    assert train.main(_args(data, cfg, cut, "--steps", "6", "--ckpt-every", "2", "--stop-after", "5")) == 0
    assert load_checkpoint(cut / "last.safetensors").train_state["step"] == 4
    assert train.main(_args(data, cfg, cut, "--steps", "6", "--ckpt-every", "2", "--resume", "--no-eval")) == 0
    _assert_same_state(full / "last.safetensors", cut / "last.safetensors")


def test_final_checkpoint_records_metrics_and_exports(setup, tmp_path):
    data, cfg = setup
    out = tmp_path / "run"
    assert train.main(_args(data, cfg, out, "--steps", "3", "--ckpt-every", "10")) == 0
    ckpt = load_checkpoint(out / "model.safetensors")
    assert ckpt.optimizer_state is None and ckpt.meta["steps"] == 3
    assert ckpt.meta["data"]["spec"] == f"sim:{data}" and ckpt.meta["data"]["eval_scenes"] >= 1
    m = ckpt.meta["metrics"]
    assert m["model"]["num_agents"] > 0 and "minADE" in m["constant_velocity"] and "occupancy_ce" in m
    dst = train.export(out / "model.safetensors", "unit", models_dir=tmp_path / "models")
    assert dst.is_file() and dst.with_suffix(".json").is_file()
    assert (tmp_path / "runs").exists() is False


def test_export_of_a_training_checkpoint_keeps_the_weights_and_drops_the_resume_state(setup, tmp_path, monkeypatch):
    data, cfg = setup
    out, models = tmp_path / "run", tmp_path / "models"
    assert train.main(_args(data, cfg, out, "--steps", "4", "--ckpt-every", "2", "--stop-after", "2")) == 0
    src = out / "last.safetensors"
    monkeypatch.setattr(train, "MODELS_DIR", models)
    assert checkpoint_cli(["export", str(src), "early"]) == 0  # python -m stopnet.checkpoint export
    dst = models / "early.safetensors"
    full, bundled = load_checkpoint(src), load_checkpoint(dst)
    assert bundled.optimizer_state is None and bundled.train_state is None
    assert bundled.meta["steps"] == 2 and bundled.meta["exported_from"] == {"path": str(src), "step": 2}
    assert bundled.state_dict.keys() == full.state_dict.keys()
    for k in full.state_dict:
        torch.testing.assert_close(bundled.state_dict[k], full.state_dict[k], rtol=0, atol=0, msg=k)
    assert dst.stat().st_size < src.stat().st_size / 2


def test_eval_every_keeps_the_best_heldout_model_across_a_resume(setup, tmp_path):
    data, cfg = setup
    full, cut = tmp_path / "full", tmp_path / "cut"
    common = ("--steps", "6", "--ckpt-every", "2", "--eval-every", "1")
    assert train.main(_args(data, cfg, full, *common)) == 0
    best = load_checkpoint(full / "best.safetensors")
    sel = best.meta["selection"]
    assert sel["by"] == "minADE" and 1 <= sel["step"] <= 6 and best.meta["steps"] == sel["step"]
    # The recorded score is the held-out minADE of exactly the stored weights, and no worse than the final model's.
    assert sel["score"] == best.meta["metrics"]["model"]["minADE"]
    assert sel["score"] <= load_checkpoint(full / "model.safetensors").meta["metrics"]["model"]["minADE"]
    # Killed after step 5 (last checkpoint at 4): the resumed run must end with the same best model.
    assert train.main(_args(data, cfg, cut, *common, "--stop-after", "5")) == 0
    assert train.main(_args(data, cfg, cut, *common, "--resume")) == 0
    again = load_checkpoint(cut / "best.safetensors")
    assert again.meta["selection"] == sel
    for k in best.state_dict:
        torch.testing.assert_close(again.state_dict[k], best.state_dict[k], rtol=0, atol=0, msg=k)


def test_eval_every_needs_a_heldout_split(setup, tmp_path):
    data, cfg = setup
    from stopnet.errors import ConfigError

    with pytest.raises(ConfigError, match="--eval-every needs a held-out split"):
        train.main(_args(data, cfg, tmp_path / "run", "--steps", "2", "--eval-every", "1", "--eval-fraction", "0"))


def test_resume_refuses_other_config(setup, tmp_path):
    data, cfg = setup
    out = tmp_path / "run"
    train.main(_args(data, cfg, out, "--steps", "2", "--ckpt-every", "1", "--no-eval"))
    from stopnet.errors import CheckpointError

    with pytest.raises(CheckpointError, match="different config"):
        train.main(_args(data, cfg, out, "--steps", "3", "--resume", "--variant", "T"))


def _no_export(src, dst, **kwargs):
    raise AssertionError(f"exported {src} to {dst}")


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--clip", "-0.1"),  # flipped the gradient: a 4,806 m minADE model, exit 0
        ("--clip", "0"),
        ("--lr", "nan"),
        ("--lr", "inf"),
        ("--lr", "-4e-4"),
        ("--lr", "0"),
        ("--steps", "0"),
        ("--steps", "-3"),
        ("--batch-size", "0"),
        ("--ckpt-every", "0"),  # ZeroDivisionError
        ("--grad-accum", "0"),  # ZeroDivisionError
        ("--eval-fraction", "1"),
        ("--eval-k", "0"),
        ("--eval-every", "-1"),
        ("--augment-scale", "0.5"),
        ("--seed", "-1"),
        ("--threads", "-2"),
        ("--export", "../crowd"),  # a path: could write anywhere
        ("--export", "/tmp/evil"),
        ("--export", ""),
    ],
)
def test_bad_training_arguments_are_refused_naming_the_option(setup, tmp_path, capsys, monkeypatch, flag, value):
    data, cfg = setup
    monkeypatch.setattr(train, "copy_checkpoint", _no_export)
    with pytest.raises(SystemExit) as e:
        train.main(_args(data, cfg, tmp_path / "run", "--steps", "1", "--no-eval", f"{flag}={value}"))
    assert e.value.code == 2
    assert f"argument {flag}: " in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def _step(path: Path) -> int:
    return load_checkpoint(path).train_state["step"]


def test_out_with_a_run_is_refused_without_resume_or_overwrite(setup, tmp_path):
    data, cfg = setup
    out = tmp_path / "run"
    assert train.main(_args(data, cfg, out, "--steps", "3", "--ckpt-every", "1", "--no-eval")) == 0
    before = (out / "model.safetensors").read_bytes()
    with pytest.raises(ConfigError, match=rf"--out {out} already holds a training run .*--resume.*--overwrite"):
        train.main(_args(data, cfg, out, "--steps", "2", "--no-eval"))
    assert _step(out / "last.safetensors") == 3 and (out / "model.safetensors").read_bytes() == before
    (out / "last.safetensors").unlink()  # --resume without last.safetensors would start over: refused too
    with pytest.raises(ConfigError, match="no last.safetensors to resume from"):
        train.main(_args(data, cfg, out, "--steps", "2", "--resume", "--no-eval"))
    assert (out / "model.safetensors").read_bytes() == before
    assert train.main(_args(data, cfg, out, "--steps", "2", "--ckpt-every", "1", "--no-eval", "--overwrite")) == 0
    assert _step(out / "last.safetensors") == 2 and load_checkpoint(out / "model.safetensors").meta["steps"] == 2
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="is a file"):
        train.main(_args(data, cfg, tmp_path / "file", "--steps", "1"))


def test_resume_refuses_other_run_options_and_records_what_was_used(setup, tmp_path):
    data, cfg = setup
    out = tmp_path / "run"
    first = _args(data, cfg, out, "--steps", "2", "--ckpt-every", "1", "--no-eval")
    assert train.main([*first, "--command", "first"]) == 0
    more = _args(data, cfg, out, "--steps", "3", "--ckpt-every", "1", "--no-eval", "--resume")
    with pytest.raises(
        ConfigError, match=r"--seed 0 \(checkpoint\) vs 3 \(given\); --lr 0\.0004 \(checkpoint\) vs 0\.001 \(given\)"
    ):
        train.main([*more, "--lr", "1e-3", "--seed", "3"])
    with pytest.raises(ConfigError, match=r"--batch-size 2 \(checkpoint\) vs 4"):
        train.main([*more, "--batch-size", "4"])
    with pytest.raises(ConfigError, match=r"--augment-rotation False \(checkpoint\) vs True"):
        train.main([*more, "--augment-rotation"])
    assert _step(out / "last.safetensors") == 2
    # --steps (continue longer), --ckpt-every, --threads and the like may change.
    assert train.main([*more, "--ckpt-every", "2", "--command", "second"]) == 0
    meta = load_checkpoint(out / "last.safetensors").meta
    assert _step(out / "last.safetensors") == 3 and meta["steps"] == 3
    assert meta["lr"] == 4e-4 and meta["seed"] == 0 and meta["command"] == "first"
    assert meta["resumes"] == [{"command": "second", "step": 2}]


def test_export_needs_a_plain_name_and_overwrite_for_an_existing_model(setup, tmp_path, monkeypatch):
    data, cfg = setup
    out = tmp_path / "run"
    models = tmp_path / "models"
    models.mkdir()
    (models / "crowd.safetensors").write_bytes(b"a bundled model")
    monkeypatch.setattr(train, "MODELS_DIR", models)
    with monkeypatch.context() as m:
        m.setattr(train, "copy_checkpoint", _no_export)
        # An existing model is refused before any training, nothing written.
        with pytest.raises(
            ConfigError, match=r"--export crowd: the model .*crowd\.safetensors already exists.*--overwrite"
        ):
            train.main(_args(data, cfg, out, "--steps", "1", "--no-eval", "--export", "crowd"))
    assert not out.exists() and (models / "crowd.safetensors").read_bytes() == b"a bundled model"
    assert train.main(_args(data, cfg, out, "--steps", "1", "--no-eval")) == 0
    src = out / "model.safetensors"
    for name in ("../escape", "/abs/path", "a/b", "x.y"):
        with pytest.raises(ConfigError, match="plain name"):
            train.export(src, name, models_dir=models)
    dst = train.export(src, "mine", models_dir=models)
    assert dst == models / "mine.safetensors" and not (tmp_path / "escape.safetensors").exists()
    with pytest.raises(ConfigError, match="already exists"):
        train.export(src, "mine", models_dir=models)
    assert train.export(src, "mine", models_dir=models, overwrite=True) == dst


@pytest.mark.slow
def test_sigkill_then_resume_matches_uninterrupted_run(setup, tmp_path):
    data, cfg = setup
    full, cut = tmp_path / "full", tmp_path / "cut"
    steps = ["--steps", "90", "--ckpt-every", "3", "--no-eval"]
    train.main(_args(data, cfg, full, *steps))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "stopnet.train", *_args(data, cfg, cut, *steps)], env=env, cwd=REPO)
    deadline = time.time() + 120
    while not (cut / "last.json").exists() and time.time() < deadline:
        time.sleep(0.05)
    # Kill as soon as the first checkpoint exists (on a loaded machine a fixed extra wait let the
    # run finish before the signal landed).
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = load_checkpoint(cut / "last.safetensors").train_state["step"]
    assert 0 < killed_at < 90
    assert train.main(_args(data, cfg, cut, *steps, "--resume")) == 0
    _assert_same_state(full / "last.safetensors", cut / "last.safetensors")


@pytest.mark.slow
def test_ddp_two_processes_match_one_process_with_accumulation(setup, tmp_path):
    data, cfg = setup
    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    if torchrun is None:
        pytest.skip("torchrun not installed")
    one, two = tmp_path / "one", tmp_path / "two"
    common = ["--steps", "4", "--ckpt-every", "4", "--no-eval"]
    train.main(_args(data, cfg, one, *common, "--grad-accum", "2"))
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [torchrun, "--standalone", "--nproc_per_node", "2", "-m", "stopnet.train", *_args(data, cfg, two, *common)]
    subprocess.run(cmd, env=env, cwd=REPO, check=True, timeout=300)
    a, b = load_checkpoint(one / "last.safetensors"), load_checkpoint(two / "last.safetensors")
    assert b.meta["world_size"] == 2
    for k, v in a.state_dict.items():
        if "running" in k or "num_batches" in k:
            continue  # BatchNorm running statistics: rank 0's micro-batch only under DDP
        torch.testing.assert_close(v, b.state_dict[k], rtol=1e-4, atol=1e-5, msg=k)


def test_learning_rate_warms_up_then_follows_the_cosine_to_its_floor():
    lr = [train.learning_rate(s, 1e-3, "cosine", 100, 10) for s in range(100)]
    assert lr[0] == pytest.approx(1e-4) and lr[9] == pytest.approx(1e-3)  # linear warm-up over 10 steps
    assert lr[10] == pytest.approx(1e-3) and all(a >= b for a, b in zip(lr[10:], lr[11:]))  # then decreasing
    assert lr[-1] == pytest.approx(1e-3 * train.COSINE_FLOOR, rel=0.01)
    assert train.learning_rate(500, 1e-3, "cosine", 100, 10) == pytest.approx(1e-3 * train.COSINE_FLOOR)
    assert {train.learning_rate(s, 1e-3, "constant", 100, 0) for s in range(100)} == {1e-3}


def test_precision_bf16_is_refused_where_the_cpu_emulates_it(monkeypatch):
    import stopnet.fast.hardware as hw

    monkeypatch.setattr(hw, "bf16_is_fast", lambda: False)
    assert train.training_dtype("auto") is None and train.training_dtype("fp32") is None
    with pytest.raises(ConfigError, match="--precision bf16: this CPU .* no fast native bf16"):
        train.training_dtype("bf16")
    monkeypatch.setattr(hw, "bf16_is_fast", lambda: True)
    assert train.training_dtype("auto") is torch.bfloat16 and train.training_dtype("bf16") is torch.bfloat16
    assert train.training_dtype("fp32") is None


def test_cosine_run_resumes_exactly_and_records_its_schedule(setup, tmp_path):
    data, cfg = setup
    sched = ["--steps", "6", "--ckpt-every", "2", "--lr-schedule", "cosine", "--warmup-steps", "2"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert train.main(_args(data, cfg, full, *sched, "--no-eval")) == 0
    assert train.main(_args(data, cfg, cut, *sched, "--stop-after", "3")) == 0
    assert train.main(_args(data, cfg, cut, *sched, "--resume", "--no-eval")) == 0
    _assert_same_state(full / "last.safetensors", cut / "last.safetensors")
    meta = read_header(full / "last.safetensors")["meta"]
    assert meta["lr_schedule"] == {"name": "cosine", "warmup_steps": 2, "total_steps": 6}
    assert meta["precision"] in ("fp32", "bf16")
    # The cosine's length defines the run: resuming it on another schedule length is refused ...
    other = ["--steps", "8", "--ckpt-every", "2", "--lr-schedule", "cosine", "--warmup-steps", "2"]
    with pytest.raises(ConfigError, match="--lr-schedule"):
        train.train(train.build_parser().parse_args(_args(data, cfg, cut, *other, "--resume", "--command", "x")))
    # ... while a run stopped early (--steps 4 of a 6-step schedule) continues on the same one.
    early = tmp_path / "early"
    assert train.main(_args(data, cfg, early, *sched[2:], "--steps", "4", "--schedule-steps", "6", "--no-eval")) == 0
    more = [*sched[2:], "--steps", "6", "--schedule-steps", "6", "--resume", "--no-eval"]
    assert train.main(_args(data, cfg, early, *more)) == 0
    _assert_same_state(full / "last.safetensors", early / "last.safetensors")


def test_resume_check_compares_only_the_data_fields_both_versions_record(tmp_path):
    old = {"seed": 0, "data": {"train_scenes": 10, "manifest_sha256_16": "aa", "config": {"seed": 1}}}
    new = {"seed": 0, "data": {"train_scenes": 10, "generator_sha256_16": "bb", "config": {"seed": 1}}}
    train._check_resume_options(tmp_path / "last.safetensors", old, new)  # an older run still resumes
    changed = {"seed": 0, "data": {"train_scenes": 11, "generator_sha256_16": "bb", "config": {"seed": 1}}}
    with pytest.raises(ConfigError, match="--data"):
        train._check_resume_options(tmp_path / "last.safetensors", old, changed)


def test_init_from_starts_a_new_run_from_the_checkpoints_weights(setup, tmp_path):
    data, cfg = setup
    base = tmp_path / "base"
    assert train.main(_args(data, cfg, base, "--steps", "3", "--no-eval")) == 0
    src = load_checkpoint(base / "last.safetensors")
    tuned = tmp_path / "tuned"
    # --lr so small that one step leaves the weights within float noise of the start.
    args = _args(data, cfg, tuned, "--steps", "1", "--no-eval", "--lr", "1e-12", "--seed", "5")
    assert train.main([*args, "--init-from", str(base / "last.safetensors")]) == 0
    out = load_checkpoint(tuned / "last.safetensors")
    assert out.train_state["step"] == 1  # a new run: its own step count and optimizer
    torch.testing.assert_close(out.anchors, src.anchors, rtol=0, atol=0)
    for k, v in src.state_dict.items():
        if v.is_floating_point() and "running" not in k:
            torch.testing.assert_close(out.state_dict[k], v, rtol=0, atol=1e-6, msg=k)
    init = out.meta["init_from"]
    assert init["steps"] == 3 and len(init["sha256"]) == 64 and init["path"].endswith("last.safetensors")
    fresh = tmp_path / "fresh"
    assert train.main(_args(data, cfg, fresh, "--steps", "1", "--no-eval", "--lr", "1e-12", "--seed", "5")) == 0
    far = load_checkpoint(fresh / "last.safetensors").state_dict
    assert any(not torch.equal(far[k], v) for k, v in src.state_dict.items() if v.is_floating_point())
    # The resume of a fine-tuning run keeps its record; a missing or mismatched checkpoint is refused.
    assert train.main([*args, "--init-from", str(base / "last.safetensors"), "--steps", "2", "--resume"]) == 0
    assert read_header(tuned / "last.safetensors")["meta"]["init_from"] == init
    with pytest.raises(ConfigError, match="--init-from .*no such checkpoint"):
        train.main([*_args(data, cfg, tmp_path / "x", "--steps", "1"), "--init-from", str(tmp_path / "none")])
    other = json.loads(cfg.read_text())
    other["traj_hidden"] = other["traj_hidden"] + 8
    cfg2 = tmp_path / "cfg2.json"
    cfg2.write_text(json.dumps(other))
    with pytest.raises(StopNetError, match="different config"):
        train.main([*_args(data, cfg2, tmp_path / "y", "--steps", "1"), "--init-from", str(base / "last.safetensors")])


def test_init_from_a_patch_only_decoder_widens_it_with_the_history_embedding(setup, tmp_path, scene_maker):
    """--init-from a checkpoint without the history embedding into its config with it: the FC gets zero
    columns, so the new run starts as the same function; any other config change stays refused."""
    data, cfg = setup
    base = tmp_path / "base"
    assert train.main(_args(data, cfg, base, "--steps", "2", "--no-eval")) == 0
    src = load_checkpoint(base / "last.safetensors")
    assert not src.config.agent_history_in_head
    wide = tmp_path / "wide.json"
    wide.write_text(json.dumps(src.config.replace(agent_history_in_head=True).to_dict()))
    model = build_model("stopnet", src.config.replace(agent_history_in_head=True), src.anchors)
    model.load_state_dict(grow_state(src.state_dict, src.config, model))
    narrow = build_model("stopnet", src.config, src.anchors)
    narrow.load_state_dict(src.state_dict)
    batch = collate_scenes([scene_maker(6, src.config.data, seed=1)])
    with torch.no_grad():
        a, b = model.eval()(batch), narrow.eval()(batch)
    torch.testing.assert_close(a.trajectories, b.trajectories, rtol=0, atol=1e-6)
    args = _args(data, wide, tmp_path / "tuned", "--steps", "1", "--no-eval", "--lr", "1e-12")
    assert train.main([*args, "--init-from", str(base / "last.safetensors")]) == 0
    out = load_checkpoint(tmp_path / "tuned" / "last.safetensors")
    assert out.config.agent_history_in_head and "patch_encoder.history.net.0.weight" in out.state_dict
    wider = tmp_path / "wider.json"  # the embedding and another change: not a growth
    wider.write_text(json.dumps(src.config.replace(agent_history_in_head=True, traj_hidden=12).to_dict()))
    with pytest.raises(StopNetError, match="different config"):
        train.main([*_args(data, wider, tmp_path / "z", "--steps", "1"), "--init-from", str(base / "last.safetensors")])


def test_time_budget_stops_the_run_and_a_resume_spends_the_rest(setup, tmp_path):
    data, cfg = setup
    out = tmp_path / "budget"
    assert train.main(_args(data, cfg, out, "--steps", "100000", "--time-budget", "0.5", "--no-eval")) == 0
    first = read_header(out / "model.safetensors")["meta"]
    assert 1 <= first["steps"] < 100000 and first["train_seconds_total"] >= 0.5
    assert load_checkpoint(out / "last.safetensors").train_state["step"] == first["steps"]  # resumable there
    args = _args(data, cfg, out, "--steps", "100000", "--time-budget", "1.0", "--resume", "--no-eval")
    assert train.main(args) == 0
    second = read_header(out / "model.safetensors")["meta"]
    assert second["steps"] > first["steps"] and second["train_seconds_total"] >= 1.0
    assert second["train_seconds_total"] - first["train_seconds_total"] < 1.0  # counted from the stored total
