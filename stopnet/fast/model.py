"""The fast path's model: ``optimize_for_inference(model) -> InferenceStopNet``, stage by stage.

``InferenceStopNet`` computes what the reference ``StopNet`` (or raster model) computes, from the same
weights (BatchNorms folded, the backbone, occupancy head and patch convs in bf16 by default), with one
fast module per reference stage: ``pillars``, ``backbone`` (+ ``render``), ``occupancy_head``, ``patches``
and ``trajectory_head``.
"""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import logging
import time

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from stopnet.batch import SceneBatch
from stopnet.fast.backbone import FastBackbone
from stopnet.fast.fused_conv import PackedWeights
from stopnet.fast.hardware import cpu_model, dtype_name, fast_path_dtype
from stopnet.fast.occupancy_head import FastOccupancyHead
from stopnet.fast.patches import FastPatchEncoder, LowPrecisionConvs
from stopnet.fast.pillars import FastPillarEncoder
from stopnet.fast.render import current_occupancy
from stopnet.fast.trajectory_head import FastMultiPathHead
from stopnet.model.config import ModelConfig
from stopnet.model.frames import agent_pose
from stopnet.model.output import ModelOutput
from stopnet.model.pillars import PillarEncoder
from stopnet.model.render import mode_density
from stopnet.prediction import BACKBONE, ENCODER, OCCUPANCY_HEAD, TRAJECTORY_HEAD, StageClock

log = logging.getLogger(__name__)

# Stated tolerance of the bf16 fast path against the float32 reference (tests/fast/test_model.py).
OCCUPANCY_TOLERANCE = 0.02  # absolute, on probabilities
TRAJECTORY_TOLERANCE_M = 0.1  # [m]
PROBABILITY_TOLERANCE = 0.02  # absolute, on mode probabilities


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters
_MALLOC_TUNED = False


def tune_malloc(threshold_bytes: int = 1 << 30) -> bool:
    """Make glibc serve large blocks from the heap and keep freed memory (no mmap/munmap per call).

    Without this, every tensor over the default 128 KiB-32 MiB mmap threshold is mmapped fresh and
    page-faulted on first touch in every forward pass. Returns True when both settings were applied
    (False off glibc). Idempotent; call it once at process start.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return True
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(_M_MMAP_THRESHOLD, threshold_bytes) == 1
        ok &= libc.mallopt(_M_TRIM_THRESHOLD, 2 * threshold_bytes) == 1
    except (OSError, AttributeError):
        return False
    _MALLOC_TUNED = bool(ok)
    log.debug("mallopt thresholds set: %s", ok)
    return _MALLOC_TUNED


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold, in place, every eval-mode BatchNorm that directly follows a Conv2d or Linear sibling.

    "Follows" means the next child in registration order (``conv1, bn1``, ``Sequential(conv, bn)``),
    the convention of every StopNet module; the BatchNorm becomes ``nn.Identity``.
    """
    for child in module.children():
        fold_batchnorm(child)
    names = [n for n, _ in module.named_children()]
    for prev, cur in zip(names[:-1], names[1:]):
        a, b = getattr(module, prev), getattr(module, cur)
        if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
            setattr(module, prev, fuse_conv_bn_eval(a, b))
        elif isinstance(a, nn.Linear) and isinstance(b, nn.BatchNorm1d):
            setattr(module, prev, fuse_linear_bn_eval(a, b))
        else:
            continue
        setattr(module, cur, nn.Identity())
    return module


class InferenceStopNet(nn.Module):
    """An eval-only StopNet (or raster model) on the fast path: ``forward(batch, timing) -> ModelOutput``
    like the reference, float32 outputs (``optimize_for_inference`` builds it).

    Args:
        model: the prepared copy of the model (BatchNorms folded, parts in ``dtype``, channels_last).
        dtype: dtype of the backbone, occupancy head and patch convs (None: float32).
        channels_last: the convs' inputs in NHWC memory format (the backbone's and occupancy head's
            kernels need it; without it those two stages run the reference code).
        compile: ``torch.compile`` the backbone and the occupancy head (as two functions, the reference
            code: numba kernels cannot be traced).
        reference: the model this one was made from; given, the first calls also time it on the same
            batches (``SPEED_CHECK_CALLS``, after one warm-up call) and, if the fast path was not faster,
            every later call runs it instead, with a warning (``path`` says which runs).
    """

    SPEED_CHECK_CALLS = 3  # timed calls of both paths after the warm-up call

    def __init__(
        self,
        model: nn.Module,
        dtype: torch.dtype | None,
        channels_last: bool,
        compile: bool,
        reference: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.model, self.dtype, self.channels_last = model, dtype, channels_last
        self._reference = [reference]  # a list: not a registered submodule (no second state_dict)
        self._speed: list[tuple[float, float]] = []  # (fast, reference) wall times [s] of the checked calls
        self._calls = 0
        self.fell_back = False
        self.cfg: ModelConfig = model.cfg
        reference_only = compile or not channels_last  # for the backbone and the occupancy head
        self.packed = None if compile else PackedWeights()  # the convs' weights in oneDNN's layout
        self.fast_encoder = None
        if isinstance(model.encoder, PillarEncoder):
            self.fast_encoder = FastPillarEncoder(model.encoder, model.cfg, dtype or torch.float32)
        self.backbone = FastBackbone(model.backbone, self.packed, reference_only)
        self.occupancy_head = None
        if model.occupancy_head is not None:
            D = model.backbone.laterals[0][0].out_channels  # scene feature channels
            self.occupancy_head = FastOccupancyHead(model.occupancy_head, D, self.packed, reference_only)
        self.patch_encoder = self.trajectory_head = None
        if model.trajectory_head is not None:
            self.patch_encoder = FastPatchEncoder(model.patch_encoder, self.packed)
            self.trajectory_head = FastMultiPathHead(model.trajectory_head, model.anchors)
        # The backbone and the occupancy head as functions: compiled apart under compile=True.
        self._run_backbone = self.backbone.forward
        self._run_occupancy_head = None if self.occupancy_head is None else self.occupancy_head.forward
        if compile:
            self._run_backbone = torch.compile(self._run_backbone, dynamic=False)
            if self._run_occupancy_head is not None:
                self._run_occupancy_head = torch.compile(self._run_occupancy_head, dynamic=False)

    def encode_input(self, batch: SceneBatch) -> torch.Tensor:
        """The pillar map [B, C, M, N] (``FastPillarEncoder``), or the raster model's rendered image
        (float32, before its stem)."""
        if self.fast_encoder is not None:
            return self.fast_encoder(batch)
        return self.model.render(batch)

    def _encode(self, batch: SceneBatch) -> torch.Tensor:
        """The backbone's input [B, C, M, N] in ``dtype`` (channels_last): the pillar map, or the raster
        model's stem on its rendered image."""
        x = self.encode_input(batch).to(self.dtype or torch.float32)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return x if self.fast_encoder is not None else self.model.encoder(x)

    @property
    def path(self) -> str:
        """What computes the outputs: "fast-bf16" / "fast-fp32", or "reference" after the speed check
        found the fast path slower."""
        return "reference" if self.fell_back else f"fast-{dtype_name(self.dtype)}"

    @torch.inference_mode()
    def forward(self, batch: SceneBatch, timing: dict[str, float] | None = None) -> ModelOutput:
        """Batch -> ModelOutput (float32, scene frame); ``timing``, when given, receives the wall time [s]
        of each stage (``stopnet.prediction`` keys; the current occupancy counts to the backbone's)."""
        reference = self._reference[0]
        if self.fell_back:
            return reference(batch, timing=timing)
        self._calls += 1
        if reference is None or self._calls == 1 or len(self._speed) >= self.SPEED_CHECK_CALLS:
            return self._forward(batch, timing)
        t0 = time.perf_counter()
        out = self._forward(batch, timing)
        t1 = time.perf_counter()
        reference(batch)
        self._speed.append((t1 - t0, time.perf_counter() - t1))
        if len(self._speed) == self.SPEED_CHECK_CALLS:
            self._decide()
        return out

    def _decide(self) -> None:
        """After the checked calls: keep the fast path if its median time beat the reference's, else fall back."""
        fast, ref = (sorted(t)[len(t) // 2] for t in zip(*self._speed))
        if fast >= ref:
            self.fell_back = True
            log.warning(
                "stopnet.fast: the fast path (%s) took %.1f ms against the reference's %.1f ms on this CPU (%s, "
                "torch capability %s); running the reference model instead",
                dtype_name(self.dtype),
                fast * 1e3,
                ref * 1e3,
                cpu_model(),
                torch.backends.cpu.get_cpu_capability(),
            )
        else:
            self._reference[0] = None  # never called again: its copy of the weights can go

    def _forward(self, batch: SceneBatch, timing: dict[str, float] | None) -> ModelOutput:
        """The fast path's forward (see ``forward``)."""
        clock = StageClock(timing, cuda=batch.agent_history.device.type == "cuda")
        x = self._encode(batch)
        clock(ENCODER)
        features = self._run_backbone(x)  # [B, D, H, W] in dtype
        occ_now = current_occupancy(batch, self.cfg.data)  # bool [B, C, H, W]
        clock(BACKBONE)
        out = ModelOutput()
        if self.trajectory_head is not None:
            origin, heading = agent_pose(batch.agent_history)  # [B, A, 2], [B, A]
            agent_features = self.patch_encoder(features, occ_now, batch, origin, heading)  # [B, A, F]
            out.anchor_logits, out.trajectories, out.log_std = self.trajectory_head(agent_features, origin, heading)
            clock(TRAJECTORY_HEAD)
        if self.occupancy_head is not None:
            prior = None
            if self.cfg.occupancy_reads_modes:  # [B, C * T, H, W]
                prior = mode_density(out.trajectories, out.anchor_logits, batch, self.cfg.data)
            out.occupancy_logits = self._run_occupancy_head(features, occ_now, prior)  # [B, C, T, H, W]
            clock(OCCUPANCY_HEAD)
        return out


def optimize_for_inference(
    model: nn.Module,
    dtype: torch.dtype | None | str = "auto",
    channels_last: bool = True,
    compile: bool = False,
    check_speed: bool = True,
) -> InferenceStopNet:
    """A fast, eval-only copy of a StopNet (or raster) model; the original is left untouched.

    Args:
        model: a ``StopNet`` (``stopnet.model.stopnet``) or ``RasterModel``.
        dtype: dtype of the backbone, the occupancy head, the raster stem and the patch convs: "auto"
            (``stopnet.fast.hardware.fast_path_dtype``: bf16 where this CPU runs it fast, else float32),
            ``torch.bfloat16``, or None (float32: only the exact rewrites apply).
        channels_last: run the convolutions in NHWC memory format.
        compile: ``torch.compile`` the backbone and the occupancy head (slow first call).
        check_speed: time the original model beside the first calls and fall back to it where the fast
            path is not faster (``InferenceStopNet``; False: always the fast path, e.g. in benchmarks).
    """
    if isinstance(dtype, str):
        if dtype != "auto":
            raise ValueError(f"optimize_for_inference: dtype must be 'auto', torch.bfloat16 or None, got {dtype!r}")
        dtype = fast_path_dtype()
    tune_malloc()
    fast = copy.deepcopy(model).eval()
    for p in fast.parameters():
        p.requires_grad_(False)
    fold_batchnorm(fast)
    if dtype is not None:  # weights stored in dtype once (autocast would re-cast them on every call)
        for part in (
            fast.backbone,
            fast.occupancy_head,
            None if isinstance(fast.encoder, PillarEncoder) else fast.encoder,
        ):
            if part is not None:
                part.to(dtype)
        if fast.patch_encoder is not None:  # its FC and the MultiPath head stay float32
            fast.patch_encoder.convs = LowPrecisionConvs(*fast.patch_encoder.convs).to(dtype)
    if channels_last:
        fast = fast.to(memory_format=torch.channels_last)
    reference = None
    if check_speed:  # its own copy: the caller's model keeps its mode and is never called from here
        reference = copy.deepcopy(model).eval().requires_grad_(False)
    return InferenceStopNet(fast, dtype, channels_last, compile, reference).eval()
