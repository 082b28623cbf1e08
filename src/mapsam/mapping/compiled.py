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

import numba
import torch
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

jit = numba.njit(cache=True, nogil=True, error_model="numpy")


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


def use_compiled(compiled: bool | None, device: torch.device) -> bool:
    """``compiled`` when given (True only on the CPU), else: on the CPU yes, on CUDA no."""
    if compiled and device.type != "cpu":
        raise ValueError(f"the compiled map loops run on the CPU, not on {device}")
    return device.type == "cpu" if compiled is None else compiled
