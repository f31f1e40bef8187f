"""Scenario families and suites: encounters inside the crowd where prediction decides the outcome.

``gymnasium.make("StopNetCrowd-v0", scenario_family="jaywalker", difficulty=0.5)`` runs one
family; the harness runs a *suite* (a named mix of families, ``--suite hard``). Each family is a
``envs.scenarios.scenario.Scenario`` subclass in ``envs.scenarios.families``; an episode is
reproducible from (family, seed, difficulty). See ``docs/scenarios.md`` for what each family
tests and how the suite was calibrated.
"""

from __future__ import annotations

from envs.scenarios.families import FAMILIES
from envs.scenarios.scenario import Scenario
from stopnet.errors import ConfigError

# Named mixes of families. "hard" (the main job's default) holds every family.
SUITES: dict[str, tuple[str, ...]] = {
    "hard": tuple(FAMILIES),
    "pedestrians": ("jaywalker", "ped_group", "right_turn_crosswalk", "crowd_dispersal"),
    "vehicles": ("unprotected_left", "red_light_runner", "cut_in", "cyclist_merge", "left_turn_across"),
    "nonlinear": ("jaywalker", "ped_group", "right_turn_crosswalk", "cut_in", "left_turn_across", "unprotected_left"),
}


def check_family(name: str) -> str:
    """``name`` if it is a family, else a ConfigError listing them."""
    if name not in FAMILIES:
        raise ConfigError(f"unknown scenario family {name!r}; choose one of {sorted(FAMILIES)}")
    return name


def suite_families(name: str) -> tuple[str, ...]:
    """The families of suite ``name`` (ConfigError listing the suites if unknown)."""
    if name not in SUITES:
        raise ConfigError(f"unknown suite {name!r}; choose one of {sorted(SUITES)}")
    return SUITES[name]


def make_scenario(family: str, difficulty: float = 0.5) -> Scenario:
    """A fresh episode of ``family`` at ``difficulty`` in [0, 1]."""
    check_family(family)
    if not (isinstance(difficulty, (int, float)) and 0.0 <= difficulty <= 1.0):
        raise ConfigError(f"difficulty must be a number in [0, 1], got {difficulty!r}")
    return FAMILIES[family](float(difficulty))


__all__ = ["FAMILIES", "SUITES", "Scenario", "check_family", "make_scenario", "suite_families"]
