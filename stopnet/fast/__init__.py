"""The inference fast path (placeholder re-export; the package is being moved here)."""

from stopnet.model.inference import InferenceStopNet, optimize_for_inference, tune_malloc

__all__ = ["InferenceStopNet", "optimize_for_inference", "tune_malloc"]
