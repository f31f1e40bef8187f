"""eval.occupancy_by_motion: cells are bucketed by their agent's displacement, and the mean probability on
them is the predictor's."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from tiny_stopnet import TINY_DATA, make_scene

from eval.occupancy_by_motion import NOT_VISIBLE, bucket_names, cells_by_motion
from stopnet.errors import ConfigError
from stopnet.occupancy import future_occupancy


class _Oracle:
    """Predicts the ground truth (``scale`` x it), so every bucket's mean probability is ``scale``."""

    data_config = TINY_DATA

    def __init__(self, scale: float):
        self.scale = scale

    def predict(self, scene):
        return SimpleNamespace(occupancy=future_occupancy(scene, TINY_DATA).astype(np.float32) * self.scale)


def test_buckets_hold_every_cell_once_and_report_the_predicted_probability():
    scenes = [make_scene(s, num_agents=8) for s in range(3)]
    got = cells_by_motion(scenes, _Oracle(0.75), "vehicle", 1.0)
    assert set(got) == {*bucket_names(), NOT_VISIBLE}
    t = list(TINY_DATA.future_times).index(1.0)
    total = sum(int(future_occupancy(s, TINY_DATA)[0, t].sum()) for s in scenes)
    # Cells shared by two agents of different buckets count in both; these scenes have few overlaps.
    assert total <= sum(b["cells"] for b in got.values()) <= total * 1.2
    for b in got.values():
        if b["cells"]:
            assert b["mean_p"] == pytest.approx(0.75) and b["above_0.5"] == 1.0
    assert cells_by_motion(scenes, _Oracle(0.0), "vehicle", 1.0)[bucket_names()[0]]["mean_p"] == 0.0


def test_an_unknown_class_or_horizon_is_an_error_naming_it():
    with pytest.raises(ConfigError, match="--class 'truck'"):
        cells_by_motion([make_scene(0)], _Oracle(1.0), "truck", 1.0)
    with pytest.raises(ConfigError, match="--horizon 2.0"):
        cells_by_motion([make_scene(0)], _Oracle(1.0), "vehicle", 2.0)
