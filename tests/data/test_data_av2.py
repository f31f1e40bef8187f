"""Argoverse 2 loading on the real sample scenario, checked against the av2 API where it can be."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from stopnet.config import data_preset
from stopnet.data import load_logs, load_scenes
from stopnet.data.av2 import load_av2
from stopnet.scene import HEADING, LENGTH, VX, VY, X, Y
from stopnet.types import AgentType, RoadType

SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture
def folder(shared_data):
    return shared_data / "av2_sample" / "motion_forecasting" / SCENARIO


def test_counts(folder):
    log = load_av2(folder)
    assert log.scene_id == SCENARIO and log.source == "av2"
    assert log.num_agents == 58 and log.num_steps == 110 and log.current_index == 49
    assert int(log.valid.sum()) == 2434 and log.dt == pytest.approx(0.1)
    # vehicle 32, pedestrian 12, riderless_bicycle 4 -> cyclist, static 8 + background 2 -> unknown.
    assert Counter(log.agent_type.tolist()) == {
        AgentType.VEHICLE: 32,
        AgentType.PEDESTRIAN: 12,
        AgentType.CYCLIST: 4,
        AgentType.UNKNOWN: 10,
    }
    assert log.agent_id[log.ego_index] == -1 and log.agent_type[log.ego_index] == AgentType.VEHICLE
    assert log.extra["city"] == "austin" and log.extra["focal_track_id"] == "138951"
    assert load_av2(next(folder.glob("*.parquet"))).num_agents == 58  # the parquet path works too


def test_tracks_agree_with_the_av2_api(folder):
    serialization = pytest.importorskip("av2.datasets.motion_forecasting.scenario_serialization")
    ref = serialization.load_argoverse_scenario_parquet(next(folder.glob("*.parquet")))
    log = load_av2(folder)
    assert [t.track_id for t in ref.tracks] == [str(i) if i >= 0 else "AV" for i in log.agent_id]
    for a, track in enumerate(ref.tracks):
        steps = np.array([s.timestep for s in track.object_states])
        np.testing.assert_array_equal(np.flatnonzero(log.valid[a]), steps)
        xy = np.array([s.position for s in track.object_states], np.float32)
        np.testing.assert_allclose(log.states[a, steps][:, [X, Y]], xy, rtol=1e-6)
        vel = np.array([s.velocity for s in track.object_states], np.float32)
        np.testing.assert_allclose(log.states[a, steps][:, [VX, VY]], vel, rtol=1e-5, atol=1e-5)
        heading = np.array([s.heading for s in track.object_states])
        np.testing.assert_allclose(np.cos(log.states[a, steps][:, HEADING]), np.cos(heading), atol=1e-5)
    ped = int(np.flatnonzero(log.agent_type == AgentType.PEDESTRIAN)[0])
    assert log.states[ped, log.valid[ped]][:, LENGTH] == pytest.approx(0.6)


def test_map(folder):
    log = load_av2(folder)
    data = json.loads(next(folder.glob("log_map_archive_*.json")).read_text())
    lanes = data["lane_segments"].values()
    n_center = sum(len(ls["centerline"]) for ls in lanes)
    sides = [
        tuple((p["x"], p["y"]) for p in ls[side])
        for ls in lanes
        for side in ("left_lane_boundary", "right_lane_boundary")
    ]
    boundaries = {min(b, b[::-1]) for b in sides}  # a boundary shared by two lanes once, in either direction
    n_lines = sum(len(b) for b in boundaries)
    n_edges = sum(len(d["area_boundary"]) + 1 for d in data["drivable_areas"].values())
    n_cross = sum(len(c["edge1"]) + len(c["edge2"]) + 1 for c in data["pedestrian_crossings"].values())
    counts = Counter(log.road_type.tolist())
    assert counts == {
        RoadType.LANE_CENTER: n_center,
        RoadType.ROAD_LINE: n_lines,
        RoadType.ROAD_EDGE: n_edges,
        RoadType.CROSSWALK: n_cross,
    }
    assert (n_center, n_lines, n_edges, n_cross) == (811, 703, 260, 30)
    assert len(np.unique(log.road_polyline_id)) == 71 + len(boundaries) + 2 + 6


def test_crosswalk_polygon_matches_the_av2_api(folder):
    map_api = pytest.importorskip("av2.map.map_api")
    static = map_api.ArgoverseStaticMap.from_json(next(folder.glob("log_map_archive_*.json")))
    log = load_av2(folder)
    crossing = log.road_points[log.road_type == RoadType.CROSSWALK][:5]
    first = next(iter(static.vector_pedestrian_crossings.values()))
    np.testing.assert_allclose(crossing, first.polygon[:, :2], rtol=1e-6)


def test_scene_validates(folder):
    (scene,) = load_scenes(folder, data_preset("paper"))
    scene.validate()
    assert scene.meta.scene_id == f"{SCENARIO}@49" and scene.meta.has_ego
    assert scene.history_steps == 11 and (scene.agent_future_valid.sum(0) > 0).all()
    assert [log.scene_id for log in load_logs(folder.parent)] == [SCENARIO]
