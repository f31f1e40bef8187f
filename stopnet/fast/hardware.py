"""What this CPU does well, measured once per process: the fast path's dtype is chosen from it.

bf16 is native on some CPUs (AVX512-BF16, AMX: bf16 GEMMs several times faster than fp32) and emulated
on others (AVX2 only: hundreds of times slower). ``fast_path_dtype()`` picks bf16 only where the CPU
reports bf16 instructions (``/proc/cpuinfo``; where it cannot be read, the probe alone decides) and a
short GEMM probe measures bf16 at least ``BF16_MIN_SPEEDUP`` times faster than fp32;
``hardware_record()`` is what every benchmark JSON stores under ``hardware``.

``$STOPNET_FAST_DTYPE`` (``auto``, the default, ``fp32`` or ``bf16``) pins the choice, e.g. to
reproduce on a bf16-native CPU a closed-loop row run where the fast path was fp32 (bf16 logits move
some occupancy cells across the planner's soft threshold, so episodes can differ).
"""

from __future__ import annotations

import functools
import os
import platform
import time
from pathlib import Path

import torch

from stopnet.errors import ConfigError

BF16_MIN_SPEEDUP = 1.5  # bf16 GEMM / fp32 GEMM throughput needed to run the fast path in bf16
PROBE_BUDGET_S = 0.05  # [s] one probe GEMM grows until it takes about this long
_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
DTYPE_ENV = "STOPNET_FAST_DTYPE"


@functools.cache
def _cpuinfo(field: str) -> str | None:
    """The first CPU's ``field`` in ``/proc/cpuinfo`` (read once per process), or None where there is none."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    return next((line.split(":", 1)[1].strip() for line in lines if line.split(":", 1)[0].strip() == field), None)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else ``platform.processor()``."""
    return _cpuinfo("model name") or platform.processor() or platform.machine()


def bf16_cpu_flags() -> list[str] | None:
    """The bf16 instruction-set flags this CPU reports (``/proc/cpuinfo``), or None where it does not say."""
    flags = _cpuinfo("flags")
    return None if flags is None else [f for f in _BF16_FLAGS if f in flags.split()]


def gemm_peak(dtype: torch.dtype, budget_s: float = PROBE_BUDGET_S, max_n: int = 2048, repeats: int = 3) -> float:
    """Best GFLOP/s of an n x n x n ``torch.mm`` in ``dtype``; n doubles from 128 while a call is short.

    Bounded in time on any CPU: an emulated dtype stays at a small n (bf16 on AVX2: ~0.3 GFLOP/s, a
    128^3 GEMM takes ~15 ms), a native one grows to ``max_n``.
    """
    n = 128
    while True:
        a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
        torch.mm(a, b)
        t0 = time.perf_counter()
        torch.mm(a, b)
        if time.perf_counter() - t0 > budget_s / 4 or n >= max_n:
            break
        n *= 2
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


@functools.cache
def gemm_peaks() -> dict[str, float]:
    """fp32 and bf16 GEMM peaks [GFLOP/s] of this process's threads, measured once (``gemm_peak``)."""
    return {"fp32_gflops_per_s": gemm_peak(torch.float32), "bf16_gflops_per_s": gemm_peak(torch.bfloat16)}


def bf16_is_fast() -> bool:
    """Whether bf16 is native here (CPU flags) and its GEMMs measure >= ``BF16_MIN_SPEEDUP`` x fp32's.

    The flags come first: on a loaded machine a probe can be stalled (in the closed loop's worker
    processes an fp32 probe once measured below an emulated bf16 one), and no CPU without the
    instructions runs bf16 fast.
    """
    if bf16_cpu_flags() == []:
        return False
    peaks = gemm_peaks()
    return peaks["bf16_gflops_per_s"] >= BF16_MIN_SPEEDUP * peaks["fp32_gflops_per_s"]


def pinned_dtype() -> str:
    """``$STOPNET_FAST_DTYPE``: "auto" (unset: measure), "fp32" or "bf16"; ConfigError for any other value."""
    pinned = os.environ.get(DTYPE_ENV, "auto").strip().lower()
    if pinned not in ("auto", "fp32", "bf16"):
        raise ConfigError(f"${DTYPE_ENV}={os.environ[DTYPE_ENV]!r}: choose auto, fp32 or bf16")
    return pinned


def fast_path_dtype() -> torch.dtype | None:
    """The fast path's dense dtype: ``torch.bfloat16`` where bf16 is fast on this CPU, else None (fp32).

    ``$STOPNET_FAST_DTYPE`` = ``fp32`` / ``bf16`` overrides the measurement (``pinned_dtype``).
    """
    pinned = pinned_dtype()
    if pinned != "auto":
        return torch.bfloat16 if pinned == "bf16" else None
    return torch.bfloat16 if bf16_is_fast() else None


def dtype_name(dtype: torch.dtype | None) -> str:
    """ "bf16" / "fp32" (None is float32, the fast path's convention)."""
    return {None: "fp32", torch.float32: "fp32", torch.bfloat16: "bf16"}.get(dtype, str(dtype))


def hardware_record() -> dict:
    """The ``hardware`` object of a benchmark JSON: CPU, torch's capability, GEMM peaks, the chosen dtype."""
    peaks = gemm_peaks()
    return {
        "cpu_model": cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "bf16_cpu_flags": bf16_cpu_flags(),
        "threads": torch.get_num_threads(),
        **peaks,
        "bf16_min_speedup": BF16_MIN_SPEEDUP,
        "fast_path_dtype": dtype_name(fast_path_dtype()),
        "fast_path_dtype_from": "measured" if pinned_dtype() == "auto" else DTYPE_ENV,
    }
