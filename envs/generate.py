"""Write simulated training scenes to sharded ``.npz`` files with a manifest.

    python -m envs.generate --agents 50:400 --scenes 1024 --seed 0 --out runs/sim

Shard ``k`` holds up to ``--scenes-per-shard`` scenes generated from a seed derived from
``--seed`` and ``k`` (so any shard can be regenerated alone). Shards are written atomically and
``manifest.json`` (the generator config, the data config, the shards) records each shard's
SHA-256 as soon as it is written. Re-running the command skips the shards that exist and match
their checksum, so an interrupted run resumes; a shard that does not match (truncated, modified)
is regenerated, with a warning naming it. A shard the manifest has no checksum for (written by an
older version, or just before a kill) is kept if it reads back with its scene count.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from envs.sim_dataset import GeneratorConfig, generate_scenes, parse_agents
from stopnet.cli import float_in, positive_float, positive_int, run_main, seed_int
from stopnet.config import DataConfig, data_preset
from stopnet.errors import ConfigError, DataFormatError, StopNetError
from stopnet.scene_io import atomic_write_text, load_scenes, save_scenes

log = logging.getLogger(__name__)
GENERATOR = "envs.generate/1"


def shard_seed(seed: int, shard: int) -> int:
    """The seed of shard ``shard`` of a run with ``seed`` (independent streams per shard)."""
    return int(np.random.SeedSequence([int(seed), int(shard)]).generate_state(1)[0])


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def shard_problem(path: Path, scenes: int, sha256: str | None) -> str | None:
    """Why the shard at ``path`` cannot be kept ("missing", a checksum mismatch, unreadable), or None.

    With a recorded ``sha256`` the file must match it; without one it must read back with ``scenes`` scenes.
    """
    if not path.is_file():
        return "missing"
    if sha256 is not None:
        return None if file_sha256(path) == sha256 else "does not match its manifest checksum (truncated or modified)"
    try:
        n = len(load_scenes(path))
    except DataFormatError as e:
        return f"is unreadable ({e})"
    return None if n == scenes else f"holds {n} scenes, the manifest says {scenes}"


def parse_agents_arg(text: str) -> tuple[int, int]:
    """'200' -> (200, 200); '50:400' -> (50, 400)."""
    try:
        parts = [int(p) for p in text.split(":")]
    except ValueError:
        raise ConfigError(f"--agents must be N or LOW:HIGH integers, got {text!r}") from None
    if len(parts) not in (1, 2):
        raise ConfigError(f"--agents must be N or LOW:HIGH, got {text!r}")
    return parse_agents(parts[0] if len(parts) == 1 else (parts[0], parts[1]))


def generate(
    out: Path,
    scenes: int,
    seed: int,
    agents: tuple[int, int],
    data_config: DataConfig,
    scenes_per_shard: int = 32,
    generator: GeneratorConfig | None = None,
    progress: bool = True,
) -> dict:
    """Generate (or resume) a sharded dataset in ``out``; return the manifest."""
    gen = generator or GeneratorConfig()
    if scenes < 1 or scenes_per_shard < 1:
        raise ConfigError(f"--scenes and --scenes-per-shard must be >= 1, got {scenes}, {scenes_per_shard}")
    out.mkdir(parents=True, exist_ok=True)
    config = {
        "agents": list(agents),
        "scenes": scenes,
        "seed": seed,
        "scenes_per_shard": scenes_per_shard,
        "generator_config": dataclasses.asdict(gen),
    }
    manifest_path = out / "manifest.json"
    recorded: dict[str, str] = {}  # shard file -> SHA-256 the manifest recorded
    if manifest_path.exists():
        try:
            old = json.loads(manifest_path.read_text())
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
        except (UnicodeDecodeError, ValueError) as e:
            raise DataFormatError(f"{manifest_path}: not a readable manifest ({e}); use another --out") from None
        same = json.loads(json.dumps({"config": config, "data_config": data_config.to_dict()}))
        if old.get("config") != same["config"] or old.get("data_config") != same["data_config"]:
            raise ConfigError(
                f"{out} holds a dataset generated with other settings ({old.get('config')}); use another --out"
            )
        for e in old.get("shards") or []:
            if isinstance(e, dict) and isinstance(e.get("sha256"), str):
                recorded[str(e.get("file"))] = e["sha256"]
    n_shards = -(-scenes // scenes_per_shard)
    shards = []
    todo = []
    for k in range(n_shards):
        n = min(scenes_per_shard, scenes - k * scenes_per_shard)
        entry = {"file": f"shard-{k:05d}.npz", "scenes": n, "seed": shard_seed(seed, k)}
        shards.append(entry)
        path = out / entry["file"]
        problem = shard_problem(path, n, recorded.get(entry["file"]))
        if problem is None:
            entry["sha256"] = recorded.get(entry["file"]) or file_sha256(path)
            continue
        if problem != "missing":
            log.warning("%s %s; regenerating it", path, problem)
        todo.append(entry)
    manifest = {
        "config": config,
        "data_config": data_config.to_dict(),
        "shards": shards,
        "generator": GENERATOR,
        "complete": False,
    }
    atomic_write_text(manifest_path, json.dumps(manifest, indent=2))
    log.info("%d of %d shards to generate in %s", len(todo), n_shards, out)
    for entry in tqdm(todo, desc="shards", unit="shard", disable=not progress):
        batch = generate_scenes(entry["seed"], entry["scenes"], agents, data_config, gen)
        save_scenes(out / entry["file"], batch)
        entry["sha256"] = file_sha256(out / entry["file"])
        atomic_write_text(manifest_path, json.dumps(manifest, indent=2))  # the shard is done, and its checksum
    manifest["complete"] = True
    atomic_write_text(manifest_path, json.dumps(manifest, indent=2))
    return manifest


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m envs.generate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--agents",
        default="50:400",
        help="background agents per rollout: N or LOW:HIGH drawn per rollout (default 50:400)",
    )
    p.add_argument("--scenes", type=positive_int, required=True, help="total number of scenes")
    p.add_argument(
        "--seed", type=seed_int, default=0, help="base seed; shard k uses a seed derived from it (default 0)"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (shards + manifest.json)")
    p.add_argument("--scenes-per-shard", type=positive_int, default=32, help="scenes per .npz shard (default 32)")
    p.add_argument("--data-config", default="small", help="DataConfig preset: small | paper | eth_ucy (default small)")
    p.add_argument(
        "--stride",
        type=positive_float,
        default=GeneratorConfig.stride_s,
        help="seconds between scene cuts of one rollout (default 2.0)",
    )
    p.add_argument(
        "--scenes-per-rollout",
        type=positive_int,
        default=GeneratorConfig.scenes_per_rollout,
        help="scenes cut from one rollout (default 8)",
    )
    p.add_argument(
        "--pedestrian-share",
        type=float_in(0.0, 1.0),
        default=GeneratorConfig.pedestrian_share,
        help="share of pedestrians (default 0.4)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        gen = GeneratorConfig(
            stride_s=args.stride, scenes_per_rollout=args.scenes_per_rollout, pedestrian_share=args.pedestrian_share
        )
        manifest = generate(
            args.out,
            args.scenes,
            args.seed,
            parse_agents_arg(args.agents),
            data_preset(args.data_config),
            args.scenes_per_shard,
            gen,
            not args.quiet,
        )
    except StopNetError as e:
        p.error(str(e))
    print(json.dumps({"out": str(args.out), "shards": len(manifest["shards"]), "scenes": args.scenes}))
    return 0


if __name__ == "__main__":
    run_main(main)
