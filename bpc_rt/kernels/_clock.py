"""A monotonic clock for jitted code: ``monotonic_ns()``, CLOCK_MONOTONIC in nanoseconds.

``time.perf_counter`` reads the same clock on Linux (through the vDSO: no system
call, about 20 ns). numba has no clock of its own; this calls libc's
``clock_gettime`` from LLVM IR, resolved in the process when the code is loaded
(from numba's cache too). Jitted code in other files that uses it must hash this
file into its numba cache key (see ``_stamp``).
"""

from __future__ import annotations

import sys

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["monotonic_ns"]

# CLOCK_MONOTONIC: 1 on Linux and the BSDs' glibc-alikes, 6 on macOS
_CLOCK_MONOTONIC = 6 if sys.platform == "darwin" else 1


@intrinsic
def monotonic_ns(typingctx):
    """CLOCK_MONOTONIC, in nanoseconds (int64)."""
    def codegen(context, builder, sig, args):
        i64, i32 = ir.IntType(64), ir.IntType(32)
        ts_t = ir.LiteralStructType([i64, i64])         # struct timespec on 64-bit
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(i32, [i32, ts_t.as_pointer()]), "clock_gettime")
        ts = cgutils.alloca_once(builder, ts_t)
        builder.call(fn, [ir.Constant(i32, _CLOCK_MONOTONIC), ts])
        sec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 0))
        nsec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 1))
        return builder.add(builder.mul(sec, ir.Constant(i64, 1_000_000_000)), nsec)
    return types.int64(), codegen
