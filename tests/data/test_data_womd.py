"""WOMD Scenario loading on the two real sample files, the proto schema and the bulk decoder."""

from __future__ import annotations

import time
from collections import Counter
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from hypothesis import given, settings
from hypothesis import strategies as st

from stopnet.config import data_preset
from stopnet.data import proto_schema, womd_tf_example
from stopnet.data.tfrecord import encode_record, read_records
from stopnet.data.wire import decode_flat
from stopnet.data.womd import load_womd
from stopnet.errors import DataFormatError
from stopnet.scene import HEADING, LENGTH, VX, X, wrap_angle
from stopnet.types import AgentType, LightState, RoadType

HERE = Path(__file__).parent
# README counts: (file, scenario id, tracks, (vehicle, pedestrian, cyclist), valid states, sdc,
# map features by kind (lane, road_line, road_edge, crosswalk, speed_bump, stop_sign)).
SAMPLES = [
    ("motion_data_one_scenario", "637f20cafde22ff8", 83, (70, 10, 3), 4596, 82, (199, 59, 28, 4, 3, 8)),
    ("womd_scenario_input", "ee519cf571686d19", 257, (189, 68, 0), 8568, 256, (114, 12, 75, 4, 6, 4)),
]


def _path(shared_data: Path, name: str) -> Path:
    return shared_data / "womd_sample" / f"{name}.tfrecord"


@pytest.mark.parametrize("name, sid, tracks, by_type, valid_states, sdc, features", SAMPLES)
def test_counts_match_the_readme(shared_data, name, sid, tracks, by_type, valid_states, sdc, features):
    (log,) = load_womd(_path(shared_data, name))
    assert log.scene_id == sid and log.source == "womd"
    assert log.num_agents == tracks and log.num_steps == 91 and log.current_index == 10
    types = Counter(log.agent_type.tolist())
    assert (types[AgentType.VEHICLE], types[AgentType.PEDESTRIAN], types[AgentType.CYCLIST]) == by_type
    assert int(log.valid.sum()) == valid_states
    assert log.ego_index == sdc and log.agent_type[sdc] == AgentType.VEHICLE
    assert log.dt == pytest.approx(0.1)
    # One polyline per map feature; the stop signs are single STOP_LINE points.
    poly_type = {int(p): int(t) for p, t in zip(log.road_polyline_id, log.road_type)}
    per_type = Counter(poly_type.values())
    kinds = (RoadType.LANE_CENTER, RoadType.ROAD_LINE, RoadType.ROAD_EDGE, RoadType.CROSSWALK, RoadType.SPEED_BUMP)
    assert tuple(per_type[k] for k in kinds) + (per_type[RoadType.STOP_LINE],) == features
    assert (log.road_type == RoadType.STOP_LINE).sum() == features[-1]
    assert len(poly_type) == sum(features) and (np.diff(log.road_polyline_id) >= 0).all()


def test_values_agree_with_the_protobuf_api(shared_data):
    """Every decoded state equals what the protobuf message API reads, track by track."""
    path = _path(shared_data, "motion_data_one_scenario")
    (log,) = load_womd(path)
    scen = proto_schema.messages()["Scenario"].FromString(next(read_records(path)))
    for a, track in enumerate(scen.tracks):
        assert log.agent_id[a] == track.id
        ref = np.array([(s.center_x, s.center_y, s.heading, s.length, s.velocity_x, s.valid) for s in track.states])
        valid = ref[:, 5].astype(bool)
        np.testing.assert_array_equal(log.valid[a], valid)
        got = log.states[a][valid]
        np.testing.assert_allclose(got[:, X], ref[valid, 0].astype(np.float32))
        # Waymo headings can sit just outside [-pi, pi) (e.g. -3.1470); the Log wraps them.
        np.testing.assert_allclose(got[:, HEADING], wrap_angle(ref[valid, 2]), atol=1e-6)
        np.testing.assert_allclose(got[:, LENGTH], ref[valid, 3], rtol=1e-6)
        np.testing.assert_allclose(got[:, VX], ref[valid, 4], rtol=1e-6)
    assert log.states[0, 0, X] == np.float32(-7792.00341796875)


def test_traffic_lights(shared_data):
    (log,) = load_womd(_path(shared_data, "motion_data_one_scenario"))
    scen = proto_schema.messages()["Scenario"].FromString(
        next(read_records(_path(shared_data, "motion_data_one_scenario")))
    )
    lanes = sorted({ls.lane for d in scen.dynamic_map_states for ls in d.lane_states})
    assert len(log.light_points) == len(lanes) == 12 and int(log.light_valid.sum()) == 1092
    # Waymo states 0 (540 lane-steps), 1 ARROW_STOP (228) and 4 STOP (324): UNKNOWN and RED.
    counts = Counter(log.light_state[log.light_valid].tolist())
    assert counts == {LightState.UNKNOWN: 540, LightState.RED: 228 + 324}
    first = scen.dynamic_map_states[0].lane_states[0]
    i = lanes.index(first.lane)
    np.testing.assert_allclose(log.light_points[i], [first.stop_point.x, first.stop_point.y], rtol=1e-6)
    (log2,) = load_womd(_path(shared_data, "womd_scenario_input"))
    assert log2.light_points.shape == (0, 2)


def test_scenes_validate_and_load_fast(shared_data):
    path = _path(shared_data, "womd_scenario_input")
    load_womd(path)  # warm (descriptor pool, imports)
    t0 = time.perf_counter()
    (log,) = load_womd(path)
    assert time.perf_counter() - t0 < 1.0
    for preset in ("paper", "small"):
        scene = log.scene_at(log.current_index, data_preset(preset)).validate()
        assert scene.meta.scene_id == "ee519cf571686d19@10" and scene.ego_index is not None
        assert scene.agent_id[scene.ego_index] == log.agent_id[256]
        assert scene.history_steps == 11 and scene.future_steps == 10


def test_tf_example_layout(shared_data):
    """The third sample (README: 128 agent slots, 1 is_sdc, 20,000 roadgraph samples, 16 light slots)."""
    path = _path(shared_data, "motion_data_one_example")
    (log,) = load_womd(path)
    assert log.scene_id == "a3bb37c25ce56418" and log.extra["layout"] == "tf_example"
    assert log.num_agents == 128 and log.num_steps == 91 and log.current_index == 10
    assert Counter(log.agent_type.tolist()) == {AgentType.VEHICLE: 119, AgentType.PEDESTRIAN: 8, AgentType.CYCLIST: 1}
    assert log.road_points.shape == (20000, 2) and len(log.light_points) == 21  # 21 lane ids over 91 steps
    assert log.times[10] == pytest.approx(0.99921) and log.dt == pytest.approx(0.1)
    feats = womd_tf_example.features(proto_schema.messages()["Example"].FromString(next(read_records(path))))
    sdc = int(np.flatnonzero(feats["state/is_sdc"] == 1)[0])
    assert log.ego_index == sdc and log.agent_id[sdc] == int(feats["state/id"][sdc])
    assert log.states[sdc, 10, X] == feats["state/current/x"][sdc]
    assert log.states[sdc, 11, X] == feats["state/future/x"][sdc * 80]
    scene = log.scene_at(10, data_preset("paper")).validate()
    assert (
        scene.ego_index is not None
        and scene.light_valid[:, -1].sum() == (feats["traffic_light_state/current/valid"] == 1).sum()
    )


def test_other_records_are_refused(tmp_path):
    ex = proto_schema.messages()["Example"]()
    entry = ex.features.feature.add()
    entry.key = "image/encoded"
    entry.value.bytes_list.value.append(b"jpeg")
    for name, payload in (("generic_example", ex.SerializeToString()), ("garbage", b"\x0b\xff\xff")):
        path = tmp_path / f"{name}.tfrecord"
        path.write_bytes(encode_record(payload))
        with pytest.raises(
            DataFormatError,
            match=rf"{name}.tfrecord \(record 0\): neither a waymo.open_dataset.Scenario nor a WOMD tf.Example",
        ):
            load_womd(path)


def test_runtime_descriptors_equal_protoc():
    """The run-time parser builds exactly what protoc builds (protoc_descriptor_set.pb).

    Regenerate after editing a .proto (protoc from grpcio-tools, not a project dependency):
    ``cd stopnet/data/protos && python -m grpc_tools.protoc -I. --descriptor_set_out=<tests/data>/protoc_descriptor_set.pb
    map.proto scenario.proto views.proto example.proto``.
    """
    ref = descriptor_pb2.FileDescriptorSet.FromString((HERE / "protoc_descriptor_set.pb").read_bytes())
    root = resources.files("stopnet.data") / "protos"
    mine = [proto_schema.parse_proto((root / n).read_text(), n) for n in proto_schema.PROTO_FILES]
    known = {}
    for f in mine:
        known.update(proto_schema._declared(f))

    def strip(msgs):
        for m in msgs:
            for f in m.field:
                f.ClearField("json_name")
            strip(m.nested_type)

    for want, got in zip(ref.file, mine):
        proto_schema._resolve(got, known)
        strip(want.message_type)
        got.ClearField("syntax")  # protoc leaves proto2's syntax field empty
        assert want == got, want.name


_FIELDS = {"x": (2, "f8"), "h": (8, "f4"), "valid": (11, "varint")}


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.tuples(st.booleans(), st.booleans(), st.integers(0, 3), st.floats(-1e6, 1e6)), min_size=1, max_size=20)
)
def test_decode_flat_matches_protobuf(states):
    """Random mixes of set/unset fields (several layouts) decode exactly as protobuf parses them."""
    cls = proto_schema.messages()["ObjectState"]
    msgs = []
    for has_x, has_h, valid, value in states:
        m = cls()
        if has_x:
            m.center_x = value
        if has_h:
            m.heading = value
        if valid:
            m.valid = valid > 1
        msgs.append(m)
    out = decode_flat([m.SerializeToString() for m in msgs], _FIELDS, "test")
    np.testing.assert_array_equal(out["x"], [m.center_x for m in msgs])
    np.testing.assert_array_equal(out["h"], np.array([m.heading for m in msgs], np.float32))
    np.testing.assert_array_equal(out["valid"] != 0, [m.valid for m in msgs])
    np.testing.assert_array_equal(out["x__present"], [m.HasField("center_x") for m in msgs])


def test_decode_flat_errors():
    with pytest.raises(DataFormatError, match="wire type 0, expected 1"):
        decode_flat([b"\x10\x01"], {"x": (2, "f8")}, "bad")
    with pytest.raises(DataFormatError, match="runs past the end"):
        decode_flat([b"\x11\x00\x00"], {"x": (2, "f8")}, "bad")
