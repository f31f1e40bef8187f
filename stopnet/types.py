"""Agent classes and map-element types shared by every loader, the env and the model.

Class ids are stored as ``int8`` in a Scene. ``UNKNOWN`` agents are kept by loaders only when a
caller asks for them; they belong to no occupancy class.
"""

from __future__ import annotations

from enum import IntEnum


class AgentType(IntEnum):
    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    UNKNOWN = 3


AGENT_TYPE_NAMES: dict[int, str] = {t.value: t.name.lower() for t in AgentType}


class RoadType(IntEnum):
    """Type of a road point (one point of a map polyline)."""

    LANE_CENTER = 0
    ROAD_LINE = 1
    ROAD_EDGE = 2
    CROSSWALK = 3
    STOP_LINE = 4
    SIDEWALK = 5
    SPEED_BUMP = 6
    OTHER = 7


NUM_ROAD_TYPES = len(RoadType)


class LightState(IntEnum):
    """State of a traffic light at one time step (collapsed from Waymo's nine states)."""

    UNKNOWN = 0
    GREEN = 1
    YELLOW = 2
    RED = 3


NUM_LIGHT_STATES = len(LightState)
