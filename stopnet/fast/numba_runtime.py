"""What every numba kernel of the fast path shares: the threading layer, the call path, bfloat16 bits.

Kernels are compiled per shape (sizes passed as ``numba.literally`` arguments) on first use and cached on
disk beside their module (or in ``$NUMBA_CACHE_DIR``). ``kernels_run_on`` says where they can run: the
CPU; elsewhere each stage runs its reference module.
"""

from __future__ import annotations

import ctypes
import os
import sys

import numba
import numpy as np
import torch
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic, overload

# Tests set this False to run every stage's reference code on the CPU too.
_KERNELS = True


def kernels_run_on(t: torch.Tensor) -> bool:
    """Whether the numba kernels can run on t's data: on the CPU."""
    return _KERNELS and t.device.type == "cpu"


def _load_tbb() -> bool:
    """Load the PyPI tbb wheel's libtbb (in the environment's lib/, off the loader's path) by path, so that
    numba's TBB layer finds it by its soname; True where it loaded."""
    for prefix in dict.fromkeys((sys.prefix, sys.base_prefix)):
        path = os.path.join(prefix, "lib", "libtbb.so.12")
        if os.path.exists(path):
            try:
                ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
                return True
            except OSError:
                return False
    return False


# Numba's OpenMP layer aborts a process that forks after using it (the closed-loop harness forks its
# workers); "forksafe" takes TBB if it loads, else numba's workqueue (which hardly runs two threads at once).
if "NUMBA_THREADING_LAYER" not in os.environ:
    _load_tbb()
    numba.config.THREADING_LAYER = "forksafe"

NJIT = {"nogil": True, "error_model": "numpy", "cache": True}


def kernel_threads() -> int:
    """Threads of the parallel kernels: torch's thread count (so a worker limited to one thread stays at
    one), capped by numba's; sets numba's count for the calling thread and returns it."""
    n = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    return n


_ENTRY_POINTS: dict[tuple, object] = {}


def _argument_key(a) -> object:
    """What numba's type of a kernel argument depends on, read without ``numba.typeof`` (slow per array):
    an array's dtype, dimensions, layout, writability and alignment; an int's value (a literal); else
    the argument's class (numpy scalars, floats)."""
    if isinstance(a, np.ndarray):
        f = a.flags
        return a.dtype, a.ndim, f.c_contiguous, f.f_contiguous, f.writeable, f.aligned
    if isinstance(a, int):
        return int, a
    return type(a)


class RuntimeInt(int):
    """An int argument that ``call_kernel`` passes as a runtime int64, not a literal: for a value that
    changes from call to call (an agent count), which as a literal would compile a kernel per value."""


def call_kernel(kernel, *args) -> None:
    """``kernel(*args)`` through the compiled code for these argument types and literal ints.

    Numba's dispatcher re-resolves ``numba.literally`` arguments on every call (milliseconds), so the
    entry point is looked up once per (kernel, argument types, literal values) and reused. Ints are
    literals (the kernels' ``numba.literally`` sizes) unless wrapped in ``RuntimeInt``."""
    args = tuple(np.int64(a) if isinstance(a, RuntimeInt) else int(a) if isinstance(a, np.integer) else a for a in args)
    key = (kernel, tuple(_argument_key(a) for a in args))
    entry = _ENTRY_POINTS.get(key)
    if entry is None:
        sig = tuple(types.literal(a) if isinstance(a, int) else numba.typeof(a) for a in args)
        kernel(*args)  # compiles, or loads from the disk cache, and runs
        _ENTRY_POINTS[key] = kernel.overloads[sig].entry_point
        return
    entry(*args)


def bits_of(t: torch.Tensor) -> np.ndarray:
    """A tensor's memory as the numpy array the kernels read: uint16 bit patterns for bfloat16, bytes
    (0 or 1) for bool (LLVM vectorises uint8 loads, not numba's bool), else itself."""
    if t.dtype == torch.bfloat16:
        return t.view(torch.int16).numpy().view(np.uint16)
    return t.view(torch.uint8).numpy() if t.dtype == torch.bool else t.numpy()


# ---------------------------------------------------------------------- bfloat16 as uint16 bits
@intrinsic
def f32_from_bits(typingctx, bits):
    """float32 with the bit pattern of a uint32 (an LLVM bitcast; numba has no scalar view)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.uint32), codegen


@intrinsic
def bits_from_f32(typingctx, value):
    """The uint32 bit pattern of a float32."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.uint32(types.float32), codegen


def load(m, i):
    """m[i] as float32; a uint16 array holds bfloat16 bit patterns (``bits_of``)."""


@overload(load)
def _load_impl(m, i):
    if m.dtype == types.uint16:
        return lambda m, i: f32_from_bits(np.uint32(m[i]) << np.uint32(16))
    return lambda m, i: np.float32(m[i])


def store(out, i, value):
    """out[i] = value (float32); into a uint16 array as bfloat16, rounded to nearest even like torch."""


@overload(store)
def _store_impl(out, i, value):
    if out.dtype == types.uint16:

        def store_bf16(out, i, value):
            b = bits_from_f32(value)
            out[i] = np.uint16((b + np.uint32(0x7FFF) + ((b >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16))

        return store_bf16

    def store_f32(out, i, value):
        out[i] = value

    return store_f32


@numba.njit(inline="always", **NJIT)
def floor_int(x):
    """floor(x) as an int for finite x: a truncation and a compare, which LLVM vectorises (``math.floor``
    is a libm call per element)."""
    i = int(x)
    return i - 1 if x < i else i
