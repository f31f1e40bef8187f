"""Run a sweep of closed-loop episodes: in this process, in a process pool, or as Ray tasks.

``run_sweep(specs, on_done, workers, threads, ray_address=None)`` is the one place that runs the
episodes of ``eval.closed_loop``; each executor calls ``on_done(row)`` as soon as an episode
finishes (in finishing order, not spec order), so the caller can write every row at once.

* ``workers <= 1`` and no Ray: in this process, one after the other.
* ``workers > 1``: a process pool (fork where available). A worker that dies (segfault, OOM
  kill) breaks the pool: its in-flight episodes become error rows and a fresh pool takes the rest.
* ``ray_address``: one Ray task per episode (``ray.remote`` on ``run_episode``), each reserving
  ``threads`` CPUs and running torch on ``threads`` threads. ``"auto"`` connects to the cluster
  running on this machine (or at ``RAY_ADDRESS``) and, if there is none, starts a local one;
  any other value is a cluster address (``HOST:6379`` or ``ray://HOST:10001``). A Ray runtime
  this process has already initialised is used as it is. Results are taken as they finish
  (``ray.wait``); a task whose worker dies (node lost, OOM kill) becomes an error row and is not
  retried (``max_retries=0``): ``--resume`` reruns exactly the episodes without an "ok" row. The
  cluster's nodes must import this project (``pip install .[ray]`` on each).

Ray is an optional extra (``pip install .[ray]``), imported only when ``ray_address`` is given.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing as mp
import sys
from collections.abc import Callable, Sequence

from tqdm import tqdm

from eval import closed_loop_episode
from eval.closed_loop_episode import EpisodeSpec
from stopnet.errors import ConfigError

log = logging.getLogger("eval.sweep_runner")

OnDone = Callable[[dict], None]


def set_threads(threads: int) -> None:
    """torch threads of this process (the episodes' predictors and the latency benchmark)."""
    import torch

    torch.set_num_threads(threads)


def error_row(spec: EpisodeSpec, why: str) -> dict:
    """The row of an episode whose worker died before it could return one (``status: "error"``)."""
    return {**spec.identity(), "status": "error", "error": why}


def run_sweep(
    specs: Sequence[EpisodeSpec],
    on_done: OnDone,
    workers: int,
    threads: int,
    ray_address: str | None = None,
) -> None:
    """Run every spec (see the module docstring); ``on_done(row)`` after each episode, a progress bar on stderr.

    Args:
        specs: the episodes to run.
        on_done: called in this process with each finished episode's row (``run_episode``'s dict).
        workers: processes of the pool (1 = in this process); unused with Ray.
        threads: torch threads per process or Ray task (and CPUs each Ray task reserves).
        ray_address: None (no Ray), "auto" or a cluster address.
    """
    bar = tqdm(total=len(specs), desc="episodes", unit="ep", file=sys.stderr, position=0)
    steps = tqdm(desc="env steps", unit="step", file=sys.stderr, position=1)

    def done(row: dict) -> None:
        on_done(row)
        bar.update()

    try:
        if not specs:
            return
        if ray_address is not None:
            _run_ray(specs, done, threads, ray_address)
        elif workers <= 1:
            set_threads(threads)
            closed_loop_episode.STEP_HOOK = steps.update
            try:
                for s in specs:
                    done(closed_loop_episode.run_episode(s))
            finally:
                closed_loop_episode.STEP_HOOK = None
        else:
            _run_pool(specs, done, workers, threads, steps)
    finally:
        steps.close()
        bar.close()


# ---------------------------------------------------------------------- process pool
def _init_pool_worker(threads: int, counter) -> None:
    """A pool worker: torch threads, and every env step counted in the shared ``counter``."""
    set_threads(threads)

    def count() -> None:
        with counter.get_lock():
            counter.value += 1

    closed_loop_episode.STEP_HOOK = count


def _run_pool(specs: Sequence[EpisodeSpec], done: OnDone, workers: int, threads: int, steps: tqdm) -> None:
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    counter = ctx.Value("q", 0)
    todo = list(specs)
    while todo:
        with cf.ProcessPoolExecutor(workers, ctx, initializer=_init_pool_worker, initargs=(threads, counter)) as pool:
            waiting = {pool.submit(closed_loop_episode.run_episode, s): s for s in todo}
            todo = []
            while waiting:
                finished, _ = cf.wait(waiting, timeout=0.5, return_when=cf.FIRST_COMPLETED)
                steps.update(counter.value - steps.n)  # the steps move within long episodes too
                for fut in finished:
                    spec = waiting.pop(fut)
                    try:
                        row = fut.result()
                    except cf.process.BrokenProcessPool as e:
                        row = error_row(spec, f"worker process died: {e}")
                    done(row)


# ---------------------------------------------------------------------- Ray
def import_ray():
    """The ``ray`` module; ConfigError naming the extra to install when it is missing."""
    try:
        import ray
    except ImportError as e:
        raise ConfigError(
            "--ray needs Ray, an optional extra of this project: pip install .[ray] (or pip install 'ray>=2.9')"
        ) from e
    return ray


def connect(ray, address: str) -> str:
    """Initialise Ray for ``address`` ("auto" or a cluster address); a sentence saying what it connected to."""
    if ray.is_initialized():
        how = "using the Ray runtime already initialised in this process"
    elif address == "auto":
        try:
            ray.init(address="auto", logging_level=logging.WARNING)
            how = "connected to the running Ray cluster"
        except ConnectionError:
            ray.init(include_dashboard=False, logging_level=logging.WARNING)
            how = "no running Ray cluster found: started a local one"
    else:
        try:
            ray.init(address=address, logging_level=logging.WARNING)
        except ConnectionError as e:
            raise ConfigError(f"--ray {address}: no Ray cluster answers there ({e})") from e
        how = f"connected to the Ray cluster at {address}"
    cpus = int(ray.cluster_resources().get("CPU", 0))
    return f"{how} ({cpus} CPUs)"


def _ray_episode(spec: EpisodeSpec, threads: int) -> dict:
    """One episode inside a Ray task, torch on ``threads`` threads."""
    set_threads(threads)
    return closed_loop_episode.run_episode(spec)


def _run_ray(specs: Sequence[EpisodeSpec], done: OnDone, threads: int, address: str) -> None:
    ray = import_ray()
    log.warning("ray: %s; %d episodes as tasks of %d CPU(s) each", connect(ray, address), len(specs), threads)
    task = ray.remote(num_cpus=threads, max_retries=0)(_ray_episode)
    pending = {task.remote(s, threads): s for s in specs}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            spec = pending.pop(ref)
            try:
                row = ray.get(ref)
            except ray.exceptions.RayError as e:  # the worker or its node died; run_episode itself never raises
                row = error_row(spec, f"ray task died: {type(e).__name__}: {e}")
            done(row)
