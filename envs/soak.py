"""Long-run soak: step StopNetCrowd-v0 many times and record the process memory (RSS).

    python -m envs.soak --agents 500 --steps 10000 --every 500

The ego follows its route with a pure-pursuit steering and a gentle speed controller; episodes
that end (collision, goal, time) are reset, so resets are soaked too. Writes a JSON record
(default eval/results/bench/env_soak.json) with RSS every ``--every`` steps and the growth after warm-up.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import envs  # noqa: F401  (registers StopNetCrowd-v0)
from stopnet.cli import rss_mb, run_main
from stopnet.scene_io import atomic_write_text

log = logging.getLogger(__name__)


def follow_route(env_u, speed: float = 8.0, look_ahead: float = 8.0) -> np.ndarray:
    """Normalised action: pure pursuit to the route point ``look_ahead`` m ahead, P control on speed."""
    route = env_u.ego_route()  # scene frame
    ahead = route[route[:, 0] > 0.5]
    target = (
        ahead[np.argmin(np.abs(np.hypot(ahead[:, 0], ahead[:, 1]) - look_ahead))]
        if len(ahead)
        else np.array([look_ahead, 0.0])
    )
    curvature = 2 * target[1] / max(float(target @ target), 1e-3)
    steer = float(np.arctan(curvature * env_u.ego.LENGTH / 2))
    accel = float(np.clip(0.8 * (speed - env_u.ego.speed), -3.0, 2.0))
    return env_u.control_to_action(accel, steer)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m envs.soak", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--agents", type=int, default=500, help="background agents (default 500)")
    p.add_argument("--steps", type=int, default=10000, help="env steps in total (default 10000)")
    p.add_argument("--every", type=int, default=500, help="record RSS every this many steps (default 500)")
    p.add_argument("--observation", default="kinematics", help="observation mode (default kinematics)")
    p.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    p.add_argument(
        "--out", type=Path, default=Path("eval/results/bench/env_soak.json"), help="JSON record (default %(default)s)"
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    env = gym.make("StopNetCrowd-v0", agents=args.agents, observation=args.observation)
    u = env.unwrapped
    seed = args.seed
    env.reset(seed=seed)
    records, episodes, collisions = [], 1, 0
    t0 = time.perf_counter()
    for step in tqdm(range(1, args.steps + 1), desc="soak", unit="step"):
        _, _, terminated, truncated, info = env.step(follow_route(u))
        if terminated or truncated:
            collisions += int(info["collision"])
            seed += 1
            episodes += 1
            env.reset(seed=seed)
        if step % args.every == 0 or step == 1:
            records.append(
                {
                    "step": step,
                    "rss_mb": round(rss_mb(), 2),
                    "elapsed_s": round(time.perf_counter() - t0, 2),
                    "agents": info["agents"],
                }
            )
    base = records[1]["rss_mb"] if len(records) > 1 else records[0]["rss_mb"]
    result = {
        "command": f"python -m envs.soak --agents {args.agents} --steps {args.steps} --every {args.every}",
        "records": records,
        "rss_start_mb": records[0]["rss_mb"],
        "rss_after_first_interval_mb": base,
        "rss_end_mb": records[-1]["rss_mb"],
        "rss_growth_after_first_interval_mb": round(records[-1]["rss_mb"] - base, 2),
        "episodes": episodes,
        "collisions": collisions,
        "ms_per_step": round((time.perf_counter() - t0) / args.steps * 1e3, 3),
    }
    atomic_write_text(args.out, json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "records"}, indent=2))
    return 0


if __name__ == "__main__":
    run_main(main)
