"""Env step time versus agent count, with highway-env's highway-v0 as the reference, in one run.

    python -m envs.bench            # full run
    python -m envs.bench --quick    # fewer steps and counts

StopNetCrowd-v0 runs at its defaults (10 Hz simulation, 5 Hz policy, kinematics observation, no
predictor); highway-v0 at its defaults (15 Hz simulation, 1 Hz policy) with ``vehicles_count``
vehicles. "sim_second_ms" is the wall time of one simulated second (StopNetCrowd: 5 steps;
highway-v0: 1 step), the fair unit across policy frequencies; each highway-v0 count is also
compared with a StopNetCrowd run made right after it ("paired" speed-ups, robust to a machine
whose load changes). Writes eval/results/bench/env_step.csv and .json.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import platform
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import envs  # noqa: F401  (registers StopNetCrowd-v0)
from stopnet.cli import run_main
from stopnet.scene_io import atomic_write_text

log = logging.getLogger(__name__)
OURS = (10, 50, 100, 200, 500, 1000)
HIGHWAY = (10, 50, 100, 200)
FIELDS = ["env", "agents", "step_ms", "sim_second_ms", "steps", "sim_hz", "policy_hz"]


def time_ours(agents: int, steps: int, seed: int = 0) -> dict:
    env = gym.make("StopNetCrowd-v0", agents=agents, duration=3600.0)
    u = env.unwrapped
    env.reset(seed=seed)
    action = u.control_to_action(0.3, 0.0)
    for _ in range(2):
        env.step(action)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        times.append(time.perf_counter() - t0)
        if terminated or truncated:
            env.reset(seed=seed)
    step_ms = float(np.median(times) * 1e3)
    policy_hz = 1.0 / (u.sim_dt * u.frames_per_action)
    return dict(
        env="StopNetCrowd-v0",
        agents=agents,
        step_ms=step_ms,
        sim_second_ms=step_ms * policy_hz,
        steps=steps,
        sim_hz=round(1 / u.sim_dt),
        policy_hz=policy_hz,
    )


def time_highway(vehicles: int, steps: int, seed: int = 0) -> dict:
    import highway_env  # noqa: F401  (registers highway-v0)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("highway-v0", config={"vehicles_count": vehicles, "duration": 3600})
        env.reset(seed=seed)
        cfg = env.unwrapped.config
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(1)  # IDLE
            times.append(time.perf_counter() - t0)
            if terminated or truncated:
                env.reset(seed=seed)
    step_ms = float(np.median(times) * 1e3)
    return dict(
        env="highway-v0",
        agents=vehicles,
        step_ms=step_ms,
        sim_second_ms=step_ms * cfg["policy_frequency"],
        steps=steps,
        sim_hz=cfg["simulation_frequency"],
        policy_hz=cfg["policy_frequency"],
    )


def summarize(rows: list[dict]) -> dict:
    """The two targets: speed-up at 200 agents per simulated second, and step(500) / step(10)."""
    ours = {r["agents"]: r for r in rows if r["env"] == "StopNetCrowd-v0"}
    hw = {r["agents"]: r for r in rows if r["env"] == "highway-v0"}
    out = {}
    if 200 in ours and 200 in hw:
        out["speedup_200_per_sim_second"] = hw[200]["sim_second_ms"] / ours[200]["sim_second_ms"]
    if 500 in ours and 10 in ours:
        out["step_500_over_10"] = ours[500]["step_ms"] / ours[10]["step_ms"]
    return out


def table(rows: list[dict]) -> str:
    lines = [f"{'env':<16} {'agents':>6} {'step_ms':>10} {'sim_second_ms':>14} {'sim_hz':>6} {'policy_hz':>9}"]
    for r in rows:
        lines.append(
            f"{r['env']:<16} {r['agents']:>6} {r['step_ms']:>10.2f} {r['sim_second_ms']:>14.2f} {r['sim_hz']:>6} {r['policy_hz']:>9.1f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m envs.bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true", help="few steps per count, highway-v0 only up to 100 vehicles")
    p.add_argument("--steps", type=int, default=None, help="timed steps per StopNetCrowd count (default 30, quick 8)")
    p.add_argument(
        "--highway-steps", type=int, default=None, help="timed highway-v0 steps per count (default 3, quick 2)"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("eval/results/bench"),
        help="folder for env_step.csv / env_step.json (default %(default)s)",
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    steps = args.steps or (8 if args.quick else 30)
    hw_steps = args.highway_steps or (2 if args.quick else 3)
    hw_counts = tuple(c for c in HIGHWAY if c <= 100) if args.quick else HIGHWAY
    # highway-v0 runs are each followed by StopNetCrowd at the same count ("paired"), so the speed-up
    # compares runs made under the same machine load.
    jobs = [("ours", n) for n in OURS] + [(k, n) for n in hw_counts for k in ("highway", "paired")]
    rows, paired = [], {}
    for kind, n in tqdm(jobs, desc="bench", unit="config"):
        if kind == "highway":
            rows.append(time_highway(n, hw_steps))
        elif kind == "paired":
            paired[n] = time_ours(n, steps)
        else:
            rows.append(time_ours(n, steps))
    summary = summarize(rows)
    hw = {r["agents"]: r for r in rows if r["env"] == "highway-v0"}
    summary.update({f"speedup_{n}_paired": hw[n]["sim_second_ms"] / paired[n]["sim_second_ms"] for n in paired})
    print(table(rows))
    for k, v in summary.items():
        print(f"{k}: {v:.1f}")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FIELDS)
    w.writeheader()
    w.writerows(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "env_step.csv", buf.getvalue())
    meta = {
        "command": "python -m envs.bench" + (" --quick" if args.quick else ""),
        "machine": platform.platform(),
        "processor": platform.processor(),
    }
    atomic_write_text(
        args.out / "env_step.json", json.dumps({"rows": rows, "summary": summary, "meta": meta}, indent=2)
    )
    return 0


if __name__ == "__main__":
    run_main(main)
