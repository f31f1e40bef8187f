"""SB3 training throughput on StopNetCrowd-v0's predicted occupancy: env steps per second, N envs batched.

    python -m eval.sb3_throughput --out eval/results/bench

For every agent count (``--agents``, default 100 and 200), predictor (``--predictors``: the bundled
StopNet model and constant velocity), number of envs N (``--n-envs``, default 1, 2, 4, 8) and VecEnv
kind (``--vec``, default workers and subproc, side by side; N = 1 runs in this process), one VecEnv is
built as ``python -m eval.train_sb3 --n-envs N --vec VEC`` builds it (``envs.vector``: the envs'
scenes predicted in one batch per step, per worker with ``workers``) and measured twice:

* **rollout**: ``--rollout-steps`` env steps (summed over the N envs) with random actions: env
  step, batched prediction and observation, no policy. Also the prediction's share (CPU ms per env
  step, summed over the workers).
* **ppo**: one PPO rollout + update of about ``--ppo-steps`` env steps (``--n-steps`` =
  ppo-steps / N per env) with train_sb3's defaults except ``--obs-pool`` (default 4 here, see
  eval/README.md) and ``--n-epochs``: the policy's forward passes, the rollout and the update.

Steps per second are env steps (all N envs together) per wall second, after an untimed reset and
warm-up. Prints a table; writes OUT/sb3_throughput.json (rows, settings, ``hardware`` from
``stopnet.fast.hardware_record``) and OUT/sb3_throughput.md. Torch runs ``--threads`` threads in this
process (the policy; the prediction of subproc), CPUs / workers in each worker.
"""

from __future__ import annotations

from eval._threads import OMP_WAIT_POLICY  # first: it sets OMP_WAIT_POLICY before torch loads OpenMP

# isort: split

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from envs.vector import VEC_KINDS, prediction_totals
from eval import train_sb3
from planners.action_modes import ACTION_MODES
from stopnet.cli import int_list, name_list, positive_int, run_main
from stopnet.fast import hardware_record
from stopnet.scene_io import atomic_write_text

log = logging.getLogger("eval.sb3_throughput")
PREDICTORS = ("stopnet", "constant_velocity")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.sb3_throughput", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--agents", type=int_list(), default=(100, 200), help="background agents (default 100,200)")
    p.add_argument("--n-envs", type=int_list(), default=(1, 2, 4, 8), help="numbers of envs N (default 1,2,4,8)")
    p.add_argument(
        "--predictors",
        default=",".join(PREDICTORS),
        help="predictors behind the observation (default stopnet,constant_velocity)",
    )
    p.add_argument(
        "--vec",
        type=vec_kinds,
        default=("workers", "subproc"),
        help=f"VecEnv kinds for N > 1, each measured ({', '.join(VEC_KINDS)}; default workers,subproc)",
    )
    p.add_argument("--rollout-steps", type=positive_int, default=160, help="env steps per rollout row (default 160)")
    p.add_argument("--ppo-steps", type=positive_int, default=256, help="env steps per ppo row (default 256)")
    p.add_argument("--obs-pool", type=positive_int, default=4, help="train_sb3 --obs-pool of the ppo rows (default 4)")
    p.add_argument(
        "--n-epochs", type=positive_int, default=10, help="train_sb3 --n-epochs of the ppo rows (default 10)"
    )
    p.add_argument(
        "--action",
        choices=ACTION_MODES,
        default="continuous",
        help="train_sb3 --action of every row (default continuous; residual plans with the occupancy planner)",
    )
    p.add_argument(
        "--workers", type=positive_int, default=None, help="train_sb3 --workers of the workers rows (default: the CPUs)"
    )
    p.add_argument("--no-ppo", action="store_true", help="rollout rows only")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--note", default="", help="a note stored with the results (e.g. what else ran on the machine)")
    p.add_argument("--out", type=Path, default=Path("eval/results/bench"), help="output folder (default %(default)s)")
    return p


def vec_kinds(text: str) -> tuple[str, ...]:
    """An argparse type: comma-separated VecEnv kinds of ``envs.vector.VEC_KINDS``."""
    kinds = name_list(text)
    bad = [k for k in kinds if k not in VEC_KINDS]
    if not kinds or bad:
        raise argparse.ArgumentTypeError(f"must be VecEnv kinds among {', '.join(VEC_KINDS)}, got {text!r}")
    return kinds


def _train_args(agents: int, predictor: str, n_envs: int, vec: str, n_steps: int, a: argparse.Namespace):
    argv = ["--agents", str(agents), "--predictor", predictor, "--n-envs", str(n_envs), "--vec", vec]
    argv += ["--action", a.action]
    if vec == "workers" and a.workers is not None:
        argv += ["--workers", str(min(a.workers, n_envs))]
    argv += ["--n-steps", str(n_steps), "--obs-pool", str(a.obs_pool), "--n-epochs", str(a.n_epochs)]
    argv += ["--timesteps", str(n_steps * n_envs), "--out", tempfile.mkdtemp(prefix="sb3_throughput_")]
    return train_sb3.build_parser().parse_args(argv)


def measure(agents: int, predictor: str, n_envs: int, vec: str, a: argparse.Namespace) -> dict:
    """One row: rollout and (unless --no-ppo) PPO env steps per second for this setting (N = 1: "dummy")."""
    n_steps = max(2, a.ppo_steps // n_envs)
    args = _train_args(agents, predictor, n_envs, vec, n_steps, a)
    t_build = time.perf_counter()
    model, venv, _ = train_sb3.build_model(args)
    venv.reset()
    actions = lambda: np.stack([venv.action_space.sample() for _ in range(n_envs)])  # noqa: E731
    for _ in range(2):  # warm-up: the predictor's one-off costs, first-touch allocations
        venv.step(actions())
    build_s = time.perf_counter() - t_build
    p0, s0 = prediction_totals(venv)
    steps = max(1, a.rollout_steps // n_envs)
    t0 = time.perf_counter()
    for _ in range(steps):
        venv.step(actions())
    rollout_s = time.perf_counter() - t0
    p1, s1 = prediction_totals(venv)
    env_steps = steps * n_envs
    row = {
        "agents": agents,
        "predictor": predictor,
        "n_envs": n_envs,
        "vec": vec,
        "rollout_env_steps": env_steps,
        "rollout_steps_per_s": env_steps / rollout_s,
        "predict_ms_per_env_step": (p1 - p0) * 1e3 / max(1, s1 - s0),
        "setup_s": build_s,
    }
    if not a.no_ppo:
        t0 = time.perf_counter()
        model.learn(total_timesteps=n_steps * n_envs, reset_num_timesteps=True)
        ppo_s = time.perf_counter() - t0
        row.update(
            ppo_env_steps=int(model.num_timesteps),
            ppo_steps_per_s=model.num_timesteps / ppo_s,
            ppo_n_steps=n_steps,
            ppo_n_epochs=a.n_epochs,
            obs_pool=a.obs_pool,
        )
    venv.close()
    return row


def markdown(doc: dict) -> str:
    hw = doc["hardware"]
    lines = [
        "# SB3 throughput on StopNetCrowd-v0 (env steps per second)",
        "",
        f"`{doc['command']}` on {hw['cpu_model']} ({hw['cpu_capability']}), {doc['cpus']} CPUs, torch threads "
        f"{hw['threads']}, fast path {hw['fast_path_dtype']}, action {doc['settings'].get('action', 'continuous')}.",
        *(["", f"Note: {doc['note']}"] if doc["note"] else []),
        "",
        "| agents | predictor | N | vec | rollout steps/s | predict ms / env step | ppo steps/s |",
        "| ---: | --- | ---: | --- | ---: | ---: | ---: |",
    ]
    for r in doc["rows"]:
        ppo = f"{r['ppo_steps_per_s']:.1f}" if "ppo_steps_per_s" in r else "-"
        lines.append(
            f"| {r['agents']} | {r['predictor']} | {r['n_envs']} | {r['vec']} | {r['rollout_steps_per_s']:.1f} | "
            f"{r['predict_ms_per_env_step']:.2f} | {ppo} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(a.threads)
    predictors = [p.strip() for p in a.predictors.split(",") if p.strip()]
    rows = []
    for agents in a.agents:
        for predictor in predictors:
            for n in a.n_envs:
                for vec in a.vec if n > 1 else ("dummy",):
                    row = measure(agents, predictor, n, vec, a)
                    log.info(
                        "agents %d %s N=%d %s: rollout %.1f steps/s, ppo %s steps/s",
                        agents,
                        predictor,
                        n,
                        vec,
                        row["rollout_steps_per_s"],
                        f"{row['ppo_steps_per_s']:.1f}" if "ppo_steps_per_s" in row else "-",
                    )
                    rows.append(row)
    doc = {
        "command": "python -m eval.sb3_throughput " + " ".join(sys.argv[1:] if argv is None else argv),
        "omp_wait_policy": OMP_WAIT_POLICY,
        "cpus": os.cpu_count(),
        "note": a.note,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
        "hardware": hardware_record(),
        "rows": rows,
    }
    a.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out / "sb3_throughput.json", json.dumps(doc, indent=2) + "\n")
    text = markdown(doc)
    atomic_write_text(a.out / "sb3_throughput.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    run_main(main)
