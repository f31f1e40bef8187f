"""Data configuration: field of view, grids, history and future steps, occupancy classes.

``DataConfig`` fixes everything about a sample that does not depend on the network: the model's
config (``stopnet.model.config``) embeds one. Named presets live in ``DATA_PRESETS``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field

from stopnet.errors import ConfigError
from stopnet.grid import Grid
from stopnet.types import AgentType

# What a config may say: sizes and counts far beyond any real use are a ConfigError when the config
# is built (a checkpoint JSON saying occupancy_size 1e9 fails at load, not later inside torch).
MAX_FOV_M = 2000.0  # [m]
MAX_GRID_CELLS = 4096  # pillars or occupancy cells per side (the paper: 80 and 400)
MAX_STEPS = 1000  # history steps, future steps
MAX_TIME_S = 600.0  # [s] history_dt and every future time
MAX_OCCUPANCY_CLASSES = 16
MAX_OCCUPANCY_VALUES = 2**28  # C x T x H x W of one scene's output grids (1 GiB of float32)


def check_int(owner: str, name: str, value: object, lo: int, hi: int) -> None:
    """ConfigError unless ``value`` is an integer (not a bool) in [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= value <= hi:
        raise ConfigError(f"{owner}.{name} must be an integer in [{lo}, {hi}], got {value!r}")


def check_float(owner: str, name: str, value: object, lo: float, hi: float, *, lo_open: bool = True) -> None:
    """ConfigError unless ``value`` is a finite number in (lo, hi] (``lo_open=False``: [lo, hi])."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (lo < value if lo_open else lo <= value) or value > hi:
        interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise ConfigError(f"{owner}.{name} must be a finite number in {interval}, got {value!r}")


def check_bool(owner: str, name: str, value: object) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{owner}.{name} must be true or false, got {value!r}")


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
        own = "DataConfig"
        check_float(own, "fov_m", self.fov_m, 0.0, MAX_FOV_M)
        check_int(own, "num_pillars", self.num_pillars, 1, MAX_GRID_CELLS)
        check_int(own, "occupancy_size", self.occupancy_size, 1, MAX_GRID_CELLS)
        check_int(own, "history_steps", self.history_steps, 1, MAX_STEPS)
        check_float(own, "history_dt", self.history_dt, 0.0, MAX_TIME_S)
        times = self.future_times
        if not isinstance(times, tuple) or not 1 <= len(times) <= MAX_STEPS:
            raise ConfigError(f"{own}.future_times must be a tuple of 1 to {MAX_STEPS} times, got {times!r}"[:300])
        for t in times:
            check_float(own, "future_times", t, 0.0, MAX_TIME_S)
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ConfigError(f"{own}.future_times must be increasing and > 0, got {times}")
        classes, names = self.occupancy_classes, self.occupancy_class_names
        if not isinstance(classes, tuple) or not 1 <= len(classes) <= MAX_OCCUPANCY_CLASSES:
            raise ConfigError(
                f"{own}.occupancy_classes must hold 1 to {MAX_OCCUPANCY_CLASSES} classes, got {classes!r}"[:300]
            )
        type_ids = {int(t) for t in AgentType}
        for c in classes:
            if not isinstance(c, tuple) or any(isinstance(t, bool) or t not in type_ids for t in c):
                raise ConfigError(f"{own}.occupancy_classes: {c!r} is not a tuple of AgentType ids {sorted(type_ids)}")
        if not isinstance(names, tuple) or any(not isinstance(n, str) or len(n) > 100 for n in names):
            raise ConfigError(f"{own}.occupancy_class_names must be a tuple of short strings, got {names!r}"[:300])
        if len(classes) != len(names):
            raise ConfigError(f"{own}.occupancy_classes and occupancy_class_names differ in length")
        check_bool(own, "ego_in_occupancy", self.ego_in_occupancy)
        values = len(classes) * len(times) * self.occupancy_size**2
        if values > MAX_OCCUPANCY_VALUES:
            raise ConfigError(
                f"{own}: the output occupancy C x T x H x W = {len(classes)} x {len(times)} x {self.occupancy_size}^2 "
                f"= {values} values per scene exceeds {MAX_OCCUPANCY_VALUES}"
            )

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
        if not isinstance(d, dict):
            raise ConfigError(f"DataConfig.from_dict needs a dict, got {type(d).__name__}")
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ConfigError(f"DataConfig.from_dict: unknown fields {sorted(unknown)[:10]}")
        d = dict(d)
        try:
            d["future_times"] = tuple(d["future_times"])
            d["occupancy_classes"] = tuple(tuple(c) for c in d["occupancy_classes"])
            d["occupancy_class_names"] = tuple(d["occupancy_class_names"])
        except (KeyError, TypeError) as e:
            raise ConfigError(f"DataConfig.from_dict: a missing or malformed field ({e!r})"[:300]) from None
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
