"""Several VecEnvs, each in its own worker process, as one stable-baselines3 VecEnv.

    venv = WorkerVecEnv([make_group_0, make_group_1])   # each a picklable callable -> VecEnv

SB3's ``SubprocVecEnv`` puts one env in each process and leaves the rest of the step in this one;
here each worker builds a whole VecEnv (``envs.vector.make_vec_env`` uses it for a group of envs
with its own batched predictor and action wrappers) and steps it, so the envs, their batched
prediction and whatever wraps them run in every worker at once. On 2 cores with StopNet occupancy
at 100 agents, 8 envs in 2 workers (4 each, one batch of 4 per worker and step) step 1.45x as many
envs per second as 8 SubprocVecEnv processes with one batch of 8 predicted in the main process,
where the envs waited for the prediction and the prediction for the envs (158 vs 109 a second;
eval/results/bench/sb3_throughput.md).

The workers' envs are numbered in worker order: worker k holds envs ``offsets[k] ..
offsets[k + 1] - 1``. ``seed(s)`` gives env i the seed ``s + i``, as every SB3 VecEnv does;
``get_attr`` / ``set_attr`` / ``env_method`` reach the envs by these global indices, and
``worker_attr(name)`` reads an attribute of each worker's VecEnv (e.g. a wrapper's timing). An
exception in a worker is raised here as itself (its class and message; the worker's traceback is
logged there), a worker that died (killed, out of memory) is a ``WorkerError`` naming it and its
exit code, and either way the VecEnv is closed. Steps, observations and infos cross the pipes pickled
between our own processes; nothing is read from disk.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper

from stopnet.errors import ConfigError, StopNetError

log = logging.getLogger("envs.workers")


class WorkerError(StopNetError):
    """A worker process of a WorkerVecEnv died (killed, out of memory) instead of replying."""


def _worker(remote, parent_remote, make_venv: CloudpickleWrapper) -> None:
    """Build one VecEnv and serve commands on ``remote`` until "close" (replies: ("ok", value) or ("error", exc))."""
    parent_remote.close()
    venv = None
    while True:
        try:
            cmd, data = remote.recv()
        except (EOFError, KeyboardInterrupt):
            break
        try:
            if cmd == "make":
                venv = make_venv.var()
                reply: Any = (venv.num_envs, venv.observation_space, venv.action_space)
            elif cmd == "step":
                venv.step_async(data)
                obs, rewards, dones, infos = venv.step_wait()
                reply = (obs, rewards, dones, list(infos), list(venv.reset_infos))
            elif cmd == "reset":
                inner = venv
                while isinstance(inner, VecEnvWrapper):
                    inner = inner.venv
                inner._seeds, inner._options = list(data[0]), list(data[1])  # SB3's per-env reset arguments
                obs = venv.reset()
                reply = (obs, list(venv.reset_infos))
            elif cmd == "get_attr":
                reply = venv.get_attr(data[0], data[1])
            elif cmd == "set_attr":
                venv.set_attr(data[0], data[1], data[2])
                reply = [None] * len(data[2])
            elif cmd == "env_method":
                name, args, kwargs, indices = data
                reply = venv.env_method(name, *args, indices=indices, **kwargs)
            elif cmd == "env_is_wrapped":
                reply = venv.env_is_wrapped(data[0], data[1])
            elif cmd == "worker_attr":
                reply = getattr(venv, data)
            elif cmd == "close":
                if venv is not None:
                    venv.close()
                remote.send(("ok", None))
                break
            else:
                raise ConfigError(f"WorkerVecEnv worker: unknown command {cmd!r}")
            remote.send(("ok", reply))
        except Exception as e:  # sent to the main process, which raises it
            log.exception("WorkerVecEnv worker: %s failed", cmd)
            try:
                remote.send(("error", e))
            except Exception:  # an exception that does not pickle: its class name and message
                remote.send(("error", RuntimeError(f"{type(e).__name__}: {e}")))
    remote.close()


class WorkerVecEnv(VecEnv):
    """The VecEnvs that ``make_venvs`` build, one per worker process, as one VecEnv (module docstring).

    Args:
        make_venvs: one picklable zero-argument callable per worker, returning that worker's VecEnv;
            all must have the same observation and action spaces.
        start_method: multiprocessing start method (default "spawn": torch and numba are not fork-safe).
    """

    def __init__(self, make_venvs: Sequence[Callable[[], VecEnv]], start_method: str = "spawn") -> None:
        if not make_venvs:
            raise ConfigError("WorkerVecEnv needs at least one worker")
        ctx = mp.get_context(start_method)
        self.remotes, self.processes, self.closed = [], [], False
        for make in make_venvs:
            remote, work_remote = ctx.Pipe()
            process = ctx.Process(target=_worker, args=(work_remote, remote, CloudpickleWrapper(make)), daemon=True)
            process.start()
            work_remote.close()
            self.remotes.append(remote)
            self.processes.append(process)
        for k in range(len(self.remotes)):  # every worker builds its VecEnv at once
            self._send(k, ("make", None))
        shapes = self._gather()
        counts = [n for n, _, _ in shapes]
        _, observation_space, action_space = shapes[0]
        for k, (_, obs_space, act_space) in enumerate(shapes):
            if obs_space != observation_space or act_space != action_space:
                self.close()
                raise ConfigError(f"WorkerVecEnv: worker {k}'s spaces differ from worker 0's")
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(int)
        super().__init__(int(self.offsets[-1]), observation_space, action_space)

    # ------------------------------------------------------------------ plumbing
    def _gather(self, remotes=None) -> list:
        """Each worker's reply, in order; a worker's exception is raised here after closing every worker,
        a worker that died is a WorkerError naming it and its exit code."""
        replies = []
        for remote in self.remotes if remotes is None else remotes:
            try:
                replies.append(remote.recv())
            except (EOFError, ConnectionResetError):
                self._died(self.remotes.index(remote))
        for status, value in replies:
            if status == "error":
                self.close()
                raise value
        return [value for _, value in replies]

    def _send(self, k: int, message: tuple) -> None:
        try:
            self.remotes[k].send(message)
        except (BrokenPipeError, ConnectionResetError):
            self._died(k)

    def _died(self, k: int) -> None:
        """Close every worker and raise the WorkerError of worker k, which is gone."""
        self.processes[k].join(timeout=5)
        code = self.processes[k].exitcode
        self.close()
        raise WorkerError(f"WorkerVecEnv: worker {k} exited (exit code {code}) before replying") from None

    def _slices(self) -> list[slice]:
        return [slice(a, b) for a, b in zip(self.offsets[:-1], self.offsets[1:])]

    def _locate(self, indices) -> list[tuple[int, int]]:
        """Global env indices -> [(worker, local index)], in the order given."""
        out = []
        for i in self._get_indices(indices):
            if not 0 <= i < self.num_envs:
                raise ConfigError(f"WorkerVecEnv: env index {i} out of range [0, {self.num_envs})")
            k = int(np.searchsorted(self.offsets, i, side="right") - 1)
            out.append((k, int(i - self.offsets[k])))
        return out

    def _per_env(self, cmd: str, indices, make_data: Callable[[list[int]], Any]) -> list:
        """Run ``cmd`` on the envs ``indices`` (each worker once, on its local indices); one value per env,
        in the order of ``indices``."""
        where = self._locate(indices)
        groups: dict[int, list[int]] = {}
        for k, local in where:
            groups.setdefault(k, []).append(local)
        for k, local in groups.items():
            self._send(k, (cmd, make_data(local)))
        replies = dict(zip(groups, self._gather([self.remotes[k] for k in groups])))
        taken = {k: iter(values) for k, values in replies.items()}
        return [next(taken[k]) for k, _ in where]

    # ------------------------------------------------------------------ VecEnv API
    def reset(self):
        for k, sl in enumerate(self._slices()):
            self._send(k, ("reset", (self._seeds[sl], self._options[sl])))
        replies = self._gather()
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [info for _, infos in replies for info in infos]
        return np.concatenate([obs for obs, _ in replies])

    def step_async(self, actions: np.ndarray) -> None:
        for k, sl in enumerate(self._slices()):
            self._send(k, ("step", actions[sl]))

    def step_wait(self):
        replies = self._gather()
        obs, rewards, dones, infos, reset_infos = zip(*replies)
        self.reset_infos = [info for group in reset_infos for info in group]
        infos = [info for group in infos for info in group]
        return np.concatenate(obs), np.concatenate(rewards), np.concatenate(dones), infos

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for remote in self.remotes:
            try:
                remote.send(("close", None))
                remote.recv()
            except (BrokenPipeError, EOFError, OSError):
                pass
        for process in self.processes:
            process.join(timeout=10)
            if process.is_alive():
                process.terminate()

    def get_attr(self, attr_name: str, indices=None) -> list:
        return self._per_env("get_attr", indices, lambda local: (attr_name, local))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        self._per_env("set_attr", indices, lambda local: (attr_name, value, local))

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        return self._per_env("env_method", indices, lambda local: (method_name, method_args, method_kwargs, local))

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return self._per_env("env_is_wrapped", indices, lambda local: (wrapper_class, local))

    def worker_attr(self, name: str) -> list:
        """``getattr(worker_venv, name)`` of every worker's VecEnv, in worker order (through its wrappers)."""
        for k in range(len(self.remotes)):
            self._send(k, ("worker_attr", name))
        return self._gather()
