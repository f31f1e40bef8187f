"""make_predictor("stopnet", ...): a trained run behind the Predictor interface."""

from __future__ import annotations

import json

import numpy as np
import pytest
from tiny_stopnet import make_scene, tiny_config, write_sim_dir

from stopnet import train
from stopnet.errors import CheckpointError, SceneError
from stopnet.prediction import (
    BACKBONE,
    ENCODER,
    NETWORK_STAGES,
    OCCUPANCY_HEAD,
    POSTPROCESS,
    RENDER,
    TOTAL,
    TRAJECTORY_HEAD,
    make_predictor,
)

PREDICTOR_KEYS = {*NETWORK_STAGES, RENDER, POSTPROCESS, TOTAL}  # what a network predictor may time


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("pred")
    data = write_sim_dir(root / "data", 10)
    out = {}
    for variant in ("TO", "T"):
        cfg = root / f"cfg{variant}.json"
        cfg.write_text(json.dumps(tiny_config(variant=variant).to_dict()))
        run = root / variant
        args = ["--config", str(cfg), "--variant", variant, "--data", f"sim:{data}", "--out", str(run)]
        train.main([*args, "--steps", "2", "--batch-size", "2", "--quiet", "--no-eval", "--threads", "1"])
        out[variant] = run
    return out


def test_predict_to_model(runs):
    pred = make_predictor("stopnet", model=str(runs["TO"]), k=3)
    cfg = pred.data_config
    s = make_scene(7, num_agents=5)
    p = pred.predict(s).validate(s, (2, cfg.future_steps, cfg.occupancy_size, cfg.occupancy_size), name="stopnet")
    assert p.trajectories.shape == (5, 3, cfg.future_steps, 2)
    assert np.all(np.diff(p.probabilities, axis=1) <= 1e-7)  # sorted, most likely first
    assert set(p.timing) == {ENCODER, BACKBONE, OCCUPANCY_HEAD, TRAJECTORY_HEAD, POSTPROCESS, TOTAL}
    assert p.timing[TOTAL] >= sum(v for k, v in p.timing.items() if k != TOTAL)  # disjoint stages


def test_timing_keys_are_prediction_keys(runs):
    s = make_scene(7, num_agents=5)
    for variant, options in (("TO", {}), ("TO", {"trajectory_classes": ("pedestrian",)}), ("T", {})):
        timing = make_predictor("stopnet", model=str(runs[variant]), **options).predict(s).timing
        assert set(timing) <= PREDICTOR_KEYS, (variant, options, timing)
        assert (RENDER in timing) == bool(options or variant == "T")


def test_fast_predictor_runs_the_fast_network(runs):
    from stopnet.fast import InferenceStopNet

    ref = make_predictor("stopnet", model=str(runs["TO"]), fast=False)
    fast = make_predictor("stopnet", model=str(runs["TO"]))  # the default
    assert ref.network is ref.model and isinstance(fast.network, InferenceStopNet)
    assert ref.path == "reference" and fast.path in ("fast-fp32", "fast-bf16")
    s = make_scene(7, num_agents=5)
    a, b = ref.predict(s), fast.predict(s).validate(s, name="stopnet")
    np.testing.assert_allclose(b.occupancy, a.occupancy, atol=0.05)


def test_trajectory_only_model_renders_occupancy(runs):
    pred = make_predictor("stopnet", model=str(runs["T"] / "model.safetensors"))
    s = make_scene(8)
    p = pred.predict(s).validate(s, name="stopnet")
    assert p.occupancy.shape[1] == s.future_steps and p.occupancy.max() > 0


def test_clear_errors(runs):
    with pytest.raises(CheckpointError, match="retrain it with: .*stopnet.train"):
        make_predictor("stopnet", model="no-such-bundled-model")
    pred = make_predictor("stopnet", model=str(runs["TO"]))
    s = make_scene(9)
    with pytest.raises(SceneError, match="frame"):
        pred.predict(s.replace(meta=s.meta.__class__(**{**s.meta.__dict__, "frame": "world"})))
    other = make_scene(9, cfg=tiny_config().data.__class__(history_steps=5, future_times=(1.0, 2.0, 3.0)))
    with pytest.raises(SceneError, match="needs H=3"):
        pred.predict(other)


def test_trajectory_classes_render_the_trajectory_head_into_those_grids(runs):
    plain = make_predictor("stopnet", model=str(runs["TO"]))
    hybrid = make_predictor("stopnet", model=str(runs["TO"]), trajectory_classes=("pedestrian",))
    s = make_scene(11, num_agents=12)
    assert (s.agent_type == 1).any()  # pedestrians to render
    a, b = plain.predict(s), hybrid.predict(s).validate(s, name="stopnet")
    np.testing.assert_array_equal(b.occupancy[0], a.occupancy[0])  # vehicles: the occupancy head alone
    assert (b.occupancy[1] >= a.occupancy[1]).all() and b.occupancy[1].max() > a.occupancy[1].max()
    assert "render" in b.timing
    with pytest.raises(CheckpointError, match="neither occupancy classes"):
        make_predictor("stopnet", model=str(runs["TO"]), trajectory_classes=("bicycle",))


def test_trajectory_classes_take_agent_types(runs):
    """An agent type inside a class (cyclists, in the vehicle class) renders only those agents into that grid."""
    plain = make_predictor("stopnet", model=str(runs["TO"]))
    cyclists = make_predictor("stopnet", model=str(runs["TO"]), trajectory_classes=("cyclist",))
    s = make_scene(11, num_agents=12)
    s = s.replace(agent_type=np.where(np.arange(s.num_agents) % 3 == 0, 2, s.agent_type).astype(s.agent_type.dtype))
    a, b = plain.predict(s), cyclists.predict(s).validate(s, name="stopnet")
    np.testing.assert_array_equal(b.occupancy[1], a.occupancy[1])  # pedestrians: the occupancy head alone
    assert (b.occupancy[0] >= a.occupancy[0]).all() and b.occupancy[0].max() > a.occupancy[0].max()
    none = s.replace(agent_type=np.where(s.agent_type == 2, 0, s.agent_type).astype(s.agent_type.dtype))
    np.testing.assert_array_equal(cyclists.predict(none).occupancy, plain.predict(none).occupancy)


def test_warm_up_runs_the_speed_check_once(runs):
    from stopnet.fast import InferenceStopNet

    pred = make_predictor("stopnet", model=str(runs["TO"]))
    s = make_scene(7, num_agents=5)
    pred.warm_up(s)
    assert len(pred.network._speed) == InferenceStopNet.SPEED_CHECK_CALLS or pred.network.fell_back
    calls = pred.network._calls
    pred.warm_up(s)  # already warm: nothing runs
    assert pred.network._calls == calls
    make_predictor("stopnet", model=str(runs["TO"]), fast=False).warm_up(s)  # the reference warms up too


@pytest.mark.parametrize(
    ("variant", "options"), [("TO", {"k": 3}), ("TO", {"trajectory_classes": ("pedestrian",)}), ("T", {})]
)
def test_predict_batch_equals_predict_scene_by_scene(runs, variant, options):
    """One forward of B = 3 scenes of different sizes gives each scene's own prediction (fast path's tolerances)."""
    from stopnet.fast import OCCUPANCY_TOLERANCE, PROBABILITY_TOLERANCE, TRAJECTORY_TOLERANCE_M
    from stopnet.prediction import predict_batch

    pred = make_predictor("stopnet", model=str(runs[variant]), **options)
    scenes = [make_scene(21, num_agents=4), make_scene(22, num_agents=11), make_scene(23, num_agents=7)]
    pred.warm_up(scenes[0])
    batched = predict_batch(pred, scenes)
    assert len(batched) == 3 and pred.predict_batch([]) == []
    for scene, b in zip(scenes, batched):
        one = pred.predict(scene)
        b.validate(scene, name="stopnet")
        assert b.trajectories.shape == one.trajectories.shape == (scene.num_agents, *one.trajectories.shape[1:])
        np.testing.assert_allclose(b.occupancy, one.occupancy, atol=OCCUPANCY_TOLERANCE)
        np.testing.assert_allclose(b.trajectories, one.trajectories, atol=TRAJECTORY_TOLERANCE_M)
        np.testing.assert_allclose(b.probabilities, one.probabilities, atol=PROBABILITY_TOLERANCE)
        assert set(b.timing) == set(one.timing) and b.timing[TOTAL] > 0
    # A scene's prediction does not depend on the others in its batch (padding changes nothing).
    again = pred.predict_batch([scenes[2], scenes[0]])
    np.testing.assert_allclose(again[1].occupancy, batched[0].occupancy, atol=1e-5)
    np.testing.assert_allclose(again[0].trajectories, batched[2].trajectories, atol=1e-4)
