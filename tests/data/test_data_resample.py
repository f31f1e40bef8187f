"""Resampling tracks to the model's time base; ETH/UCY at 10 Hz (synthetic files and the real ones)."""

from __future__ import annotations

import numpy as np
import pytest

from stopnet.config import data_preset
from stopnet.data.eth_ucy import load_4col, load_4col_resampled
from stopnet.data.log import sliding_scenes, window_indices
from stopnet.data.resample import resample_tracks, time_grid
from stopnet.errors import DataFormatError
from stopnet.scene import HEADING, VX, X, Y


def test_exact_at_samples_linear_between_and_never_extrapolated():
    # Track 0 observed at 0.0, 0.4, 0.8 s; track 1 at 0.2 s and 0.6 s only.
    t = np.array([0.0, 0.4, 0.8, 0.2, 0.6])
    track = np.array([0, 0, 0, 1, 1])
    vals = np.array([[0.0, 1.0], [4.0, 1.0], [4.0, 3.0], [10.0, 0.0], [12.0, 0.0]])
    grid = time_grid(0.0, 0.8, 0.1)
    assert grid.shape == (9,)
    out, valid = resample_tracks(t, track, vals, grid, max_gap=0.5)
    assert valid[0].all()
    np.testing.assert_array_equal(out[0, [0, 4, 8]], vals[:3])  # exact at the original samples
    np.testing.assert_allclose(out[0, 1], [1.0, 1.0])  # a quarter of the way from (0, 1) to (4, 1)
    np.testing.assert_allclose(out[0, 6], [4.0, 2.0])
    # Track 1: valid 0.2 .. 0.6 s only, zero elsewhere.
    np.testing.assert_array_equal(valid[1], [False, False, True, True, True, True, True, False, False])
    np.testing.assert_allclose(out[1, 4], [11.0, 0.0])
    assert not out[1, ~valid[1]].any()


def test_gaps_longer_than_max_gap_stay_invalid_and_angles_take_the_short_arc():
    t = np.array([0.0, 0.4, 1.2, 1.6])
    vals = np.array([[3.0], [-3.0], [0.0], [0.0]])  # 3 rad -> -3 rad: the short way crosses pi
    out, valid = resample_tracks(t, np.zeros(4, int), vals, time_grid(0.0, 1.6, 0.2), max_gap=0.5, angle_cols=(0,))
    np.testing.assert_array_equal(valid, [[True, True, True, False, False, False, True, True, True]])
    mid = out[0, 1, 0]  # halfway from 3 to -3 through pi
    assert abs(abs(mid) - np.pi) < 1e-6
    with pytest.raises(DataFormatError, match="observed twice"):
        resample_tracks(np.array([0.0, 0.0]), np.zeros(2, int), np.zeros((2, 1)), np.array([0.0]), 1.0)


def test_eth_ucy_10hz_synthetic_file(tmp_path):
    # Frames 10 apart = 0.4 s. Ped 1 at frames 0, 10, 20; ped 2 at 0, 10, then after a gap at 40.
    rows = [
        (0, 1, 0.0, 0.0),
        (10, 1, 0.4, 0.0),
        (20, 1, 0.4, 0.8),
        (0, 2, 5.0, 5.0),
        (10, 2, 5.0, 5.4),
        (40, 2, 9.0, 9.0),
    ]
    (tmp_path / "toy.txt").write_text("".join(f"{f}\t{p}\t{x}\t{y}\n" for f, p, x, y in rows))
    log = load_4col_resampled(tmp_path / "toy.txt")
    assert log.dt == 0.1 and log.num_steps == 17  # 0 .. 1.6 s
    ped1, ped2 = list(log.agent_id).index(1), list(log.agent_id).index(2)
    np.testing.assert_array_equal(np.flatnonzero(log.valid[ped1]), np.arange(9))  # 0 .. 0.8 s, nothing after
    np.testing.assert_array_equal(np.flatnonzero(log.valid[ped2]), [0, 1, 2, 3, 4, 16])  # not across the gap
    np.testing.assert_allclose(log.states[ped1, [0, 4, 8]][:, [X, Y]], [[0, 0], [0.4, 0], [0.4, 0.8]], atol=1e-6)
    np.testing.assert_allclose(log.states[ped1, 2, [X, Y]], [0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(log.states[ped1, 2, VX], 1.0, atol=1e-5)  # 0.4 m in 0.4 s
    assert abs(log.states[ped1, 6, HEADING] - np.pi / 2) < 1e-6  # moving +y in the second segment


def test_eth_ucy_10hz_real_files_match_the_annotations(shared_data):
    path = shared_data / "eth_ucy" / "all_data" / "crowds_zara01.txt"
    log, bench = load_4col_resampled(path), load_4col(path)
    rows = np.loadtxt(path)
    steps = np.round((rows[:, 0] - rows[:, 0].min()) * 0.04 / 0.1).astype(int)  # 10 frames = 4 steps
    a = np.searchsorted(log.agent_id, rows[:, 1].astype(int))
    np.testing.assert_array_equal(log.valid[a, steps], True)
    np.testing.assert_array_equal(log.states[a, steps][:, [X, Y]], np.round(rows[:, 2:4], 4).astype(np.float32))
    # Valid only from each pedestrian's first to its last annotation, and as many annotations as the benchmark log.
    for i in range(log.num_agents):
        own = steps[a == i]
        v = np.flatnonzero(log.valid[i])
        assert v.min() == own.min() and v.max() == own.max()
    assert bench.valid.sum() == len(rows)
    # 1 s of history + 6 s of future fit: windows of the small config exist, every 1 s.
    cfg = data_preset("small")
    idx = window_indices(log, cfg, 1.0)
    assert idx[0] == 10 and (np.diff(idx) == 10).all() and idx[-1] + 60 < log.num_steps
    scenes = sliding_scenes(log, cfg, 1.0)
    assert len(scenes) > 250 and all(s.history_steps == 11 and s.future_steps == 10 for s in scenes)


def test_biwi_eth_runs_on_its_true_frame_rate(shared_data):
    log = load_4col_resampled(shared_data / "eth_ucy" / "all_data" / "biwi_eth.txt")
    speed = np.linalg.norm(log.states[..., VX : VX + 2], axis=-1)[log.valid].mean()
    assert 1.2 < speed < 1.6  # 2.29 m/s if its 10-frame step were taken as 0.4 s
