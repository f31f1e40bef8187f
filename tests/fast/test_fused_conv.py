"""conv2d_relu (oneDNN post-ops on the CPU) equals the separate torch ops, fused or not."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from stopnet.fast import fused_conv
from stopnet.fast.fused_conv import conv2d_relu


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("stride", [1, 2])
def test_conv2d_relu_equals_torch_ops(monkeypatch, fused, dtype, stride):
    probe = torch.zeros(1, 2, 3, 3, dtype=dtype).contiguous(memory_format=torch.channels_last)
    if fused and not fused_conv._onednn_fusable(probe, nn.Conv2d(2, 2, 3)):
        pytest.skip("no oneDNN fusion for this dtype on this CPU")
    if not fused:
        monkeypatch.setattr(fused_conv, "_POINTWISE", None)
    g = torch.Generator().manual_seed(stride)
    conv = nn.Conv2d(12, 16, 3, stride=stride, padding=1).to(dtype).to(memory_format=torch.channels_last)
    x = torch.randn(2, 12, 21, 17, generator=g).to(dtype).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        y = conv(x)
        residual = torch.randn(y.shape, generator=g).to(dtype).contiguous(memory_format=torch.channels_last)
        tol = (
            {"atol": 1e-5, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 0.04, "rtol": 0.02}
        )  # bf16: one rounding less
        torch.testing.assert_close(conv2d_relu(x, conv), torch.relu(y), **tol)
        torch.testing.assert_close(conv2d_relu(x, conv, residual=residual), torch.relu(y + residual), **tol)
        torch.testing.assert_close(conv2d_relu(x, conv, relu=False), y, **tol)
        # a slice of the input channels with its own weights and no bias
        w = conv.weight[:, :5].contiguous(memory_format=torch.channels_last)
        want = F.conv2d(x[:, :5], w, None, stride, 1)
        got = conv2d_relu(x[:, :5].contiguous(memory_format=torch.channels_last), conv, w, None, relu=False)
        torch.testing.assert_close(got, want, **tol)


def test_conv2d_relu_bf16_nchw_input_falls_back():
    """bf16 in NCHW layout (optimize_for_inference(channels_last=False)) is not fused, and still works."""
    conv = nn.Conv2d(4, 4, 3, padding=1).to(torch.bfloat16)
    x, residual = torch.randn(1, 4, 9, 7).to(torch.bfloat16), torch.randn(1, 4, 9, 7).to(torch.bfloat16)
    assert not fused_conv._onednn_fusable(x, conv)
    with torch.no_grad():
        torch.testing.assert_close(conv2d_relu(x, conv, residual=residual), torch.relu(conv(x) + residual))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_packed_weights_give_identical_outputs_for_any_batch(dtype):
    """Weights packed once into oneDNN's layout (PackedWeights): the same bits as plain weights, for
    batch sizes other than the one they were packed for; one packing per weight and input shape."""
    probe = torch.zeros(1, 2, 3, 3, dtype=dtype).contiguous(memory_format=torch.channels_last)
    if not fused_conv._onednn_fusable(probe, nn.Conv2d(2, 2, 3)):
        pytest.skip("no oneDNN fusion for this dtype on this CPU")
    g = torch.Generator().manual_seed(5)
    conv = nn.Conv2d(34, 32, 3, stride=2, padding=1).to(dtype).to(memory_format=torch.channels_last)
    packed = fused_conv.PackedWeights()
    with torch.no_grad():
        for batch in (7, 200, 3):
            x = torch.randn(batch, 34, 11, 11, generator=g).to(dtype).contiguous(memory_format=torch.channels_last)
            residual = torch.randn(batch, 32, 6, 6, generator=g).to(dtype).contiguous(memory_format=torch.channels_last)
            assert torch.equal(conv2d_relu(x, conv, packed=packed), conv2d_relu(x, conv))
            assert torch.equal(
                conv2d_relu(x, conv, residual=residual, packed=packed), conv2d_relu(x, conv, residual=residual)
            )
    assert len(packed._packed) == 1
