"""A cache prefetch hint for numba kernels: ``prefetch(a, i)`` asks the CPU to load the line of ``a[i]`` (``a[i, 0]``).

a : 1-D or 2-D array of any dtype ; i : int (row index of a 2-D array). No bounds check, no effect on any value:
LLVM's ``llvm.prefetch`` (read, high locality, data cache) never faults, so an index past the end only wastes the
hint. Used where a kernel knows an address several dependent loads ahead (the decimator's heap: the rows two levels
below the one it is comparing, ``geometry/decimate.py``). ``PREFETCH_INTRINSIC`` names the intrinsic for this
LLVM: ``llvm.prefetch.p0`` with opaque pointers (LLVM >= 15), ``llvm.prefetch.p0i8`` before.
"""
from __future__ import annotations

from llvmlite import binding as _llvm
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

PREFETCH_INTRINSIC = "llvm.prefetch.p0" if _llvm.llvm_version_info[0] >= 15 else "llvm.prefetch.p0i8"


@intrinsic
def prefetch(typingctx, arr, i):
    """arr : (n,) or (n, k) array ; i : integer → nothing (a hint to load the cache line of arr[i] / arr[i, 0])."""
    if not isinstance(arr, types.Array) or arr.ndim not in (1, 2) or not isinstance(i, types.Integer):
        return None

    def codegen(context, builder, sig, args):
        aryty, ity = sig.args
        ary = context.make_array(aryty)(context, builder, args[0])
        idx = context.cast(builder, args[1], ity, types.intp)
        zero = context.get_constant(types.intp, 0)
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [idx, zero] if aryty.ndim == 2 else [idx],
                                       wraparound=False, boundscheck=False)
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            PREFETCH_INTRINSIC)
        # rw = 0 (read), locality = 3 (keep in all levels), cache type = 1 (data)
        builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return types.void(arr, i), codegen
