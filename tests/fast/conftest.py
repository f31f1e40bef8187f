"""Random-weight models for the fast-path tests, and a switch that runs every stage's reference code."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from stopnet.fast import numba_runtime
from stopnet.model.config import model_preset
from stopnet.model.registry import build_model


def trained_like(name: str, preset: str, seed: int = 0, **overrides) -> nn.Module:
    """A random-weight eval-mode model whose BatchNorms have non-trivial statistics, like a trained one."""
    torch.manual_seed(seed)
    cfg = model_preset(preset, **overrides)
    m = build_model(name, cfg, anchors=torch.randn(cfg.num_anchors, cfg.data.future_steps, 2) * 5)
    for mod in m.modules():
        if isinstance(mod, nn.BatchNorm1d | nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
    return m.eval()


@pytest.fixture
def model_maker():
    """``trained_like(name, preset, seed, **config overrides)``."""
    return trained_like


@pytest.fixture
def no_kernels(monkeypatch):
    """Run every fast stage as where the numba kernels cannot run: the reference modules' code."""
    monkeypatch.setattr(numba_runtime, "_KERNELS", False)
