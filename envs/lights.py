"""Traffic-light phases: a fixed cycle per intersection, vectorised over all lights.

Each intersection runs the cycle (x-axis approaches green, yellow, all-red pedestrian walk,
y-axis approaches green, yellow, all-red pedestrian walk), shifted by a per-intersection
offset. Only one axis ever has green, vehicles go straight or turn right, and pedestrians
cross during the exclusive walk phases, so no two green movements conflict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stopnet.errors import ConfigError
from stopnet.types import LightState


@dataclass(frozen=True)
class LightConfig:
    """Durations of the signal phases [s]."""

    green_s: float = 12.0  # [s]
    yellow_s: float = 3.0  # [s]
    walk_s: float = 7.0  # [s] all-red for vehicles, pedestrians cross

    def __post_init__(self) -> None:
        if min(self.green_s, self.yellow_s, self.walk_s) <= 0:
            raise ConfigError(f"LightConfig phase durations must be > 0 s, got {self}")

    @property
    def cycle_s(self) -> float:
        return 2 * (self.green_s + self.yellow_s + self.walk_s)


def group_states(config: LightConfig, t: float, offsets: np.ndarray) -> np.ndarray:
    """int8 [2 * I] LightState of every (intersection, axis) group at time ``t`` [s].

    Group ``x * 2 + axis``: axis 0 = approaches along x (east/west arms), axis 1 = along y.
    """
    g, y, w = config.green_s, config.yellow_s, config.walk_s
    ph = np.mod(t + offsets, config.cycle_s)  # [I]
    half = g + y + w
    out = np.full((offsets.size, 2), int(LightState.RED), np.int8)
    for axis in (0, 1):
        p = ph - axis * half
        out[:, axis] = np.where((p >= 0) & (p < g), int(LightState.GREEN), out[:, axis])
        out[:, axis] = np.where((p >= g) & (p < g + y), int(LightState.YELLOW), out[:, axis])
    return out.reshape(-1)


def walk_allowed(config: LightConfig, t: float, offsets: np.ndarray) -> np.ndarray:
    """bool [I]: pedestrians may start crossing at intersection i at time ``t`` [s]."""
    g, y, w = config.green_s, config.yellow_s, config.walk_s
    ph = np.mod(t + offsets, config.cycle_s)
    half = g + y + w
    # Stop starting to cross 2 s before the walk phase ends so crossings clear before green.
    return ((ph >= g + y) & (ph < half - 2.0)) | ((ph >= half + g + y) & (ph < 2 * half - 2.0))
