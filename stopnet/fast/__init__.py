"""The inference fast path (placeholder re-export; the package is being moved here)."""

from stopnet.fast.inference import InferenceStopNet, optimize_for_inference, tune_malloc

__all__ = ["InferenceStopNet", "optimize_for_inference", "tune_malloc"]
