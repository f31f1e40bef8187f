"""eval.open_loop on hand-built scenes and tiny data folders with known numbers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval.open_loop import evaluate, evaluation_mask, main
from stopnet.config import data_preset
from stopnet.prediction import make_predictor
from stopnet.scene_io import save_scenes
from stopnet.types import AgentType

SMALL = data_preset("small")


def _scene(scene_factory, shift_m: float):
    """Ego + 2 vehicles + 1 pedestrian at constant velocity; the pedestrian's future shifted by shift_m in y."""
    scene = scene_factory(
        positions=[[0.0, 0.0], [10.0, 4.0], [-12.0, -4.0], [5.0, -8.0]],
        velocities=[[5.0, 0.0], [3.0, 0.0], [0.0, 2.0], [1.0, 0.0]],
        headings=[0.0, 0.0, np.pi / 2, 0.0],
        types=[AgentType.VEHICLE, AgentType.VEHICLE, AgentType.VEHICLE, AgentType.PEDESTRIAN],
        history_steps=SMALL.history_steps,
        future_times=SMALL.future_times,
    )
    fut = scene.agent_future.copy()
    fut[3, :, 1] += shift_m
    return scene.replace(agent_future=fut)


def test_evaluation_mask_excludes_the_ego_and_agents_without_future(scene_factory):
    scene = _scene(scene_factory, 0.0)
    fv = scene.agent_future_valid.copy()
    fv[2] = False
    assert evaluation_mask(scene.replace(agent_future_valid=fv), SMALL).tolist() == [False, True, False, True]


def test_evaluate_known_numbers(scene_factory):
    scenes = [_scene(scene_factory, 1.5), _scene(scene_factory, 0.0)]
    cv = make_predictor("constant_velocity", data_config=SMALL)
    r = evaluate(scenes, cv, SMALL, k=6, progress=False)
    # 6 agents scored (3 per scene, ego excluded); only one is off, by 1.5 m at every step.
    assert r["num_agents"] == 6 and r["num_scenes"] == 2
    assert r["minADE"] == pytest.approx(1.5 / 6) and r["minFDE"] == pytest.approx(1.5 / 6)
    assert r["MR@1m"] == pytest.approx(1 / 6) and r["MR@2m"] == 0.0
    veh = r["occupancy"]["vehicle"]
    # Vehicles move exactly at constant velocity: the rendered boxes are the ground truth.
    assert veh["overall"]["AUC"] == pytest.approx(1.0) and veh["overall"]["SoftIoU"] == pytest.approx(1.0, abs=1e-6)
    assert veh["3s"]["time_s"] == 3.0 and veh["6s"]["valid_steps"] == 2
    ped = r["occupancy"]["pedestrian"]
    assert ped["overall"]["SoftIoU"] < 1.0  # the shifted scene
    oracle = evaluate(scenes, make_predictor("oracle", data_config=SMALL), SMALL, k=6, progress=False)
    assert oracle["minADE"] == 0.0 and oracle["occupancy"]["pedestrian"]["overall"]["SoftIoU"] == 1.0


def test_main_on_sim_shards_writes_json(scene_factory, tmp_path, capsys):
    save_scenes(tmp_path / "shards" / "shard-00000.npz", [_scene(scene_factory, 1.5), _scene(scene_factory, 0.0)])
    out = tmp_path / "res" / "cv.json"
    rc = main(["--dataset", "sim", "--data-dir", str(tmp_path / "shards"), "--json", str(out), "--quiet"])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["minADE"] == pytest.approx(0.25) and r["k"] == 6 and r["predictor"] == "constant_velocity"
    assert {"minFDE", "MR@1m", "MR@2m", "num_agents", "dataset", "scene", "split", "model", "occupancy"} <= set(r)
    assert "minADE" in capsys.readouterr().out
    assert r["trajectory_classes"] == []  # the occupancy head alone unless asked


def test_main_reports_bad_input_with_exit_code(tmp_path):
    assert main(["--dataset", "sim", "--data-dir", str(tmp_path), "--quiet"]) == 2  # no shards
    # Trajectory-mode rendering is a learned model's option; constant velocity has none.
    assert main(["--dataset", "sim", "--trajectory-classes", "pedestrian", "--scenes", "1", "--quiet"]) == 2
    assert main(["--dataset", "eth_ucy", "--predictor", "no_such_predictor", "--data-dir", str(tmp_path)]) == 2


def _write_eth_ucy_folder(root):
    """One 20-frame window, 2 pedestrians at 1 m/s: one keeps going, the other stops at the last observation."""
    rows = []
    for i in range(20):
        rows.append((10 * i, 1.0, 0.4 * i, 0.0))
        rows.append((10 * i, 2.0, 5.0, 0.4 * min(i, 7)))
    folder = root / "toy" / "test"
    folder.mkdir(parents=True)
    (folder / "toy.txt").write_text("".join(f"{f:.1f}\t{p:.1f}\t{x:.4f}\t{y:.4f}\n" for f, p, x, y in rows))
    return root


def test_main_on_a_tiny_eth_ucy_folder(tmp_path):
    pytest.importorskip("stopnet.data.eth_ucy")
    root = _write_eth_ucy_folder(tmp_path / "eth_ucy")
    out = tmp_path / "toy.json"
    rc = main(["--dataset", "eth_ucy", "--data-dir", str(root), "--scene", "toy", "--json", str(out), "--quiet"])
    assert rc == 0
    r = json.loads(out.read_text())
    # Pedestrian 1 is exact; pedestrian 2's CV error at step j is 0.4 (j + 1) m: ADE 2.6, FDE 4.8.
    assert r["num_agents"] == 2 and r["num_scenes"] == 1 and r["k"] == 20
    assert r["minADE"] == pytest.approx(1.3, abs=1e-5) and r["minFDE"] == pytest.approx(2.4, abs=1e-5)
    assert r["MR@1m"] == 0.5 and r["MR@2m"] == 0.5
    assert "occupancy" not in r  # no ego: trajectories only
    assert (r["dataset"], r["scene"], r["split"], r["predictor"], r["model"]) == (
        "eth_ucy",
        "toy",
        "test",
        "constant_velocity",
        None,
    )


def test_main_writes_plots(scene_factory, tmp_path):
    save_scenes(tmp_path / "shards" / "shard-00000.npz", [_scene(scene_factory, 1.5)])
    rc = main(
        ["--dataset", "sim", "--data-dir", str(tmp_path / "shards"), "--plot-dir", str(tmp_path / "png"), "--quiet"]
    )
    assert rc == 0
    pngs = list((tmp_path / "png").glob("*.png"))
    assert len(pngs) == 1 and pngs[0].read_bytes()[:4] == b"\x89PNG"


def test_build_predictor_uses_a_model_backed_predictors_own_config():
    import argparse

    from eval.open_loop import build_predictor
    from stopnet.config import DataConfig
    from stopnet.errors import ConfigError
    from stopnet.prediction import PREDICTORS, register_predictor

    own = DataConfig(fov_m=30.0, num_pillars=10, occupancy_size=30)
    seen = {}

    class FakeModel:
        name = "fake_model"
        data_config = own

        def predict(self, scene):
            raise NotImplementedError

    def factory(model: str = "default", data_config=None):
        seen.update(model=model, data_config=data_config)
        return FakeModel()

    register_predictor("fake_model_for_test")(factory)
    try:

        def ns(**kw):
            base = dict(dataset="sim", predictor="fake_model_for_test", model=None, config=None, trajectory_classes=())
            return argparse.Namespace(**{**base, **kw})

        _, config = build_predictor(ns(model="ckpt"))
        assert config == own and seen == {"model": "ckpt", "data_config": None}
        with pytest.raises(ConfigError, match="differs"):
            build_predictor(ns(config="small"))
        assert seen["data_config"] == SMALL  # an explicit --config is handed to the factory
        _, config = build_predictor(ns(predictor="constant_velocity", config="eth_ucy"))
        assert config == data_preset("eth_ucy")
    finally:
        PREDICTORS.pop("fake_model_for_test")


def test_main_on_generated_sim_scenes(tmp_path):
    pytest.importorskip("envs.sim_dataset")
    out = tmp_path / "sim.json"
    argv = ["--dataset", "sim", "--scenes", "1", "--agents", "20", "--seed", "3", "--predictor", "oracle"]
    assert main([*argv, "--json", str(out), "--quiet"]) == 0
    r = json.loads(out.read_text())
    assert r["num_scenes"] == 1 and r["dataset"] == "sim" and set(r["occupancy"]) == {"vehicle", "pedestrian"}
    # The oracle reproduces the generator's own future exactly.
    assert r["num_agents"] > 0 and r["minADE"] == 0.0 and r["minFDE"] == 0.0
    for m in r["occupancy"].values():
        assert m["overall"]["valid_steps"] == 0 or m["overall"]["SoftIoU"] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("flags", "match"),
    [
        (["--limit", "-1"], "--limit must be >= 1, got -1 (omit it to evaluate every scene)"),
        (["--limit", "0"], "--limit must be >= 1, got 0"),
        (["--k", "0"], "--k must be >= 1"),
        (["--plot-scenes", "-2"], "--plot-scenes must be >= 0"),
    ],
)
def test_counts_out_of_range_are_errors_naming_the_option(scene_factory, tmp_path, caplog, flags, match):
    save_scenes(tmp_path / "shards" / "shard-00000.npz", [_scene(scene_factory, 1.5), _scene(scene_factory, 0.0)])
    out = tmp_path / "r.json"
    assert (
        main(["--dataset", "sim", "--data-dir", str(tmp_path / "shards"), "--json", str(out), "--quiet", *flags]) == 2
    )
    assert match in caplog.text and not out.exists()  # -1 used to drop the last scene silently
    assert main(["--dataset", "sim", "--data-dir", str(tmp_path / "shards"), "--json", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["num_scenes"] == 2


def test_output_options_that_cannot_be_written_are_errors(scene_factory, tmp_path, caplog):
    save_scenes(tmp_path / "shards" / "shard-00000.npz", [_scene(scene_factory, 1.5)])
    base = ["--dataset", "sim", "--data-dir", str(tmp_path / "shards"), "--quiet"]
    a_file = tmp_path / "f"
    a_file.write_text("mine")
    for flags, match in [
        (["--json", str(tmp_path)], "is a folder"),
        (["--json", "/proc/r.json"], "cannot create files in /proc"),
        (["--plot-dir", str(a_file)], "exists and is not a folder"),
    ]:
        caplog.clear()
        assert main(base + flags) == 2
        assert f"{flags[0]} " in caplog.text and match in caplog.text
    assert a_file.read_text() == "mine"


def test_a_dataset_flag_that_does_not_match_the_files_is_refused(shared_data, caplog):
    av2 = shared_data / "av2_sample"
    assert main(["--dataset", "womd", "--data-dir", str(av2), "--quiet"]) == 2
    assert "--dataset womd, but --data-dir" in caplog.text and "(av2)" in caplog.text
    caplog.clear()
    womd = shared_data / "womd_sample" / "womd_scenario_input.tfrecord"
    assert main(["--dataset", "av2", "--data-dir", str(womd), "--quiet"]) == 2
    assert "(womd)" in caplog.text
