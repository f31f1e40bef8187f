"""Planner (and predictor) latency benchmark on env scenes, as a section of the closed-loop outputs.

For each agent count the env is driven for a few steps by the no-prediction planner (a fixed
seed), and the same scenes are then given, in one process and one after another, to every
predictor and planner under test, so machine load hits them alike:

* predictors: the main one (StopNet, else constant velocity), constant velocity, and the
  agent-centric PointNet-style baseline from the model registry with the same decoder (random
  weights: latency does not depend on their values; marked "untrained");
* planners: the occupancy planner (reads only the grids) and the trajectory planner (box tests
  against every agent's modes), on the main predictor's predictions;
* "predict+plan": main predictor + occupancy planner per step (the 10 Hz loop budget).

The env map is small (``map_grid`` intersections per side, default 2) so that more agents means
more agents inside the field of view; each row records the mean agents in the scene.
"""

from __future__ import annotations

import logging
import sys
import time

import numpy as np
from tqdm import tqdm

from eval.closed_loop_episode import EpisodeSpec, build_predictor, make_env
from planners.no_prediction import NoPredictionPlanner
from planners.occupancy_planner import OccupancyPlanner
from planners.trajectory_planner import TrajectoryPlanner
from stopnet.config import DataConfig
from stopnet.prediction import Predictor, warm_up
from stopnet.scene import Scene

log = logging.getLogger("eval.closed_loop")


def pointnet_predictor(data_config: DataConfig, device: str = "cpu") -> Predictor | None:
    """The registry's "pointnet" agent-centric baseline as a Predictor (random weights), or None if unavailable."""
    try:
        import torch

        from eval.model_zoo import random_init
        from stopnet.checkpoint import Checkpoint
        from stopnet.model.config import model_preset
        from stopnet.model.registry import build_model
        from stopnet.predictors.stopnet_model import StopNetPredictor

        cfg = model_preset("tiny")
        if cfg.data != data_config:
            cfg = model_preset("small")
        if cfg.data != data_config:
            return None
        net = random_init(build_model("pointnet", cfg), 0).to(device)
        ckpt = Checkpoint(
            model_type="pointnet",
            config=cfg,
            anchors=net.anchors.detach().cpu(),
            state_dict={},
            meta={"untrained": True},
        )
        with torch.inference_mode():
            pred = StopNetPredictor(net, ckpt, device=device)
        pred.name = "pointnet"
        return pred
    except Exception as e:  # noqa: BLE001  (optional comparison: report and go on)
        log.warning("agent-centric pointnet baseline unavailable for the latency benchmark: %s", e)
        return None


def collect_scenes(spec: EpisodeSpec, data_config: DataConfig, steps: int, warmup: int = 5) -> list[Scene]:
    """``steps`` scenes of one episode driven by the no-prediction planner (after ``warmup`` steps)."""
    env = make_env(spec, data_config)
    u = env.unwrapped
    env.reset(seed=spec.seed)
    planner = NoPredictionPlanner()
    scenes = []
    for k in range(warmup + steps):
        scene = u.current_scene()
        if k >= warmup:
            scenes.append(scene)
        _, _, term, trunc, _ = env.step(u.control_to_action(*planner.plan(scene, None, u.ego_route()).control))
        if term or trunc:
            env.reset(seed=spec.seed + 1000 + k)
    env.close()
    return scenes


def latency_benchmark(
    agent_counts: list[int],
    data_config: DataConfig,
    main_predictor: str,
    model: str = "crowd",
    device: str = "cpu",
    steps: int = 20,
    seed: int = 0,
    map_grid: int = 2,
    trajectory_classes: tuple[str, ...] = (),
) -> list[dict]:
    """Rows {kind, name, agents, scene_agents, p50_ms, p99_ms} (see the module docstring).

    Timing is interleaved: round i times scene i of every agent count with every predictor and
    planner, so a change in machine load during the run hits every row alike.
    """
    predictors: dict[str, Predictor] = {
        main_predictor: build_predictor(main_predictor, data_config, model, device, trajectory_classes)
    }
    if "constant_velocity" not in predictors:
        predictors["constant_velocity"] = build_predictor("constant_velocity", data_config)
    pn = pointnet_predictor(data_config, device)
    if pn is not None:
        predictors["pointnet (untrained)"] = pn
    planners = {"occupancy": OccupancyPlanner(data_config), "trajectory": TrajectoryPlanner(data_config)}
    scenes = {}
    for agents in agent_counts:
        spec = EpisodeSpec(
            "no_prediction",
            "none",
            agents,
            seed,
            max_steps=steps + 10,
            data_config=data_config.to_dict(),
            map_grid=map_grid,
        )
        scenes[agents] = collect_scenes(spec, data_config, steps + 1)  # +1: a warm-up round, not timed
        log.info(
            "latency benchmark: %d agents, %.0f in the scene", agents, np.mean([s.num_agents for s in scenes[agents]])
        )
    for pred in predictors.values():  # one-off costs and the fast path's speed check, untimed
        warm_up(pred, scenes[agent_counts[0]][0])
    ms: dict[tuple[str, str, int], list[float]] = {}
    for i in tqdm(range(steps + 1), desc="latency benchmark", unit="round", file=sys.stderr):
        for agents in agent_counts:
            scene = scenes[agents][i]
            main, main_ms = None, 0.0
            for name, pred in predictors.items():
                t0 = time.perf_counter()
                out = pred.predict(scene)
                dt_pred = (time.perf_counter() - t0) * 1e3
                ms.setdefault(("predictor", name, agents), []).append(dt_pred)
                if name == main_predictor:
                    main, main_ms = out, dt_pred
            for name, planner in planners.items():
                t0 = time.perf_counter()
                planner.plan(scene, main, None)
                dt_plan = (time.perf_counter() - t0) * 1e3
                ms.setdefault(("planner", name, agents), []).append(dt_plan)
                if name == "occupancy":
                    ms.setdefault(("predict+plan", f"{main_predictor}+occupancy", agents), []).append(main_ms + dt_plan)
    rows = []
    for (kind, name, agents), samples in ms.items():
        warm = np.asarray(samples[1:])  # round 0 pays one-off costs
        rows.append(
            {
                "kind": kind,
                "name": name,
                "agents": agents,
                "scene_agents": float(np.mean([s.num_agents for s in scenes[agents][1:]])),
                "p50_ms": float(np.percentile(warm, 50)),
                "p99_ms": float(np.percentile(warm, 99)),
            }
        )
    return sorted(rows, key=lambda r: (r["kind"], r["name"], r["agents"]))


def benchmark_summary(rows: list[dict]) -> dict:
    """Ratios the goals ask for: planner latency at the most vs the fewest agents (p50), and predict+plan p99."""
    out: dict = {}
    counts = sorted({r["agents"] for r in rows})
    if len(counts) < 2:
        return out
    lo, hi = counts[0], counts[-1]
    for r in rows:
        if r["kind"] == "planner" and r["agents"] == hi:
            base = next(b for b in rows if b["kind"] == "planner" and b["name"] == r["name"] and b["agents"] == lo)
            out[f"{r['name']}_planner_p50_ratio_{hi}_vs_{lo}"] = r["p50_ms"] / base["p50_ms"]
        if r["kind"] == "predictor" and r["agents"] == hi:
            base = next(b for b in rows if b["kind"] == "predictor" and b["name"] == r["name"] and b["agents"] == lo)
            out[f"{r['name']}_predictor_p50_ratio_{hi}_vs_{lo}"] = r["p50_ms"] / base["p50_ms"]
        if r["kind"] == "predict+plan":
            out[f"{r['name']}_p99_ms_at_{r['agents']}"] = r["p99_ms"]
    return out
