"""Argoverse 2 motion forecasting: ``scenario_<id>.parquet`` + ``log_map_archive_<id>.json`` -> ``Log``.

What becomes what:

* Tracks: ``object_type`` vehicle, bus -> VEHICLE; pedestrian -> PEDESTRIAN; cyclist,
  motorcyclist, riderless_bicycle -> CYCLIST; static, background, construction, unknown (and any
  other string) -> UNKNOWN (kept; it is in no occupancy class). Position, heading and velocity come
  from the parquet; AV2 gives no extents, so ``stopnet.data.log.DEFAULT_EXTENTS`` apply. The
  track ``AV`` is the ego. Numeric track ids become ``agent_id``; the others (``AV``, ...) get
  -1, -2, ... in order of appearance.
* Time: ``timestep`` at 10 Hz (dt from start/end timestamps); the current index is the last
  observed timestep (49 in the benchmark: 50 observed steps, 60 future ones).
* Map (``log_map_archive_*.json`` beside the parquet; an absent map gives a log without one):
  lane centerlines -> LANE_CENTER, lane boundaries -> ROAD_LINE (a boundary shared by two lanes
  is kept once), drivable-area boundaries -> ROAD_EDGE (closed), pedestrian crossings ->
  CROSSWALK (closed polygon edge1 + reversed edge2). No traffic-light states exist in AV2.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stopnet.data.log import Log, build_states
from stopnet.errors import DataFormatError
from stopnet.types import AgentType, RoadType

log = logging.getLogger(__name__)

_OBJECT_TYPES = {
    "vehicle": AgentType.VEHICLE,
    "bus": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST,
    "motorcyclist": AgentType.CYCLIST,
    "riderless_bicycle": AgentType.CYCLIST,
}
_COLUMNS = ("track_id", "object_type", "timestep", "position_x", "position_y", "heading", "velocity_x", "velocity_y")
_EGO_TRACK = "AV"
_DEFAULT_DT = 0.1  # [s] AV2's 10 Hz, when the timestamps cannot give it


def find_scenario_files(folder: Path) -> tuple[Path, Path | None]:
    """(parquet, map json or None) of one AV2 scenario folder."""
    parquets = sorted(folder.glob("scenario_*.parquet"))
    if len(parquets) != 1:
        raise DataFormatError(f"{folder}: an AV2 scenario folder holds one scenario_*.parquet, found {len(parquets)}")
    return parquets[0], _map_beside(parquets[0])


def _map_beside(parquet: Path) -> Path | None:
    scenario = parquet.stem.removeprefix("scenario_")
    maps = sorted(parquet.parent.glob("log_map_archive_*.json"))
    exact = [m for m in maps if scenario in m.name]
    return (exact or maps or [None])[0]


def load_av2(path: str | Path) -> Log:
    """Read one AV2 scenario from its folder or its parquet file (the map json is found beside it).

    Raises:
        DataFormatError: naming the file when the parquet is unreadable or lacks columns, or the
            map json is malformed.
    """
    path = Path(path)
    parquet, map_json = find_scenario_files(path) if path.is_dir() else (path, _map_beside(path))
    try:
        table = pq.read_table(parquet)
    except (pa.ArrowException, OSError) as e:
        raise DataFormatError(f"{parquet}: not a readable parquet file ({e})") from None
    missing = [c for c in _COLUMNS if c not in table.column_names]
    if missing:
        raise DataFormatError(f"{parquet}: not an AV2 motion-forecasting scenario, missing columns {missing}")
    if table.num_rows == 0:
        raise DataFormatError(f"{parquet}: the scenario table has no rows")
    _check_column_types(table, parquet)
    try:
        cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in _COLUMNS}
        observed = table.column("observed").to_numpy(zero_copy_only=False) if "observed" in table.column_names else None
    except (pa.ArrowException, ValueError) as e:
        raise DataFormatError(f"{parquet}: cannot read the scenario columns ({e})") from None
    if not (np.isfinite(cols["timestep"]).all() and (cols["timestep"] == np.round(cols["timestep"])).all()):
        raise DataFormatError(f"{parquet}: column 'timestep' holds values that are not whole numbers")

    track_ids, first, track = np.unique(cols["track_id"].astype(str), return_index=True, return_inverse=True)
    order = np.argsort(first)  # tracks in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    track, track_ids = rank[track], track_ids[order]
    step = cols["timestep"].astype(np.int64)
    if (step < 0).any() or step.max() > 10_000:
        raise DataFormatError(f"{parquet}: timestep values outside [0, 10000]")
    A, S = len(track_ids), int(step.max()) + 1
    if len(np.unique(track * S + step)) != len(step):
        raise DataFormatError(f"{parquet}: a track has two rows for the same timestep")

    def grid(values: np.ndarray) -> np.ndarray:
        out = np.zeros((A, S), np.float64)
        out[track, step] = values
        return out

    valid = np.zeros((A, S), bool)
    valid[track, step] = True
    types = np.empty(A, object)
    types[track] = cols["object_type"].astype(str)
    agent_type = np.array([_OBJECT_TYPES.get(t, AgentType.UNKNOWN) for t in types], np.int8)
    dt = _dt(table, S, parquet)
    states = build_states(
        xy=np.stack([grid(cols["position_x"]), grid(cols["position_y"])], -1),
        valid=valid,
        agent_type=agent_type,
        dt=dt,
        heading=grid(cols["heading"]),
        velocity=np.stack([grid(cols["velocity_x"]), grid(cols["velocity_y"])], -1),
    )
    ego = np.flatnonzero(track_ids == _EGO_TRACK)
    current = int(step[observed.astype(bool)].max()) if observed is not None and observed.any() else S - 1
    road = _read_map(map_json) if map_json is not None else _no_map(parquet)
    extra = {"path": str(parquet)}
    for key in ("city", "focal_track_id"):
        if key in table.column_names:
            extra[key] = str(table.column(key)[0].as_py())
    scenario_id = str(table.column("scenario_id")[0].as_py()) if "scenario_id" in table.column_names else parquet.stem
    return Log(
        times=np.arange(S, dtype=np.float64) * dt,
        states=states,
        valid=valid,
        agent_type=agent_type,
        agent_id=_numeric_ids(track_ids),
        ego_index=int(ego[0]) if ego.size else None,
        **road,
        light_points=np.zeros((0, 2), np.float32),
        light_state=np.zeros((0, S), np.int8),
        light_valid=np.zeros((0, S), bool),
        source="av2",
        scene_id=scenario_id,
        current_index=current,
        dt=dt,
        extra=extra,
    ).validate()


def _value_type(t: pa.DataType) -> pa.DataType:
    """The type of a column's values (a dictionary-encoded column's value type)."""
    return t.value_type if pa.types.is_dictionary(t) else t


_NUMERIC = ("timestep", "position_x", "position_y", "heading", "velocity_x", "velocity_y")
_OPTIONAL_NUMERIC = ("start_timestamp", "end_timestamp")


def _check_column_types(table: pa.Table, parquet: Path) -> None:
    """DataFormatError naming the file and the column for a column of the wrong type or with nulls.

    Numbers where numbers belong (a string, or a list, in ``heading`` is a corrupt file, not a
    ValueError deep inside numpy), strings or integers as track ids, strings as object types.
    """

    def is_number(t: pa.DataType) -> bool:
        return pa.types.is_integer(t) or pa.types.is_floating(t)

    def is_text(t: pa.DataType) -> bool:
        return pa.types.is_string(t) or pa.types.is_large_string(t)

    expected = {c: ("a number", is_number) for c in _NUMERIC}
    expected |= {c: ("a number", is_number) for c in _OPTIONAL_NUMERIC if c in table.column_names}
    expected["track_id"] = ("a string or an integer", lambda t: is_text(t) or pa.types.is_integer(t))
    expected["object_type"] = ("a string", is_text)
    if "observed" in table.column_names:
        expected["observed"] = ("a boolean", lambda t: pa.types.is_boolean(t) or pa.types.is_integer(t))
    for name, (what, ok) in expected.items():
        t = _value_type(table.schema.field(name).type)
        if not ok(t):
            raise DataFormatError(f"{parquet}: column {name!r} must hold {what} per row, got type {t}")
        nulls = table.column(name).null_count
        if nulls:
            raise DataFormatError(f"{parquet}: column {name!r} has {nulls} missing (null) values")


def _dt(table: pa.Table, S: int, where: Path) -> float:
    """The time step from the start/end timestamps (AV2 default without them).

    Argoverse 2 scenarios are 10 Hz: a span that gives another step (more than 5% off) is a
    corrupt file, a DataFormatError naming it, not a log that later fails to cut into scenes.
    """
    names = table.column_names
    if S > 1 and "start_timestamp" in names and "end_timestamp" in names:
        span = (
            float(table.column("end_timestamp")[0].as_py()) - float(table.column("start_timestamp")[0].as_py())
        ) * 1e-9
        dt = span / (S - 1)
        if not abs(dt - _DEFAULT_DT) <= 0.05 * _DEFAULT_DT:
            raise DataFormatError(
                f"{where}: start/end timestamps give a {dt:.4g} s step over {S} timesteps; "
                f"Argoverse 2 scenarios are 10 Hz ({_DEFAULT_DT} s)"
            )
        return round(dt, 3)
    return _DEFAULT_DT


def _numeric_ids(track_ids: np.ndarray) -> np.ndarray:
    ids = np.zeros(len(track_ids), np.int64)
    next_other = -1
    for i, t in enumerate(track_ids):
        if t.isdigit():
            ids[i] = int(t)
        else:
            ids[i], next_other = next_other, next_other - 1
    return ids


def _no_map(parquet: Path) -> dict[str, np.ndarray]:
    log.warning("%s: no log_map_archive_*.json beside it; the log has no map", parquet)
    return dict(
        road_points=np.zeros((0, 2), np.float32),
        road_type=np.zeros(0, np.int8),
        road_polyline_id=np.zeros(0, np.int32),
    )


def _xy(points: list, where: str) -> np.ndarray:
    try:
        return np.array([[p["x"], p["y"]] for p in points], np.float64).reshape(-1, 2)
    except (KeyError, TypeError, ValueError) as e:
        raise DataFormatError(f"{where}: a polyline point is not {{'x': .., 'y': ..}} ({e!r})") from None


def _read_map(path: Path) -> dict[str, np.ndarray]:
    """Road points of an AV2 vector map (see the module docstring)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataFormatError(f"{path}: not a readable JSON map ({e})") from None
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: an AV2 map is a JSON object, got {type(data).__name__}")
    missing = [k for k in ("lane_segments", "drivable_areas", "pedestrian_crossings") if k not in data]
    if missing:
        raise DataFormatError(f"{path}: not an AV2 log_map_archive, missing keys {missing}")
    polylines: list[tuple[np.ndarray, RoadType]] = []
    boundaries: set[bytes] = set()
    try:
        for lane in data["lane_segments"].values():
            polylines.append((_xy(lane["centerline"], str(path)), RoadType.LANE_CENTER))
            for side in ("left_lane_boundary", "right_lane_boundary"):
                xy = _xy(lane[side], str(path))
                if xy.tobytes() not in boundaries and xy[::-1].tobytes() not in boundaries:
                    boundaries.add(xy.tobytes())
                    polylines.append((xy, RoadType.ROAD_LINE))
        for area in data["drivable_areas"].values():
            xy = _xy(area["area_boundary"], str(path))
            polylines.append((np.concatenate([xy, xy[:1]]), RoadType.ROAD_EDGE))
        for crossing in data["pedestrian_crossings"].values():
            xy = np.concatenate([_xy(crossing["edge1"], str(path)), _xy(crossing["edge2"], str(path))[::-1]])
            polylines.append((np.concatenate([xy, xy[:1]]), RoadType.CROSSWALK))
    except (KeyError, TypeError, AttributeError) as e:
        raise DataFormatError(f"{path}: malformed AV2 map element (missing or wrong key {e!r})") from None
    polylines = [(xy, t) for xy, t in polylines if len(xy)]
    sizes = [len(xy) for xy, _ in polylines]
    if not polylines:
        return _no_map(path)
    return dict(
        road_points=np.concatenate([xy for xy, _ in polylines]).astype(np.float32),
        road_type=np.repeat(np.array([int(t) for _, t in polylines], np.int8), sizes),
        road_polyline_id=np.repeat(np.arange(len(polylines), dtype=np.int32), sizes),
    )
