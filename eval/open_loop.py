"""Open-loop evaluation: run a predictor over a dataset's scenes and score it.

    python -m eval.open_loop --dataset eth_ucy --data-dir ../shared/data/eth_ucy --scene zara1 \
        --split test --predictor constant_velocity --json out.json

Every scene is mapped into the scene frame (``to_scene_frame``) and predicted. Trajectory metrics
(``stopnet.metrics``: minADE_k, minFDE_k, MR@1m, MR@2m) are pooled over the evaluated agents of
all scenes: those observed at t = 0 with some future ground truth, whose type is in one of the
config's occupancy classes, excluding the ego. For ETH/UCY that is every pedestrian of every
Social-GAN window (the loader keeps only pedestrians present in all 20 frames). On scenes with an
ego (sim, womd, av2) the per-class occupancy report (CE, PR-AUC, Soft-IoU, overall and at 3 s /
6 s) is added; its per-step values are averaged over all (scene, step) pairs with non-empty
ground truth. A trajectory-only predictor's occupancy is its modes rendered by
``stopnet.occupancy.trajectories_to_occupancy``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from stopnet.cli import name_list, run_main
from stopnet.config import DataConfig, data_preset
from stopnet.errors import ConfigError, StopNetError
from stopnet.metrics import (
    OCCUPANCY_METRICS,
    occupancy_report_from_steps,
    occupancy_step_metrics,
    summarize_trajectory_errors,
    trajectory_errors,
)
from stopnet.occupancy import agent_occupancy_class, future_occupancy, trajectories_to_occupancy
from stopnet.prediction import PREDICTORS, Prediction, Predictor, make_predictor
from stopnet.scene import Scene, to_scene_frame
from stopnet.scene_io import atomic_write_text, output_dir, output_file

log = logging.getLogger("eval.open_loop")

DATASETS = ("eth_ucy", "sim", "womd", "av2")
MISS_THRESHOLDS = (1.0, 2.0)  # [m]
HORIZONS = (3.0, 6.0)  # [s]


# ---------------------------------------------------------------------- scoring
def evaluation_mask(scene: Scene, config: DataConfig) -> np.ndarray:
    """bool [A]: agents scored for trajectories (observed at t = 0, some future, in a class, not the ego)."""
    in_class = agent_occupancy_class(scene, config) >= 0
    return scene.current_valid & scene.agent_future_valid.any(1) & in_class & ~scene.agent_is_ego


def evaluate(
    scenes: Sequence[Scene],
    predictor: Predictor,
    config: DataConfig,
    k: int,
    horizons: Sequence[float] = HORIZONS,
    progress: bool = True,
    visit: Callable[[int, Scene, Prediction], None] | None = None,
) -> dict:
    """Predict every scene and score it; ``visit(index, scene, prediction)`` sees each scene-frame scene.

    Returns:
        {"minADE", "minFDE", "MR@1m", "MR@2m", "num_agents", "num_agents_final", "num_scenes",
        "latency_ms_mean", and "occupancy" (per-class report) when any scene has an ego}.
    """
    ades, fdes = [], []
    steps: dict[str, list[dict[str, np.ndarray]]] = {name: [] for name in config.occupancy_class_names}
    latency = []
    future_times = None
    C, S = config.num_occupancy_classes, config.occupancy_size
    for raw in tqdm(scenes, desc=f"open loop ({predictor.name})", unit="scene", disable=not progress):
        scene = raw if raw.meta.frame == "scene" else to_scene_frame(raw)
        t0 = time.perf_counter()
        pred = predictor.predict(scene)
        latency.append(time.perf_counter() - t0)
        pred.validate(scene, name=predictor.name)
        if visit is not None:
            visit(len(latency) - 1, scene, pred)
        if future_times is None:
            future_times = scene.meta.future_times
        elif tuple(scene.meta.future_times) != tuple(future_times):
            raise ConfigError(
                f"scene {scene.meta.scene_id!r} has future times {scene.meta.future_times}, others {future_times}"
            )
        if pred.trajectories is not None:
            m = evaluation_mask(scene, config)
            ade, fde = trajectory_errors(
                pred.trajectories[m],
                pred.probabilities[m],
                scene.agent_future[m][..., :2],
                scene.agent_future_valid[m],
                k,
            )
            ades.append(ade)
            fdes.append(fde)
        if scene.meta.has_ego:
            occ = pred.occupancy
            if occ is None:
                occ = trajectories_to_occupancy(scene, pred.trajectories, pred.probabilities, config)
            expected = (C, scene.future_steps, S, S)
            if occ.shape != expected:
                raise ConfigError(
                    f"{predictor.name}: occupancy has shape {occ.shape}, the data config's grid needs {expected}"
                )
            gt = future_occupancy(scene, config)
            for c, name in enumerate(config.occupancy_class_names):
                steps[name].append(occupancy_step_metrics(occ[c], gt[c]))
    if not ades and not any(steps.values()):
        raise StopNetError(f"{predictor.name}: nothing to evaluate ({len(scenes)} scenes)")
    result: dict = {}
    if ades:
        result.update(summarize_trajectory_errors(np.concatenate(ades), np.concatenate(fdes), MISS_THRESHOLDS))
    result["num_scenes"] = len(scenes)
    result["latency_ms_mean"] = 1000.0 * float(np.mean(latency)) if latency else float("nan")
    if any(steps.values()):
        stacked = {
            name: {key: np.stack([s[key] for s in per_scene]) for key in (*OCCUPANCY_METRICS, "valid")}
            for name, per_scene in steps.items()
        }
        result["occupancy"] = occupancy_report_from_steps(stacked, future_times, horizons)
    return result


# ---------------------------------------------------------------------- inputs
def parse_agents(text: str) -> int | tuple[int, int]:
    """'200' -> 200; '50:400' -> (50, 400) (a range the generator samples from)."""
    try:
        if ":" in text:
            lo, hi = (int(v) for v in text.split(":"))
            return (lo, hi)
        return int(text)
    except ValueError:
        raise ConfigError(f"--agents must be N or LO:HI, got {text!r}") from None


def load_dataset(args: argparse.Namespace, config: DataConfig) -> list[Scene]:
    """The scenes of ``args.dataset`` (world or scene frame), loaders imported lazily."""
    if args.dataset == "eth_ucy":
        from stopnet.data.eth_ucy import load_eth_ucy

        if args.data_dir is None or args.scene is None:
            raise ConfigError("--dataset eth_ucy needs --data-dir and --scene")
        return load_eth_ucy(args.data_dir, args.scene, args.split, config)
    if args.dataset == "sim":
        if args.data_dir is not None:  # shards written by `python -m envs.generate`
            from stopnet.scene_io import load_scenes as load_shard

            files = sorted(Path(args.data_dir).glob("*.npz")) if Path(args.data_dir).is_dir() else [Path(args.data_dir)]
            if not files:
                raise ConfigError(f"--data-dir {args.data_dir}: no .npz shards found")
            return [s for f in files for s in load_shard(f)]
        from envs.sim_dataset import generate_scenes

        return generate_scenes(args.seed, args.scenes, parse_agents(args.agents), config)
    from stopnet.data import load_scenes

    if args.data_dir is None:
        raise ConfigError(f"--dataset {args.dataset} needs --data-dir (a file or folder)")
    check_data_format(args.dataset, Path(args.data_dir))
    return load_scenes(args.data_dir, config)


def check_data_format(dataset: str, path: Path) -> None:
    """ConfigError when ``path`` (a file or folder) holds data files of another format than ``dataset``.

    The format of each file found is detected by content (``stopnet.data.detect_format``), so AV2
    files passed as ``--dataset womd`` are refused instead of being read and labelled "womd".
    """
    from stopnet.data import detect_format, supported_files

    if not path.exists():
        return  # the loader names the missing path
    is_scenario_dir = path.is_dir() and any(path.glob("scenario_*.parquet"))
    files = supported_files(path) if path.is_dir() and not is_scenario_dir else [path]
    other = [(f, fmt) for f in files if (fmt := detect_format(f)) != dataset]
    if other:
        listed = ", ".join(f"{f} ({fmt})" for f, fmt in other[:3]) + (" ..." if len(other) > 3 else "")
        raise ConfigError(
            f"--dataset {dataset}, but --data-dir {path} holds {len(other)} of {len(files)} data files "
            f"of another format: {listed}; pass the matching --dataset or another --data-dir"
        )


def build_predictor(args: argparse.Namespace) -> tuple[Predictor, DataConfig]:
    """The predictor named by --predictor and the DataConfig to evaluate with.

    A predictor that carries its own ``data_config`` (e.g. a trained model) decides the config;
    an explicit --config that disagrees with it is an error. Otherwise --config (default
    "eth_ucy" for ETH/UCY, "small" elsewhere) is passed as ``data_config=`` to factories that take
    it (to model-backed factories, those with a ``model`` parameter, only when given explicitly).
    """
    import stopnet.predictors  # noqa: F401  (registers the built-in predictors)

    default = "eth_ucy" if args.dataset == "eth_ucy" else "small"
    config = data_preset(args.config or default)
    factory = PREDICTORS.get(args.predictor)
    params = inspect.signature(factory).parameters if factory is not None else {}
    kwargs: dict = {}
    if args.model is not None:
        if factory is not None and "model" not in params:
            raise ConfigError(f"--model: predictor {args.predictor!r} takes no model")
        kwargs["model"] = args.model
    if args.trajectory_classes:
        if factory is not None and "trajectory_classes" not in params:
            raise ConfigError(f"--trajectory-classes: predictor {args.predictor!r} has no trajectory-mode rendering")
        kwargs["trajectory_classes"] = args.trajectory_classes
    # A model-backed predictor brings its own config: pass ours only when the user asked for one.
    if "data_config" in params and ("model" not in params or args.config is not None):
        kwargs["data_config"] = config
    predictor = make_predictor(args.predictor, **kwargs)
    own = getattr(predictor, "data_config", None)
    if own is not None and own != config:
        if args.config is not None:
            raise ConfigError(
                f"--config {args.config} differs from the data config predictor {args.predictor!r} was built for"
            )
        config = own
    return predictor, config


# ---------------------------------------------------------------------- output
def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _fmt(v) -> str:
    return (
        "n/a"
        if v is None or (isinstance(v, float) and not math.isfinite(v))
        else f"{v:.3f}"
        if isinstance(v, float)
        else str(v)
    )


def format_table(result: dict) -> str:
    """Markdown tables of one result: trajectories, then occupancy per class and horizon."""
    keys = ["minADE", "minFDE", *[f"MR@{d:g}m" for d in MISS_THRESHOLDS], "num_agents"]
    head = f"{result['dataset']} {result.get('scene') or ''} {result.get('split') or ''} | {result['predictor']} | k={result['k']}"
    lines = [head.strip(), "", "| " + " | ".join(keys) + " |", "|" + " --- |" * len(keys)]
    lines.append("| " + " | ".join(_fmt(result.get(key)) for key in keys) + " |")
    occ = result.get("occupancy")
    if occ:
        lines += ["", "| class | horizon | CE | AUC | SoftIoU | steps |", "|" + " --- |" * 6]
        for name, entry in occ.items():
            for horizon, m in entry.items():
                row = [name, horizon, *(_fmt(m[key]) for key in OCCUPANCY_METRICS), str(m["valid_steps"])]
                lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def plotter(folder: Path, count: int, config: DataConfig) -> Callable[[int, Scene, Prediction], None]:
    """A ``visit`` callback saving ``<folder>/<scene id>.png`` (ground-truth vs predicted) for the first ``count`` scenes."""
    from stopnet.viz import save_scene_png

    def visit(index: int, scene: Scene, pred: Prediction) -> None:
        if index < count:
            gt = future_occupancy(scene, config) if scene.meta.has_ego else None
            name = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in scene.meta.scene_id)
            path = save_scene_png(
                folder / f"{scene.meta.source}_{name}.png", scene, prediction=pred, gt_occupancy=gt, config=config
            )
            log.info("wrote %s", path)

    return visit


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.open_loop", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", choices=DATASETS, required=True, help="which data to evaluate on")
    p.add_argument(
        "--data-dir",
        help="eth_ucy: the folder with <scene>/<split>/*.txt; womd/av2: a file or folder; "
        "sim: optional folder (or file) of .npz shards from envs.generate instead of generating",
    )
    p.add_argument(
        "--scene", help="eth_ucy: scene folder (eth, hotel, univ, zara1, ...); recorded in the JSON otherwise"
    )
    p.add_argument("--split", default="test", help="eth_ucy split: train, val or test (default: test)")
    p.add_argument(
        "--predictor", default="constant_velocity", help="registered predictor name (default: constant_velocity)"
    )
    p.add_argument("--model", help="model name or checkpoint path, passed to the predictor (e.g. for stopnet)")
    p.add_argument(
        "--trajectory-classes",
        type=name_list,
        default=(),
        metavar="NAMES",
        help="stopnet: comma list of occupancy classes or agent types whose grids also get the model's own "
        "trajectory modes rendered in (as in the closed loop's default); default '': the occupancy head alone",
    )
    p.add_argument("--k", type=int, help="modes scored (default: 20 for eth_ucy, 6 otherwise)")
    p.add_argument(
        "--config", help="data preset (default: eth_ucy for eth_ucy, small otherwise, or the predictor's own)"
    )
    p.add_argument("--seed", type=int, default=0, help="sim: generator seed (default: 0)")
    p.add_argument("--scenes", type=int, default=20, help="sim: number of scenes to generate (default: 20)")
    p.add_argument("--agents", default="200", help="sim: agents per scene, N or LO:HI (default: 200)")
    p.add_argument("--limit", type=int, help="evaluate only the first N >= 1 scenes (default: every scene)")
    p.add_argument("--json", help="write the result JSON here (atomically)")
    p.add_argument("--plot-dir", help="save Fig. 8-style PNGs (stopnet.viz) of the first --plot-scenes scenes here")
    p.add_argument("--plot-scenes", type=int, default=4, help="how many scenes --plot-dir draws (default: 4)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def check_args(args: argparse.Namespace) -> None:
    """ConfigError naming the option for a count out of range or an output that cannot be written."""
    for option, value, low in (("--limit", args.limit, 1), ("--k", args.k, 1), ("--scenes", args.scenes, 1)):
        if value is not None and value < low:
            hint = " (omit it to evaluate every scene)" if option == "--limit" else ""
            raise ConfigError(f"{option} must be >= {low}, got {value}{hint}")
    if args.plot_scenes < 0:
        raise ConfigError(f"--plot-scenes must be >= 0, got {args.plot_scenes}")
    if args.json is not None:
        output_file(args.json, "--json")
    if args.plot_dir is not None:
        output_dir(args.plot_dir, "--plot-dir")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        check_args(args)
        predictor, config = build_predictor(args)
        k = args.k if args.k is not None else (20 if args.dataset == "eth_ucy" else 6)
        scenes = load_dataset(args, config)
        if args.limit is not None:
            scenes = scenes[: args.limit]
        visit = None if args.plot_dir is None else plotter(Path(args.plot_dir), args.plot_scenes, config)
        result = evaluate(scenes, predictor, config, k, progress=not args.quiet, visit=visit)
    except StopNetError as e:
        log.error("%s", e)
        return 2
    result = {
        "dataset": args.dataset,
        "scene": args.scene or (Path(args.data_dir).name if args.data_dir and args.dataset != "eth_ucy" else None),
        "split": args.split if args.dataset == "eth_ucy" else None,
        "predictor": args.predictor,
        "model": args.model,
        "trajectory_classes": list(args.trajectory_classes),
        "k": k,
        "config": config.to_dict(),
        **result,
    }
    print(format_table(result))
    if args.json:
        atomic_write_text(args.json, json.dumps(_json_safe(result), indent=2) + "\n")
        log.info("wrote %s", args.json)
    return 0


if __name__ == "__main__":
    run_main(main)
