"""The background agents around the ego: the one protocol the env steps, whatever their source.

Two implementations: ``envs.world.CrowdWorld`` (the reactive, vectorised urban crowd on a synthetic
map) and ``envs.replay.LogReplay`` (a recorded log played back, non-reactive). The env asks its
background where the ego starts (``ego_start``), lets it fill and warm itself up around the
standing ego (``warm_up``), then steps it with the ego as an obstacle and reads snapshots, boxes
and lights off it; ``clone`` gives the oracle a copy to roll forward. Everything is in the world
frame of the source's map.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from stopnet.errors import ConfigError

if TYPE_CHECKING:
    from highway_env.road.road import RoadNetwork

    from envs.scene_builder import Snapshot, StaticMap
    from envs.urban_map import UrbanMap

CROWD_REACTIONS = ("all", "follow", "none")
EGO_LENGTH = 4.8  # [m] the ego's box where the source does not give one
EGO_WIDTH = 2.0  # [m]


@dataclass
class EgoObstacle:
    """The ego as the background sees it: a box, a velocity and who reacts to it.

    Attributes:
        box: float64 [5] x, y [m], heading [rad], length, width [m].
        velocity: float64 [2] [m/s].
        reaction: "all": every lane agent with the ego in its corridor brakes for it and
            pedestrians step around it; "follow": only lane agents heading the ego's way (within
            ``IDMConfig.follow_max_heading_diff``, i.e. followers behind it in its lane) keep it as
            an IDM obstacle, while crossing / turning / oncoming vehicles and pedestrians ignore it;
            "none": nobody reacts to it (a scenario's triggers still read where it is).
    """

    box: np.ndarray
    velocity: np.ndarray
    reaction: str = "all"

    def __post_init__(self) -> None:
        if self.reaction not in CROWD_REACTIONS:
            raise ConfigError(f"EgoObstacle.reaction must be one of {list(CROWD_REACTIONS)}, got {self.reaction!r}")


@dataclass(frozen=True)
class WarmUp:
    """How a background starts an episode: the warm-up before t = 0 and the history it records.

    Attributes:
        dt: sim step [s].
        steps: sim steps before t = 0 (for a source that can run before its start).
        record_every: sim steps between two history records.
        history_steps: history records kept (the last at t = 0).
    """

    dt: float
    steps: int
    record_every: int
    history_steps: int


@dataclass(frozen=True)
class EgoStart:
    """Where an episode's ego starts and where it has to go.

    Attributes:
        ego_id: the ego's agent id in snapshots and scenes.
        xy: float64 [2] start position [m]; heading [rad]; speed [m/s].
        route: float64 [P, 2] route polyline from the start on [m].
        route_stops: float64 [S, 2] (arc length along the route [m], light group) of the stop lines
            on the route, checked against ``Background.group_states`` (empty: no red-light checks).
        goal_m: route distance to the goal [m].
        network: highway-env road network the ego drives on, or None (a logged map is only points).
        length, width: the ego's box [m].
    """

    ego_id: int
    xy: np.ndarray
    heading: float
    speed: float
    route: np.ndarray
    route_stops: np.ndarray
    goal_m: float
    network: RoadNetwork | None = None
    length: float = EGO_LENGTH
    width: float = EGO_WIDTH


class Background(Protocol):
    """What the env needs from the agents around the ego (see the module docstring).

    Attributes:
        source: ``SceneMeta.source`` of the scenes cut from it ("sim", "replay-womd", ...).
        map: the synthetic ``UrbanMap`` the renderer draws, or None (it draws ``static`` instead).
    """

    source: str
    map: UrbanMap | None

    @property
    def static(self) -> StaticMap:
        """World-frame road points and light positions (fixed over the episode)."""
        ...

    @property
    def done(self) -> bool:
        """No further step to show (the end of a log; a crowd never ends)."""
        ...

    @property
    def lights(self) -> np.ndarray:
        """int8 [L] LightState of every light point of ``static`` now."""
        ...

    def group_states(self) -> np.ndarray:
        """int8 [G] LightState of every light group that ``EgoStart.route_stops`` names."""
        ...

    def drivable_boxes(self) -> np.ndarray:
        """float64 [n, 5] world-frame boxes whose union is the drivable area."""
        ...

    def ego_start(self, rng: np.random.Generator, goal_distance: float) -> EgoStart:
        """The ego's start and route (``goal_distance`` [m] where the source picks the route)."""
        ...

    def warm_up(self, ego: EgoObstacle, ego_id: int, ego_state: np.ndarray, how: WarmUp) -> list[Snapshot]:
        """Fill the world around the standing ego and run ``how.steps`` sim steps (if it can).

        Returns the history up to t = 0, oldest first, one snapshot every ``how.record_every`` sim
        steps (at most ``how.history_steps``), each with the ego row ``ego_state`` float32 [9] (or
        the ego's own logged state) under ``ego_id``.
        """
        ...

    def step(self, dt: float, ego: EgoObstacle | None = None, spawn: bool = True) -> None:
        """Advance by ``dt`` [s]; ``ego`` is an obstacle for those its reaction names (None: nobody)."""
        ...

    def snapshot(self) -> Snapshot:
        """The agents (without the ego) and the lights now."""
        ...

    def boxes_kinds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(boxes float64 [n, 5], kinds int8 [n], ids int64 [n], velocities float64 [n, 2]) of the agents now."""
        ...

    def collision_pairs(self) -> np.ndarray:
        """int64 [P, 2] ids of agent pairs whose boxes overlap now."""
        ...

    def clone(self) -> Background:
        """An independent copy to roll forward (the oracle's future); the map is shared."""
        ...
