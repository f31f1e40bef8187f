"""Waymo Open Motion Dataset: ``Scenario`` protos in TFRecord files -> ``Log``.

What becomes what:

* Tracks: ``Track.object_type`` 1 vehicle, 2 pedestrian, 3 cyclist -> VEHICLE, PEDESTRIAN,
  CYCLIST; anything else (unset, other, out of range) -> UNKNOWN (kept; it is in no occupancy
  class). Positions, heading, length, width and velocity come from ``ObjectState``;
  accelerations are finite differences of the velocities. ``sdc_track_index`` is the ego.
* Map features -> road points, one polyline each (``road_polyline_id`` numbers them 0.. in file
  order): lane -> LANE_CENTER, road_line -> ROAD_LINE, road_edge -> ROAD_EDGE, crosswalk ->
  CROSSWALK, speed_bump -> SPEED_BUMP, driveway -> OTHER (polygons closed by repeating their first
  point), stop_sign -> one STOP_LINE point at the sign's position.
* Traffic signals: one light per controlled lane id (sorted), at its ``stop_point``, valid at
  the steps whose ``dynamic_map_states`` list it. States collapse as follows:

  | Waymo ``TrafficSignalLaneState.State``         | LightState |
  | ---------------------------------------------- | ---------- |
  | LANE_STATE_UNKNOWN (0)                         | UNKNOWN    |
  | ARROW_STOP (1), STOP (4)                       | RED        |
  | ARROW_CAUTION (2), CAUTION (5)                 | YELLOW     |
  | ARROW_GO (3), GO (6)                           | GREEN      |
  | FLASHING_STOP (7): stop, then go (a stop sign)  | RED        |
  | FLASHING_CAUTION (8): proceed with caution     | YELLOW     |

The TFRecord framing and both CRCs are checked (``stopnet.data.tfrecord``); track states and map
points are decoded in bulk (``stopnet.data.wire``). Records in the WOMD ``tf.Example`` layout
are recognised and read by ``stopnet.data.womd_tf_example``.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
from google.protobuf.message import DecodeError

from stopnet.data.log import Log, build_states
from stopnet.data.proto_schema import messages
from stopnet.data.tfrecord import read_records
from stopnet.data.wire import decode_flat
from stopnet.data.womd_tf_example import example_to_log, features
from stopnet.errors import DataFormatError
from stopnet.types import AgentType, LightState, RoadType

_OBJECT_TYPES = {1: AgentType.VEHICLE, 2: AgentType.PEDESTRIAN, 3: AgentType.CYCLIST}
LIGHT_STATES = np.array(
    [LightState.UNKNOWN]
    + [LightState.RED, LightState.YELLOW, LightState.GREEN] * 2
    + [LightState.RED, LightState.YELLOW],
    np.int8,
)
# MapFeature oneof name -> (RoadType, repeated MapPoint field in the view, closed polygon?)
_FEATURES = {
    "lane": (RoadType.LANE_CENTER, "polyline", False),
    "road_line": (RoadType.ROAD_LINE, "polyline", False),
    "road_edge": (RoadType.ROAD_EDGE, "polyline", False),
    "crosswalk": (RoadType.CROSSWALK, "polygon", True),
    "speed_bump": (RoadType.SPEED_BUMP, "polygon", True),
    "driveway": (RoadType.OTHER, "polygon", True),
}
_STATE_FIELDS = {
    "x": (2, "f8"),
    "y": (3, "f8"),
    "length": (5, "f4"),
    "width": (6, "f4"),
    "heading": (8, "f4"),
    "vx": (9, "f4"),
    "vy": (10, "f4"),
    "valid": (11, "varint"),
}
_POINT_FIELDS = {"x": (1, "f8"), "y": (2, "f8")}
_DEFAULT_DT = 0.1  # [s] WOMD's 10 Hz, used only when a scenario has a single timestamp


def load_womd(path: str | Path) -> list[Log]:
    """Read every record (Scenario, or WOMD tf.Example) of a WOMD TFRecord file.

    Raises:
        DataFormatError: naming the file (and record) when it is truncated, fails a CRC, holds no
            records, holds something else, or a record is inconsistent.
    """
    path = Path(path)
    logs = [record_to_log(payload, f"{path} (record {i})", path) for i, payload in enumerate(read_records(path))]
    if not logs:
        raise DataFormatError(f"{path}: the TFRecord file holds no records (empty file?)")
    return logs


def _tf_example_features(payload: bytes) -> dict | None:
    """The features when the payload is a tf.train.Example in the WOMD tf_example layout, else None."""
    try:
        feats = features(messages()["Example"].FromString(payload))
    except DecodeError:
        return None
    return feats if "state/id" in feats and "state/current/x" in feats else None


def record_to_log(payload: bytes, where: str, path: Path | None = None) -> Log:
    """Convert one record, a Scenario or a WOMD tf.Example, into a Log."""
    msgs = messages()
    try:
        scen = msgs["Scenario"].FromString(payload)
        view = msgs["ScenarioView"].FromString(payload)
        why = "it has no tracks or no timestamps" if not scen.tracks or not scen.timestamps_seconds else ""
    except DecodeError as e:
        why = f"protobuf decoding failed ({e})"
    if why:
        feats = _tf_example_features(payload)
        if feats is None:
            raise DataFormatError(f"{where}: neither a waymo.open_dataset.Scenario nor a WOMD tf.Example: {why}")
        return example_to_log(feats, where, LIGHT_STATES, path)
    return _scenario_to_log(scen, view, where, path)


def _scenario_to_log(scen, view, where: str, path: Path | None) -> Log:
    """Convert one parsed Scenario (and its bulk view) into a Log (see the module docstring)."""
    times = np.asarray(scen.timestamps_seconds, np.float64)
    A, S = len(view.tracks), len(times)
    counts = np.fromiter((len(t.states) for t in view.tracks), np.int64, A)
    if (counts != S).any():
        a = int(np.flatnonzero(counts != S)[0])
        raise DataFormatError(f"{where}: track {a} has {counts[a]} states but the scenario has {S} timestamps")

    cols = decode_flat(list(itertools.chain.from_iterable(t.states for t in view.tracks)), _STATE_FIELDS, where)
    col = {k: v.reshape(A, S) for k, v in cols.items()}
    valid = col["valid"] != 0
    agent_type = np.array([_OBJECT_TYPES.get(t.object_type, AgentType.UNKNOWN) for t in view.tracks], np.int8)
    dt = float(np.round(np.median(np.diff(times)), 3)) if S > 1 else _DEFAULT_DT
    states = build_states(
        xy=np.stack([col["x"], col["y"]], -1),
        valid=valid,
        agent_type=agent_type,
        dt=dt,
        heading=col["heading"].astype(np.float64),
        extent=np.stack([col["length"], col["width"]], -1),
        velocity=np.stack([col["vx"], col["vy"]], -1),
    )
    with np.errstate(over="ignore", invalid="ignore"):  # corrupt values become inf; Log.validate refuses them
        road_points, road_type, road_polyline_id = _road_points(view, where)
        light_points, light_state, light_valid = _lights(scen, S, where)
    extra = {"path": str(path)} if path is not None else {}
    sdc = scen.sdc_track_index if scen.HasField("sdc_track_index") else None
    return Log(
        times=times,
        states=states,
        valid=valid,
        agent_type=agent_type,
        agent_id=np.array([t.id for t in view.tracks], np.int64),
        ego_index=sdc,
        road_points=road_points,
        road_type=road_type,
        road_polyline_id=road_polyline_id,
        light_points=light_points,
        light_state=light_state,
        light_valid=light_valid,
        source="womd",
        scene_id=scen.scenario_id or where,
        current_index=int(scen.current_time_index),
        dt=dt,
        extra=extra,
    ).validate()


def _road_points(view, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Road points [R, 2], types [R], polyline ids [R] of every map feature (see module docstring)."""
    payloads: list[bytes] = []
    index: list[np.ndarray] = []  # per polyline: indices into the decoded points
    types: list[int] = []
    for feature in view.map_features:
        kind = feature.WhichOneof("feature_data")
        if kind == "stop_sign":
            pts, rtype, closed = [feature.stop_sign.position], RoadType.STOP_LINE, False
        elif kind in _FEATURES:
            rtype, field, closed = _FEATURES[kind]
            pts = list(getattr(getattr(feature, kind), field))
        else:
            continue
        if not pts:
            continue
        idx = np.arange(len(payloads), len(payloads) + len(pts))
        index.append(np.append(idx, idx[0]) if closed and len(pts) > 2 else idx)
        types.append(int(rtype))
        payloads.extend(pts)
    if not index:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.int8), np.zeros(0, np.int32)
    pts = decode_flat(payloads, _POINT_FIELDS, f"{where} map points")
    xy = np.stack([pts["x"], pts["y"]], -1)
    order = np.concatenate(index)
    sizes = [len(i) for i in index]
    return (
        xy[order].astype(np.float32),
        np.repeat(np.array(types, np.int8), sizes),
        np.repeat(np.arange(len(index), dtype=np.int32), sizes),
    )


def _lights(scen, S: int, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Light stop points [L, 2], states [L, S], valid [L, S] from dynamic_map_states."""
    if len(scen.dynamic_map_states) > S:
        raise DataFormatError(f"{where}: {len(scen.dynamic_map_states)} dynamic_map_states for {S} timestamps")
    rows = [
        (t, ls.lane, ls.state, ls.stop_point.x, ls.stop_point.y)
        for t, dms in enumerate(scen.dynamic_map_states)
        for ls in dms.lane_states
    ]
    if not rows:
        return np.zeros((0, 2), np.float32), np.zeros((0, S), np.int8), np.zeros((0, S), bool)
    table = np.array(rows, np.float64)  # [N, 5] step, lane, state, x, y
    step, state = table[:, 0].astype(np.int64), table[:, 2].astype(np.int64)
    lanes, first, light = np.unique(table[:, 1].astype(np.int64), return_index=True, return_inverse=True)
    light_state = np.zeros((len(lanes), S), np.int8)
    light_valid = np.zeros((len(lanes), S), bool)
    light_state[light, step] = LIGHT_STATES[np.clip(state, 0, len(LIGHT_STATES) - 1)]
    light_valid[light, step] = True
    return table[first, 3:5].astype(np.float32), light_state, light_valid
