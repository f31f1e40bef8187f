"""Mixed training data: simulated and logged sources, per-source sampling weights, held-out logs.

``load_dataset("mix:FILE_OR_NAME", cfg)`` reads a mix file (JSON; ``NAME`` is a file
``stopnet/data/mixes/NAME.json``)::

    {"name": "crowd",
     "sources": [
       {"spec": "sim:${STOPNET_SIM:-runs/sim}", "weight": 0.6},
       {"spec": "dut:../shared/data/dut_vci", "weight": 0.25, "stride_s": 0.5},
       {"spec": "eth_ucy10:../shared/data/eth_ucy", "weight": 0.15, "held_out": "benchmark"},
       {"spec": "av2:../shared/data/av2_sample/motion_forecasting", "weight": 0}]}

Source fields (``SourceConfig``): ``spec`` ``KIND:PATH`` with KIND one of ``SOURCE_KINDS``;
``weight`` >= 0, the share of training samples drawn from the source (weights are normalised; 0
makes the source evaluation-only: all of it is held out); ``held_out`` the names of the logs to
hold out (clip names, file stems, AV2 scenario ids, sim shard seeds), ``[]`` for none, or
``"benchmark"`` (eth_ucy10: every file a leave-one-out fold tests on); ``eval_fraction`` (default:
``load_dataset``'s) for the default held-out choice, evenly spaced logs in name order;
``stride_s`` the window stride of logged sources [s] (default 1.0) and ``eval_stride_s`` that of
their held-out windows (default ``stride_s``; a whole multiple of it); ``min_agents`` the fewest
occupancy-class agents observed at a window's t = 0 (default 1); ``name`` (default the kind);
``pseudo_ego`` (logged sources, default false) marks one agent of every ego-less window as its ego
(``data.log.with_pseudo_ego``: the frame is centred on it and it leaves the occupancy targets, as
the simulator's ego does; without it a mix teaches two rules for the agent at the origin).

PATHs may use ``${VAR}`` / ``${VAR:-default}`` (environment; the bundled mixes read
``STOPNET_SHARED_DATA`` like ``stopnet.paths`` and ``STOPNET_SIM``); a relative PATH is relative to
the repository root (the folder holding ``stopnet/``), so a mix file works from any checkout.

Kinds: ``sim:DIR`` (``python -m envs.generate`` shards; a log is one shard, i.e. one generator
seed and all its rollouts), ``dut:DIR`` (``stopnet.data.dut``, one log per clip),
``eth_ucy10:DIR`` (a folder like ``shared/data/eth_ucy``: ``all_data/*.txt`` through
``eth_ucy.load_4col_resampled``; or ``*.txt`` in DIR), ``av2:PATH`` (``stopnet.data.load_logs``,
one log per scenario). Logged sources are cut into sliding windows (``data.log.sliding_scenes``).
Held-out splits are by whole log: no log gives windows to both sides. WOMD is the project's real-
log test set and is refused in a mix (by kind, by a ``womd_sample`` path, or by file content).

Sampling: ``MixedScenes`` is a ``Sequence[Scene]`` whose epoch gives source s ``w_s * V`` slots,
V just large enough that every source's slots cover all its scenes, so uniform draws over it
(``train_data.sample_indices``) take each source with probability ``w_s`` and batches stay a
pure function of (seed, step, piece).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stopnet.config import MAX_TIME_S, DataConfig, check_float, check_int
from stopnet.errors import ConfigError, DataFormatError
from stopnet.paths import REPO_ROOT
from stopnet.scene import Scene

MIXES_DIR = Path(__file__).parent / "data" / "mixes"
SOURCE_KINDS = ("sim", "dut", "eth_ucy10", "av2")
MAX_EPOCH = 5_000_000  # scenes in one mixed epoch (a permutation of it is drawn per epoch)
WOMD_REFUSED = (
    "the Waymo Open Motion samples are the project's real-log test set and never enter training; "
    "drop this source from the mix"
)
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")
_NAME = re.compile(r"[A-Za-z0-9_-]{1,100}")
_SOURCE_KEYS = {
    "spec",
    "weight",
    "held_out",
    "eval_fraction",
    "stride_s",
    "eval_stride_s",
    "min_agents",
    "name",
    "pseudo_ego",
}
_MIX_KEYS = {"name", "description", "sources"}


@dataclass(frozen=True)
class SourceConfig:
    """One source of a mix (module docstring lists the fields and their defaults)."""

    spec: str
    weight: float
    held_out: tuple[str, ...] | str | None = None
    eval_fraction: float | None = None
    stride_s: float = 1.0  # [s]
    min_agents: int = 1
    name: str = ""
    eval_stride_s: float | None = None  # [s] None: stride_s
    pseudo_ego: bool = False

    @property
    def kind(self) -> str:
        return self.spec.partition(":")[0]

    @classmethod
    def from_dict(cls, d: object, where: str) -> SourceConfig:
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: a source must be an object with spec and weight, got {d!r}"[:200])
        unknown = sorted(set(d) - _SOURCE_KEYS)
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {unknown}; a source has {sorted(_SOURCE_KEYS)}")
        spec = d.get("spec")
        if not isinstance(spec, str) or ":" not in spec or not spec.partition(":")[2]:
            raise ConfigError(f"{where}.spec must be a string KIND:PATH, got {spec!r}")
        kind = spec.partition(":")[0]
        if kind == "womd":
            raise ConfigError(f"{where}.spec {spec!r}: {WOMD_REFUSED}")
        if kind not in SOURCE_KINDS:
            raise ConfigError(f"{where}.spec {spec!r}: unknown kind {kind!r}; a mix takes {', '.join(SOURCE_KINDS)}")
        if "weight" not in d:
            raise ConfigError(f"{where}: missing weight (>= 0; 0 holds the whole source out)")
        weight = d["weight"]
        check_float(where, "weight", weight, 0.0, 1e9, lo_open=False)
        held = d.get("held_out")
        if held is not None:
            if held == "benchmark":
                if kind != "eth_ucy10":
                    raise ConfigError(f"{where}.held_out 'benchmark' is for eth_ucy10 sources only")
            elif not isinstance(held, list) or not all(isinstance(h, str) for h in held):
                raise ConfigError(f"{where}.held_out must be a list of log names or 'benchmark', got {held!r}"[:200])
            elif len(set(held)) != len(held):
                raise ConfigError(f"{where}.held_out lists a name twice")
            if weight == 0:
                raise ConfigError(f"{where}: weight 0 holds the whole source out; drop held_out")
            held = held if held == "benchmark" else tuple(held)
        frac = d.get("eval_fraction")
        if frac is not None:
            check_float(where, "eval_fraction", frac, 0.0, 0.99, lo_open=False)
        stride = d.get("stride_s", 1.0)
        check_float(where, "stride_s", stride, 0.0, MAX_TIME_S)
        min_agents = d.get("min_agents", 1)
        check_int(where, "min_agents", min_agents, 1, 100_000)
        eval_stride = d.get("eval_stride_s")
        if eval_stride is not None:
            check_float(where, "eval_stride_s", eval_stride, 0.0, MAX_TIME_S)
            ratio = eval_stride / stride
            if kind == "sim" or abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
                raise ConfigError(f"{where}.eval_stride_s must be a whole multiple of stride_s (logged sources only)")
        name = d.get("name", kind)
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise ConfigError(f"{where}.name must be a plain name (letters, digits, _ and -), got {name!r}")
        pseudo_ego = d.get("pseudo_ego", False)
        if not isinstance(pseudo_ego, bool):
            raise ConfigError(f"{where}.pseudo_ego must be true or false, got {pseudo_ego!r}"[:200])
        if pseudo_ego and kind == "sim":
            raise ConfigError(f"{where}.pseudo_ego is for logged sources (every simulated scene has an ego)")
        frac = None if frac is None else float(frac)
        eval_stride = None if eval_stride is None else float(eval_stride)
        return cls(spec, float(weight), held, frac, float(stride), min_agents, name, eval_stride, pseudo_ego)


@dataclass(frozen=True)
class MixConfig:
    """A mix file: sources with weights (module docstring)."""

    sources: tuple[SourceConfig, ...]
    name: str = ""
    description: str = ""

    @classmethod
    def from_dict(cls, d: object, where: str = "mix") -> MixConfig:
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: a mix must be a JSON object with 'sources', got {type(d).__name__}")
        unknown = sorted(set(d) - _MIX_KEYS)
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {unknown}; a mix has {sorted(_MIX_KEYS)}")
        for key in ("name", "description"):
            if not isinstance(d.get(key, ""), str):
                raise ConfigError(f"{where}.{key} must be a string, got {d[key]!r}"[:200])
        raw = d.get("sources")
        if not isinstance(raw, list) or not raw:
            raise ConfigError(f"{where}.sources must be a non-empty list of sources, got {raw!r}"[:200])
        sources = tuple(SourceConfig.from_dict(s, f"{where}.sources[{i}]") for i, s in enumerate(raw))
        names = [s.name for s in sources]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"{where}: source name(s) {dup} appear twice; give each source a distinct name")
        if not any(s.weight > 0 for s in sources):
            raise ConfigError(f"{where}: every weight is 0; at least one source must be trained on")
        return cls(sources, d.get("name", ""), d.get("description", ""))


def mix_path(ref: str) -> Path:
    """The file of ``mix:REF``: a path, or a plain name of ``stopnet/data/mixes/NAME.json``."""
    p = Path(ref)
    if p.is_file():
        return p
    if _NAME.fullmatch(ref) and (MIXES_DIR / f"{ref}.json").is_file():
        return MIXES_DIR / f"{ref}.json"
    known = sorted(f.stem for f in MIXES_DIR.glob("*.json"))
    raise ConfigError(f"mix {ref!r}: no such file, and not a named mix ({', '.join(known) or 'none'})")


def read_mix(ref: str) -> MixConfig:
    """Parse the mix file of ``mix:REF``; ConfigError naming the file and the bad field."""
    path = mix_path(ref)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the mix file ({e})") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: invalid JSON ({e})") from None
    return MixConfig.from_dict(d, str(path))


def resolve_path(text: str, where: str) -> Path:
    """Expand ``${VAR}`` / ``${VAR:-default}`` and anchor a relative path at the repository root."""

    def sub(m: re.Match) -> str:
        value = os.environ.get(m.group(1))
        if value:
            return value
        if m.group(2) is None:
            raise ConfigError(
                f"{where}: environment variable {m.group(1)} is not set (write ${{{m.group(1)}:-DEFAULT}})"
            )
        return m.group(2)

    p = Path(_VAR.sub(sub, text)).expanduser()
    return p if p.is_absolute() else REPO_ROOT / p


# ---------------------------------------------------------------------- sampling
class MixedScenes(Sequence):
    """A ``Sequence[Scene]`` of one mixed epoch: source s has ``slots[s]`` consecutive positions,
    position j of them is its scene ``j mod n_s``; ``slots[s] / len`` is the normalised weight (to
    within 1 / len) and ``slots[s] >= n_s``, so a uniform permutation of the epoch shows every
    scene of every source, source s in a share ``w_s`` of the draws."""

    def __init__(self, parts: list[list[Scene]], weights: list[float], names: list[str] | None = None):
        if not parts or len(parts) != len(weights) or any(not p for p in parts) or any(w <= 0 for w in weights):
            raise ConfigError("MixedScenes needs one non-empty scene list per weight > 0")
        w = np.asarray(weights, np.float64) / float(np.sum(weights))
        n = np.array([len(p) for p in parts], np.int64)
        total = int(np.max(np.ceil(n / w - 1e-9)))
        if total > MAX_EPOCH:
            s = int(np.argmax(n / w))
            who = names[s] if names else f"source {s}"
            raise ConfigError(
                f"mix: {who} has {n[s]} scenes at weight share {w[s]:.4g}, so one mixed epoch would hold "
                f"{total} scenes (limit {MAX_EPOCH}); raise its weight"
            )
        slots = np.floor(w * total + 1e-9).astype(np.int64)
        rest = total - int(slots.sum())  # largest remainders get the rest
        slots[np.argsort(-(w * total - slots), kind="stable")[:rest]] += 1
        self.parts = parts
        self.slots = slots
        self.offsets = np.concatenate([[0], np.cumsum(slots)])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def source_of(self, i: int) -> int:
        """The source index of epoch position ``i``."""
        if not 0 <= i < len(self):
            raise IndexError(f"mixed epoch position {i} outside [0, {len(self)})")
        return int(np.searchsorted(self.offsets, i, side="right") - 1)

    def __getitem__(self, i: int | slice) -> Scene | list[Scene]:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        i = int(i) + (len(self) if int(i) < 0 else 0)
        s = self.source_of(i)
        part = self.parts[s]
        return part[(i - int(self.offsets[s])) % len(part)]


# ---------------------------------------------------------------------- loading
@dataclass
class _Loaded:
    groups: list[tuple[str, list[Scene]]]  # (log name, its scenes in the scene frame), name order
    extra: dict
    default_held: tuple[str, ...] | None = None  # eth_ucy10 "benchmark" names


def _refuse_womd(path: Path, where: str) -> None:
    if "womd_sample" in path.parts:
        raise ConfigError(f"{where}: {path} {WOMD_REFUSED}")


def _group_windows(logs: list, cfg: DataConfig, src: SourceConfig, where: str) -> list[tuple[str, list[Scene]]]:
    from stopnet.data.log import sliding_scenes, with_pseudo_ego
    from stopnet.train_data import _scene_frame

    out = []
    for lg in logs:
        if lg.source == "womd":
            raise ConfigError(f"{where}: {lg.where} {WOMD_REFUSED}")
        windows = sliding_scenes(lg, cfg, src.stride_s, src.min_agents)
        if src.pseudo_ego:
            windows = [with_pseudo_ego(w) for w in windows]
        out.append((lg.scene_id, _scene_frame(windows)))
    names = [g[0] for g in out]
    if len(set(names)) != len(names):
        raise DataFormatError(
            f"{where}: two logs share the name {sorted({n for n in names if names.count(n) > 1})[0]!r}"
        )
    return sorted(out, key=lambda g: g[0])


def _load_source(src: SourceConfig, cfg: DataConfig, where: str) -> _Loaded:
    path = resolve_path(src.spec.partition(":")[2], where)
    _refuse_womd(path, where)
    if src.kind == "sim":
        from stopnet.train_data import _load_sim, _scene_frame

        scenes, extra = _load_sim(str(path), cfg)
        by_seed: dict[str, list[Scene]] = {}
        for s in _scene_frame(scenes):
            by_seed.setdefault(f"seed{s.meta.extra.get('seed', s.meta.scene_id)}", []).append(s)
        return _Loaded(sorted(by_seed.items()), extra)
    if not path.exists():
        raise DataFormatError(f"{where}: {path} does not exist")
    if src.kind == "dut":
        from stopnet.data.dut import load_dut

        logs = load_dut(path, cfg.history_dt)
        return _Loaded(_group_windows(logs, cfg, src, where), {})
    if src.kind == "eth_ucy10":
        from stopnet.data.eth_ucy import benchmark_test_files, load_4col_resampled

        folder = path / "all_data" if (path / "all_data").is_dir() else path
        files = sorted(folder.glob("*.txt"))
        if not files:
            raise DataFormatError(f"{where}: {folder} holds no 4-column .txt files")
        logs = [load_4col_resampled(f, cfg.history_dt) for f in files]
        return _Loaded(_group_windows(logs, cfg, src, where), {}, tuple(benchmark_test_files(path)))
    from stopnet.data import load_logs  # av2

    return _Loaded(_group_windows(load_logs(path), cfg, src, where), {})


def _held_out(src: SourceConfig, loaded: _Loaded, eval_fraction: float, where: str) -> list[str]:
    """Names of the held-out logs: given, "benchmark", or evenly spaced over the logs that give scenes."""
    names = [g[0] for g in loaded.groups]
    if src.weight == 0:
        return names
    held = src.held_out
    if held is None and loaded.default_held is not None:
        held = "benchmark"
    if held == "benchmark":
        held = tuple(n for n in (loaded.default_held or ()) if n in names)
        if not held:
            raise ConfigError(f"{where}: held_out 'benchmark' matches no file of the source ({names})")
    if held is not None:
        unknown = sorted(set(held) - set(names))
        if unknown:
            raise ConfigError(f"{where}.held_out: {unknown} are not logs of this source; it has {names}"[:400])
        return sorted(held)
    frac = eval_fraction if src.eval_fraction is None else src.eval_fraction
    names = [n for n, g in loaded.groups if g]  # a log too short for a window would hold out nothing
    m = int(round(len(names) * frac))
    if frac > 0 and m == 0:
        if len(names) < 2:
            raise ConfigError(
                f"{where}: the source has one log ({names}), which cannot be split by log; give held_out [] to "
                "train on all of it or weight 0 to hold it out"
            )
        m = 1
    return [names[int((j + 0.5) * len(names) / m)] for j in range(m)]


def _thin(scenes: list[Scene], src: SourceConfig, cfg: DataConfig) -> list[Scene]:
    """The held-out windows every ``eval_stride_s``, counted from a log's first window (logged
    sources have steps of ``cfg.history_dt``: DUT and ETH/UCY are resampled to it, AV2 is 10 Hz)."""
    if src.eval_stride_s is None:
        return scenes
    every = int(round(src.eval_stride_s / cfg.history_dt))
    return [s for s in scenes if (int(s.meta.extra["current_index"]) - (cfg.history_steps - 1)) % every == 0]


def _class_counts(scenes: list[Scene], cfg: DataConfig) -> dict[str, int]:
    """Agents of each occupancy class observed at t = 0, summed over the scenes."""
    counts = dict.fromkeys(cfg.occupancy_class_names, 0)
    for s in scenes:
        for name, types in zip(cfg.occupancy_class_names, cfg.occupancy_classes):
            counts[name] += int((s.current_valid & np.isin(s.agent_type, types)).sum())
    return counts


def _digest(scenes: list[Scene]) -> str:
    return hashlib.sha256("\n".join(s.meta.scene_id for s in scenes).encode()).hexdigest()[:16]


def load_mix(mix: MixConfig, cfg: DataConfig, eval_fraction: float, spec: str):
    """Load every source, split by whole log, and build the weighted ``TrainData`` (module docstring).

    Returns:
        TrainData with ``train`` a ``MixedScenes``, ``eval`` the held-out scenes of every source
        (source order), ``eval_sources`` them by source name, and an ``identity`` recording per
        source its spec as written, weight, options, scene and agent counts, and the held-out logs.

    Raises:
        ConfigError: a malformed source, an unknown held-out name, WOMD data, a source whose
            scenes do not fit ``cfg``; DataFormatError: a bad data file, a source with no scenes.
    """
    from stopnet.train_data import TrainData, _check_steps

    parts, weights, names, eval_all, eval_sources, ids = [], [], [], [], {}, []
    for src in mix.sources:
        where = f"{spec} source {src.name!r}"
        loaded = _load_source(src, cfg, where)
        held = set(_held_out(src, loaded, eval_fraction, where))
        train = [s for n, g in loaded.groups if n not in held for s in g]
        evals = [s for n, g in loaded.groups if n in held for s in _thin(g, src, cfg)]
        _check_steps(train + evals, cfg, f"{spec} source {src.name!r}")
        if src.weight > 0 and not train:
            raise DataFormatError(
                f"{where}: no training scenes (windows of {cfg.scene_fields()}) outside the held-out logs"
            )
        if src.weight > 0:
            parts.append(train)
            weights.append(src.weight)
            names.append(src.name)
        eval_all.extend(evals)
        eval_sources[src.name] = evals
        entry = {
            "name": src.name,
            "spec": src.spec,
            "weight": src.weight,
            "train_scenes": len(train),
            "eval_scenes": len(evals),
            "train_logs": sum(1 for n, g in loaded.groups if g and n not in held),
            "logs_without_windows": sum(1 for _, g in loaded.groups if not g),
            "held_out": sorted(held),
            "train_agents_t0": _class_counts(train, cfg),
            "eval_agents_t0": _class_counts(evals, cfg),
            "scene_ids_sha256_16": _digest(train + evals),
        }
        if src.kind != "sim":
            entry.update(stride_s=src.stride_s, eval_stride_s=src.eval_stride_s, min_agents=src.min_agents)
            if src.pseudo_ego:  # recorded only when set, so runs from before the option keep their identity
                entry["pseudo_ego"] = True
        ids.append({**entry, **loaded.extra})
    mixed = MixedScenes(parts, weights, names)
    share = {n: int(k) for n, k in zip(names, mixed.slots)}
    identity = {
        "spec": spec,
        "mix": mix.name,
        "train_scenes": sum(len(p) for p in parts),
        "eval_scenes": len(eval_all),
        "epoch": len(mixed),
        "epoch_slots": share,
        "sources": ids,
    }
    return TrainData(train=mixed, eval=eval_all, identity=identity, eval_sources=eval_sources)


# ---------------------------------------------------------------------- command line
def summary_table(identity: dict) -> str:
    """A markdown table of a mix identity: per source weight, logs, scenes and agents at t = 0."""
    rows = [
        "| source | weight | epoch slots | train logs | held-out logs | train scenes | eval scenes | train agents t=0 | eval agents t=0 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    slots = identity.get("epoch_slots", {})
    for s in identity["sources"]:
        agents = [", ".join(f"{k} {v:,}" for k, v in s[key].items()) for key in ("train_agents_t0", "eval_agents_t0")]
        rows.append(
            f"| {s['name']} | {s['weight']:g} | {slots.get(s['name'], 0):,} | {s['train_logs']} | {len(s['held_out'])} "
            f"| {s['train_scenes']:,} | {s['eval_scenes']:,} | {agents[0]} | {agents[1]} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    """``python -m stopnet.train_mix MIX``: load a mix and print its per-source counts (and JSON)."""
    import argparse

    from stopnet.cli import float_in
    from stopnet.config import data_preset
    from stopnet.scene_io import atomic_write_text
    from stopnet.train_data import load_dataset

    p = argparse.ArgumentParser(prog="python -m stopnet.train_mix", description=__doc__.split("\n\n")[0])
    p.add_argument("mix", help="a mix file or the name of one in stopnet/data/mixes (e.g. crowd, real)")
    p.add_argument("--data-config", default="small", help="DataConfig preset the windows are cut for (default small)")
    p.add_argument(
        "--eval-fraction",
        type=float_in(0.0, 1.0, hi_open=True),
        default=0.1,
        help="default held-out share of logs (default 0.1)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the identity to this JSON file")
    args = p.parse_args(argv)
    data = load_dataset(f"mix:{args.mix}", data_preset(args.data_config), eval_fraction=args.eval_fraction)
    print(summary_table(data.identity))
    print(f"\nmixed epoch {data.identity['epoch']:,} positions; held out: ")
    for s in data.identity["sources"]:
        print(f"  {s['name']}: {', '.join(s['held_out']) or '(none)'}"[:400])
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(data.identity, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    from stopnet.cli import run_main

    run_main(main)
