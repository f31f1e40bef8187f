"""The paper's tables on our data: Table I (trajectories), Table II (occupancy), ETH/UCY leave-one-out.

    python -m eval.tables --runs RUNS.json --out eval/results/tables.md

RUNS.json lists what to evaluate (checkpoints written by ``python -m stopnet.train``, see
``bench/tables_train.sh``, or built-in predictors such as ``constant_velocity``)::

    {
      "sim_test": {"data_dir": "runs/sim-test"},            # shards of `python -m envs.generate`
      #   or      {"seed": 999, "scenes": 50, "agents": "50:250"}   (generated with each row's config)
      "table1": [{"label": "M_TO (ours)", "checkpoint": "runs/mto/model.safetensors"},
                 {"label": "Constant velocity", "predictor": "constant_velocity"}],
      "table2": [{"label": "Raster", "pillars": null, "checkpoint": "runs/raster-o/model.safetensors"},
                 {"label": "Sparse", "pillars": 40, "checkpoint": "runs/sparse40-o/model.safetensors"}],
      "eth_ucy": {"data_dir": "../shared/data/eth_ucy",
                  "rows": [{"label": "StopNet M_TO", "folds": {"eth": "runs/eth/model.safetensors", ...}},
                           {"label": "Constant velocity", "predictor": "constant_velocity"}]},
      "limit": null                                          # optional: score only the first N test scenes
    }

Every row is scored by ``eval.open_loop.evaluate`` (``stopnet.metrics``: minADE/minFDE/MR over the
evaluated agents; per-class CE, PR-AUC and Soft-IoU at 3 s and 6 s) on the same test scenes. Table I
uses k = 6, ETH/UCY k = 20 (best-of-20). The ETH/UCY table is printed next to the published rows of
``../shared/data/eth_ucy/PUBLISHED_RESULTS.md`` (``$STOPNET_SHARED_DATA`` overrides ``../shared/data``). The Markdown goes to ``--out`` and the raw
numbers to the same path with ``.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from eval.open_loop import MISS_THRESHOLDS, _json_safe, evaluate
from stopnet.checkpoint import read_header
from stopnet.cli import run_main
from stopnet.config import DataConfig, data_preset
from stopnet.errors import ConfigError, StopNetError
from stopnet.paths import shared_data_dir
from stopnet.prediction import Predictor, make_predictor
from stopnet.scene import Scene
from stopnet.scene_io import atomic_write_text, output_file

log = logging.getLogger("eval.tables")

ETH_UCY_SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
PUBLISHED = shared_data_dir() / "eth_ucy" / "PUBLISHED_RESULTS.md"
TABLE1_K, ETH_UCY_K = 6, 20
TABLE2_CLASSES = ("pedestrian", "vehicle")  # the paper's column order
HORIZONS = ("3s", "6s")


# ---------------------------------------------------------------------- predictors and scenes
# Table I's rows: (label, run folder of bench/tables_train.sh and bench/table1_wallclock.sh).
TABLE1_RUNS = (
    ("MultiPath (raster) + MultiPath", "raster_t"),
    ("VectorNet + MultiPath", "vectornet_t"),
    ("PointNet + MultiPath", "pointnet_t"),
    ("M_T (ours)", "m_t"),
    ("M_TO (ours)", "m_to"),
)


def table1_rows(out_dir: str) -> list[dict]:
    """RUNS.json's "table1" for the runs under ``out_dir`` (``TABLE1_RUNS``), then constant velocity."""
    rows: list[dict] = [
        {"label": label, "checkpoint": f"{out_dir}/{name}/model.safetensors"} for label, name in TABLE1_RUNS
    ]
    return rows + [{"label": "Constant velocity", "predictor": "constant_velocity"}]


def row_predictor(row: dict, default_config: DataConfig, checkpoint: str | None = None) -> tuple[Predictor, DataConfig]:
    """A RUNS.json row -> (predictor, its data config). Checkpoints load through ``make_predictor("stopnet")``."""
    path = checkpoint or row.get("checkpoint")
    if path is not None:
        if not Path(path).exists():
            raise ConfigError(
                f"row {row.get('label')!r}: checkpoint {path} does not exist (train it with bench/tables_train.sh)"
            )
        predictor = make_predictor("stopnet", model=path)
        return predictor, predictor.data_config
    name = row.get("predictor")
    if name is None:
        raise ConfigError(f"row {row.get('label')!r} needs a 'checkpoint' or a 'predictor'")
    config = data_preset(row["config"]) if "config" in row else default_config
    return make_predictor(name, data_config=config), config


def trained_steps(row: dict) -> int | None:
    """Optimizer steps recorded in a row's checkpoint (None for predictors without one)."""
    path = row.get("checkpoint")
    if path is None:
        return None
    return read_header(path).get("meta", {}).get("steps")


class SimTestSet:
    """The simulated-crowd test scenes: loaded once from shards, or generated per data config (cached)."""

    def __init__(self, spec: dict, limit: int | None) -> None:
        self.spec, self.limit = spec, limit
        self._cache: dict[DataConfig | None, list[Scene]] = {}

    def scenes(self, config: DataConfig) -> list[Scene]:
        if "data_dir" in self.spec:
            key = None
            if key not in self._cache:
                from stopnet.scene_io import load_scenes

                root = Path(self.spec["data_dir"])
                files = sorted(root.glob("*.npz")) if root.is_dir() else [root]
                if not files or not files[0].exists():
                    raise ConfigError(f"sim_test.data_dir {root}: no .npz shards")
                self._cache[key] = [s for f in files for s in load_scenes(f)]
        else:
            key = config
            if key not in self._cache:
                from envs.sim_dataset import generate_scenes
                from eval.open_loop import parse_agents

                s = self.spec
                self._cache[key] = generate_scenes(
                    int(s.get("seed", 999)),
                    int(s.get("scenes", 50)),
                    parse_agents(str(s.get("agents", "50:250"))),
                    config,
                )
        scenes = self._cache[key]
        return scenes if self.limit is None else scenes[: self.limit]


def _check_same(configs: list[DataConfig], what: str, fields: tuple[str, ...]) -> None:
    for f in fields:
        values = {getattr(c, f) for c in configs}
        if len(values) > 1:
            raise ConfigError(
                f"{what}: rows disagree on data config field {f!r} ({sorted(map(str, values))}); "
                "their metrics would not be comparable"
            )


# ---------------------------------------------------------------------- the tables
def table1(rows: list[dict], test: SimTestSet, default_config: DataConfig) -> list[dict]:
    """Trajectory metrics (k = 6) of every row on the simulated test set."""
    out, configs = [], []
    for row in rows:
        predictor, config = row_predictor(row, default_config)
        configs.append(config)
        result = evaluate(test.scenes(config), predictor, config, TABLE1_K, progress=False)
        out.append(
            {
                "label": row["label"],
                **_trajectory_part(result),
                "num_scenes": result["num_scenes"],
                "steps": trained_steps(row),
            }
        )
        log.info("table1 %s: %s", row["label"], out[-1])
    _check_same(configs, "table1", ("future_times", "history_steps"))
    return out


def _trajectory_part(result: dict) -> dict:
    keys = ("minADE", "minFDE", *[f"MR@{d:g}m" for d in MISS_THRESHOLDS], "num_agents")
    return {k: result.get(k) for k in keys}


def table2(rows: list[dict], test: SimTestSet, default_config: DataConfig) -> list[dict]:
    """Occupancy metrics per class at 3 s and 6 s; CE averaged over classes and all steps."""
    out, configs = [], []
    for row in rows:
        predictor, config = row_predictor(row, default_config)
        configs.append(config)
        result = evaluate(test.scenes(config), predictor, config, TABLE1_K, progress=False)
        occ = result.get("occupancy")
        if not occ:
            raise StopNetError(f"table2 row {row['label']!r}: no occupancy was scored (scenes without an ego?)")
        ce = [occ[c]["overall"]["CE"] for c in occ if _finite(occ[c]["overall"]["CE"])]
        entry = {
            "label": row["label"],
            "pillars": row.get("pillars", config.num_pillars),
            "CE": sum(ce) / len(ce) if ce else None,
            "steps": trained_steps(row),
        }
        for c in occ:
            for h in HORIZONS:
                entry[f"{c}_AUC_{h}"] = occ[c][h]["AUC"]
                entry[f"{c}_IoU_{h}"] = occ[c][h]["SoftIoU"]
        entry["occupancy"] = occ
        out.append(entry)
        log.info("table2 %s: CE %s", row["label"], entry["CE"])
    _check_same(configs, "table2", ("fov_m", "occupancy_size", "future_times", "occupancy_class_names"))
    return out


def eth_ucy_table(spec: dict, limit: int | None) -> list[dict]:
    """Leave-one-out ADE/FDE (best-of-20) per test scene; a row's 'folds' maps scene -> checkpoint."""
    from stopnet.data.eth_ucy import load_eth_ucy

    data_dir = Path(spec["data_dir"])
    available = [s for s in ETH_UCY_SCENES if (data_dir / s).is_dir()]
    out = []
    for row in spec["rows"]:
        cells = {}
        for scene in available:
            ckpt = row["folds"].get(scene) if "folds" in row else None
            if "folds" in row and ckpt is None:
                continue
            predictor, config = row_predictor(row, data_preset("eth_ucy"), ckpt)
            scenes = load_eth_ucy(data_dir, scene, "test", config)
            scenes = scenes if limit is None else scenes[:limit]
            result = evaluate(scenes, predictor, config, ETH_UCY_K, progress=False)
            cells[scene] = _trajectory_part(result)
        done = [c for c in cells.values() if _finite(c["minADE"])]
        avg = (
            {"minADE": sum(c["minADE"] for c in done) / len(done), "minFDE": sum(c["minFDE"] for c in done) / len(done)}
            if done
            else None
        )
        out.append({"label": row["label"], "scenes": cells, "mean": avg, "mean_over": sorted(cells)})
        log.info("eth_ucy %s: %s", row["label"], avg)
    return out


def published_rows(path: Path = PUBLISHED) -> list[list[str]]:
    """The table rows of PUBLISHED_RESULTS.md: [method, ETH, HOTEL, UNIV, ZARA1, ZARA2, AVG, source]."""
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 8 and cells[0] not in ("method", "---") and not set(cells[0]) <= set("-: "):
            rows.append(cells)
    return rows


# ---------------------------------------------------------------------- Markdown
def _finite(v) -> bool:
    return isinstance(v, int | float) and math.isfinite(v)


def _f(v, digits: int = 2) -> str:
    return f"{v:.{digits}f}" if _finite(v) else "n/a"


def _steps(row: dict) -> str:
    return "-" if row.get("steps") is None else f"{row['steps']:,}"


def markdown_table1(rows: list[dict]) -> str:
    lines = [
        "| Simulated crowds | minADE6 ↓ | minFDE6 ↓ | MR @ 1m, 2m ↓ | agents | training steps |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['label']} | {_f(r['minADE'])} | {_f(r['minFDE'])} | {_f(r['MR@1m'], 3)}, {_f(r['MR@2m'], 3)} "
            f"| {r['num_agents']} | {_steps(r)} |"
        )
    return "\n".join(lines)


def markdown_table2(rows: list[dict]) -> str:
    classes = [c for c in TABLE2_CLASSES if rows and f"{c}_AUC_3s" in rows[0]] or sorted(
        {k.split("_AUC_")[0] for r in rows for k in r if "_AUC_" in k}
    )
    head = (
        "| Input | # of pillars | CE ↓ | "
        + " | ".join(f"{c} AUC {h} ↑ | {c} IoU {h} ↑" for c in classes for h in HORIZONS)
        + " | training steps |"
    )
    lines = [head, "| --- | --- | ---: |" + " ---: |" * (4 * len(classes) + 1)]
    for r in rows:
        pillars = "-" if r["pillars"] is None else f"{r['pillars']}x{r['pillars']}"
        cells = [f"{_f(r[f'{c}_AUC_{h}'])} | {_f(r[f'{c}_IoU_{h}'])}" for c in classes for h in HORIZONS]
        lines.append(f"| {r['label']} | {pillars} | {_f(r['CE'], 4)} | " + " | ".join(cells) + f" | {_steps(r)} |")
    return "\n".join(lines)


def _ade_fde(cell: str) -> tuple[float, float] | None:
    """'0.64/1.11' -> (0.64, 1.11); None for 'n/a' or anything else."""
    try:
        ade, fde = (float(v) for v in cell.split("(")[0].strip().split("/"))
    except ValueError:
        return None
    return ade, fde


def markdown_eth_ucy(rows: list[dict], published: list[list[str]]) -> str:
    """Our rows, then the published ones; the last column averages every row over the scenes our rows
    cover (published rows with per-scene numbers only), so rows missing a scene compare like for like."""
    ours = sorted({s for r in rows for s in r["mean_over"]}, key=ETH_UCY_SCENES.index)
    same = f"AVG over {'/'.join(s.upper() for s in ours)} (c)"
    lines = [
        f"| method | ETH | HOTEL | UNIV | ZARA1 | ZARA2 | AVG | {same} | source |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def mean_over_ours(per_scene: dict[str, tuple[float, float] | None]) -> str:
        values = [per_scene.get(s) for s in ours]
        if not ours or any(v is None for v in values):
            return "n/a"
        return f"{_f(sum(v[0] for v in values) / len(values))}/{_f(sum(v[1] for v in values) / len(values))}"

    for r in rows:
        cells, per_scene = [], {}
        for s in ETH_UCY_SCENES:
            c = r["scenes"].get(s)
            cells.append(f"{_f(c['minADE'])}/{_f(c['minFDE'])}" if c else "n/a")
            per_scene[s] = (c["minADE"], c["minFDE"]) if c and _finite(c["minADE"]) else None
        avg = (
            "n/a"
            if r["mean"] is None
            else f"{_f(r['mean']['minADE'])}/{_f(r['mean']['minFDE'])} ({len(r['mean_over'])} scenes)"
        )
        lines.append(
            f"| {r['label']} | "
            + " | ".join(cells)
            + f" | {avg} | {mean_over_ours(per_scene)} | this repo, eval.tables |"
        )
    for p in published:
        per_scene = {s: _ade_fde(c) for s, c in zip(ETH_UCY_SCENES, p[1:6])}
        lines.append("| " + " | ".join(p[:7]) + f" | {mean_over_ours(per_scene)} | {p[7]} |")
    return "\n".join(lines)


def render(result: dict) -> str:
    parts = ["# The paper's tables on our data", "", f"Command: `{result['command']}`", ""]
    if "table1" in result:
        parts += [
            "## Table I: trajectory prediction (simulated crowds, k = 6)",
            "",
            markdown_table1(result["table1"]),
            "",
        ]
    if "table2" in result:
        parts += [
            "## Table II: occupancy prediction, raster vs sparse inputs (simulated crowds)",
            "",
            "CE: mean over classes and future steps; AUC: PR-AUC; IoU: Soft-IoU.",
            "",
            markdown_table2(result["table2"]),
            "",
        ]
    if "eth_ucy" in result:
        parts += [
            "## ETH/UCY leave-one-out (best-of-20 ADE/FDE [m])",
            "",
            "Published rows are copied from PUBLISHED_RESULTS.md (read its caveats); our AVG is over the scenes we have,"
            " and the (c) column recomputes every row's average over those same scenes.",
            "",
            markdown_eth_ucy(result["eth_ucy"], published_rows()),
            "",
        ]
    return "\n".join(parts)


# ---------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.tables", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=Path, required=True, help="RUNS.json listing checkpoints/predictors per table")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("eval/results/tables.md"),
        help="Markdown output (default %(default)s); JSON beside it",
    )
    p.add_argument("--config", default="small", help="data preset for rows without a checkpoint (default %(default)s)")
    p.add_argument("--limit", type=int, default=None, help="score only the first N test scenes (overrides RUNS.json)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        output_file(args.out, "--out")
        if args.out.suffix == ".json":
            raise ConfigError(f"--out {args.out}: the Markdown output; its JSON is written beside it (name it .md)")
        output_file(args.out.with_suffix(".json"), "--out (its .json beside)")
    except ConfigError as e:
        log.error("%s", e)
        return 2
    try:
        runs = json.loads(args.runs.read_text())
    except (OSError, json.JSONDecodeError) as e:
        log.error("--runs %s: %s", args.runs, e)
        return 2
    limit = args.limit if args.limit is not None else runs.get("limit")
    default = data_preset(args.config)
    result: dict = {
        "command": "python -m eval.tables " + " ".join(argv if argv is not None else sys.argv[1:]),
        "runs": runs,
    }
    try:
        if runs.get("table1") or runs.get("table2"):
            if "sim_test" not in runs:
                raise ConfigError("RUNS.json: table1/table2 need 'sim_test'")
            test = SimTestSet(runs["sim_test"], limit)
            if runs.get("table1"):
                result["table1"] = table1(runs["table1"], test, default)
            if runs.get("table2"):
                result["table2"] = table2(runs["table2"], test, default)
        if runs.get("eth_ucy"):
            result["eth_ucy"] = eth_ucy_table(runs["eth_ucy"], limit)
    except StopNetError as e:
        log.error("%s", e)
        return 2
    text = render(result)
    atomic_write_text(args.out, text)
    atomic_write_text(args.out.with_suffix(".json"), json.dumps(_json_safe(result), indent=2) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    run_main(main)
