"""DUT vehicle-crowd clips: the real files at 10 Hz, format detection, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from stopnet.config import data_preset
from stopnet.data import detect_format, load_logs
from stopnet.data.dut import DUT_FPS, VEHICLE_ID_OFFSET, load_dut, read_dut_csv
from stopnet.data.log import sliding_scenes
from stopnet.errors import DataFormatError
from stopnet.scene import HEADING, VX, VY, X, Y
from stopnet.types import AgentType


@pytest.fixture
def dut(shared_data):
    return shared_data / "dut_vci"


def test_every_clip_and_the_readme_track_counts(dut):
    logs = load_dut(dut)
    assert len(logs) == 26 and all(lg.dt == 0.1 and lg.ego_index is None for lg in logs)
    peds = sum(int((lg.agent_type == AgentType.PEDESTRIAN).sum()) for lg in logs)
    cars = sum(int((lg.agent_type == AgentType.VEHICLE).sum()) for lg in logs)
    assert (peds, cars) == (1190, 58)  # README: 1,190 pedestrian and 58 vehicle trajectories
    assert len(load_logs(dut)) == 26  # the folder, with ratios/*.txt skipped


def test_positions_are_the_csv_interpolated_at_10_hz_and_never_extrapolated(dut):
    (log,) = load_dut(dut / "trajectories_filtered" / "intersection_01_traj_ped_filtered.csv")
    ped = read_dut_csv(dut / "trajectories_filtered" / "intersection_01_traj_ped_filtered.csv")
    veh = read_dut_csv(dut / "trajectories_filtered" / "intersection_01_traj_veh_filtered.csv")
    f0 = min(ped[:, 1].min(), veh[:, 1].min())
    for rows, track_id, a_id in ((ped, 2, 2), (veh, 0, VEHICLE_ID_OFFSET)):
        r = rows[rows[:, 0] == track_id]
        t = (r[:, 1] - f0) / DUT_FPS
        a = list(log.agent_id).index(a_id)
        v = np.flatnonzero(log.valid[a])
        # Valid exactly on the grid times inside [first, last] frame.
        assert v[0] == int(np.ceil(t[0] / 0.1 - 1e-6)) and v[-1] == int(np.floor(t[-1] / 0.1 + 1e-6))
        assert len(v) == v[-1] - v[0] + 1
        g = log.times[v]
        np.testing.assert_allclose(log.states[a, v, X], np.interp(g, t, r[:, 2]), atol=1e-5)
        np.testing.assert_allclose(log.states[a, v, Y], np.interp(g, t, r[:, 3]), atol=1e-5)
    # Pedestrian 2 (frames 1..83): steps 0..34; vehicle 0 (frames 22..163): steps 9..67.
    assert np.flatnonzero(log.valid[list(log.agent_id).index(2)])[[0, -1]].tolist() == [0, 34]
    car = list(log.agent_id).index(VEHICLE_ID_OFFSET)
    assert np.flatnonzero(log.valid[car])[[0, -1]].tolist() == [9, 67]
    # The car's velocity is its speed along its heading; extents are the documented defaults.
    s = log.states[car, 30]
    assert abs(np.arctan2(s[VY], s[VX]) - s[HEADING]) < 1e-4
    np.testing.assert_array_equal(log.states[car, 30, 3:5], [4.5, 2.0])


def test_small_config_windows(dut):
    cfg = data_preset("small")
    scenes = [s for lg in load_dut(dut) for s in sliding_scenes(lg, cfg, 1.0)]
    assert 100 < len(scenes) < 200  # 7 s windows of clips 3.7 .. 26 s long
    assert all(not s.meta.has_ego and s.history_steps == 11 and s.future_steps == 10 for s in scenes)


def test_detection_and_bad_files(tmp_path):
    good = "id,frame,label,x_est,y_est,vx_est,vy_est\n0,1,ped,1.0,2.0,0.5,0.0\n0,2,ped,1.02,2.0,0.5,0.0\n"
    ped = tmp_path / "c_traj_ped_filtered.csv"
    ped.write_text(good)
    assert detect_format(ped) == "dut"
    (log,) = load_logs(ped)  # no vehicle file beside it: pedestrians only
    assert log.num_agents == 1 and log.scene_id == "c"
    for text, match in [
        ("id,frame,x,y\n0,1,1,2\n", "header must be"),
        (good.replace("1.02", "abc"), "not numeric"),
        (good.replace("1.02", "nan"), "NaN"),
        (good.splitlines()[0] + "\n", "no rows"),
        (good + "0,3,ped,1\n", "fields"),
    ]:
        ped.write_text(text)
        with pytest.raises(DataFormatError, match=match):
            load_dut(ped)
    with pytest.raises(DataFormatError, match="no DUT clip files"):
        load_dut(tmp_path / "empty" if (tmp_path / "empty").mkdir() is None else None)
