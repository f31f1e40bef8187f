"""Conv2d, optional residual add and ReLU as one oneDNN call on the CPU, with weights packed once.

``torch.ops.mkldnn._convolution_pointwise`` (the op Inductor emits for its CPU conv fusions) applies
the residual add and the ReLU as oneDNN post-ops while the convolution writes its output; the residual
is added in float32 before the one rounding to bf16. ``PackedWeights`` keeps each weight in oneDNN's
blocked layout, as Inductor's freezing does (outputs bit-identical). Off the CPU, without oneDNN, or
for bf16 that is not channels_last or on a CPU without oneDNN bf16 support, the same function runs as
torch ops.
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
        if residual is None:
            return _POINTWISE(x, weight, bias, *geometry, "relu" if relu else "none", [], "")
        # The binary form takes None, not "none", for no unary post-op (torch 2.13).
        return _POINTWISE.binary(x, residual, weight, bias, *geometry, "add", None, "relu" if relu else None, [], "")
    y = F.conv2d(x, weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups)
    if residual is not None:
        y = y + residual
    return y.relu_() if relu else y
