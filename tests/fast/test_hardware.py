"""The fast path's dtype follows measured bf16 speed; the speed check falls back to a faster reference."""

from __future__ import annotations

import logging
import time

import pytest
import torch

import stopnet.fast.hardware as hardware
from stopnet.batch import collate_scenes
from stopnet.errors import ConfigError
from stopnet.fast import hardware_record, optimize_for_inference
from stopnet.fast.model import InferenceStopNet


@pytest.fixture
def peaks(monkeypatch):
    """Set the measured GEMM peaks [GFLOP/s] that the dtype rule reads, on a CPU reporting AMX."""
    monkeypatch.setattr(hardware, "bf16_cpu_flags", lambda: ["amx_bf16"])

    def set_peaks(fp32: float, bf16: float) -> None:
        monkeypatch.setattr(hardware, "gemm_peaks", lambda: {"fp32_gflops_per_s": fp32, "bf16_gflops_per_s": bf16})

    return set_peaks


def test_bf16_only_where_measured_at_least_1_5x_faster(peaks):
    peaks(100.0, 149.0)
    assert hardware.fast_path_dtype() is None
    peaks(100.0, 150.0)
    assert hardware.fast_path_dtype() is torch.bfloat16
    peaks(106.0, 0.28)  # AVX2: bf16 emulated
    assert hardware.fast_path_dtype() is None and hardware_record()["fast_path_dtype"] == "fp32"


def test_no_bf16_instructions_means_fp32_whatever_a_probe_says(peaks, monkeypatch):
    peaks(1.0, 400.0)  # a stalled fp32 probe
    monkeypatch.setattr(hardware, "bf16_cpu_flags", lambda: [])  # AVX2 only
    assert hardware.fast_path_dtype() is None
    monkeypatch.setattr(hardware, "bf16_cpu_flags", lambda: None)  # flags unknown: the probe decides
    assert hardware.fast_path_dtype() is torch.bfloat16


def test_environment_pins_the_dtype(peaks, monkeypatch):
    peaks(100.0, 400.0)
    monkeypatch.setenv("STOPNET_FAST_DTYPE", "fp32")
    assert hardware.fast_path_dtype() is None
    assert (
        hardware_record()["fast_path_dtype"] == "fp32"
        and hardware_record()["fast_path_dtype_from"] == "STOPNET_FAST_DTYPE"
    )
    peaks(106.0, 0.28)
    monkeypatch.setenv("STOPNET_FAST_DTYPE", "BF16")
    assert hardware.fast_path_dtype() is torch.bfloat16
    monkeypatch.setenv("STOPNET_FAST_DTYPE", "auto")
    assert hardware.fast_path_dtype() is None and hardware_record()["fast_path_dtype_from"] == "measured"
    monkeypatch.setenv("STOPNET_FAST_DTYPE", "fp16")
    with pytest.raises(ConfigError, match=r"STOPNET_FAST_DTYPE='fp16': choose auto, fp32 or bf16"):
        hardware.fast_path_dtype()


def test_auto_dtype_follows_the_measurement(peaks, model_maker):
    model = model_maker("stopnet", "tiny", 3)
    peaks(100.0, 400.0)
    assert optimize_for_inference(model).dtype is torch.bfloat16
    peaks(100.0, 1.0)
    assert optimize_for_inference(model).dtype is None
    with pytest.raises(ValueError, match="dtype"):
        optimize_for_inference(model, dtype="fp16")


def test_gemm_probe_is_bounded_and_record_complete():
    t0 = time.perf_counter()
    assert hardware.gemm_peak(torch.float32, budget_s=0.01, max_n=256) > 0
    assert time.perf_counter() - t0 < 5.0
    rec = hardware_record()
    for key in ("cpu_model", "cpu_capability", "fp32_gflops_per_s", "bf16_gflops_per_s", "fast_path_dtype"):
        assert key in rec


class _Stub(torch.nn.Module):
    """Stands in for a network: returns ``out`` after sleeping ``seconds``."""

    def __init__(self, out, seconds: float) -> None:
        super().__init__()
        self.out, self.seconds = out, seconds

    def forward(self, batch, timing=None):
        time.sleep(self.seconds)
        return self.out


def test_speed_check_falls_back_to_a_faster_reference(scene_maker, model_maker, caplog):
    model = model_maker("stopnet", "tiny", 4)
    batch = collate_scenes([scene_maker(6, model.cfg.data, seed=4)])
    fast = optimize_for_inference(model, dtype=None)
    with torch.inference_mode():
        want = model.eval()(batch)
    fast._reference[0] = _Stub(want, 0.0)  # the reference: instant
    real = fast._forward
    fast._forward = lambda b, t: (time.sleep(0.05), real(b, t))[1]  # the fast path: 50 ms slower
    with caplog.at_level(logging.WARNING, logger="stopnet.fast.model"):
        for _ in range(1 + InferenceStopNet.SPEED_CHECK_CALLS):
            assert fast.path == "fast-fp32"
            fast(batch)
    assert fast.fell_back and fast.path == "reference" and "running the reference model" in caplog.text
    assert fast(batch) is want  # from now on the reference's outputs


def test_speed_check_keeps_a_faster_fast_path(scene_maker, model_maker):
    model = model_maker("stopnet", "tiny", 5)
    batch = collate_scenes([scene_maker(6, model.cfg.data, seed=5)])
    fast = optimize_for_inference(model, dtype=None)
    fast._reference[0] = _Stub(None, 0.3)  # the reference: 300 ms a call
    for _ in range(2 + InferenceStopNet.SPEED_CHECK_CALLS):
        assert fast(batch) is not None
    assert not fast.fell_back and fast.path == "fast-fp32" and len(fast._speed) == InferenceStopNet.SPEED_CHECK_CALLS
    assert optimize_for_inference(model, check_speed=False)._reference[0] is None
