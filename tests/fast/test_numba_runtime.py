"""The kernels' runtime: the call path, bfloat16 and bool bits, the threading layer (stopnet.fast.numba_runtime)."""

from __future__ import annotations

import multiprocessing as mp
import os

import numba
import numpy as np
import pytest
import torch

from stopnet.fast import numba_runtime
from stopnet.fast.numba_runtime import _argument_key, bits_of, call_kernel, load, store


@numba.njit(parallel=True)
def _fill_ones(out):
    for i in numba.prange(out.shape[0]):
        out[i] = 1.0


def _ones_mean() -> float:
    out = np.zeros(1000, np.float32)
    _fill_ones(out)
    return float(out.mean())


def _ones_in_child(conn) -> None:
    conn.send(_ones_mean())


def test_parallel_kernels_run_on_tbb_where_installed():
    """The tbb wheel (a dependency on x86_64) is found off the loader path and numba runs on it (its
    workqueue layer hardly runs two threads at once)."""
    if os.environ.get("NUMBA_THREADING_LAYER") or not numba_runtime._load_tbb():
        pytest.skip("threading layer chosen by the environment, or no tbb installed")
    assert _ones_mean() == pytest.approx(1.0)  # a parallel kernel has run
    assert numba.threading_layer() == "tbb"


def test_parallel_kernels_survive_fork():
    """The closed-loop harness forks workers: a process that ran a parallel kernel must fork safely
    (numba's OpenMP layer would abort the child)."""
    assert _ones_mean() == pytest.approx(1.0)  # run a parallel kernel here first
    parent, child = mp.get_context("fork").Pipe()
    proc = mp.get_context("fork").Process(target=_ones_in_child, args=(child,))
    proc.start()
    proc.join(60)
    assert proc.exitcode == 0
    assert parent.recv() == pytest.approx(1.0)


def test_call_kernel_argument_key_tells_apart_what_numba_types_tell_apart():
    """``call_kernel`` reuses a compiled entry point per argument key: arguments that share a key must
    get the same numba type (dtype, dimensions, layout, writability; ints: their literal value)."""
    base = np.zeros((4, 6), np.float32)
    readonly = base.copy()
    readonly.flags.writeable = False
    unaligned = np.frombuffer(bytes(4 * 24 + 1), np.uint8)[1:].view(np.float32).reshape(4, 6)
    args = [base, base.copy(), base.T, base[:, ::2], base[0], base.astype(np.float64), base.astype(np.uint16),
            base.reshape(2, 2, 6), readonly, unaligned, np.float32(1.0), 1.0, 3, 4]  # fmt: skip
    types_of = [numba.types.literal(a) if isinstance(a, int) else numba.typeof(a) for a in args]
    for a, type_a in zip(args, types_of):
        for b, type_b in zip(args, types_of):
            if _argument_key(a) == _argument_key(b):
                assert type_a == type_b, (a, b)
    assert len({_argument_key(a) for a in args}) >= len(set(types_of))


@numba.njit
def _scaled_copy(x, out, scale):
    numba.literally(scale)
    for i in range(x.shape[0]):
        store(out, i, load(x, i) * np.float32(scale))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_call_kernel_with_literals_and_bf16_bits_round_like_torch(dtype):
    x = torch.randn(257, generator=torch.Generator().manual_seed(0)).to(dtype)
    for scale in (3, 5, 3):  # a literal int: one compiled entry point each, then reused
        out = torch.empty_like(x)
        call_kernel(_scaled_copy, bits_of(x), bits_of(out), scale)
        assert torch.equal(out, (x.float() * scale).to(dtype))


def test_bits_of_bool_is_bytes():
    t = torch.tensor([True, False, True])
    assert bits_of(t).dtype == np.uint8 and bits_of(t).tolist() == [1, 0, 1]
