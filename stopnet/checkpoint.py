"""Checkpoints: weights in safetensors, config + anchors + metadata as JSON; loading runs no code.

A checkpoint ``NAME.safetensors`` has a sibling ``NAME.json``:

    {"format": "stopnet-checkpoint-v1", "model_type": "stopnet", "config": ModelConfig.to_dict(),
     "anchors": [K][T][2], "meta": {...how it was trained...}, "weights_sha256": "...",
     "optimizer": {...param groups...} | null, "train_state": {...step, seed...} | null}

Tensors are stored under "model/<state-dict key>", and for training checkpoints also
"optim/<param index>/<name>" (Adam moments and steps) and "rng/torch". Both files are written
atomically (weights first; the JSON carries the weights' SHA-256, so a pair torn by a crash, a
truncated file or a foreign file is a ``CheckpointError``, never a silent half-load).
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from stopnet.errors import CheckpointError, StopNetError
from stopnet.model.config import ModelConfig
from stopnet.scene_io import atomic_write_bytes, atomic_write_text

log = logging.getLogger(__name__)
FORMAT = "stopnet-checkpoint-v1"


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
    blob = st_save(tensors)
    header = {
        "format": FORMAT,
        "model_type": model_type,
        "config": cfg.to_dict(),
        "anchors": torch.as_tensor(anchors, dtype=torch.float32).tolist(),
        "meta": meta,
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "optimizer": opt_json,
        "train_state": train_state,
    }
    text = json.dumps(header, indent=1)
    atomic_write_bytes(path, blob)
    atomic_write_text(json_path(path), text)


def load_checkpoint(path: str | Path, expected_config: ModelConfig | None = None) -> Checkpoint:
    """Read a checkpoint pair; CheckpointError (naming the file) if missing, truncated, foreign or mismatched.

    Args:
        path: ``NAME.safetensors`` (or ``NAME.json``).
        expected_config: when given, the stored config must equal it.
    """
    path = Path(path).with_suffix(".safetensors")
    jpath = json_path(path)
    for p in (path, jpath):
        if not p.is_file():
            raise CheckpointError(f"checkpoint file {p} does not exist")
    try:
        header = json.loads(jpath.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{jpath}: not a StopNet checkpoint header (invalid JSON: {e})") from e
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        got = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise CheckpointError(f"{jpath}: not a {FORMAT} checkpoint (format {got!r})")
    blob = path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != header.get("weights_sha256"):
        raise CheckpointError(f"{path}: weights do not match {jpath.name} (truncated, modified or from another save)")
    try:
        tensors = st_load(blob)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: cannot read safetensors weights ({e})") from e
    try:
        cfg = ModelConfig.from_dict(header["config"])
    except (KeyError, TypeError, StopNetError) as e:
        raise CheckpointError(f"{jpath}: invalid model config ({e})") from e
    if expected_config is not None and cfg != expected_config:
        diff = {
            k: (v, expected_config.to_dict()[k]) for k, v in cfg.to_dict().items() if expected_config.to_dict()[k] != v
        }
        raise CheckpointError(f"{path}: trained with a different config; (stored, requested) differ in {diff}")
    anchors = torch.tensor(header["anchors"], dtype=torch.float32)
    expected = (cfg.num_anchors, cfg.data.future_steps, 2)
    if tuple(anchors.shape) != expected:
        raise CheckpointError(f"{jpath}: anchors have shape {tuple(anchors.shape)}, the config needs {expected}")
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
    return Checkpoint(
        model_type=str(header.get("model_type", "stopnet")),
        config=cfg,
        anchors=anchors,
        state_dict=state,
        meta=header.get("meta") or {},
        optimizer_state=opt_state,
        train_state=header.get("train_state"),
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
