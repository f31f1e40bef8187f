"""StopNet's inference fast path: the trained model's function, computed with less work on the CPU.

``optimize_for_inference(model)`` returns an ``InferenceStopNet``: the same function as the reference
``StopNet`` (``stopnet.model``) or raster model, from the same weights (BatchNorms folded; backbone,
occupancy head and patch convs in bf16 where this CPU runs bf16 fast, within the stated tolerances
below, else float32: ``hardware``). Its first calls also time the reference, and it runs the reference
from then on if it was not faster. Each reference stage has one fast module here, named after it (``pillars``,
``backbone``, ``render``, ``occupancy_head``, ``patches``, ``trajectory_head``), whose numba CPU kernels
compute it; where the kernels cannot run (another device, ``compile=True``) the stage runs the
reference module's code. The rewrites, their derivations and tolerances: docs/fast_path.md.
"""

from stopnet.fast.hardware import fast_path_dtype, hardware_record
from stopnet.fast.model import (
    OCCUPANCY_TOLERANCE,
    PROBABILITY_TOLERANCE,
    TRAJECTORY_TOLERANCE_M,
    InferenceStopNet,
    fold_batchnorm,
    optimize_for_inference,
    tune_malloc,
)

__all__ = [
    "OCCUPANCY_TOLERANCE",
    "PROBABILITY_TOLERANCE",
    "TRAJECTORY_TOLERANCE_M",
    "InferenceStopNet",
    "fast_path_dtype",
    "fold_batchnorm",
    "hardware_record",
    "optimize_for_inference",
    "tune_malloc",
]
