"""Constant-velocity and oracle predictors on hand-built scenes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stopnet.config import DataConfig, data_preset
from stopnet.errors import PredictionError, SceneError
from stopnet.metrics import trajectory_metrics
from stopnet.occupancy import future_occupancy
from stopnet.prediction import Prediction, make_predictor
from stopnet.predictors.constant_velocity import constant_velocity_positions
from stopnet.scene import LENGTH

CFG = DataConfig(fov_m=40.0, num_pillars=10, occupancy_size=40, future_times=(1.0, 2.0))


def test_constant_velocity_is_exact_on_a_constant_velocity_scene(crossing_scene):
    scene = crossing_scene(CFG.future_times)
    pred = make_predictor("constant_velocity", data_config=CFG).predict(scene)
    pred.validate(scene, occupancy_shape=(2, 2, 40, 40))
    m = trajectory_metrics(pred.trajectories, pred.probabilities, scene.agent_future[..., :2], scene.agent_future_valid)
    assert m["minADE"] == pytest.approx(0.0, abs=1e-6) and m["minFDE"] == pytest.approx(0.0, abs=1e-6)
    assert pred.trajectories.shape == (3, 1, 2, 2) and (pred.probabilities == 1).all()
    # Standard deviation 0.5 m/s x horizon.
    np.testing.assert_allclose(pred.stddevs[0, 0, :, 0], [0.5, 1.0])
    assert {"trajectories", "occupancy", "total"} <= set(pred.timing)


def test_constant_velocity_occupancy_is_the_rendered_future_boxes(crossing_scene):
    scene = crossing_scene(CFG.future_times)
    pred = make_predictor("constant_velocity", data_config=CFG).predict(scene)
    gt = future_occupancy(scene, CFG)
    # Same boxes (headings here are along the motion) -> the same cells, probability ~1.
    np.testing.assert_array_equal(pred.occupancy > 0.5, gt)
    assert gt.sum() > 0


def test_constant_velocity_uses_the_last_valid_observation(scene_factory):
    scene = scene_factory(positions=[[0.0, 0.0], [10.0, 0.0]], velocities=[[0.0, 0.0], [3.0, 0.0]], history_steps=3)
    valid = scene.agent_history_valid.copy()
    valid[1, -1] = False  # agent 1 last seen at t = -0.1 s, at x = 9.7
    scene = scene.replace(agent_history_valid=valid)
    xy = constant_velocity_positions(scene)
    np.testing.assert_allclose(xy[1, :, 0], [9.7 + 3.0 * 1.1, 9.7 + 3.0 * 2.1], rtol=1e-6)


def test_oracle_reproduces_the_future_and_falls_back_to_constant_velocity(crossing_scene):
    scene = crossing_scene(CFG.future_times)
    fut = scene.agent_future.copy()
    fut[1, :, :2] += [[0.0, 1.0], [2.0, 2.0]]  # not constant velocity any more
    fvalid = scene.agent_future_valid.copy()
    fvalid[2, 1] = False
    scene = scene.replace(agent_future=fut, agent_future_valid=fvalid)
    oracle = make_predictor("oracle", data_config=CFG)
    pred = oracle.predict(scene).validate(scene, occupancy_shape=(2, 2, 40, 40))
    m = trajectory_metrics(pred.trajectories, pred.probabilities, scene.agent_future[..., :2], scene.agent_future_valid)
    assert m["minADE"] == 0.0 and m["minFDE"] == 0.0
    np.testing.assert_allclose(pred.trajectories[2, 0, 1], constant_velocity_positions(scene)[2, 1])
    np.testing.assert_array_equal(pred.occupancy, future_occupancy(scene, CFG).astype(np.float32))
    assert pred.occupancy.dtype == np.float32


def test_predictors_accept_preset_names_and_refuse_world_frames(crossing_scene):
    scene = crossing_scene(CFG.future_times)
    p = make_predictor("constant_velocity", data_config="eth_ucy")
    assert p.data_config == data_preset("eth_ucy")
    world = scene.replace(meta=dataclasses.replace(scene.meta, frame="world"))
    with pytest.raises(SceneError, match="to_scene_frame"):
        p.predict(world)


def test_prediction_validation_catches_nan(crossing_scene):
    scene = crossing_scene(CFG.future_times)
    pred = make_predictor("constant_velocity", data_config=CFG).predict(scene)
    bad = pred.trajectories.copy()
    bad[0, 0, 1, 0] = np.nan
    broken = Prediction(pred.occupancy, bad, pred.probabilities, pred.stddevs)
    with pytest.raises(PredictionError, match="NaN"):
        broken.validate(scene)


def test_stopnet_predictor_occupancy_is_c_contiguous_on_both_paths():
    """The heads return strided logits (``ModelOutput``: a different layout per path); the Prediction
    is C-contiguous either way, with the same shape."""
    from eval.scenes import synthetic_scenes

    reference, fast = make_predictor("stopnet", fast=False), make_predictor("stopnet")
    scene = synthetic_scenes(0, 1, 20, reference.data_config)[0]
    a, b = reference.predict(scene), fast.predict(scene)
    assert a.occupancy.shape == b.occupancy.shape
    assert a.occupancy.flags.c_contiguous and b.occupancy.flags.c_contiguous


def test_only_the_oracle_needs_the_future_and_none_means_the_small_preset():
    from stopnet.prediction import needs_future

    oracle, cv = make_predictor("oracle", data_config=None), make_predictor("constant_velocity", data_config=None)
    assert needs_future(oracle) and not needs_future(cv)
    assert oracle.data_config == cv.data_config == data_preset("small")


def _zero_size_box(s):
    hist = s.agent_history.copy()
    hist[1, -1, LENGTH] = 0.0
    return s.replace(agent_history=hist)


def _duplicate_ids(s):
    return s.replace(agent_id=np.zeros_like(s.agent_id))


@pytest.mark.parametrize("name", ["constant_velocity", "oracle", "stopnet"])
@pytest.mark.parametrize(
    "mutate, message",
    [
        (_zero_size_box, "field agent_history has non-positive length/width at agent 1"),
        (_duplicate_ids, "field agent_id has duplicate ids"),
    ],
)
def test_predictors_refuse_a_scene_that_validate_rejects(crossing_scene, name, mutate, message):
    """Zero-size boxes went straight into the predictors (and on into the planners)."""
    if name == "stopnet":
        from eval.scenes import synthetic_scenes

        predictor = make_predictor("stopnet")
        scene = synthetic_scenes(0, 1, 5, predictor.data_config)[0]
    else:
        predictor = make_predictor(name, data_config=CFG)
        scene = crossing_scene(CFG.future_times)
    predictor.predict(scene)  # the scene itself is fine
    bad = mutate(scene)
    with pytest.raises(SceneError, match=rf"^{name}: scene {scene.meta.scene_id!r} .*{message}"):
        predictor.predict(bad)
