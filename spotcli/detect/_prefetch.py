"""``prefetch(arr, idx)``: a cache hint for the kernels (``llvm.prefetch``: a read,
kept in every cache level; no load, no fault, no result). ``idx`` is an integer (an
element of a 1-D array) or a tuple of integers, one per axis. An intrinsic, inlined
into the kernel that calls it: no cached kernel of its own."""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core.extending import intrinsic


@intrinsic
def prefetch(typingctx, arr, idx):
    def codegen(context, builder, sig, args):
        aryty, idxty = sig.args
        ary = context.make_array(aryty)(context, builder, args[0])
        if isinstance(idxty, types.BaseTuple):
            inds = cgutils.unpack_tuple(builder, args[1])
        else:
            inds = [args[1]]
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, inds, wraparound=False)
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
        rw, locality, data = ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)
        builder.call(fn, [builder.bitcast(ptr, i8p), rw, locality, data])
        return context.get_dummy_value()

    return types.void(arr, idx), codegen
