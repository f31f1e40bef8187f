"""stopnet.rerun_log writes a readable .rrd with the documented entity paths, frames and blueprint."""

from __future__ import annotations

import numpy as np
import pytest
from rrd_contents import read_rrd

from stopnet import rerun_log
from stopnet.config import DataConfig
from stopnet.prediction import make_predictor
from stopnet.scene import empty_map, transform_scene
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


def _record(path, scene, steps: int = 3, leave_after: int | None = None):
    """A closed-loop-like recording: the map once, then per step the pose, scene, prediction, plan and scalars."""
    pred = make_predictor("constant_velocity", data_config=CFG).predict(scene)
    rec = rerun_log.open_recording(path)
    rerun_log.send_blueprint(rec, fov_m=CFG.fov_m)
    rerun_log.log_series_styles(rec)
    rerun_log.log_road(scene.road_points, scene.road_type, rec)  # static, logged once
    shown: set[str] = set()
    for step in range(steps):
        now = scene
        if leave_after is not None and step > leave_after:
            keep = ~np.isin(np.arange(scene.num_agents), [2])  # agent row 2 has left the scene
            now = scene.replace(**{k: getattr(scene, k)[keep] for k in _AGENT_FIELDS}).validate()
        rerun_log.set_time(0.1 * step, recording=rec)
        rerun_log.log_scene_pose(now, rec)
        shown = rerun_log.log_scene(now, rec, shown=shown)
        rerun_log.log_prediction(pred, scene, CFG, recording=rec)
        rerun_log.log_plan(np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]), rec, candidates=np.zeros((3, 2, 3)))
        rerun_log.log_scalar("metrics/ego_speed", 2.0 + step, rec)
        rerun_log.log_scalar("metrics/plan_risk", None, rec)  # None: nothing logged
        rerun_log.log_scalar("latency/planner_ms", 1.5, rec)
    rerun_log.close_recording(rec)
    return shown


_AGENT_FIELDS = (
    "agent_history",
    "agent_history_valid",
    "agent_future",
    "agent_future_valid",
    "agent_type",
    "agent_is_ego",
    "agent_id",
)


def test_recording_is_written_and_reads_back(scene_factory, tmp_path):
    scene = _scene(scene_factory)
    path = tmp_path / "rec" / "demo.rrd"
    _record(path, scene)
    assert path.is_file() and path.stat().st_size > 0
    rrd = read_rrd(path)
    assert rrd.application_ids == ["stopnet"]
    vehicle, walker = (
        f"/world/scene/agents/{c}/{int(scene.agent_id[a])}" for c, a in (("vehicle", 1), ("pedestrian", 2))
    )
    expected = {
        "/world/map/road_edge",
        "/world/map/crosswalk",
        "/world/scene",
        vehicle,
        walker,
        "/world/scene/ego",
        "/world/scene/trails/pedestrian",
        "/world/scene/lights",
        "/world/scene/prediction/trajectories",
        "/world/scene/occupancy/vehicle/t=1.0s",
        "/world/scene/occupancy/pedestrian/t=2.0s",
        "/world/scene/plan/chosen",
        "/world/scene/plan/candidates",
        "/metrics/ego_speed",
        "/latency/planner_ms",
    }
    assert expected <= set(rrd.components), expected - set(rrd.components)
    # The map: static (logged once), never on the timeline.
    assert {"/world/map/road_edge", "/world/map/crosswalk"} <= rrd.static
    assert "/world/map/road_edge" not in rrd.timelines
    # Agents: Boxes2D with a class colour and the id as label, posed by a Transform3D, every step.
    for p in (vehicle, walker, "/world/scene/ego"):
        assert {"Boxes2D:half_sizes", "Boxes2D:colors", "Boxes2D:labels", "Transform3D:translation"} <= rrd.components[
            p
        ]
        assert "time" in rrd.timelines[p] and rrd.rows[p] == 3 and p not in rrd.static
    assert "Transform3D:rotation_axis_angle" in rrd.components["/world/scene"]
    # Scalar timelines: one sample per step; a None risk logs nothing, legends are static.
    assert "Scalars:scalars" in rrd.components["/metrics/ego_speed"] and rrd.rows["/metrics/ego_speed"] == 3
    assert "/metrics/plan_risk" not in rrd.rows and "/metrics/plan_risk" in rrd.static
    assert "SeriesLines:names" in rrd.components["/latency/predictor_ms"]
    # The blueprint travels with the recording.
    assert rrd.views["world"] == "/world" and rrd.views["ego view"] == "/world/scene"
    assert {"ego and plan", "latency [ms]"} <= set(rrd.views)
    assert not any(origin.startswith("/policy") for origin in rrd.views.values())


def test_agents_are_posed_in_view_coordinates(scene_factory, tmp_path):
    """A box's Transform3D is its scene-frame pose as (x, -y) and -heading (rerun's 2D views point +y down)."""
    scene = _scene(scene_factory)
    moved = transform_scene(scene, (1.0, 2.0), np.pi / 2)  # the same world, a frame whose origin is elsewhere
    rec = rerun_log.open_recording(tmp_path / "p.rrd")
    rerun_log.set_time(0.0, rec)
    rerun_log.log_scene(moved, rec)
    rerun_log.log_scene_pose(moved, rec)
    rerun_log.close_recording(rec)
    from rerun.chunk import RrdReader

    chunks = {c.entity_path: c.to_record_batch() for c in RrdReader(tmp_path / "p.rrd").stream().to_chunks()}
    a = 1
    tr = chunks[f"/world/scene/agents/vehicle/{int(scene.agent_id[a])}"]
    xy = tr.column("Transform3D:translation").to_pylist()[0][0]
    x, y, h = moved.current_state[a, [0, 1, 2]]
    assert np.allclose(xy, [x, -y, 0.0], atol=1e-5)
    angle = tr.column("Transform3D:rotation_axis_angle").to_pylist()[0][0]
    assert np.allclose(angle["axis"], [0, 0, 1]) and np.isclose(angle["angle"], -h, atol=1e-5)
    pose = chunks["/world/scene"].column("Transform3D:translation").to_pylist()[0][0]
    assert np.allclose(pose, [1.0, -2.0, 0.0])  # the scene frame placed back where it was in the world


def test_an_agent_that_leaves_is_cleared(scene_factory, tmp_path):
    scene = _scene(scene_factory)
    path = tmp_path / "leave.rrd"
    shown = _record(path, scene, steps=3, leave_after=0)
    walker = f"/world/scene/agents/pedestrian/{int(scene.agent_id[2])}"
    assert walker not in shown
    rrd = read_rrd(path)
    assert any(c.startswith("Clear:") for c in rrd.components[walker])  # not left at its last pose


def test_policy_observation_is_logged_as_one_image_per_channel(tmp_path):
    channels = ["predicted/vehicle/t=1s", "current/vehicle", "drivable"]
    obs = np.zeros((3, 20, 20), np.uint8)
    obs[2, 0] = 255  # grid row 0 is the -y edge: the image's bottom row
    path = tmp_path / "sb3.rrd"
    rec = rerun_log.open_recording(path)
    rerun_log.send_blueprint(rec, policy_channels=channels, policy_actions=("accel", "steer"))
    rerun_log.set_time(0.0, rec)
    rerun_log.log_policy_observation(obs, channels, rec)
    rerun_log.log_policy_action(np.array([0.5, -0.25], np.float32), ("accel", "steer"), rec)
    with pytest.raises(ValueError, match="2 channel names"):
        rerun_log.log_policy_observation(obs, channels[:2], rec)
    rerun_log.close_recording(rec)
    rrd = read_rrd(path)
    for c in channels:
        assert "Image:buffer" in rrd.components[f"/policy/observation/{c}"]
    from rerun.chunk import RrdReader

    (img,) = [c for c in RrdReader(path).stream().to_chunks() if c.entity_path.endswith("drivable")]
    pixels = np.asarray(img.to_record_batch().column("Image:buffer").to_pylist()[0][0], np.uint8).reshape(20, 20)
    assert (pixels[-1] == 255).all() and (pixels[:-1] == 0).all()  # flipped: +y up, like the world views
    assert "Scalars:scalars" in rrd.components["/policy/action/steer"]
    assert rrd.views["drivable"] == "/policy/observation/drivable" and "policy action" in rrd.views
