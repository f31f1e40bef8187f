"""StopNetCrowd-v0 as a stable-baselines3 VecEnv whose predictor runs once per step for a batch of envs.

    venv = make_vec_env(8, "workers", functools.partial(make_predictor, "stopnet"), env_kwargs={"agents": 100})
    venv = make_vec_env(4, "subproc", predictor, env_kwargs={"agents": 100}, seed=0)

Each env is made with ``observation="predicted_occupancy", defer_prediction=True``: it steps its
world, builds the observation's current-occupancy and drivable channels, leaves the predicted block
0 and returns the Scene its predictor reads in ``info["scene"]``. No env holds a predictor (except
one that reads the future, the oracle: the env builds its ``oracle_scene``). ``BatchedPrediction``,
a VecEnvWrapper, then predicts the envs' scenes with one ``stopnet.prediction.predict_batch`` (the
StopNet predictor: one collate and one network forward for all of them) and writes each predicted
block into the stacked observations in place (``envs.observations.write_predicted``). Where an
episode ended, SB3's auto-reset returns the new episode's first observation and the last one in
``info["terminal_observation"]``; both scenes join the same batch. The observations equal those of
single envs that predict for themselves (a test compares them), within the predictor's batch
tolerance (exact for the rule-based predictors).

Where the work runs (``vec``):

* ``"workers"`` (the fastest on a multi-core CPU): the N envs are split into groups, one per worker
  process (``envs.workers.WorkerVecEnv``); each worker steps its envs, predicts their scenes in one
  batch with its own copy of the predictor and applies ``wrap_vec``, so every core steps envs and
  predicts at once.
* ``"subproc"``: each env in its own process (SB3's ``SubprocVecEnv``), all N scenes predicted in
  one batch in this process, while the envs wait.
* ``"dummy"``: everything in this process, one env after another.

Scenes and observations cross the process boundaries through pipes (pickled between our own
processes; nothing is read from disk).
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecEnvWrapper

from envs.observations import observed_occupancy, predictor_name, write_predicted
from envs.scenarios.schedule import EpisodeSchedule, ScheduledEpisodes
from envs.workers import WorkerVecEnv
from stopnet.config import DataConfig
from stopnet.errors import ConfigError
from stopnet.prediction import Predictor, needs_future, predict_batch, warm_up
from stopnet.scene import Scene

VEC_KINDS = ("workers", "subproc", "dummy")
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
    predictor: Predictor | Callable[[], Predictor],
    env_kwargs: dict,
    wrap: Callable[[gym.Env], gym.Env] | None = None,
    seed: int | None = None,
    monitor: bool = True,
    schedule: EpisodeSchedule | None = None,
    wrap_vec: Callable[[BatchedPrediction], VecEnv] | None = None,
    workers: int | None = None,
) -> VecEnv:
    """N StopNetCrowd-v0 envs on predicted occupancy, predicted in one batch per step (module docstring).

    Args:
        n_envs: number of envs N (>= 1).
        vec: "workers" (the envs in ``workers`` processes, each with its own predictor and batch;
            ``envs.workers``), "subproc" (each env in its own process, one batch predicted here) or
            "dummy" (all in this process, one after another).
        predictor: the Predictor behind the observation, or a zero-argument callable that builds it
            (``vec="workers"`` needs one that pickles, e.g. a ``functools.partial``: every worker
            builds its own; the other kinds call it once here).
        env_kwargs: ``gymnasium.make`` options of every env (not observation, predictor, defer_prediction).
        wrap: applied to each env inside its process before the Monitor (e.g. an action mode,
            ``eval.sb3_actions.wrap_actions``); it must not read the predicted channels.
        seed: env i's first reset is seeded ``seed + i`` (SB3's ``VecEnv.seed``); None: unseeded.
        monitor: wrap each env in SB3's Monitor (episode return, length and ``MONITOR_KEYS`` in
            ``info["episode"]``).
        schedule: env i runs the schedule's episodes of env i (family and seed per reset,
            ``envs.scenarios.schedule``; its ``n_envs`` must be ``n_envs``); None: as ``seed`` says.
        wrap_vec: applied to the BatchedPrediction of the envs (of each worker's envs with
            ``"workers"``; e.g. ``eval.sb3_actions.wrap_vec_actions``); picklable for "workers".
        workers: processes of ``vec="workers"`` (default: the CPUs, at most N); envs are split
            among them as evenly as possible, each worker running torch on CPUs / workers threads.

    Returns:
        the VecEnv: ``wrap_vec(BatchedPrediction)``, or a ``envs.workers.WorkerVecEnv`` of those.
        ``prediction_totals(venv)`` reads its prediction time either way.
    """
    if vec not in VEC_KINDS:
        raise ConfigError(f"vec must be one of {list(VEC_KINDS)}, got {vec!r}")
    if not isinstance(n_envs, int) or n_envs < 1:
        raise ConfigError(f"n_envs must be a positive integer, got {n_envs!r}")
    taken = sorted({"observation", "predictor", "defer_prediction"} & set(env_kwargs))
    if taken:
        raise ConfigError(f"make_vec_env sets {taken} itself; leave them out of env_kwargs")
    if schedule is not None and schedule.n_envs != n_envs:
        raise ConfigError(f"the episode schedule is for {schedule.n_envs} envs, not n_envs={n_envs}")
    if vec == "workers":
        if not _builds_predictor(predictor):
            raise ConfigError(
                "make_vec_env(vec='workers') needs a picklable callable that builds the predictor (each worker "
                "loads its own), e.g. functools.partial(stopnet.prediction.make_predictor, 'stopnet', model='crowd')"
            )
        cpus = os.cpu_count() or 1
        workers = min(n_envs, cpus) if workers is None else workers
        if not isinstance(workers, int) or not 1 <= workers <= n_envs:
            raise ConfigError(f"workers must be an integer in [1, n_envs={n_envs}], got {workers!r}")
        groups = np.array_split(np.arange(n_envs), workers)
        threads = max(1, cpus // workers)
        make = [
            _EnvGroup([int(i) for i in g], predictor, env_kwargs, wrap, monitor, schedule, wrap_vec, threads)
            for g in groups
        ]
        venv: VecEnv = WorkerVecEnv(make)
    else:
        group = _EnvGroup(list(range(n_envs)), predictor, env_kwargs, wrap, monitor, schedule, wrap_vec)
        venv = group(subproc=vec == "subproc")
    if seed is not None:
        venv.seed(seed)
    return venv


class _EnvGroup:
    """Builds envs ``indices`` of ``make_vec_env`` as one VecEnv: the envs (in this process, or each in
    its own subprocess), one BatchedPrediction over them, then ``wrap_vec``. Picklable when its
    parts are, so a worker of ``vec="workers"`` builds its group itself."""

    def __init__(self, indices, predictor, env_kwargs, wrap, monitor, schedule, wrap_vec, threads=None) -> None:
        self.indices, self.predictor, self.env_kwargs = indices, predictor, env_kwargs
        self.wrap, self.monitor, self.schedule, self.wrap_vec, self.threads = wrap, monitor, schedule, wrap_vec, threads

    def __call__(self, subproc: bool = False) -> VecEnv:
        if self.threads is not None:  # in a worker: its share of the CPUs
            import torch

            torch.set_num_threads(self.threads)
        predictor = self.predictor() if _builds_predictor(self.predictor) else self.predictor
        data_config = self.env_kwargs.get("data_config") or getattr(predictor, "data_config", None)
        if not isinstance(data_config, DataConfig):
            raise ConfigError("make_vec_env needs a DataConfig: give env_kwargs['data_config'] or a predictor with one")
        kwargs = {
            **self.env_kwargs,
            "data_config": data_config,
            "observation": "predicted_occupancy",
            "defer_prediction": True,
            # An env needs the predictor only to know which scene it reads (the oracle: the future).
            "predictor": predictor if needs_future(predictor) else None,
        }
        fns = [functools.partial(_make_env, i, kwargs, self.schedule, self.wrap, self.monitor) for i in self.indices]
        envs: VecEnv = SubprocVecEnv(fns, start_method="spawn") if subproc else DummyVecEnv(fns)
        venv = BatchedPrediction(envs, predictor, data_config)
        return venv if self.wrap_vec is None else self.wrap_vec(venv)


def _builds_predictor(predictor) -> bool:
    """Whether make_vec_env's ``predictor`` is a callable that builds one rather than a Predictor."""
    return callable(predictor) and not hasattr(predictor, "predict")


def _make_env(i: int, kwargs: dict, schedule, wrap, monitor: bool) -> gym.Env:
    """Env i of a make_vec_env VecEnv (in whichever process steps it)."""
    from envs.registration import register_envs

    register_envs()
    env = gym.make("StopNetCrowd-v0", **kwargs)
    if schedule is not None:
        env = ScheduledEpisodes(env, schedule, i)
    if wrap is not None:
        env = wrap(env)
    return Monitor(env, info_keywords=MONITOR_KEYS) if monitor else env


def prediction_totals(venv: VecEnv) -> tuple[float, int]:
    """(Seconds spent predicting, scenes predicted) since the VecEnv was made, over all its BatchedPredictions
    (the workers' too); seconds are summed over workers, so they are CPU time, not wall time."""
    while venv is not None and not isinstance(venv, (BatchedPrediction, WorkerVecEnv)):
        venv = getattr(venv, "venv", None)
    if venv is None:
        raise ConfigError("prediction_totals: no BatchedPrediction in this VecEnv (make it with make_vec_env)")
    if isinstance(venv, WorkerVecEnv):
        return float(sum(venv.worker_attr("predict_seconds"))), int(sum(venv.worker_attr("predicted_scenes")))
    return venv.predict_seconds, venv.predicted_scenes
