"""stopnet.rerun_log writes a readable .rrd with the documented entity paths."""

from __future__ import annotations

import numpy as np

from stopnet import rerun_log
from stopnet.config import DataConfig
from stopnet.prediction import make_predictor
from stopnet.scene import empty_map
from stopnet.types import AgentType, LightState, RoadType

CFG = DataConfig(fov_m=40.0, num_pillars=10, occupancy_size=20, future_times=(1.0, 2.0))


def _scene(scene_factory):
    s = scene_factory(
        positions=[[0.0, 0.0], [5.0, 3.0], [-6.0, -2.0]],
        velocities=[[2.0, 0.0], [0.0, -1.5], [1.0, 1.0]],
        types=[AgentType.VEHICLE, AgentType.VEHICLE, AgentType.PEDESTRIAN],
    )
    m = empty_map(s.history_steps)
    m.update(
        road_points=np.array([[-10.0, -3.0], [10.0, -3.0], [0.0, 5.0]], np.float32),
        road_type=np.array([RoadType.ROAD_EDGE, RoadType.ROAD_EDGE, RoadType.CROSSWALK], np.int8),
        road_polyline_id=np.array([0, 0, 1], np.int32),
        light_points=np.full((1, s.history_steps, 2), 4.0, np.float32),
        light_state=np.full((1, s.history_steps), LightState.RED, np.int8),
        light_valid=np.ones((1, s.history_steps), bool),
    )
    return s.replace(**m).validate()


def test_recording_is_written_and_reads_back(scene_factory, tmp_path):
    scene = _scene(scene_factory)
    pred = make_predictor("constant_velocity", data_config=CFG).predict(scene)
    path = tmp_path / "rec" / "demo.rrd"
    rec = rerun_log.open_recording(path)
    rerun_log.log_map(scene, recording=rec)
    for step in range(2):
        rerun_log.set_time(0.1 * step, recording=rec)
        rerun_log.log_scene(scene, recording=rec)
        rerun_log.log_prediction(pred, scene, CFG, recording=rec)
        rerun_log.log_plan(np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]), rec, candidates=np.zeros((3, 2, 2)))
    rerun_log.close_recording(rec)
    assert path.is_file() and path.stat().st_size > 0

    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert [r.application_id for r in reader.recordings()] == ["stopnet"]
    chunks = reader.stream().to_chunks()
    paths = {c.entity_path.replace("\\", "") for c in chunks}
    expected = {
        "/world/map/road_edge",
        "/world/map/crosswalk",
        "/world/agents/vehicle",
        "/world/agents/pedestrian/history",
        "/world/ego",
        "/world/lights",
        "/world/prediction/trajectories",
        "/world/occupancy/vehicle/t=1.0s",
        "/world/occupancy/pedestrian/t=2.0s",
        "/world/plan/best",
        "/world/plan/candidates",
    }
    assert expected <= paths, expected - paths
    static = {c.entity_path for c in chunks if c.is_static}
    assert "/world/map/road_edge" in static and "/world/agents/vehicle" not in static
    timed = [c for c in chunks if c.entity_path == "/world/agents/vehicle"]
    assert timed and all("time" in c.timeline_names for c in timed)
