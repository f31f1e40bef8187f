"""Data configuration: field of view, grids, history and future steps, occupancy classes.

``DataConfig`` fixes everything about a sample that does not depend on the network: the model's
config (``stopnet.model.config``) embeds one. Named presets live in ``DATA_PRESETS``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from stopnet.errors import ConfigError
from stopnet.grid import Grid
from stopnet.types import AgentType


def _linspace_times(dt: float, steps: int) -> tuple[float, ...]:
    return tuple(round(dt * (i + 1), 6) for i in range(steps))


@dataclass(frozen=True)
class DataConfig:
    """What one sample covers.

    Attributes:
        fov_m: side of the square field of view centred on the ego [m].
        num_pillars: pillars per side of the encoder grid (M = N).
        occupancy_size: occupancy cells per side (W = H).
        history_steps: observed steps H, the last one at t = 0.
        history_dt: time between history steps [s].
        future_times: the T output times [s], strictly increasing, > 0.
        occupancy_classes: one tuple of AgentType ids per occupancy class.
        occupancy_class_names: a name per occupancy class (for logs, plots, metrics).
        ego_in_occupancy: whether the ego's own box is part of the *output* occupancy (targets,
            predictions, the consistency rendering, ground truth for metrics). Off by default: a
            planner reads these grids, and must not avoid itself. Inputs always include the ego.
    """

    fov_m: float = 160.0  # [m]
    num_pillars: int = 80
    occupancy_size: int = 400
    history_steps: int = 11
    history_dt: float = 0.1  # [s]
    future_times: tuple[float, ...] = field(default_factory=lambda: _linspace_times(0.6, 10))
    occupancy_classes: tuple[tuple[int, ...], ...] = (
        (int(AgentType.VEHICLE), int(AgentType.CYCLIST)),
        (int(AgentType.PEDESTRIAN),),
    )
    occupancy_class_names: tuple[str, ...] = ("vehicle", "pedestrian")
    ego_in_occupancy: bool = False

    def __post_init__(self) -> None:
        if not self.fov_m > 0:
            raise ConfigError(f"DataConfig.fov_m must be > 0 m, got {self.fov_m}")
        for name in ("num_pillars", "occupancy_size", "history_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"DataConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.history_dt > 0:
            raise ConfigError(f"DataConfig.history_dt must be > 0 s, got {self.history_dt}")
        times = self.future_times
        if len(times) == 0 or times[0] <= 0 or any(b <= a for a, b in zip(times, times[1:])):
            raise ConfigError(f"DataConfig.future_times must be increasing and > 0, got {times}")
        if len(self.occupancy_classes) != len(self.occupancy_class_names):
            raise ConfigError("DataConfig.occupancy_classes and occupancy_class_names differ in length")

    @property
    def future_steps(self) -> int:
        return len(self.future_times)

    @property
    def num_occupancy_classes(self) -> int:
        return len(self.occupancy_classes)

    @property
    def pillar_grid(self) -> Grid:
        return Grid(self.num_pillars, self.fov_m)

    @property
    def occupancy_grid(self) -> Grid:
        return Grid(self.occupancy_size, self.fov_m)

    @property
    def history_times(self) -> tuple[float, ...]:
        """Times of the history steps [s], oldest first, the last one 0."""
        h = self.history_steps
        return tuple(round(-(h - 1 - i) * self.history_dt, 6) for i in range(h))

    def occupancy_class_of(self) -> dict[int, int]:
        """Map AgentType id -> occupancy class index (types in no class are absent)."""
        return {t: c for c, types in enumerate(self.occupancy_classes) for t in types}

    def scene_fields(self) -> dict:
        """The fields that shape a Scene itself (FOV, history, future); grids and classes don't."""
        return {k: getattr(self, k) for k in ("fov_m", "history_steps", "history_dt", "future_times")}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DataConfig:
        d = dict(d)
        d["future_times"] = tuple(d["future_times"])
        d["occupancy_classes"] = tuple(tuple(c) for c in d["occupancy_classes"])
        d["occupancy_class_names"] = tuple(d["occupancy_class_names"])
        return cls(**d)


DATA_PRESETS: dict[str, DataConfig] = {
    # The paper: 160 m FOV, 80 x 80 pillars, 400 x 400 occupancy, 1 s history at 10 Hz, 0.6..6 s.
    "paper": DataConfig(),
    # CPU-friendly: 80 m FOV, 40 x 40 pillars, 100 x 100 occupancy (0.8 m cells), same times.
    "small": DataConfig(fov_m=80.0, num_pillars=40, occupancy_size=100),
    # ETH/UCY protocol: 8 observed + 12 predicted at 0.4 s (2.5 Hz); pedestrians only.
    "eth_ucy": DataConfig(
        fov_m=40.0,
        num_pillars=40,
        occupancy_size=100,
        history_steps=8,
        history_dt=0.4,
        future_times=_linspace_times(0.4, 12),
        occupancy_classes=((int(AgentType.PEDESTRIAN),),),
        occupancy_class_names=("pedestrian",),
    ),
}


def data_preset(name: str) -> DataConfig:
    """Return the named DataConfig preset; unknown names are a ConfigError listing the choices."""
    try:
        return DATA_PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown data preset {name!r}; choose one of {sorted(DATA_PRESETS)}") from None
