"""Training episodes drawn from a suite: which scenario family and seed each reset of each env gets.

A run of N envs numbers its episodes k = 0, 1, 2, ...: episode j of env i is k = i + N * j, of
family ``families[k % F]`` (so the run cycles through the suite's F families) and seed
``seed_start + k``. ``seed_start`` defaults to ``TRAIN_SEED_START`` (10**6), far from the seeds
the closed-loop harness evaluates (``--seed`` .. ``--seed + --episodes - 1``, 0 .. 2 by default),
so a trained policy is never scored on an episode it trained on. (family, seed) reproduces an
episode exactly, as in the harness: the env is reconfigured to the family and reset with the seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym

from envs.scenarios import check_family
from stopnet.errors import ConfigError

TRAIN_SEED_START = 10**6  # first training seed; the harness evaluates seeds from 0 on
MIN_TRAIN_SEED = 10**5  # training seeds below this could be evaluation seeds of a long sweep


@dataclass(frozen=True)
class EpisodeSchedule:
    """Family and seed of every episode of a run of ``n_envs`` envs (module docstring).

    Attributes:
        families: scenario families to cycle through; ``(None,)`` is the plain crowd.
        seed_start: seed of the run's first episode (>= ``MIN_TRAIN_SEED``).
        n_envs: envs N of the run.
    """

    families: tuple[str | None, ...] = (None,)
    seed_start: int = TRAIN_SEED_START
    n_envs: int = 1

    def __post_init__(self) -> None:
        if not self.families:
            raise ConfigError("EpisodeSchedule needs at least one family (None: the plain crowd)")
        for f in self.families:
            if f is not None:
                check_family(f)
        if not isinstance(self.seed_start, int) or self.seed_start < MIN_TRAIN_SEED:
            raise ConfigError(
                f"training seeds start at {self.seed_start!r}; they must be an integer >= {MIN_TRAIN_SEED} so no "
                "training episode is one the closed-loop harness evaluates (seeds from 0 on)"
            )
        if not isinstance(self.n_envs, int) or self.n_envs < 1:
            raise ConfigError(f"EpisodeSchedule.n_envs must be a positive integer, got {self.n_envs!r}")

    def episode(self, env_index: int, j: int) -> tuple[str | None, int]:
        """(family, seed) of episode ``j`` (0 = the first) of env ``env_index``."""
        k = env_index + self.n_envs * j
        return self.families[k % len(self.families)], self.seed_start + k

    def to_dict(self) -> dict:
        return {"families": list(self.families), "seed_start": self.seed_start, "n_envs": self.n_envs}


class ScheduledEpisodes(gym.Wrapper):
    """StopNetCrowd-v0 whose every ``reset`` runs the schedule's next episode of env ``env_index``.

    The seed passed to ``reset`` is ignored (SB3 passes its own to the first reset): the schedule's
    decides. ``episodes`` counts the resets so far; ``continue_from(episode_in_progress)`` makes a
    resumed run restart the episode a saved one was in.
    """

    def __init__(self, env: gym.Env, schedule: EpisodeSchedule, env_index: int) -> None:
        super().__init__(env)
        if not 0 <= env_index < schedule.n_envs:
            raise ConfigError(f"env_index {env_index} is not one of the schedule's {schedule.n_envs} envs")
        self.schedule, self.env_index = schedule, env_index
        self.episodes = 0

    @property
    def episode_in_progress(self) -> int:
        """Index j of this env's episode now (0 before the first reset)."""
        return max(self.episodes - 1, 0)

    def continue_from(self, episodes: int) -> None:
        """Make the next reset this env's scheduled episode ``episodes`` (0 = its first): resumes a run."""
        if not isinstance(episodes, int) or episodes < 0:
            raise ConfigError(f"continue_from needs an episode count >= 0, got {episodes!r}")
        self.episodes = episodes

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        family, episode_seed = self.schedule.episode(self.env_index, self.episodes)
        self.episodes += 1
        u = self.env.unwrapped
        if u.config["scenario_family"] != family:
            u.configure({"scenario_family": family})  # rebuilt at this reset (~0.1 s)
        obs, info = self.env.reset(seed=episode_seed, options=options)
        info["family"], info["seed"] = family, episode_seed
        return obs, info
