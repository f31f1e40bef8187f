"""FastBackbone equals the reference ResNetBackbone (stopnet.fast.backbone)."""

from __future__ import annotations

import copy

import torch

from stopnet.fast import fold_batchnorm
from stopnet.fast.backbone import FastBackbone, interpolation_matrix
from stopnet.model.backbone import ResNetBackbone


def _backbone() -> ResNetBackbone:
    torch.manual_seed(0)
    backbone = ResNetBackbone(8, (8, 16, 16), (1, 1, 1), (1, 2, 2), out_channels=6, out_size=37).eval()
    for m in backbone.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    return backbone


def test_fast_backbone_equals_reference_also_for_non_square_stage_maps():
    """Fused convs (BatchNorms folded) and the sparse upsample-and-sum kernel, fp32 and bf16."""
    backbone = _backbone()
    x = torch.randn(2, 8, 12, 9)
    with torch.no_grad():
        want = backbone(x)
        torch.testing.assert_close(FastBackbone(backbone)(x), want, atol=1e-5, rtol=1e-5)  # BatchNorms unfolded
        folded = fold_batchnorm(copy.deepcopy(backbone))
        torch.testing.assert_close(FastBackbone(folded)(x), want, atol=1e-5, rtol=1e-5)
        last = folded.to(memory_format=torch.channels_last)
        xl = x.contiguous(memory_format=torch.channels_last)
        got = FastBackbone(last)(xl)
        assert got.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        # bf16 against the reference in bf16: the kernel rounds once at the end, the reference after
        # every interpolation and add.
        half = copy.deepcopy(last).to(torch.bfloat16)
        xb = xl.to(torch.bfloat16)
        got, ref = FastBackbone(half)(xb), half(xb)
        torch.testing.assert_close(got.float(), ref.float(), atol=3e-2, rtol=2e-2)
        assert (ref > 0).any() and (ref == 0).any()


def test_reference_only_runs_the_reference():
    """As under torch.compile, or without channels_last."""
    backbone = fold_batchnorm(_backbone())
    x = torch.randn(1, 8, 12, 9)
    with torch.no_grad():
        assert torch.equal(FastBackbone(backbone, reference_only=True)(x), backbone(x))


def test_without_kernels_the_reference_runs(no_kernels):
    backbone = fold_batchnorm(_backbone())
    x = torch.randn(1, 8, 12, 9)
    with torch.no_grad():
        assert torch.equal(FastBackbone(backbone)(x), backbone(x))


def test_interpolation_matrix_is_f_interpolate():
    weights = interpolation_matrix(5, 13)
    assert weights.shape == (13, 5)
    torch.testing.assert_close(weights.sum(1), torch.ones(13))  # rows are convex combinations
    x = torch.randn(3, 5)
    want = torch.nn.functional.interpolate(x[None], size=13, mode="linear", align_corners=False)[0]
    torch.testing.assert_close(x @ weights.t(), want)
