"""What a .rrd file holds, read back with rerun's own reader (rerun.chunk.RrdReader, rerun-sdk 0.41)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass
class RrdContents:
    """Entities of a recording and the views of its blueprint.

    Attributes:
        application_ids: of the recording stores.
        components: entity path ("/world/map/road_edge", unescaped) -> component names ("Boxes2D:half_sizes").
        static: entity paths holding static data.
        timelines: entity path -> timeline names of its temporal data.
        rows: entity path -> rows of temporal data (one per logged step).
        views: blueprint view name -> its space origin (empty without a blueprint).
    """

    application_ids: list[str]
    components: dict[str, set[str]]
    static: set[str]
    timelines: dict[str, set[str]]
    rows: dict[str, int]
    views: dict[str, str]


def read_rrd(path: str | Path) -> RrdContents:
    from rerun.chunk import RrdReader

    reader = RrdReader(Path(path))
    components: dict[str, set[str]] = {}
    static: set[str] = set()
    timelines: dict[str, set[str]] = {}
    rows: dict[str, int] = {}
    for chunk in reader.stream().to_chunks():
        path_ = chunk.entity_path.replace("\\", "")
        names = {n for n in chunk.to_record_batch().schema.names if ":" in n}
        components.setdefault(path_, set()).update(names)
        if chunk.is_static:
            static.add(path_)
        else:
            timelines.setdefault(path_, set()).update(chunk.timeline_names)
            rows[path_] = rows.get(path_, 0) + chunk.num_rows
    views: dict[str, str] = {}
    for store in reader.blueprints():
        for chunk in reader.stream(store=store).to_chunks():
            batch = chunk.to_record_batch()
            cols = batch.schema.names
            if "ViewBlueprint:display_name" in cols and "ViewBlueprint:space_origin" in cols:
                for name, origin in zip(
                    batch.column("ViewBlueprint:display_name").to_pylist(),
                    batch.column("ViewBlueprint:space_origin").to_pylist(),
                ):
                    views[_first(name)] = "/" + _first(origin).lstrip("/")
    return RrdContents([r.application_id for r in reader.recordings()], components, static, timelines, rows, views)


def _first(value):
    """A component cell is a list of one value."""
    return value[0] if isinstance(value, list) else value
