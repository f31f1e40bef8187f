"""The main job: drive the ego through the scenario suite with each planner + predictor and compare.

    python -m eval.closed_loop --agents 200

runs the ``hard`` suite (every family of ``envs.scenarios``, each for ``--episodes`` seeds, inside
a crowd of ``--agents``; ``--suite none`` for the plain crowd with a random route) on the bundled
``crowd`` StopNet model: the main configuration occupancy+stopnet and the baselines no_prediction,
occupancy+constant_velocity and occupancy+oracle (the ground-truth future: an upper bound). It
prints a table and writes ``OUT/results.json`` (``runs``: one row per configuration and agent count
with 95% intervals, the gap closed and the per-family rates; ``pairwise``: paired comparisons;
every episode), ``OUT/results.csv``, ``OUT/families.md`` (collision rate per family and
configuration), ``OUT/outcomes.png`` (collision rate, score and progress with intervals),
``OUT/collisions_vs_agents.png`` (with several agent counts) and ``OUT/latency_vs_agents.png``
with a planner latency benchmark section (``eval.closed_loop_bench``).

Episodes run in a process pool, or as Ray tasks with ``--ray`` (``eval.sweep_runner``); every
finished episode is written at once (atomically), a crashing episode is recorded with its seed and
the others go on, and ``--resume`` skips the episodes already in OUT/results.json. An OUT that
already holds results is never replaced silently: give ``--resume`` to continue it or
``--overwrite`` to start over.

Configurations: ``--configs occupancy+stopnet,trajectory+constant_velocity,no_prediction,sb3:DIR``
or the cross product of ``--planner`` and ``--predictor`` lists. The episode metrics are
documented in ``eval.closed_loop_episode`` and ``eval.nuplan_metrics``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import sys
import time
from pathlib import Path

from envs.background import CROWD_REACTIONS
from envs.scenarios import FAMILIES, SUITES, check_family, suite_families
from eval.closed_loop_bench import benchmark_summary, latency_benchmark
from eval.closed_loop_episode import (
    CROWD_DEFAULTS,
    PLANNER_FACTORIES,
    STOPNET_TRAJECTORY_CLASSES,
    EpisodeSpec,
    build_predictor,
    episode_key,
)
from eval.closed_loop_report import (
    benchmark_table,
    family_table,
    indistinguishable,
    plot_collisions_vs_agents,
    plot_latency,
    plot_outcomes,
    summary,
    table,
    write_csv,
)
from eval.sweep_runner import import_ray, run_sweep, set_threads
from planners.sb3_policy import TRUST_PICKLE_HELP
from planners.scoring import ScoringConfig
from stopnet.cli import name_list, run_main
from stopnet.config import DataConfig, data_preset
from stopnet.errors import CheckpointError, ConfigError
from stopnet.fast import hardware_record
from stopnet.scene_io import atomic_write_text, output_dir, output_file

log = logging.getLogger("eval.closed_loop")

DEFAULT_CONFIGS = "occupancy+stopnet,no_prediction,occupancy+constant_velocity,occupancy+oracle"
RESULTS_FORMAT = "stopnet-closed-loop-v1"


def _int_list(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers separated by commas, got {text!r}") from None
    if not vals or min(vals) < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative integers, got {text!r}")
    return vals


def _scoring_overrides(text: str) -> dict[str, float]:
    """``KEY=VALUE,...`` -> {ScoringConfig field: value}; the fields are checked by ``ScoringConfig.with_overrides``."""
    out = {}
    for part in (p.strip() for p in text.split(",") if p.strip()):
        key, eq, value = part.partition("=")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            eq = ""
        if not eq or not key.strip():
            raise argparse.ArgumentTypeError(f"expected KEY=NUMBER pairs separated by commas, got {part!r}")
    try:
        ScoringConfig().with_overrides(out)  # unknown fields and bad values fail here, before any episode
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.closed_loop", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--agents",
        type=_int_list,
        default=None,
        help="background agents: one number or a list for a sweep, e.g. 10,50,100,200,500 (default 200; "
        "with --scenario the log's own agents, so not allowed there)",
    )
    p.add_argument(
        "--episodes", type=int, default=3, help="episodes (seeds) per configuration and agent count (default 3)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode i uses seed + i (default 0)")
    p.add_argument(
        "--suite",
        default="hard",
        help=f"scenario suite: a named mix of families, each run for --episodes seeds ({', '.join(sorted(SUITES))}; "
        "default hard, every family), or 'none' for the plain crowd with a random route (docs/scenarios.md)",
    )
    p.add_argument(
        "--family",
        default=None,
        help=f"comma list of scenario families instead of a suite's ({', '.join(FAMILIES)})",
    )
    p.add_argument(
        "--difficulty",
        type=float,
        default=0.5,
        help="difficulty of the scenario families in [0, 1]: later, closer threats when higher (default 0.5)",
    )
    p.add_argument(
        "--configs",
        default=None,
        help=f"comma list of PLANNER+PREDICTOR, no_prediction or sb3:NAME/DIR (a bundled or trained SB3 policy; default {DEFAULT_CONFIGS})",
    )
    p.add_argument(
        "--planner",
        default=None,
        help=f"comma list of planners ({', '.join(sorted(PLANNER_FACTORIES))}, sb3:DIR); crossed with --predictor",
    )
    p.add_argument(
        "--predictor",
        default=None,
        help="comma list of predictors (stopnet, constant_velocity, oracle, ...); crossed with --planner",
    )
    p.add_argument(
        "--scoring",
        type=_scoring_overrides,
        default={},
        metavar="KEY=VALUE,...",
        help="ScoringConfig fields of the occupancy and trajectory planners instead of their defaults, e.g. "
        "occupancy_floor=0.3,occupancy_full=0.7 (planners/scoring.py; recorded in the results' settings)",
    )
    p.add_argument(
        "--model",
        default="crowd",
        help="StopNet model for the stopnet predictor: bundled name or checkpoint path (default crowd)",
    )
    p.add_argument(
        "--trajectory-classes",
        type=name_list,
        default=STOPNET_TRAJECTORY_CLASSES,
        help="comma list of occupancy classes or agent types the stopnet predictor also renders from its own "
        "trajectory head (default pedestrian,cyclist: the bundled crowd model's occupancy head barely learns "
        "pedestrians and loses cyclists, inside the vehicle class, after about a second; "
        "'' = the occupancy head alone)",
    )
    p.add_argument("--out", type=Path, default=Path("out/closed_loop"), help="output folder (default out/closed_loop)")
    p.add_argument(
        "--rerun",
        type=Path,
        default=None,
        help="write a rerun recording (.rrd) of the first episode of the first configuration",
    )
    p.add_argument("--rerun-steps", type=int, default=100, help="steps logged to the recording (default 100)")
    p.add_argument("--device", default="cpu", help="torch device of learned predictors (default cpu)")
    p.add_argument("--trust-pickle", action="store_true", help="sb3: policies: " + TRUST_PICKLE_HELP)
    p.add_argument(
        "--workers", type=int, default=2, help="worker processes for episodes (default 2; 1 = in this process)"
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads per process or Ray task (default: CPU cores / workers, 1 with --ray; the benchmark "
        "uses the same)",
    )
    p.add_argument(
        "--ray",
        metavar="auto|ADDRESS",
        default=None,
        help="run the episodes as Ray tasks instead of --workers: auto = the cluster running here (or at "
        "RAY_ADDRESS), else a local one started for the sweep; ADDRESS = a cluster's HOST:6379 or ray://HOST:10001 "
        "(needs pip install .[ray]; each task reserves --threads CPUs)",
    )
    p.add_argument(
        "--resume", action="store_true", help="keep the episodes already in OUT/results.json and run only the rest"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the results already in OUT (without it, or --resume, an OUT holding results is an error)",
    )
    p.add_argument(
        "--max-steps",
        type=int,
        default=300,
        help="policy steps per episode, the time budget to reach the goal (default 300 = 30 s: the oracle reaches "
        "its goal in >= 90%% of the hard suite's episodes, eval/README.md 'Scenario suite')",
    )
    p.add_argument("--policy-frequency", type=int, default=10, help="planning / control rate [Hz] (default 10)")
    p.add_argument("--goal-m", type=float, default=100.0, help="route distance to the goal [m] (default 100)")
    p.add_argument(
        "--map-grid",
        type=int,
        default=3,
        help="intersections per side of the env map, fixed so more agents = denser (default 3)",
    )
    p.add_argument(
        "--scenario",
        default=None,
        help="replay a logged scene (Waymo Scenario TFRecord or AV2 folder) around the ego instead of the simulated "
        "crowd: non-reactive agents; the agents column is then the log's tracks other than the SDC",
    )
    p.add_argument(
        "--crowd-reaction",
        choices=CROWD_REACTIONS,
        default="all",
        help="how the background agents react to the ego: all (vehicles brake for it, pedestrians avoid it; default), "
        "follow (only vehicles behind it in its lane follow it, nobody yields to it), none (nuPlan-style non-reactive)",
    )
    p.add_argument(
        "--non-reactive",
        dest="crowd_reaction",
        action="store_const",
        const="none",
        help="alias of --crowd-reaction none",
    )
    p.add_argument(
        "--jaywalker-share",
        type=float,
        default=CROWD_DEFAULTS["jaywalker_share"],
        help=f"share of pedestrians who cross mid-block now and then (default {CROWD_DEFAULTS['jaywalker_share']})",
    )
    p.add_argument(
        "--pedestrian-share",
        type=float,
        default=CROWD_DEFAULTS["pedestrian_share"],
        help=f"share of pedestrians among the agents (default {CROWD_DEFAULTS['pedestrian_share']})",
    )
    p.add_argument(
        "--benchmark-agents",
        type=_int_list,
        default=[10, 100, 200, 500],
        help="agent counts of the latency benchmark section (default 10,100,200,500)",
    )
    p.add_argument(
        "--benchmark-steps", type=int, default=20, help="timed scenes per agent count in the benchmark (default 20)"
    )
    p.add_argument("--no-benchmark", action="store_true", help="skip the latency benchmark section")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    return p


def parse_configs(args: argparse.Namespace) -> list[tuple[str, str]]:
    """[(planner, predictor)] from --configs or --planner x --predictor ("none" for planners without one)."""
    if args.configs and (args.planner or args.predictor):
        raise ConfigError("give either --configs or --planner/--predictor, not both")
    if args.planner or args.predictor:
        planners = (args.planner or "occupancy").split(",")
        predictors = (args.predictor or "stopnet").split(",")
        items = [
            p if p == "no_prediction" or p.startswith("sb3:") else f"{p}+{q}" for p in planners for q in predictors
        ]
        items = list(dict.fromkeys(items))
    else:
        items = (args.configs or DEFAULT_CONFIGS).split(",")
    import stopnet.predictors  # noqa: F401  (registers the built-in predictors)
    from stopnet.prediction import PREDICTORS

    out = []
    for item in (i.strip() for i in items if i.strip()):
        if item.startswith("sb3:"):
            from planners.sb3_policy import SB3Policy

            policy = SB3Policy.load(item[4:], trust_pickle=args.trust_pickle)
            trained_hz = policy.config.get("policy_frequency")
            if trained_hz is not None and int(trained_hz) != args.policy_frequency:
                raise ConfigError(
                    f"config {item!r}: the policy was trained acting at {trained_hz} Hz, the harness runs at "
                    f"--policy-frequency {args.policy_frequency} (its actions would be held for another time); "
                    f"run with --policy-frequency {trained_hz}"
                )
            out.append((item, policy.predictor))
            continue
        planner, _, predictor = item.partition("+")
        if planner not in PLANNER_FACTORIES:
            raise ConfigError(
                f"config {item!r}: unknown planner {planner!r}; choose one of {sorted(PLANNER_FACTORIES)} or sb3:DIR"
            )
        if planner == "no_prediction":
            if predictor:
                raise ConfigError(f"config {item!r}: no_prediction takes no predictor")
            out.append((planner, "none"))
        elif not predictor:
            raise ConfigError(f"config {item!r}: planner {planner!r} needs a predictor, e.g. {planner}+stopnet")
        elif predictor not in PREDICTORS:
            raise ConfigError(f"config {item!r}: unknown predictor {predictor!r}; choose one of {sorted(PREDICTORS)}")
        else:
            out.append((planner, predictor))
    if not out:
        raise ConfigError("--configs: no configuration given")
    return list(dict.fromkeys(out))


def replay_agents(scenario: str) -> int:
    """The agents a --scenario log replays around the ego (its tracks other than the SDC); ConfigError if none."""
    from stopnet.data import load_logs

    logs = load_logs(scenario)
    if not logs:
        raise ConfigError(f"--scenario {scenario}: holds no log to replay")
    first = logs[0]
    return int(first.num_agents - (first.ego_index is not None))


def check_outputs(args: argparse.Namespace) -> None:
    """Every output option is writable, and OUT's earlier results are only continued or replaced on request."""
    if args.resume and args.overwrite:
        raise ConfigError("give --resume (continue OUT's results) or --overwrite (replace them), not both")
    out = output_dir(args.out, "--out")
    if args.rerun is not None:
        output_file(args.rerun, "--rerun")
    results = out / "results.json"
    if results.exists() and not (args.resume or args.overwrite):
        raise ConfigError(
            f"--out {out} already holds results ({results}); use --resume to continue them, "
            "--overwrite to replace them, or another --out"
        )


def resolve_data_config(
    configs: list[tuple[str, str]], model: str, device: str, trust_pickle: bool = False
) -> DataConfig:
    """The StopNet model's data config when a configuration uses it (so every predictor shares its grid), else "small".

    A missing bundled model is a CheckpointError naming the command that trains it.
    """
    if any(pred == "stopnet" for _, pred in configs):
        try:
            return build_predictor("stopnet", None, model, device).data_config  # type: ignore[arg-type]
        except CheckpointError as e:
            raise CheckpointError(
                f"{e}\n(or run without StopNet: --configs no_prediction,occupancy+constant_velocity,occupancy+oracle)"
            ) from e
    for planner, _ in configs:
        if planner.startswith("sb3:"):
            from planners.sb3_policy import SB3Policy

            return SB3Policy.load(planner[4:], trust_pickle=trust_pickle).data_config
    return data_preset("small")


def resolve_families(args: argparse.Namespace) -> tuple[str | None, list[str | None]]:
    """(suite name or None, the families to run: [None] for the plain crowd); ConfigError on unknown names."""
    if args.family:
        fams = [check_family(f.strip()) for f in args.family.split(",") if f.strip()]
        if not fams:
            raise ConfigError("--family: no family given")
        return None, list(dict.fromkeys(fams))
    if args.scenario or args.suite in (None, "none"):
        return None, [None]
    return args.suite, list(suite_families(args.suite))


def _settings(args: argparse.Namespace, cfg: DataConfig) -> dict:
    return {
        "suite": args.suite_name,
        "families": args.families,
        "difficulty": args.difficulty,
        "max_steps": args.max_steps,
        "policy_frequency": args.policy_frequency,
        "goal_m": args.goal_m,
        "map_grid": args.map_grid,
        "scenario": args.scenario,
        "crowd_reaction": args.crowd_reaction,
        "jaywalker_share": args.jaywalker_share,
        "pedestrian_share": args.pedestrian_share,
        "model": args.model,
        "trajectory_classes": list(args.trajectory_classes),
        "data_config": cfg.to_dict(),
        # Only when given: results written before the flag existed resume under the defaults.
        **({"scoring": args.scoring} if args.scoring else {}),
    }


def load_previous(path: Path, settings: dict) -> list[dict]:
    """Finished episodes of an earlier run with the same settings (ConfigError if they differ)."""
    if not path.is_file():
        return []
    try:
        prev = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"--resume: {path} is not valid JSON ({e}); remove it or use another --out") from e
    if prev.get("format") != RESULTS_FORMAT:
        raise ConfigError(f"--resume: {path} is not a closed-loop results file")
    if prev.get("settings") != json.loads(json.dumps(settings)):
        raise ConfigError(
            f"--resume: {path} was written with other settings {prev.get('settings')}; use the same flags or another --out"
        )
    return [e for e in prev.get("episodes", []) if e.get("status") == "ok"]


def _write(out: Path, settings: dict, episodes: list[dict], bench: list[dict], command: list[str]) -> list[dict]:
    report = summary(episodes)  # scored episodes, rows with intervals, paired comparisons
    runs = report["runs"]
    doc = {
        "format": RESULTS_FORMAT,
        "command": "python -m eval.closed_loop " + " ".join(command),
        "settings": settings,
        "hardware": hardware_record(),
        "runs": runs,
        "pairwise": report["pairwise"],
        "latency_benchmark": {"rows": bench, "summary": benchmark_summary(bench)} if bench else None,
        "memory": memory_summary(episodes),
        "errors": [
            {k: e.get(k) for k in ("planner", "predictor", "agents", "seed", "error")}
            for e in episodes
            if e["status"] != "ok"
        ],
        "episodes": report["episodes"],
    }
    atomic_write_text(out / "results.json", json.dumps(doc, indent=1))
    write_csv(out / "results.csv", runs)
    return runs


def memory_summary(episodes: list[dict]) -> dict:
    """RSS [MiB] of each worker at its first and last episode (flat memory: last ~ first)."""
    by_pid: dict[int, list[dict]] = {}
    for e in episodes:
        by_pid.setdefault(e.get("pid", 0), []).append(e)
    return {
        str(pid): {
            "episodes": len(rows),
            "rss_mb_first_end": rows[0].get("rss_mb_end"),
            "rss_mb_last_end": rows[-1].get("rss_mb_end"),
        }
        for pid, rows in by_pid.items()
    }


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    if args.episodes < 1 or args.max_steps < 1 or args.workers < 1 or (args.threads is not None and args.threads < 1):
        raise ConfigError("--episodes, --max-steps, --workers and --threads must be >= 1")
    if args.ray is not None:
        import_ray()  # a missing optional extra fails before any work
    configs = parse_configs(args)
    if not 0.0 <= args.difficulty <= 1.0:
        raise ConfigError(f"--difficulty must be in [0, 1], got {args.difficulty}")
    if args.scenario and args.family:
        raise ConfigError("--family runs on the synthetic crowd; it cannot be combined with --scenario (a log)")
    args.suite_name, args.families = resolve_families(args)
    if args.scenario:
        if args.agents is not None:
            raise ConfigError("--agents does not apply with --scenario: the log's own agents are replayed")
        args.agents = [replay_agents(args.scenario)]
        print(f"replaying {args.scenario}: {args.agents[0]} logged agents around the ego")
    elif args.agents is None:
        args.agents = [200]
    check_outputs(args)
    cfg = resolve_data_config(configs, args.model, args.device, args.trust_pickle)
    out: Path = args.out
    settings = _settings(args, cfg)
    episodes = load_previous(out / "results.json", settings) if args.resume else []
    done = {episode_key(e) for e in episodes}
    env_kwargs = {"jaywalker_share": args.jaywalker_share, "pedestrian_share": args.pedestrian_share}
    if args.scenario:
        env_kwargs["scenario"] = args.scenario
    specs = []
    # Seed-major order: a sweep stopped early (or still running) holds every family and configuration.
    for agents, i, family, (planner, predictor) in itertools.product(
        args.agents, range(args.episodes), args.families, configs
    ):
        spec = EpisodeSpec(
            planner=planner,
            predictor=predictor,
            agents=agents,
            seed=args.seed + i,
            max_steps=args.max_steps,
            data_config=cfg.to_dict(),
            model=args.model,
            trajectory_classes=args.trajectory_classes,
            device=args.device,
            trust_pickle=args.trust_pickle,
            policy_frequency=args.policy_frequency,
            goal_m=args.goal_m,
            map_grid=args.map_grid,
            rerun=str(args.rerun) if args.rerun and not specs and not episodes else "",
            rerun_steps=args.rerun_steps,
            env_kwargs=env_kwargs,
            scoring=args.scoring,
            crowd_reaction=args.crowd_reaction,
            suite=args.suite_name,
            family=family,
            difficulty=args.difficulty,
        )
        if spec.key not in done:
            specs.append(spec)
    if len(done):
        log.warning("resuming: %d finished episodes kept, %d to run", len(done), len(specs))
    command = list(sys.argv[1:]) if argv is None else list(argv)
    bench: list[dict] = []

    def on_done(row: dict) -> None:
        episodes.append(row)
        if row["status"] != "ok":
            log.error("episode %s seed %s failed: %s", row.get("planner"), row.get("seed"), row.get("error"))
        _write(out, settings, episodes, bench, command)

    t0 = time.perf_counter()
    if args.threads:
        threads = args.threads
    else:
        threads = 1 if args.ray is not None else max(1, (os.cpu_count() or 2) // args.workers)
    run_sweep(specs, on_done, args.workers, threads, ray_address=args.ray)
    if not args.no_benchmark:
        # Same threads per process as the episodes: on a loaded 2-core machine a second torch
        # thread makes StopNet 10-20x slower (measured 47 ms vs 1,050 ms per call).
        set_threads(threads)
        main_pred = "stopnet" if any(p == "stopnet" for _, p in configs) else "constant_velocity"
        bench.extend(
            latency_benchmark(
                args.benchmark_agents,
                cfg,
                main_pred,
                args.model,
                args.device,
                args.benchmark_steps,
                args.seed,
                trajectory_classes=args.trajectory_classes,
            )
        )
    runs = _write(out, settings, episodes, bench, command)
    if any(f is not None for f in args.families):
        atomic_write_text(out / "families.md", family_table(runs) + "\n")
    plot_outcomes(out / "outcomes.png", runs)
    if len(args.agents) > 1:
        plot_collisions_vs_agents(out / "collisions_vs_agents.png", runs)
    plot_latency(out / "latency_vs_agents.png", runs, bench)
    print(table(runs))
    print(indistinguishable(summary(episodes)["pairwise"]))
    if bench:
        print()
        print("planner latency benchmark (same scenes for every row)")
        print(benchmark_table(bench))
        for k, v in benchmark_summary(bench).items():
            print(f"  {k}: {v:.3g}")
    errors = [e for e in episodes if e["status"] != "ok"]
    for e in errors:
        print(
            f"FAILED episode planner={e['planner']} predictor={e['predictor']} agents={e['agents']} seed={e['seed']}: {e['error']}"
        )
    print(
        f"\nwrote {out / 'results.json'}, {out / 'results.csv'}, {out / 'outcomes.png'}, {out / 'latency_vs_agents.png'} ({time.perf_counter() - t0:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    run_main(main)
