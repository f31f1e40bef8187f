"""stopnet.viz draws the expected artists and writes PNGs."""

from __future__ import annotations

import pytest
from matplotlib.figure import Figure

from stopnet.config import DataConfig
from stopnet.occupancy import future_occupancy
from stopnet.prediction import make_predictor
from stopnet.viz import plot_scene, save_scene_png

CFG = DataConfig(fov_m=40.0, num_pillars=10, occupancy_size=40, future_times=(1.0, 2.0, 3.0))


def test_plot_scene_panels_and_artists(crossing_scene):
    scene = crossing_scene(CFG.future_times)
    pred = make_predictor("constant_velocity", data_config=CFG).predict(scene)
    gt = future_occupancy(scene, CFG)
    fig = plot_scene(scene, prediction=pred, gt_occupancy=gt, config=CFG, crop_m=30.0)
    assert isinstance(fig, Figure)
    axes = fig.axes
    assert [a.get_title() for a in axes] == [
        "vehicle: ground truth",
        "vehicle: predicted",
        "pedestrian: ground truth",
        "pedestrian: predicted",
        "trajectories",
    ]
    assert axes[0].get_xlim() == (-15.0, 15.0)
    # One contour set per future step where the class is present.
    assert sum(1 for ch in axes[0].get_children() if ch.__class__.__name__ == "QuadContourSet") == 3
    # 3 agents' black boxes in every panel; trajectories panel: predicted + ground-truth line collections.
    polys = [c for c in axes[4].collections if c.__class__.__name__ == "PolyCollection"]
    assert len(polys) == 1 and len(polys[0].get_paths()) == 3
    lines = [c for c in axes[4].collections if c.__class__.__name__ == "LineCollection"]
    assert len(lines) == 2 and all(len(c.get_segments()) == 3 for c in lines)


def test_plot_scene_overlay_on_given_axis(crossing_scene):
    scene = crossing_scene(CFG.future_times)
    fig = Figure()
    ax = fig.subplots()
    out = plot_scene(scene, gt_occupancy=future_occupancy(scene, CFG), config=CFG, ax=ax)
    assert out is fig and len(fig.axes) == 1


def test_save_scene_png(crossing_scene, tmp_path):
    scene = crossing_scene(CFG.future_times)
    path = save_scene_png(tmp_path / "out" / "scene.png", scene, config=CFG)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("bad", ["no_such_preset"])
def test_unknown_config_is_a_clear_error(crossing_scene, bad):
    from stopnet.errors import ConfigError

    with pytest.raises(ConfigError):
        plot_scene(crossing_scene(CFG.future_times), config=bad)
