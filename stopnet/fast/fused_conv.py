"""Conv2d, optional residual add and ReLU as one oneDNN call on the CPU (inference fast path).

``torch.ops.mkldnn._convolution_pointwise`` is the op Inductor emits for its CPU conv fusions: the
add of a residual and the ReLU are oneDNN post-ops, applied while the convolution writes its output,
where separate torch ops make one more pass over it each (paper preset's 400 x 400 x 32 bf16 maps,
2 threads, interleaved: conv + ReLU 5.1 -> 4.0 ms p50, conv + add + ReLU 6.6 -> 5.4 ms). The residual
is added in fp32 before the one rounding to bf16 (the separate ops round twice). Off the CPU, without
oneDNN, or for bf16 that is not channels_last or on a CPU without oneDNN bf16 support, the same
function runs as torch ops.

``PackedWeights`` keeps each weight reordered into oneDNN's blocked layout, as Inductor's freezing
does: a plain weight is reordered on every call (``ONEDNN_VERBOSE``: 21 reorders per forward of the
paper preset, 0.03-0.3 ms each). Outputs are bit-identical.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

_POINTWISE = getattr(torch.ops.mkldnn, "_convolution_pointwise", None) if torch.backends.mkldnn.is_available() else None


def _onednn_fusable(x: torch.Tensor, conv: nn.Conv2d) -> bool:
    if _POINTWISE is None or x.device.type != "cpu" or conv.padding_mode != "zeros" or isinstance(conv.padding, str):
        return False
    if x.dtype == torch.bfloat16:  # NCHW bf16 falls back to an add_relu without bf16 support (torch 2.13)
        return x.is_contiguous(memory_format=torch.channels_last) and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    return x.dtype == torch.float32


class PackedWeights:
    """Conv weights in oneDNN's blocked layout, reordered on first use, one per weight and input shape
    (batch size aside: the layout does not depend on it, so a varying number of agents reuses it)."""

    def __init__(self) -> None:
        self._packed: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def __call__(self, x: torch.Tensor, conv: nn.Conv2d, weight: torch.Tensor) -> torch.Tensor:
        """``weight`` of ``conv`` for input x, packed (call only where ``_onednn_fusable(x, conv)``)."""
        key = (id(weight), tuple(x.shape[1:]), x.dtype)
        hit = self._packed.get(key)
        if hit is None:
            packed = torch.ops.mkldnn._reorder_convolution_weight(
                weight, list(conv.padding), list(conv.stride), list(conv.dilation), conv.groups, list(x.shape)
            )
            hit = self._packed[key] = (weight, packed)  # holds the weight, so its id is not reused
        return hit[1]


def conv2d_relu(
    x: torch.Tensor,
    conv: nn.Conv2d,
    weight: torch.Tensor | None = None,
    bias: torch.Tensor | None = None,
    residual: torch.Tensor | None = None,
    relu: bool = True,
    packed: PackedWeights | None = None,
) -> torch.Tensor:
    """``relu(conv(x) + residual)`` (each part optional) with ``conv``'s stride, padding, dilation, groups.

    Args:
        x: [B, C_in, H, W] input (channels_last is fastest).
        conv: the Conv2d whose geometry is used, and whose weight and bias unless ``weight`` is given.
        weight, bias: replace conv's weight and bias (e.g. a slice of its input channels; bias may be None).
        residual: [B, C_out, H', W'] added before the ReLU.
        relu: apply the ReLU.
        packed: where to keep the weight in oneDNN's layout (None: reordered by each call).
    """
    if weight is None:
        weight, bias = conv.weight, conv.bias
    if _onednn_fusable(x, conv):
        if packed is not None:
            weight = packed(x, conv, weight)
        geometry = (list(conv.padding), list(conv.stride), list(conv.dilation), conv.groups)
        unary = "relu" if relu else "none"
        if residual is None:
            return _POINTWISE(x, weight, bias, *geometry, unary, [], "")
        return _POINTWISE.binary(x, residual, weight, bias, *geometry, "add", None, unary, [], "")
    y = F.conv2d(x, weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups)
    if residual is not None:
        y = y + residual
    return y.relu_() if relu else y
