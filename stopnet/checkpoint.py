"""Checkpoints: weights in safetensors, config + anchors + metadata as JSON; loading runs no code.

A checkpoint ``NAME.safetensors`` has a sibling ``NAME.json``:

    {"format": "stopnet-checkpoint-v1", "model_type": "stopnet", "config": ModelConfig.to_dict(),
     "anchors": [K][T][2], "meta": {...how it was trained...}, "weights_sha256": "...",
     "optimizer": {...param groups...} | null, "train_state": {...step, seed...} | null}

Tensors are stored under "model/<state-dict key>", and for training checkpoints also
"optim/<param index>/<name>" (Adam moments and steps) and "rng/torch". ``save_tensors`` /
``load_tensors`` write and check the same file pair for any header format (SB3 policies:
``planners.sb3_policy``).

The weights file is the single commit point: its safetensors metadata carries the whole header
(key ``"stopnet"``), so one atomic rename publishes a checkpoint and a kill at any moment leaves
either the old or the new one, never a torn pair. The ``.json`` sibling is a readable copy written
atomically after the weights (with their SHA-256); loading uses the embedded header when the copy is
missing (a weights file copied alone) or stale (a kill between the two writes; a warning). A copy
that names the current weights but says something else (an edited config: ``occupancy_size``, the
anchors, ...) is a ``CheckpointError`` naming the file and the fields: edits to a checkpoint's JSON
are never silently ignored, nor silently used. Checkpoints written before the header was embedded are read from the
JSON, whose SHA-256 must match the weights; nothing checks their config, so loading one warns, and
``python -m stopnet.checkpoint migrate PATH`` (``migrate_checkpoint``) rewrites it in the current
form, its tensors byte for byte unchanged. A truncated, foreign or mismatched file is a
``CheckpointError``, never a silent half-load; so is a header beyond ``MAX_HEADER_BYTES`` or nested
deeper than ``MAX_JSON_DEPTH``, and a config outside the ranges ``ModelConfig`` allows.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from stopnet.errors import CheckpointError
from stopnet.model.config import ModelConfig
from stopnet.scene_io import atomic_write_bytes, atomic_write_text

log = logging.getLogger(__name__)
FORMAT = "stopnet-checkpoint-v1"
HEADER_KEY = "stopnet"  # safetensors metadata key holding the JSON header
MAX_HEADER_BYTES = 100_000_000  # a header (embedded or the JSON copy) at most this long: safetensors' own limit
MAX_JSON_DEPTH = 64  # nesting of a header's JSON (a real one: under 10)
MIGRATE = "python -m stopnet.checkpoint migrate"


@dataclass
class Checkpoint:
    """A loaded checkpoint (nothing built yet).

    Attributes:
        model_type: registry name ("stopnet", "raster", ...).
        config: the ModelConfig it was trained with.
        anchors: float32 [K, T, 2] agent-frame anchors.
        state_dict: the model's tensors.
        meta: how it was trained (data identity, steps, metrics, command line).
        optimizer_state: a torch optimizer state_dict, or None.
        train_state: JSON training state (step, seed, ...), or None.
        rng_state: torch's RNG state (uint8 tensor), or None.
    """

    model_type: str
    config: ModelConfig
    anchors: torch.Tensor
    state_dict: dict[str, torch.Tensor]
    meta: dict = field(default_factory=dict)
    optimizer_state: dict | None = None
    train_state: dict | None = None
    rng_state: torch.Tensor | None = None


def json_path(path: str | Path) -> Path:
    """The JSON sibling of a ``.safetensors`` checkpoint path."""
    return Path(path).with_suffix(".json")


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    cfg: ModelConfig,
    anchors: torch.Tensor,
    meta: dict,
    *,
    model_type: str = "stopnet",
    optimizer: torch.optim.Optimizer | None = None,
    train_state: dict | None = None,
) -> None:
    """Write ``path`` (.safetensors) and its ``.json`` atomically.

    Args:
        path: target ``NAME.safetensors``.
        model: the network (its state_dict is saved; DDP wrappers are unwrapped).
        cfg: its ModelConfig.
        anchors: [K, T, 2].
        meta: JSON-serialisable training metadata.
        model_type: registry name.
        optimizer: also save its state (training checkpoints).
        train_state: JSON-serialisable training state (step, ...); the torch RNG state is added.
    """
    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path {path} must end in .safetensors")
    model = getattr(model, "module", model)
    tensors = {f"model/{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    opt_json = None
    if optimizer is not None:
        sd = optimizer.state_dict()
        scalars: dict[str, dict] = {}
        for pid, st in sd["state"].items():
            for name, value in st.items():
                if torch.is_tensor(value):
                    tensors[f"optim/{pid}/{name}"] = value.detach().cpu().contiguous()
                else:
                    scalars.setdefault(str(pid), {})[name] = value
        opt_json = {"param_groups": sd["param_groups"], "scalars": scalars}
    if train_state is not None:
        tensors["rng/torch"] = torch.get_rng_state()
    header = {
        "format": FORMAT,
        "model_type": model_type,
        "config": cfg.to_dict(),
        "anchors": torch.as_tensor(anchors, dtype=torch.float32).tolist(),
        "meta": meta,
        "optimizer": opt_json,
        "train_state": train_state,
    }
    save_tensors(path, tensors, header)


def save_tensors(path: str | Path, tensors: dict[str, torch.Tensor], header: dict) -> None:
    """Write ``tensors`` with ``header`` embedded (the commit point), then the readable ``.json`` copy.

    The one writer of this module's file pair, for any format: StopNet checkpoints
    (``save_checkpoint``) and SB3 policies (``planners.sb3_policy``) alike. ``header`` must carry a
    ``"format"`` string and be JSON-serialisable.
    """
    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path {path} must end in .safetensors")
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    _write(path, st_save(tensors, metadata={HEADER_KEY: json.dumps(header)}), header)


def load_tensors(path: str | Path, fmt: str) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, header) of a file pair written by ``save_tensors`` whose header's format is ``fmt``.

    The same checks as ``load_checkpoint``: CheckpointError naming the file when it is missing,
    truncated, not safetensors, of another format, or when its ``.json`` copy was edited.
    """
    path, blob = _read_weights(path)
    try:
        tensors = st_load(blob)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: cannot read safetensors weights, truncated or corrupt ({e})") from e
    return tensors, _header(path, blob, fmt)


def _write(path: Path, blob: bytes, header: dict) -> None:
    """Publish the weights ``blob`` at ``path`` (the commit point), then its readable JSON copy."""
    atomic_write_bytes(path, blob)
    readable = {**header, "weights_sha256": hashlib.sha256(blob).hexdigest()}
    atomic_write_text(json_path(path), json.dumps(readable, indent=1))


def copy_checkpoint(src: str | Path, dst: str | Path, weights_only: bool = False) -> None:
    """Copy a valid checkpoint to ``dst`` (.safetensors) with the same atomic writes as a save.

    ``weights_only`` drops what only resuming needs (optimizer state, RNG state, train_state) and
    records the source and its step in ``meta["exported_from"]``: a training checkpoint
    (``RUN_DIR/last.safetensors``) becomes a model file a third of its size.
    """
    load_checkpoint(src)  # refuse to copy a broken checkpoint
    src, blob = _read_weights(src)
    header = _header(src, blob)
    if not weights_only or (header.get("optimizer") is None and header.get("train_state") is None):
        _write(Path(dst), blob, header)
        return
    tensors = {k: v for k, v in st_load(blob).items() if k.startswith("model/")}
    step = (header.get("train_state") or {}).get("step")
    meta = {**(header.get("meta") or {}), "exported_from": {"path": str(src), "step": step}}
    save_tensors(dst, tensors, {**header, "meta": meta, "optimizer": None, "train_state": None})


def _depth(obj: object) -> int:
    """Nesting depth of a parsed JSON value (iterative; stops counting past MAX_JSON_DEPTH)."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        value, depth = stack.pop()
        children = value.values() if isinstance(value, dict) else value
        deepest = max(deepest, depth)
        if depth > MAX_JSON_DEPTH:
            break
        stack.extend((c, depth + 1) for c in children if isinstance(c, dict | list))
    return deepest if isinstance(obj, dict | list) else 0


def _loads(text: str | bytes, where: str) -> object:
    """``json.loads`` with bounded size and nesting (CheckpointError naming ``where``); decode errors propagate."""
    if len(text) > MAX_HEADER_BYTES:
        raise CheckpointError(f"{where}: a {len(text)}-byte checkpoint header, more than {MAX_HEADER_BYTES}")
    try:
        obj = json.loads(text)
    except RecursionError:
        raise CheckpointError(f"{where}: checkpoint header JSON nested too deeply") from None
    if _depth(obj) > MAX_JSON_DEPTH:
        raise CheckpointError(f"{where}: checkpoint header JSON nested deeper than {MAX_JSON_DEPTH} levels")
    return obj


def _embedded_header(path: Path, blob: bytes) -> dict | None:
    """The header in the weights' safetensors metadata, or None for checkpoints saved without one.

    Reads the safetensors preamble (u64 little-endian header length, then the JSON header) directly:
    safetensors' ``load`` returns the tensors only.
    """
    if len(blob) < 8:
        raise CheckpointError(f"{path}: truncated weights file ({len(blob)} bytes)")
    (n,) = struct.unpack("<Q", blob[:8])
    if n > min(len(blob) - 8, MAX_HEADER_BYTES):
        raise CheckpointError(f"{path}: not a safetensors file, or truncated (header of {n} bytes)")
    try:
        st_header = _loads(blob[8 : 8 + n].decode("utf-8"), str(path))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: not a safetensors file, or truncated (unreadable header: {e})") from e
    text = (st_header.get("__metadata__") or {}).get(HEADER_KEY) if isinstance(st_header, dict) else None
    if text is None:
        return None
    try:
        return _loads(text, str(path))
    except (TypeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: embedded checkpoint header is not JSON ({e})") from e


def _json_header(jpath: Path) -> dict:
    """The header in the ``.json`` sibling (CheckpointError if missing, too large or not JSON)."""
    if not jpath.is_file():
        raise CheckpointError(f"checkpoint file {jpath} does not exist")
    if jpath.stat().st_size > MAX_HEADER_BYTES:
        raise CheckpointError(
            f"{jpath}: {jpath.stat().st_size} bytes, more than a header may hold ({MAX_HEADER_BYTES})"
        )
    try:
        return _loads(jpath.read_text(encoding="utf-8"), str(jpath))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{jpath}: not a checkpoint header (invalid JSON: {e})") from e


def _canonical(obj: object) -> str:
    return json.dumps(obj, sort_keys=True)  # NaN-safe equality of JSON values


def _differences(a: object, b: object, where: str = "", out: list[str] | None = None) -> list[str]:
    """Paths (``config.data.occupancy_size``) at which two JSON values differ, the first few."""
    out = [] if out is None else out
    if len(out) >= 5 or _canonical(a) == _canonical(b):
        return out
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            _differences(a.get(k), b.get(k), f"{where}.{k}" if where else str(k), out)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            _differences(x, y, f"{where}[{i}]", out)
    else:
        out.append(f"{where or '(the whole header)'}: {_short(a)} (weights) vs {_short(b)} (json)")
    return out


def _short(value: object) -> str:
    text = _canonical(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _header(path: Path, blob: bytes, fmt: str = FORMAT) -> dict:
    """The authoritative header (of format ``fmt``) of the checkpoint ``path`` whose bytes are ``blob``."""
    jpath = json_path(path)
    sha = hashlib.sha256(blob).hexdigest()
    embedded = _embedded_header(path, blob)
    header = _json_header(jpath) if embedded is None else embedded
    if not isinstance(header, dict) or header.get("format") != fmt:
        got = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise CheckpointError(f"{path}: not a {fmt} checkpoint (format {got!r})")
    if embedded is None:  # saved before headers were embedded: the JSON must match the weights
        if header.get("weights_sha256") != sha:
            raise CheckpointError(
                f"{path}: weights do not match {jpath.name} (truncated, modified or from another save)"
            )
        log.warning(
            "%s was saved before checkpoints embedded their header: nothing checks the config in %s; "
            "rewrite it with `%s %s`",
            path,
            jpath.name,
            MIGRATE,
            path,
        )
        return header
    try:
        copy = _json_header(jpath)
    except CheckpointError:
        copy = None
    if not isinstance(copy, dict) or copy.get("weights_sha256") != sha:
        if jpath.exists():
            log.warning("%s is stale (interrupted save?); using the header embedded in %s", jpath, path)
        else:  # e.g. the weights file alone was copied: the embedded header is the whole header
            log.debug("%s is missing; using the header embedded in %s", jpath, path)
        return header
    readable = {k: v for k, v in copy.items() if k != "weights_sha256"}
    if _canonical(readable) != _canonical(header):
        raise CheckpointError(
            f"{jpath}: differs from the header embedded in {path.name} (edited?): "
            f"{'; '.join(_differences(header, readable))}. The config a model was trained with is part of "
            f"its checkpoint: to change it, retrain; to drop the edit, delete {jpath.name} (loading then uses "
            "the embedded header, with a warning)"
        )
    return header


def _read_weights(path: str | Path) -> tuple[Path, bytes]:
    """(the ``.safetensors`` path of a checkpoint named by either file, its bytes); CheckpointError if missing."""
    path = Path(path).with_suffix(".safetensors")
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} does not exist")
    return path, path.read_bytes()


def read_header(path: str | Path) -> dict:
    """The header (format, model_type, config, anchors, meta, ...) of a checkpoint, without building tensors."""
    return _header(*_read_weights(path))


def load_checkpoint(path: str | Path, expected_config: ModelConfig | None = None) -> Checkpoint:
    """Read a checkpoint pair; CheckpointError (naming the file) if missing, truncated, foreign or mismatched.

    Args:
        path: ``NAME.safetensors`` (or ``NAME.json``).
        expected_config: when given, the stored config must equal it.
    """
    path = Path(path).with_suffix(".safetensors")
    tensors, header = load_tensors(path, FORMAT)
    try:
        cfg = ModelConfig.from_dict(header["config"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:  # StopNetError is a ValueError
        raise CheckpointError(f"{path}: invalid model config ({e})") from e
    if expected_config is not None and cfg != expected_config:
        diff = {
            k: (v, expected_config.to_dict()[k]) for k, v in cfg.to_dict().items() if expected_config.to_dict()[k] != v
        }
        raise CheckpointError(f"{path}: trained with a different config; (stored, requested) differ in {diff}")
    try:
        return _checkpoint(header, tensors, cfg, path)
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as e:
        if isinstance(e, CheckpointError):
            raise
        raise CheckpointError(f"{path}: malformed checkpoint header ({e!r})"[:500]) from None


def _checkpoint(header: dict, tensors: dict[str, torch.Tensor], cfg: ModelConfig, path: Path) -> Checkpoint:
    """The Checkpoint a (format-checked) header and its tensors describe."""
    anchors = torch.tensor(header["anchors"], dtype=torch.float32)
    expected = (cfg.num_anchors, cfg.data.future_steps, 2)
    if tuple(anchors.shape) != expected:
        raise CheckpointError(f"{path}: anchors have shape {tuple(anchors.shape)}, the config needs {expected}")
    if not torch.isfinite(anchors).all():
        raise CheckpointError(f"{path}: anchors hold NaN or inf")
    state = {k[len("model/") :]: v for k, v in tensors.items() if k.startswith("model/")}
    opt_state = None
    if header.get("optimizer") is not None:
        per_param: dict[int, dict] = {}
        for k, v in tensors.items():
            if k.startswith("optim/"):
                _, pid, name = k.split("/", 2)
                per_param.setdefault(int(pid), {})[name] = v
        for pid, sc in header["optimizer"]["scalars"].items():
            per_param.setdefault(int(pid), {}).update(sc)
        opt_state = {"state": per_param, "param_groups": header["optimizer"]["param_groups"]}
    meta, train_state = header.get("meta") or {}, header.get("train_state")
    if not isinstance(meta, dict) or not (train_state is None or isinstance(train_state, dict)):
        raise CheckpointError(f"{path}: the header's meta and train_state must be JSON objects")
    return Checkpoint(
        model_type=str(header.get("model_type", "stopnet")),
        config=cfg,
        anchors=anchors,
        state_dict=state,
        meta=meta,
        optimizer_state=opt_state,
        train_state=train_state,
        rng_state=tensors.get("rng/torch"),
    )


def load_model(
    path: str | Path, device: str | torch.device = "cpu", expected_config: ModelConfig | None = None
) -> tuple[nn.Module, Checkpoint]:
    """Build the checkpoint's model, load its weights (strictly) and put it in eval mode on ``device``."""
    from stopnet.model.registry import build_model

    ckpt = load_checkpoint(path, expected_config)
    model = build_model(ckpt.model_type, ckpt.config, ckpt.anchors)
    try:
        missing, unexpected = model.load_state_dict(ckpt.state_dict, strict=False)
    except RuntimeError as e:  # shape mismatches
        raise CheckpointError(f"{path}: weights do not fit a {ckpt.model_type!r} model of its config ({e})") from e
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: weights do not fit a {ckpt.model_type!r} model of its config (missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    return model.to(device).eval(), ckpt


def migrate_checkpoint(path: str | Path) -> bool:
    """Rewrite a checkpoint saved before headers were embedded in the current form; False if it already is.

    The header (config, anchors, meta, ...) of the ``.json`` copy, which must match the weights'
    SHA-256, moves into the weights' safetensors metadata, where it is covered by the file's own
    hash; the tensors, and the bytes that hold them, stay exactly as they were (checked before the
    atomic write). The ``.json`` copy is rewritten with the new SHA-256.
    """
    path, blob = _read_weights(path)
    if _embedded_header(path, blob) is not None:
        return False
    load_checkpoint(path)  # a valid legacy checkpoint: its JSON matches the weights and parses
    header = {k: v for k, v in _json_header(json_path(path)).items() if k != "weights_sha256"}
    new = st_save(st_load(blob), metadata={HEADER_KEY: json.dumps(header)})
    if _tensor_bytes(new) != _tensor_bytes(blob) or _embedded_header(path, new) != header:
        raise CheckpointError(f"{path}: migration would change its tensors; left as it is")
    _write(path, new, header)
    return True


def _tensor_bytes(blob: bytes) -> bytes:
    """The data section of a safetensors file (everything after its JSON header)."""
    (n,) = struct.unpack("<Q", blob[:8])
    return blob[8 + n :]


def main(argv: list[str] | None = None) -> int:
    """``python -m stopnet.checkpoint migrate PATH...``: rewrite legacy checkpoints (``migrate_checkpoint``).

    ``python -m stopnet.checkpoint export CKPT NAME [--overwrite]``: bundle a checkpoint, e.g. a
    run's ``last.safetensors`` stopped before its ``--steps``, as ``stopnet/models/NAME.*`` (weights
    only; ``stopnet.train.export``), as ``stopnet.train --export`` does at the end of a run.
    """
    parser = argparse.ArgumentParser(
        prog="python -m stopnet.checkpoint",
        description=main.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    m = sub.add_parser("migrate", help="embed the JSON header of checkpoints saved before headers were embedded")
    m.add_argument("paths", nargs="+", type=Path, help="NAME.safetensors (or NAME.json) files")
    e = sub.add_parser("export", help="bundle a checkpoint (weights only) as stopnet/models/NAME.*")
    e.add_argument("checkpoint", type=Path, help="CKPT.safetensors (a run's last.safetensors, model.safetensors, ...)")
    e.add_argument("name", help="bundled model name: letters, digits, _ and -")
    e.add_argument("--overwrite", action="store_true", help="replace a bundled model of that name")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.command == "export":
        from stopnet.train import export  # lazy: stopnet.train imports this module

        print(f"{args.checkpoint} -> {export(args.checkpoint, args.name, overwrite=args.overwrite)}")
        return 0
    for p in args.paths:
        print(f"{p}: {'migrated' if migrate_checkpoint(p) else 'already current, left as it is'}")
    return 0


if __name__ == "__main__":
    from stopnet.cli import run_main

    run_main(main)
