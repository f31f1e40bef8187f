"""predict_batch on the rule-based predictors and on a predictor without the method: predict, scene by scene."""

from __future__ import annotations

import numpy as np
from tiny_stopnet import make_scene

from stopnet.prediction import make_predictor, predict_batch


class _OnlyPredict:
    name = "only_predict"

    def __init__(self) -> None:
        self.inner = make_predictor("constant_velocity")

    def predict(self, scene):
        return self.inner.predict(scene)


def test_predict_batch_loops_where_there_is_no_batched_forward():
    scenes = [make_scene(3, num_agents=4), make_scene(4, num_agents=9)]
    for predictor in (make_predictor("constant_velocity"), make_predictor("oracle"), _OnlyPredict()):
        got = predict_batch(predictor, scenes)
        assert len(got) == 2
        for scene, p in zip(scenes, got):
            want = predictor.predict(scene)
            np.testing.assert_array_equal(p.occupancy, want.occupancy)
            np.testing.assert_array_equal(p.trajectories, want.trajectories)
