"""When the map runs compiled CPU loops (numba) instead of vectorised torch operations.

On the CPU an eager torch operation costs microseconds, and integrating or ray casting a
frame issues hundreds to thousands of them; a loop compiled with numba does the same work in
one pass over the data, twice as fast and near Open3D's pace. On CUDA the torch path is the
fast one (few large launches), so the choice follows the device. The loops are compiled on
first use and cached beside their source (``cache=True``); ``nogil`` lets a map work while
other Python threads run the network; ``error_model='numpy'`` gives IEEE division (1 / 0 =
inf), as torch does. numba's cache follows each loop's own file only: after changing
:func:`fma` here, delete the ``*.nbi`` / ``*.nbc`` files under ``mapping/__pycache__``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numba
import torch
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from mapsam.errors import InputError

jit = numba.njit(cache=True, nogil=True, error_model="numpy")
parallel_jit = numba.njit(cache=True, nogil=True, error_model="numpy", parallel=True)
"""For loops whose ``numba.prange`` runs on :func:`compiled_threads` threads (1 by default)."""


@contextlib.contextmanager
def compiled_threads(threads: int) -> Iterator[None]:
    """Parallel loops started by the calling thread use ``threads`` threads inside (numba's
    count is per calling thread; restored on exit). Under numba's OpenMP layer the count is
    OpenMP's, which torch uses too: torch's is restored as well, or a process that set torch to
    one thread would train on all cores after its first map update (and, beside other jobs,
    several times slower)."""
    before, torch_before = numba.get_num_threads(), torch.get_num_threads()
    numba.set_num_threads(threads)
    try:
        yield
    finally:
        numba.set_num_threads(before)
        if torch.get_num_threads() != torch_before:
            torch.set_num_threads(torch_before)


def check_threads(threads: int) -> int:
    """``threads`` if the compiled loops can use that many (1 to the CPU's cores)."""
    most = numba.config.NUMBA_NUM_THREADS
    if not 1 <= threads <= most:
        raise InputError(f"threads {threads}: must be 1 to {most} (the CPU's cores)")
    return threads


@intrinsic
def fma(typingctx, a, b, c):
    """a * b + c rounded once, in float32 (arguments must be float32): the fused multiply-add
    torch's ``addcmul`` computes on the CPU, as one instruction where the CPU has it."""
    if not all(t == types.float32 for t in (a, b, c)):
        return None
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):
        f32 = ir.FloatType()
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(f32, [f32, f32, f32]), "llvm.fma.f32"
        )
        return builder.call(fn, args)

    return sig, codegen


@intrinsic
def half_to_float(typingctx, bits):
    """The float32 value of a float16 given by its bits (uint16): numba has no CPU float16,
    so half-float arrays are passed as their bits and converted with LLVM's ``fpext``."""
    if bits != types.uint16:
        return None

    def codegen(context, builder, signature, args):
        return builder.fpext(builder.bitcast(args[0], ir.HalfType()), ir.FloatType())

    return types.float32(types.uint16), codegen


@intrinsic
def float_to_half(typingctx, value):
    """The float16 bits (uint16) nearest a float32 (ties to even, as torch rounds a half
    tensor's result): LLVM's ``fptrunc``."""
    if value != types.float32:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(builder.fptrunc(args[0], ir.HalfType()), ir.IntType(16))

    return types.uint16(types.float32), codegen


def use_compiled(compiled: bool | None, device: torch.device) -> bool:
    """``compiled`` when given (True only on the CPU), else: on the CPU yes, on CUDA no."""
    if compiled and device.type != "cpu":
        raise ValueError(f"the compiled map loops run on the CPU, not on {device}")
    return device.type == "cpu" if compiled is None else compiled
