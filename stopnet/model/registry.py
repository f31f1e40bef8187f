"""A plain dict registry of model classes: ``register_model(name)`` and ``build_model(name, cfg)``.

Contract of a registered model: ``cls(cfg: ModelConfig)`` builds it; it has a buffer ``anchors``
float32 [K, T, 2] (agent frame) and ``forward(batch: SceneBatch, timing: dict | None = None) -> ModelOutput``
(scene frame; ``timing`` receives its stages under ``stopnet.prediction``'s keys).
"stopnet" lives in ``stopnet.model.stopnet``; "raster", "pointnet", "vectornet" in
``stopnet.baselines`` (imported lazily on the first lookup of an unknown name).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

import torch
from torch import nn

from stopnet.errors import ConfigError, StopNetError
from stopnet.model.config import ModelConfig

MODELS: dict[str, Callable[[ModelConfig], nn.Module]] = {}
_LAZY_MODULES = (
    "stopnet.model.stopnet",
    "stopnet.baselines.raster",
    "stopnet.baselines.pointnet",
    "stopnet.baselines.vectornet",
)


def register_model(name: str) -> Callable:
    """Class decorator adding a model under ``name``; a second, different class of that name is an error."""

    def deco(cls: Callable[[ModelConfig], nn.Module]) -> Callable[[ModelConfig], nn.Module]:
        if name in MODELS and MODELS[name] is not cls:
            raise StopNetError(f"a model named {name!r} is already registered ({MODELS[name]!r})")
        MODELS[name] = cls
        return cls

    return deco


def build_model(name: str, cfg: ModelConfig, anchors: torch.Tensor | None = None) -> nn.Module:
    """Build the registered model ``name`` for ``cfg``; copy ``anchors`` [K, T, 2] into it when given."""
    for module in _LAZY_MODULES:
        if name in MODELS:
            break
        importlib.import_module(module)
    if name not in MODELS:
        raise ConfigError(f"unknown model type {name!r}; choose one of {sorted(MODELS)}")
    model = MODELS[name](cfg)
    if anchors is not None:
        anchors = torch.as_tensor(anchors, dtype=torch.float32)
        if tuple(anchors.shape) != tuple(model.anchors.shape):
            raise ConfigError(
                f"anchors have shape {tuple(anchors.shape)}, model {name!r} expects {tuple(model.anchors.shape)}"
            )
        with torch.no_grad():
            model.anchors.copy_(anchors)
    return model
