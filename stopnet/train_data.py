"""Training data: dataset specs -> scene lists, deterministic per-step batches, occupancy targets.

Dataset specs (``load_dataset``):

* ``sim:DIR`` — the env's shards (``DIR/manifest.json`` + ``shard-*.npz``, ``python -m envs.generate``);
  the last ``eval_fraction`` of the scenes is held out. A shard that does not match its manifest
  checksum is a DataFormatError.
* ``eth_ucy:DATA_DIR:FOLD`` — ETH/UCY Social-GAN windows of one leave-one-out fold (``stopnet.data.eth_ucy``):
  trains on the fold's train split, holds out its val split.
* ``womd:PATH`` / ``av2:PATH`` — any file/folder ``stopnet.data.load_scenes`` reads (smoke tests);
  the last ``eval_fraction`` is held out.
* ``mix:FILE_OR_NAME`` — simulated and logged sources with sampling weights, held out by whole
  log (``stopnet.train_mix``; named mixes in ``stopnet/data/mixes/``). ``dut:DIR`` and
  ``eth_ucy10:DIR`` are one-source mixes of weight 1 (sliding 10 Hz windows, held out by log).

Every scene is mapped to the scene frame (``to_scene_frame``) once. Batches are a pure function of
(seed, step, rank): resuming at step s replays exactly the batches an uninterrupted run would see.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from stopnet.batch import SceneBatch, collate_scenes
from stopnet.config import DataConfig
from stopnet.errors import ConfigError, DataFormatError
from stopnet.occupancy import future_occupancy
from stopnet.scene import AX, AY, LENGTH, VX, VY, WIDTH, Scene, X, Y, to_scene_frame, transform_scene
from stopnet.scene_io import load_scenes

log = logging.getLogger(__name__)


@dataclass
class TrainData:
    """Train and held-out scenes (scene frame) plus a JSON identity of where they came from.

    ``train`` is a list, or for a mix a ``train_mix.MixedScenes`` (a sequence whose uniform
    draws follow the source weights); ``eval_sources`` holds a mix's held-out scenes by source.
    """

    train: Sequence[Scene]
    eval: list[Scene]
    identity: dict = field(default_factory=dict)
    eval_sources: dict[str, list[Scene]] = field(default_factory=dict)


def _check_steps(scenes: list[Scene], cfg: DataConfig, spec: str) -> None:
    for s in scenes:
        if s.history_steps != cfg.history_steps or s.future_steps != cfg.future_steps:
            raise ConfigError(
                f"dataset {spec!r}: scene {s.meta.scene_id!r} has H={s.history_steps}, T={s.future_steps}; "
                f"the model's data config needs H={cfg.history_steps}, T={cfg.future_steps}"
            )


def _scene_frame(scenes: list[Scene]) -> list[Scene]:
    return [s if s.meta.frame == "scene" else to_scene_frame(s) for s in scenes]


def _load_sim(directory: str, cfg: DataConfig) -> tuple[list[Scene], dict]:
    d = Path(directory)
    mpath = d / "manifest.json"
    try:
        manifest = json.loads(mpath.read_text())
    except FileNotFoundError:
        raise DataFormatError(f"{mpath} not found: generate data with `python -m envs.generate --out {d}`") from None
    except json.JSONDecodeError as e:
        raise DataFormatError(f"{mpath}: invalid JSON ({e})") from e
    stored = manifest.get("data_config")
    # Only the fields that shape a scene must agree: the same shards serve any pillar/occupancy grid.
    if stored is not None and DataConfig.from_dict(stored).scene_fields() != cfg.scene_fields():
        raise ConfigError(
            f"{mpath}: generated for {DataConfig.from_dict(stored).scene_fields()}, the model needs {cfg.scene_fields()}"
        )
    scenes: list[Scene] = []
    for shard in manifest.get("shards", []):
        path = d / shard["file"]
        sha = shard.get("sha256")
        if sha is not None and path.is_file() and hashlib.sha256(path.read_bytes()).hexdigest() != sha:
            raise DataFormatError(
                f"{path}: does not match the checksum in {mpath.name} (truncated or modified); re-run the "
                "`python -m envs.generate` command that made it to regenerate it"
            )
        scenes.extend(load_scenes(path))
    if not scenes:
        raise DataFormatError(f"{mpath}: lists no scenes")
    # The dataset's identity is what generated it (config, seeds, shard list), not the shards' bytes:
    # ``envs.generate`` re-run on another machine writes the same scenes in differently stamped zips,
    # and a run resumed there must accept them. The bytes are checked against the manifest above.
    recipe = {k: manifest.get(k) for k in ("generator", "config", "data_config")}
    recipe["shards"] = [(sh.get("file"), sh.get("scenes"), sh.get("seed")) for sh in manifest.get("shards", [])]
    digest = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:16]
    return scenes, {
        "generator_sha256_16": digest,
        "generator": manifest.get("generator"),
        "config": manifest.get("config"),
    }


def _split(scenes: list[Scene], eval_fraction: float) -> tuple[list[Scene], list[Scene]]:
    n_eval = int(round(len(scenes) * eval_fraction))
    if eval_fraction > 0 and len(scenes) > 1:
        n_eval = max(1, n_eval)
    return scenes[: len(scenes) - n_eval], scenes[len(scenes) - n_eval :]


def load_dataset(spec: str, cfg: DataConfig, eval_fraction: float = 0.1) -> TrainData:
    """Parse a dataset spec (module docstring) into train / held-out scene lists in the scene frame."""
    kind, _, rest = spec.partition(":")
    if not rest:
        raise ConfigError(
            f"dataset spec {spec!r} must look like sim:DIR, eth_ucy:DATA_DIR:FOLD, womd:PATH, av2:PATH, "
            "mix:FILE_OR_NAME, dut:DIR or eth_ucy10:DIR"
        )
    if kind in ("mix", "dut", "eth_ucy10"):
        from stopnet.train_mix import MixConfig, SourceConfig, load_mix, read_mix

        mix = read_mix(rest) if kind == "mix" else MixConfig((SourceConfig(spec, 1.0, name=kind),), name=kind)
        return load_mix(mix, cfg, eval_fraction, spec)
    if kind == "sim":
        scenes, extra = _load_sim(rest, cfg)
        train, held = _split(_scene_frame(scenes), eval_fraction)
    elif kind == "eth_ucy":
        from stopnet.data.eth_ucy import load_eth_ucy

        data_dir, _, fold = rest.rpartition(":")
        if not data_dir:
            raise ConfigError(f"dataset spec {spec!r}: expected eth_ucy:DATA_DIR:FOLD")
        train = _scene_frame(load_eth_ucy(data_dir, fold, "train", cfg))
        held = _scene_frame(load_eth_ucy(data_dir, fold, "val", cfg))
        extra = {"fold": fold, "train_split": "train", "eval_split": "val"}
    elif kind in ("womd", "av2"):
        from stopnet.data import load_scenes as load_source_scenes

        train, held = _split(_scene_frame(load_source_scenes(rest, cfg)), eval_fraction)
        extra = {}
    else:
        raise ConfigError(
            f"dataset spec {spec!r}: unknown kind {kind!r} (sim, eth_ucy, womd, av2, mix, dut, eth_ucy10)"
        )
    _check_steps(train + held, cfg, spec)
    if not train:
        raise DataFormatError(f"dataset {spec!r} has no training scenes")
    identity = {"spec": spec, "train_scenes": len(train), "eval_scenes": len(held), **extra}
    return TrainData(train=train, eval=held, identity=identity)


def sample_indices(n: int, global_batch: int, step: int, seed: int, piece: int = 0, pieces: int = 1) -> list[int]:
    """Scene indices of one piece of the global batch of ``step`` (pieces = processes x micro-batches).

    The global batch takes positions step * B .. step * B + B - 1 of an endless stream of epochs,
    each a permutation seeded by (seed, epoch); piece q takes the positions congruent to q mod pieces.
    """
    out = []
    for i in range(piece, global_batch, pieces):
        p = step * global_batch + i
        epoch, pos = divmod(p, n)
        out.append(int(_epoch_permutation(n, seed, epoch)[pos]))
    return out


@functools.lru_cache(maxsize=2)
def _epoch_permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    """The permutation of epoch ``epoch`` (cached: a step's batch mostly lies in one epoch)."""
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    perm.flags.writeable = False
    return perm


@dataclass(frozen=True)
class Augmentation:
    """Random whole-scene augmentation of training batches (about the scene-frame origin).

    Attributes:
        rotate: rotate each scene by an angle uniform in [-pi, pi).
        max_scale: scale each scene (positions, extents, velocities, accelerations, map points) by a
            factor log-uniform in [1 / max_scale, max_scale]; 1 keeps the scale. A change of units,
            as if the same crowd walked faster or slower in a larger or smaller world.
        ego_shift_m, ego_turn_deg: move everything but the ego (other agents, road, lights) by a
            rigid transform about the ego: a shift uniform in [-ego_shift_m, ego_shift_m] along each
            axis [m], then a turn uniform in [-ego_turn_deg, ego_turn_deg] [deg] (``jitter_around_ego``).
            Every simulated ego drives exactly on a lane centre line; a model trained on that alone
            told the ego from other vehicles by it: with the map moved 0.8 m, or turned 1 degree,
            about a lone ego, the ``crowd`` model predicted p ~ 1.0 vehicle occupancy on the ego's
            own path (the closed-loop ego, which steers, is never exactly on the line).
    """

    rotate: bool = False
    max_scale: float = 1.0
    ego_shift_m: float = 0.0
    ego_turn_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.max_scale) and self.max_scale >= 1.0):
            raise ConfigError(f"augmentation max_scale must be a finite number >= 1, got {self.max_scale}")
        for name in ("ego_shift_m", "ego_turn_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0.0 <= v <= 90.0):
                raise ConfigError(f"augmentation {name} must be a number in [0, 90], got {v}")

    @property
    def jitters_ego(self) -> bool:
        return self.ego_shift_m > 0.0 or self.ego_turn_deg > 0.0

    @property
    def active(self) -> bool:
        return self.rotate or self.max_scale > 1.0 or self.jitters_ego


def rotate_scene(scene: Scene, angle: float) -> Scene:
    """Rotate a whole scene-frame scene about its origin by ``angle`` [rad] (augmentation)."""
    return transform_scene(scene, (0.0, 0.0), -angle)


def scale_scene(scene: Scene, factor: float) -> Scene:
    """Scale a whole scene-frame scene about its origin by ``factor`` (augmentation; headings unchanged)."""
    hist = scene.agent_history.copy()
    hist[..., [X, Y, LENGTH, WIDTH, VX, VY, AX, AY]] *= factor
    fut = scene.agent_future.copy()
    fut[..., :2] *= factor
    return scene.replace(
        agent_history=hist,
        agent_future=fut,
        road_points=scene.road_points * np.float32(factor),
        light_points=scene.light_points * np.float32(factor),
    )


def jitter_around_ego(scene: Scene, shift_xy: tuple[float, float], turn: float) -> Scene:
    """``scene`` with everything but its ego shifted by ``shift_xy`` [m], then turned by ``turn``
    [rad] about the origin (augmentation; the ego's own history and future are kept as they are).
    A scene without an ego is returned unchanged."""
    e = scene.ego_index
    if e is None:
        return scene
    # transform_scene maps p -> R(-h) (p - o): with o = -shift and h = -turn, p -> R(turn) (p + shift).
    moved = transform_scene(scene, (-float(shift_xy[0]), -float(shift_xy[1])), -turn)
    moved.agent_history[e], moved.agent_future[e] = scene.agent_history[e], scene.agent_future[e]  # fresh arrays
    return moved.replace(meta=scene.meta)


def make_batch(
    scenes: list[Scene],
    cfg: DataConfig,
    with_targets: bool = True,
    augment: Augmentation | None = None,
    seed: tuple[int, ...] = (0,),
) -> tuple[SceneBatch, torch.Tensor | None]:
    """Collate scenes (optionally augmented, drawn from ``seed``) -> (SceneBatch, occupancy target bool
    [B, C, T, H, W] or None). Each scene draws its rotation angle, then its scale, then its jitter
    about the ego (each only when that augmentation is on)."""
    if augment is not None and augment.active:
        rng = np.random.default_rng(list(seed))
        out = []
        for s in scenes:
            if augment.rotate:
                s = rotate_scene(s, float(rng.uniform(-np.pi, np.pi)))
            if augment.max_scale > 1.0:
                s = scale_scene(s, float(np.exp(rng.uniform(-1.0, 1.0) * np.log(augment.max_scale))))
            if augment.jitters_ego:
                shift = rng.uniform(-1.0, 1.0, 2) * augment.ego_shift_m
                turn = np.deg2rad(rng.uniform(-1.0, 1.0) * augment.ego_turn_deg)
                s = jitter_around_ego(s, (float(shift[0]), float(shift[1])), float(turn))
            out.append(s)
        scenes = out
    batch = collate_scenes(scenes)
    target = None
    if with_targets:
        target = torch.from_numpy(np.stack([future_occupancy(s, cfg) for s in scenes]))
    return batch, target
