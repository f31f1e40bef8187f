"""Where an occupancy head loses its mass: predicted probability on ground-truth cells, by how far the
agent that fills them moves before the horizon.

    python -m eval.occupancy_by_motion --model crowd --modes --out eval/results/crowd_model/occupancy_by_motion.md

Held-out simulated crowds (``envs.sim_dataset.generate_scenes``, the open-loop split by default). For
one class and horizon, every ground-truth cell is attributed to the agent(s) whose box fills it and
bucketed by that agent's displacement from t = 0 to the horizon; a bucket reports its cells, the mean
predicted probability on them and the share above 0.5. Agents outside the input FOV at t = 0 (in the
scene's margin, invisible to the model) are a bucket of their own. A head whose probability falls
with the displacement while the same model's trajectory modes, rendered (``--modes``: the predictor's
``trajectory_classes``), do not, cannot reach that far: a receptive-field limit, not a lack of
knowledge (docs/training.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging

import numpy as np

from stopnet.cli import run_main
from stopnet.errors import ConfigError
from stopnet.occupancy import future_occupancy
from stopnet.prediction import make_predictor
from stopnet.scene import to_scene_frame
from stopnet.scene_io import atomic_write_text, output_file

log = logging.getLogger("eval.occupancy_by_motion")

BUCKETS_M = (0.0, 5.0, 15.0, 25.0, 35.0, np.inf)  # displacement bucket edges [m]
NOT_VISIBLE = "not visible at t = 0"


def bucket_names(edges=BUCKETS_M) -> list[str]:
    return [f"{lo:g}-{hi:g} m" if np.isfinite(hi) else f">= {lo:g} m" for lo, hi in zip(edges[:-1], edges[1:])]


def cells_by_motion(scenes, predictor, class_name: str, horizon_s: float) -> dict[str, dict[str, float]]:
    """{bucket: {"cells", "mean_p", "above_0.5"}} of ``class_name``'s ground truth at ``horizon_s``."""
    cfg = predictor.data_config
    if class_name not in cfg.occupancy_class_names:
        raise ConfigError(f"--class {class_name!r}: the model's classes are {list(cfg.occupancy_class_names)}")
    if horizon_s not in cfg.future_times:
        raise ConfigError(f"--horizon {horizon_s}: the model predicts at {list(cfg.future_times)} s")
    c, t = cfg.occupancy_class_names.index(class_name), list(cfg.future_times).index(horizon_s)
    names = [*bucket_names(), NOT_VISIBLE]
    acc = {n: [0, 0.0, 0] for n in names}
    half = cfg.fov_m / 2
    for raw in scenes:
        scene = raw if raw.meta.frame == "scene" else to_scene_frame(raw)
        p = predictor.predict(scene).occupancy[c, t]  # [H, W]
        now = scene.agent_history[:, -1, :2]
        seen = scene.current_valid & (np.abs(now) <= half).all(1)
        moved = np.linalg.norm(scene.agent_future[:, t, :2] - now, axis=1)
        groups = [seen & (moved >= lo) & (moved < hi) for lo, hi in zip(BUCKETS_M[:-1], BUCKETS_M[1:])]
        for name, agents in zip(names, [*groups, ~seen]):
            only = dataclasses.replace(scene, agent_future_valid=scene.agent_future_valid & agents[:, None])
            gt = future_occupancy(only, cfg)[c, t]  # bool [H, W]
            acc[name][0] += int(gt.sum())
            acc[name][1] += float(p[gt].sum())
            acc[name][2] += int((p[gt] > 0.5).sum())
    return {n: {"cells": k, "mean_p": s / max(k, 1), "above_0.5": a / max(k, 1)} for n, (k, s, a) in acc.items()}


def format_markdown(rows: dict[str, dict], header: str) -> str:
    names = [*bucket_names(), NOT_VISIBLE]
    first = next(iter(rows.values()))
    out = [header, "", "| predictor | " + " | ".join(names) + " |", "| --- |" + " ---: |" * len(names)]
    out.append("| ground-truth cells | " + " | ".join(str(first[n]["cells"]) for n in names) + " |")
    for label, by in rows.items():
        out.append(
            f"| {label} | " + " | ".join(f"{by[n]['mean_p']:.2f} / {by[n]['above_0.5']:.2f}" for n in names) + " |"
        )
    return "\n".join(out) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.occupancy_by_motion", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", action="append", required=True, help="model name or checkpoint (repeatable)")
    p.add_argument("--modes", action="store_true", help="also each model with the class's trajectory modes rendered")
    p.add_argument("--class", dest="class_name", default="vehicle", help="occupancy class (default: vehicle)")
    p.add_argument("--horizon", type=float, default=3.0, help="seconds ahead (default: 3.0)")
    p.add_argument("--seed", type=int, default=7, help="generator seed (default: 7, the open-loop split)")
    p.add_argument("--scenes", type=int, default=40, help="scenes (default: 40)")
    p.add_argument("--agents", type=int, default=150, help="agents per scene (default: 150)")
    p.add_argument("--out", required=True, help="Markdown table to write (the JSON beside it)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = output_file(args.out, "--out")
    if args.scenes < 1 or args.agents < 1:
        raise ConfigError("--scenes and --agents must be >= 1")
    from envs.sim_dataset import generate_scenes

    rows, scenes, config = {}, None, None
    for model in args.model:
        for modes in (False, True) if args.modes else (False,):
            predictor = make_predictor("stopnet", model=model, trajectory_classes=(args.class_name,) if modes else ())
            if config is None:
                config = predictor.data_config
                scenes = generate_scenes(args.seed, args.scenes, args.agents, config)
            elif predictor.data_config != config:
                raise ConfigError(f"--model {model}: another data config than {args.model[0]}'s")
            label = f"`{model}`" + (f", {args.class_name} modes rendered" if modes else ", occupancy head")
            rows[label] = cells_by_motion(scenes, predictor, args.class_name, args.horizon)
            log.info("%s done", label)
    header = (
        f"{args.class_name} ground-truth cells at {args.horizon:g} s by the displacement of their agent; "
        f"mean predicted probability / share above 0.5 (`python -m eval.occupancy_by_motion "
        f"{' '.join(f'--model {m}' for m in args.model)}{' --modes' if args.modes else ''} --seed {args.seed} "
        f"--scenes {args.scenes} --agents {args.agents}`)"
    )
    text = format_markdown(rows, header)
    print(text)
    atomic_write_text(out, text)
    atomic_write_text(out.with_suffix(".json"), json.dumps({"args": vars(args), "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    run_main(main)
