"""Waymo Open Motion ``tf.Example`` records (the fixed-size "tf_example" layout) -> ``Log``.

The layout (https://waymo.com/open/data/motion/tfexample) stores N agent slots (128) with
``state/{past,current,future}/<field>`` arrays [N, 10], [N, 1], [N, 80] (agent-major), per-slot
``state/{id,type,is_sdc}``, ``roadgraph_samples/{xyz,type,id,valid}`` [R(, 3)] (points 0.5 m apart,
20,000 slots) and ``traffic_light_state/{past,current,future}/{state,x,y,valid,id}`` [steps, 16]
(time-major). What becomes what:

* Agents: the slots valid at some step; ``state/type`` as in the Scenario reader (1 vehicle,
  2 pedestrian, 3 cyclist, else UNKNOWN); ``bbox_yaw`` is the heading; ``is_sdc`` the ego;
  current index = the number of past steps (10).
* Road points: the valid samples, one polyline per run of equal ``roadgraph_samples/id``;
  types 0-3 lane -> LANE_CENTER, 5-13 road line -> ROAD_LINE, 14-16 road edge -> ROAD_EDGE,
  17 stop sign -> STOP_LINE, 18 crosswalk -> CROSSWALK, 19 speed bump -> SPEED_BUMP, others -> OTHER.
* Lights: one per controlled lane id, at its first observed stop point, states collapsed with
  the same table as the Scenario reader (``womd.LIGHT_STATES``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stopnet.data.log import Log, build_states
from stopnet.errors import DataFormatError
from stopnet.types import AgentType, RoadType

_PARTS = ("past", "current", "future")
_AGENT_FIELDS = ("x", "y", "bbox_yaw", "length", "width", "velocity_x", "velocity_y", "valid")
_ROAD_TYPES = np.full(21, RoadType.OTHER, np.int8)
_ROAD_TYPES[0:4] = RoadType.LANE_CENTER
_ROAD_TYPES[5:14] = RoadType.ROAD_LINE
_ROAD_TYPES[14:17] = RoadType.ROAD_EDGE
_ROAD_TYPES[17] = RoadType.STOP_LINE
_ROAD_TYPES[18] = RoadType.CROSSWALK
_ROAD_TYPES[19] = RoadType.SPEED_BUMP
_DEFAULT_DT = 0.1  # [s]


def features(example) -> dict[str, np.ndarray | list[bytes]]:
    """A parsed tf.train.Example's features as {key: float32/int64 array or list of bytes}."""
    out: dict[str, np.ndarray | list[bytes]] = {}
    for entry in example.features.feature:
        kind = entry.value.WhichOneof("kind")
        if kind == "float_list":
            out[entry.key] = np.array(entry.value.float_list.value, np.float32)
        elif kind == "int64_list":
            out[entry.key] = np.array(entry.value.int64_list.value, np.int64)
        elif kind == "bytes_list":
            out[entry.key] = list(entry.value.bytes_list.value)
    return out


def example_to_log(feats: dict, where: str, light_states: np.ndarray, path: Path | None = None) -> Log:
    """Convert one WOMD tf.Example (as ``features``) into a Log (see the module docstring).

    Args:
        feats: the record's features.
        where: the input, for error messages.
        light_states: int8 [9] Waymo signal state -> LightState (shared with the Scenario reader).
        path: the file, kept in ``Log.extra``.
    """
    needed = [f"state/{p}/{f}" for p in _PARTS for f in _AGENT_FIELDS] + ["state/id", "state/type"]
    missing = [k for k in needed if k not in feats]
    if missing:
        raise DataFormatError(f"{where}: a tf.Example without the WOMD agent features {missing[:4]}")
    ids = feats["state/id"]
    N = len(ids)
    if N == 0:
        raise DataFormatError(f"{where}: the tf.Example has no agent slots")

    def agent(field: str) -> np.ndarray:
        parts = []
        for p in _PARTS:
            a = np.asarray(feats[f"state/{p}/{field}"])
            if a.size % N:
                raise DataFormatError(f"{where}: state/{p}/{field} has {a.size} values for {N} agent slots")
            parts.append(a.reshape(N, -1))
        return np.concatenate(parts, axis=1)  # [N, S]

    col = {f: agent(f) for f in _AGENT_FIELDS}
    S = col["x"].shape[1]
    if any(c.shape != (N, S) for c in col.values()):
        raise DataFormatError(f"{where}: the state/* agent features disagree in their number of steps")
    num_past = np.asarray(feats["state/past/x"]).size // N
    keep = np.flatnonzero((col["valid"] != 0).any(1))
    if keep.size == 0:
        raise DataFormatError(f"{where}: no agent slot of the tf.Example is valid at any step")
    valid = col["valid"][keep] != 0
    raw_type = np.asarray(feats["state/type"])
    if raw_type.size != N:
        raise DataFormatError(f"{where}: state/type has {raw_type.size} values for {N} agent slots")
    type_map = {1: AgentType.VEHICLE, 2: AgentType.PEDESTRIAN, 3: AgentType.CYCLIST}
    agent_type = np.array([type_map.get(int(t), AgentType.UNKNOWN) for t in raw_type[keep]], np.int8)
    times, dt = _times(feats, S)
    with np.errstate(over="ignore", invalid="ignore"):  # corrupt values become inf; Log.validate refuses them
        states = build_states(
            xy=np.stack([col["x"][keep], col["y"][keep]], -1).astype(np.float64),
            valid=valid,
            agent_type=agent_type,
            dt=dt,
            heading=col["bbox_yaw"][keep].astype(np.float64),
            extent=np.stack([col["length"][keep], col["width"][keep]], -1),
            velocity=np.stack([col["velocity_x"][keep], col["velocity_y"][keep]], -1),
        )
        road = _road(feats, where)
        lights = _lights(feats, S, where, light_states)
    sdc = np.flatnonzero(np.asarray(feats.get("state/is_sdc", np.zeros(N)))[keep] == 1)
    scenario_id = feats.get("scenario/id", [b""])
    return Log(
        times=times,
        states=states,
        valid=valid,
        agent_type=agent_type,
        agent_id=ids[keep].astype(np.int64),
        ego_index=int(sdc[0]) if sdc.size == 1 else None,
        **road,
        **lights,
        source="womd",
        scene_id=scenario_id[0].decode("utf-8", "replace") if scenario_id and scenario_id[0] else where,
        current_index=num_past,
        dt=dt,
        extra={"path": str(path), "layout": "tf_example"} if path is not None else {"layout": "tf_example"},
    ).validate()


def _times(feats: dict, S: int) -> tuple[np.ndarray, float]:
    """Per-step times [S] from the traffic-light timestamps (one per step) when present."""
    keys = [f"traffic_light_state/{p}/timestamp_micros" for p in _PARTS]
    if all(k in feats for k in keys):
        micros = np.concatenate([np.asarray(feats[k], np.float64) for k in keys])
        if micros.size == S and (np.diff(micros) > 0).all():
            times = (micros - micros[0]) * 1e-6
            return times, float(np.round(np.median(np.diff(times)), 3)) if S > 1 else _DEFAULT_DT
    return np.arange(S, dtype=np.float64) * _DEFAULT_DT, _DEFAULT_DT


def _road(feats: dict, where: str) -> dict[str, np.ndarray]:
    keys = ("roadgraph_samples/xyz", "roadgraph_samples/type", "roadgraph_samples/id", "roadgraph_samples/valid")
    if not all(k in feats for k in keys):
        return dict(
            road_points=np.zeros((0, 2), np.float32),
            road_type=np.zeros(0, np.int8),
            road_polyline_id=np.zeros(0, np.int32),
        )
    xyz, rtype, rid, rvalid = (np.asarray(feats[k]) for k in keys)
    R = rid.size
    if xyz.size != 3 * R or rtype.size != R or rvalid.size != R:
        raise DataFormatError(f"{where}: roadgraph_samples arrays disagree in length ({xyz.size} xyz for {R} ids)")
    ok = rvalid.reshape(R) != 0
    xy, rtype, rid = xyz.reshape(R, 3)[ok, :2], rtype.reshape(R)[ok], rid.reshape(R)[ok]
    polyline = np.cumsum(np.r_[True, rid[1:] != rid[:-1]]) - 1 if rid.size else rid
    mapped = np.where(
        (rtype >= 0) & (rtype < len(_ROAD_TYPES)), _ROAD_TYPES[np.clip(rtype, 0, len(_ROAD_TYPES) - 1)], RoadType.OTHER
    )
    return dict(
        road_points=xy.astype(np.float32), road_type=mapped.astype(np.int8), road_polyline_id=polyline.astype(np.int32)
    )


def _lights(feats: dict, S: int, where: str, light_states: np.ndarray) -> dict[str, np.ndarray]:
    fields = ("state", "x", "y", "valid", "id")
    if not all(f"traffic_light_state/{p}/{f}" in feats for p in _PARTS for f in fields):
        return dict(
            light_points=np.zeros((0, 2), np.float32),
            light_state=np.zeros((0, S), np.int8),
            light_valid=np.zeros((0, S), bool),
        )
    col = {f: np.concatenate([np.asarray(feats[f"traffic_light_state/{p}/{f}"]) for p in _PARTS]) for f in fields}
    sizes = {v.size for v in col.values()}
    if len(sizes) != 1 or col["id"].size % S:
        raise DataFormatError(
            f"{where}: traffic_light_state arrays have sizes {sorted(sizes)}, not one multiple of {S} steps"
        )
    slots = col["id"].size // S
    grid = {f: v.reshape(S, slots) for f, v in col.items()}  # time-major [S, slots]
    step, slot = np.nonzero(grid["valid"] != 0)
    lanes, first, light = np.unique(grid["id"][step, slot], return_index=True, return_inverse=True)
    state = np.clip(grid["state"][step, slot].astype(np.int64), 0, len(light_states) - 1)
    light_state = np.zeros((len(lanes), S), np.int8)
    light_valid = np.zeros((len(lanes), S), bool)
    light_state[light, step] = light_states[state]
    light_valid[light, step] = True
    points = np.stack([grid["x"][step, slot], grid["y"][step, slot]], -1)[first] if len(lanes) else np.zeros((0, 2))
    return dict(light_points=points.astype(np.float32), light_state=light_state, light_valid=light_valid)
