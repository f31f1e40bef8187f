"""StopNetCrowd-v0 as a stable-baselines3 VecEnv whose predictor runs once per step for all N envs.

    venv = make_vec_env(4, "subproc", predictor, env_kwargs={"agents": 100}, seed=0)

Each env is made with ``observation="predicted_occupancy", defer_prediction=True`` (in its own
subprocess with ``vec="subproc"``, SB3's ``SubprocVecEnv``; in this process with ``"dummy"``): it
steps its world, builds the observation's current-occupancy and drivable channels, leaves the
predicted block 0 and returns the Scene its predictor reads in ``info["scene"]``. No env holds a
predictor (except one that reads the future, the oracle: the env builds its ``oracle_scene``).
``BatchedPrediction``, a VecEnvWrapper in this process, then predicts the N scenes with one
``stopnet.prediction.predict_batch`` (the StopNet predictor: one collate and one network forward of
batch size N) and writes each predicted block into the stacked observations in place
(``envs.observations.write_predicted``). Where an episode ended, SB3's auto-reset returns the new
episode's first observation and the last one in ``info["terminal_observation"]``; both scenes join
the same batch. The observations equal those of single envs that predict for themselves (a test
compares them), within the predictor's batch tolerance (exact for the rule-based predictors).
Scenes cross the process boundary through SubprocVecEnv's pipes (pickled between our own
processes; nothing is read from disk).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecEnvWrapper

from envs.observations import observed_occupancy, predictor_name, write_predicted
from envs.scenarios.schedule import EpisodeSchedule, ScheduledEpisodes
from stopnet.config import DataConfig
from stopnet.errors import ConfigError
from stopnet.prediction import Predictor, needs_future, predict_batch, warm_up
from stopnet.scene import Scene

VEC_KINDS = ("subproc", "dummy")
MONITOR_KEYS = ("collision", "progress_m")  # the last step's info values the Monitor adds to info["episode"]


class BatchedPrediction(VecEnvWrapper):
    """Fills the predicted block of N deferred-prediction envs' observations from one batched prediction.

    Args:
        venv: a VecEnv of StopNetCrowd-v0 envs made with ``defer_prediction=True``.
        predictor: the Predictor for every env (``predict_batch`` where it has one).
        data_config: the grid and classes of the observation (the envs').

    ``latency_ms`` is the wall time of the last batch's prediction [ms] (all N scenes together),
    ``predict_seconds`` and ``predicted_scenes`` their totals since it was made. ``scenes[i]`` is
    the Scene env i's last returned observation was made from (after an auto-reset: the new episode's).
    """

    def __init__(self, venv: VecEnv, predictor: Predictor, data_config: DataConfig) -> None:
        super().__init__(venv)
        self.predictor, self.data_config = predictor, data_config
        self.name = predictor_name(predictor)
        self.latency_ms = 0.0
        self.predict_seconds = 0.0
        self.predicted_scenes = 0
        self.scenes: list[Scene] = []

    def _fill(self, targets: list[np.ndarray], scenes: list[Scene]) -> None:
        """Write the prediction for ``scenes[k]`` into the uint8 observation ``targets[k]`` [C*T + C + 1, H, W]."""
        warm_up(self.predictor, scenes[0])  # one-off costs stay out of the timing
        t0 = time.perf_counter()
        predictions = predict_batch(self.predictor, scenes)
        dt = time.perf_counter() - t0
        self.latency_ms = dt * 1e3
        self.predict_seconds += dt
        self.predicted_scenes += len(scenes)
        for target, scene, prediction in zip(targets, scenes, predictions):
            write_predicted(target, observed_occupancy(prediction, scene, self.data_config, self.name))

    @staticmethod
    def _scene(info: dict, i: int) -> Scene:
        scene = info.pop("scene", None)
        if not isinstance(scene, Scene):
            raise ConfigError(
                f"BatchedPrediction: env {i} returned no info['scene']; make its envs with defer_prediction=True "
                "(envs.vector.make_vec_env does)"
            )
        return scene

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        reset_infos = list(self.venv.reset_infos)
        self.scenes = [self._scene(info, i) for i, info in enumerate(reset_infos)]
        self._fill([obs[i] for i in range(self.num_envs)], self.scenes)
        self.reset_infos = reset_infos
        return obs

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        reset_infos = list(self.venv.reset_infos)
        targets, scenes, current = [], [], []
        for i, info in enumerate(infos):
            scene = self._scene(info, i)
            if dones[i]:  # info's scene is the terminal observation's; the new episode's is in reset_infos
                current.append(self._scene(reset_infos[i], i))
                targets += [info["terminal_observation"], obs[i]]
                scenes += [scene, current[-1]]
            else:
                current.append(scene)
                targets.append(obs[i])
                scenes.append(scene)
        self._fill(targets, scenes)
        self.scenes = current
        self.reset_infos = reset_infos
        return obs, rewards, dones, infos


def make_vec_env(
    n_envs: int,
    vec: str,
    predictor: Predictor,
    env_kwargs: dict,
    wrap: Callable[[gym.Env], gym.Env] | None = None,
    seed: int | None = None,
    monitor: bool = True,
    schedule: EpisodeSchedule | None = None,
) -> BatchedPrediction:
    """N StopNetCrowd-v0 envs on predicted occupancy, predicted in one batch per step (module docstring).

    Args:
        n_envs: number of envs N (>= 1).
        vec: "subproc" (each env in its own process) or "dummy" (all in this process, one after another).
        predictor: the Predictor behind the observation (it runs here, never in the envs).
        env_kwargs: ``gymnasium.make`` options of every env (not observation, predictor, defer_prediction).
        wrap: applied to each env inside its process before the Monitor (e.g. an action mode,
            ``eval.sb3_actions.wrap_actions``); it must not read the predicted channels.
        seed: env i's first reset is seeded ``seed + i`` (SB3's ``VecEnv.seed``); None: unseeded.
        monitor: wrap each env in SB3's Monitor (episode return, length and ``MONITOR_KEYS`` in
            ``info["episode"]``).
        schedule: env i runs the schedule's episodes of env i (family and seed per reset,
            ``envs.scenarios.schedule``; its ``n_envs`` must be ``n_envs``); None: as ``seed`` says.
    """
    if vec not in VEC_KINDS:
        raise ConfigError(f"vec must be one of {list(VEC_KINDS)}, got {vec!r}")
    if not isinstance(n_envs, int) or n_envs < 1:
        raise ConfigError(f"n_envs must be a positive integer, got {n_envs!r}")
    taken = sorted({"observation", "predictor", "defer_prediction"} & set(env_kwargs))
    if taken:
        raise ConfigError(f"make_vec_env sets {taken} itself; leave them out of env_kwargs")
    data_config = env_kwargs.get("data_config") or getattr(predictor, "data_config", None)
    if not isinstance(data_config, DataConfig):
        raise ConfigError("make_vec_env needs a DataConfig: give env_kwargs['data_config'] or a predictor with one")
    kwargs = {
        **env_kwargs,
        "data_config": data_config,
        "observation": "predicted_occupancy",
        "defer_prediction": True,
        # An env needs the predictor only to know which scene it reads (the oracle: the future).
        "predictor": predictor if needs_future(predictor) else None,
    }

    if schedule is not None and schedule.n_envs != n_envs:
        raise ConfigError(f"the episode schedule is for {schedule.n_envs} envs, not n_envs={n_envs}")

    def env_fn(i: int) -> gym.Env:
        from envs.registration import register_envs

        register_envs()
        env = gym.make("StopNetCrowd-v0", **kwargs)
        if schedule is not None:
            env = ScheduledEpisodes(env, schedule, i)
        if wrap is not None:
            env = wrap(env)
        return Monitor(env, info_keywords=MONITOR_KEYS) if monitor else env

    fns = [functools.partial(env_fn, i) for i in range(n_envs)]
    venv: VecEnv = SubprocVecEnv(fns, start_method="spawn") if vec == "subproc" else DummyVecEnv(fns)
    if seed is not None:
        venv.seed(seed)
    return BatchedPrediction(venv, predictor, data_config)
