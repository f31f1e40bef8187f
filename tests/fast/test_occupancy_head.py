"""FastOccupancyHead and its stamp kernel equal the reference OccupancyHead (stopnet.fast.occupancy_head)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from stopnet.fast import fold_batchnorm
from stopnet.fast.numba_runtime import bits_of, call_kernel
from stopnet.fast.occupancy_head import FastOccupancyHead, add_occupancy_relu
from stopnet.model.occupancy_head import OccupancyHead


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_occupancy_stamp_kernel_equals_conv(dtype):
    """h + conv3x3(occupancy) then ReLU, in place, equals the dense conv (cells on the border included)."""
    g = torch.Generator().manual_seed(3)
    B, S, C, K = 2, 17, 2, 12
    occupied = torch.rand(B, S, S, C, generator=g) < 0.03  # channels last
    occupied[0, 0, 0, 0] = occupied[1, S - 1, 5, 1] = occupied[1, 8, S - 1, 0] = True
    weight = torch.randn(K, C, 3, 3, generator=g)
    h = torch.randn(B, S, S, K, generator=g).to(dtype)
    want = torch.relu(h.float() + F.conv2d(occupied.permute(0, 3, 1, 2).float(), weight, padding=1).permute(0, 2, 3, 1))
    got = h.clone()
    stamps = weight.permute(2, 3, 1, 0).contiguous()  # [3, 3, C, K]
    call_kernel(add_occupancy_relu, bits_of(got.view(-1)), bits_of(occupied.view(-1)), stamps.numpy(), B, S, C, K)
    tol = 1e-6 if dtype == torch.float32 else 2e-2  # bf16: the pre-activations, and the result, rounded
    torch.testing.assert_close(got.float(), want, atol=tol, rtol=tol)
    assert (want == 0).any() and (got.float() != torch.relu(h.float())).any()  # ReLU applied, stamps added


def _head_and_inputs(D=6, C=2, S=23):
    torch.manual_seed(0)
    head = OccupancyHead(D + C, 10, C, 4).eval().requires_grad_(False)
    for m in head.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    folded = fold_batchnorm(head).to(memory_format=torch.channels_last)
    features = torch.randn(2, D, S, S).contiguous(memory_format=torch.channels_last)
    occ_now = (torch.rand(2, C, S, S) < 0.05).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        want = folded(torch.cat([features, occ_now.float()], 1))
    return folded, features, occ_now, want


def test_fast_occupancy_head_equals_reference():
    head, features, occ_now, want = _head_and_inputs()
    got = FastOccupancyHead(head, features.shape[1])(features, occ_now)
    assert got.shape == want.shape and got.dtype == torch.float32
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert torch.equal(FastOccupancyHead(head, features.shape[1], reference_only=True)(features, occ_now), want)


def test_without_kernels_the_reference_head_runs(no_kernels):
    head, features, occ_now, want = _head_and_inputs()
    assert torch.equal(FastOccupancyHead(head, features.shape[1])(features, occ_now), want)
