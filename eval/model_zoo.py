"""The scaling benchmark's models: how each row is built and run, and what it costs (FLOPs, parameters, GEMM peak).

Rows (random weights: latency and FLOPs do not depend on the values):

* ``stopnet`` / ``stopnet_small``: StopNet (M_TO) at two presets, the inference fast path (``stopnet.fast``);
  ``*_reference`` rows are the plain fp32 model;
* ``stopnet_occupancy``: M_O, the whole-scene part alone (no per-agent trajectory decoder), fast path;
* ``agent_centric_pointnet`` / ``agent_centric_vectornet``: the agent-centric baselines, under bf16 autocast
  where the fast path runs bf16 (the same dtype rule: ``stopnet.fast.hardware``);
* ``raster``: the raster baseline, rendering included, with the same fast-path treatment as StopNet.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from stopnet.batch import SceneBatch
from stopnet.errors import ConfigError
from stopnet.fast import optimize_for_inference
from stopnet.model.config import ModelConfig, model_preset
from stopnet.model.points import build_points
from stopnet.model.registry import build_model

MODELS = (
    "stopnet",
    "stopnet_small",
    "stopnet_occupancy",
    "agent_centric_pointnet",
    "agent_centric_vectornet",
    "raster",
)
PRESETS = ("paper", "small", "tiny", "eth_ucy")  # the names a row's config is matched against


@dataclass
class Bench:
    """One benchmarked model: how to build its input and run it."""

    name: str  # row name in the JSON
    kind: str  # registry name of the underlying model
    cfg: ModelConfig
    reference: nn.Module  # fp32 eval model (FLOPs, parameters)
    run: Callable[[SceneBatch], object]  # the timed forward
    path: str  # "optimized" or "reference"


def stopnet_configs(preset: str, small_preset: str) -> dict[str, ModelConfig]:
    """The StopNet rows' configs: ``preset`` for ``stopnet`` (and M_O), ``small_preset`` for ``stopnet_small``."""
    return {
        "stopnet": model_preset(preset),
        "stopnet_small": model_preset(small_preset),
        "stopnet_occupancy": model_preset(preset, variant="O"),
    }


def preset_name(cfg: ModelConfig) -> str:
    """The name of the preset (with ``cfg``'s variant) that equals ``cfg``, or "custom"."""
    return next((p for p in PRESETS if model_preset(p, variant=cfg.variant) == cfg), "custom")


class AutocastModel(nn.Module):
    """Eval-mode wrapper running a model under inference mode and (optionally) CPU bf16 autocast."""

    def __init__(self, model: nn.Module, dtype: torch.dtype | None) -> None:
        super().__init__()
        self.model, self.dtype = model.eval(), dtype

    @torch.inference_mode()
    def forward(self, batch: SceneBatch):
        with torch.autocast("cpu", dtype=self.dtype or torch.bfloat16, enabled=self.dtype is not None):
            return self.model(batch)


def random_init(model: nn.Module, seed: int) -> nn.Module:
    """Give BatchNorm layers non-trivial statistics (as after training) so folding is exercised; eval mode."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm1d | nn.BatchNorm2d):
            m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
    return model.eval()


def build_benches(
    stopnet_configs: dict[str, ModelConfig],
    baseline_preset: str,
    models: list[str],
    dtype: torch.dtype | None,
    reference: bool,
    compile: bool,
) -> list[Bench]:
    """The benchmarked models (random weights: latency and FLOPs do not depend on the values)."""
    benches = []
    for i, name in enumerate(models):
        if name in stopnet_configs:
            cfg = stopnet_configs[name]
            ref = random_init(build_model("stopnet", cfg), i)
            fast = optimize_for_inference(ref, dtype=dtype, compile=compile, check_speed=False)
            benches.append(Bench(name, "stopnet", cfg, ref, fast, "optimized"))
            if reference:
                benches.append(Bench(f"{name}_reference", "stopnet", cfg, ref, AutocastModel(ref, None), "reference"))
        elif name == "raster":
            cfg = model_preset(baseline_preset)
            ref = random_init(build_model("raster", cfg), i)
            benches.append(
                Bench(
                    name,
                    "raster",
                    cfg,
                    ref,
                    optimize_for_inference(ref, dtype=dtype, compile=compile, check_speed=False),
                    "optimized",
                )
            )
        elif name.startswith("agent_centric_"):
            kind = name.removeprefix("agent_centric_")
            cfg = model_preset(baseline_preset)
            ref = random_init(build_model(kind, cfg), i)
            benches.append(Bench(name, kind, cfg, ref, AutocastModel(ref, dtype), "optimized"))
        else:
            raise ConfigError(f"unknown benchmark model {name!r}; choose from {MODELS}")
    return benches


def _params(*modules: nn.Module) -> int:
    return int(sum(p.numel() for m in modules for p in m.parameters()))


def count_flops(fn: Callable, *args) -> int:
    """FLOPs of one call (FlopCounterMode: matmuls and convolutions, 2 per multiply-add)."""
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        fn(*args)
    return int(counter.get_total_flops())


def encoder_cost(bench: Bench, batch: SceneBatch) -> dict[str, int]:
    """FLOPs and parameters of the encoder (and backbone) and of the whole model, fp32 reference."""
    m = bench.reference
    with torch.no_grad():
        if bench.kind == "stopnet":
            points = build_points(batch, bench.cfg)
            enc_flops = count_flops(m.encoder, points)
            bb_flops = count_flops(m.backbone, m.encoder(points))
            enc_params, bb_params = _params(m.encoder), _params(m.backbone)
        elif bench.kind == "raster":
            image = m.render(batch)
            enc_flops = count_flops(m.encoder, image)
            bb_flops = count_flops(m.backbone, m.encoder(image))
            enc_params, bb_params = _params(m.encoder), _params(m.backbone)
        else:
            enc_flops, bb_flops = count_flops(m.encode, batch), 0
            enc_params, bb_params = _params(m.encoder, m.state), 0
        total = count_flops(m, batch)
    return {
        "flops": enc_flops + bb_flops,
        "params": enc_params + bb_params,
        "encoder_flops": enc_flops,
        "backbone_flops": bb_flops,
        "encoder_params": enc_params,
        "backbone_params": bb_params,
        "total_flops": total,
        "total_params": _params(m),
    }


def backbone_throughput(bench: Bench, batch: SceneBatch, repeats: int) -> dict[str, float]:
    """Median time and GFLOP/s of the optimized backbone alone (its dtype, channels_last, BN folded)."""
    fast = bench.run
    with torch.inference_mode():
        x = fast.encode_input(batch)
        if fast.dtype is not None:
            x = x.to(fast.dtype)
        x = x.contiguous(memory_format=torch.channels_last)
        if fast.fast_encoder is None:
            x = fast.model.encoder(x)
        flops = count_flops(bench.reference.backbone, x.float().contiguous())
        fast.backbone(x)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fast.backbone(x)
            times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    return {"backbone_ms": 1000 * t, "backbone_gflops_per_s": flops / t / 1e9, "backbone_flops": flops}
