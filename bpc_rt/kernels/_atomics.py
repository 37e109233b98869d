"""Atomic loads and stores of int64 array elements, and the spin-loop hint, for numba.

The hand-overs between threads that run jitted code without the GIL: the
FXLMS kernel's worker pool (release/acquire on sequence numbers) and the
loopback card's plant worker (sequentially consistent flags: its request and
the worker's asleep flag are a Dekker pair; a compare-and-swap decides which
thread runs a block's part). numba has no atomics of its own,
so these are LLVM IR. Jitted code in other files that uses them must hash
this file into its numba cache key (``fxlms.SOURCE_STAMP``, the loopback
card's stamp): they are inlined into the caller's machine code.
"""

from __future__ import annotations

import platform

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["cas_seqcst", "load_acquire", "store_release", "load_seqcst", "store_seqcst",
           "pause"]

_X86 = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")


def _item_ptr(context, builder, sig, args):
    aryty = sig.args[0]
    ary = context.make_array(aryty)(context, builder, args[0])
    return cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])


def _load(ordering: str):
    @intrinsic
    def load(typingctx, arr, idx):
        def codegen(context, builder, sig, args):
            return builder.load_atomic(_item_ptr(context, builder, sig, args), ordering, 8)
        return types.int64(arr, types.intp), codegen
    load.__doc__ = f"``arr[idx]`` (int64), an atomic load with {ordering} ordering."
    return load


def _store(ordering: str):
    @intrinsic
    def store(typingctx, arr, idx, val):
        def codegen(context, builder, sig, args):
            v = context.cast(builder, args[2], sig.args[2], types.int64)
            builder.store_atomic(v, _item_ptr(context, builder, sig, args), ordering, 8)
            return context.get_dummy_value()
        return types.void(arr, types.intp, val), codegen
    store.__doc__ = f"``arr[idx] = val`` (int64), an atomic store with {ordering} ordering."
    return store


@intrinsic
def cas_seqcst(typingctx, arr, idx, expected, new):
    """``arr[idx] = new`` if it holds ``expected`` (int64), atomically, sequentially
    consistent: True if it did (a compare-and-swap: of two threads that race for one
    element, exactly one wins)."""
    def codegen(context, builder, sig, args):
        ptr = _item_ptr(context, builder, sig, args)
        old = context.cast(builder, args[2], sig.args[2], types.int64)
        val = context.cast(builder, args[3], sig.args[3], types.int64)
        res = builder.cmpxchg(ptr, old, val, "seq_cst", "seq_cst")
        return builder.extract_value(res, 1)
    return types.boolean(arr, types.intp, expected, new), codegen


load_acquire = _load("acquire")
store_release = _store("release")
load_seqcst = _load("seq_cst")
store_seqcst = _store("seq_cst")


@intrinsic
def pause(typingctx):
    """The x86 ``pause`` spin-loop hint (nothing elsewhere)."""
    def codegen(context, builder, sig, args):
        if _X86:
            fn = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(ir.VoidType(), []), "llvm.x86.sse2.pause")
            builder.call(fn, [])
        return context.get_dummy_value()
    return types.void(), codegen
