"""Clocks for jitted code, in nanoseconds (int64): ``monotonic_ns()``, CLOCK_MONOTONIC,
and ``thread_cpu_ns()``, CLOCK_THREAD_CPUTIME_ID (the calling thread's CPU time).

``time.perf_counter`` reads the monotonic clock on Linux (through the vDSO: no system
call, about 20 ns); ``time.thread_time`` reads the thread's CPU time (a system call,
0.7 us from Python on this KVM guest). The thread's CPU time leaves out the time its
CPU was stolen by the hypervisor (the guest kernel's steal accounting: a 20 s busy
loop here lost 0.112 s of CPU time against its wall time while ``/proc/stat`` counted
0.110 s stolen from its vCPU), so wall minus CPU time over a callback is the time its
thread did not run. numba has no clock of its own; these call libc's ``clock_gettime``
from LLVM IR, resolved in the process when the code is loaded (from numba's cache
too). Jitted code in other files that uses them must hash this file into its numba
cache key (see ``_stamp``).
"""

from __future__ import annotations

import sys

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["monotonic_ns", "thread_cpu_ns"]

# CLOCK_MONOTONIC: 1 on Linux, 6 on macOS; CLOCK_THREAD_CPUTIME_ID: 3 on Linux, 16 on macOS
_DARWIN = sys.platform == "darwin"
_CLOCK_MONOTONIC = 6 if _DARWIN else 1
_CLOCK_THREAD_CPUTIME_ID = 16 if _DARWIN else 3


def _clock_codegen(clock_id):
    """The LLVM IR of ``clock_gettime(clock_id, &ts)``, returned as nanoseconds."""
    def codegen(context, builder, sig, args):
        i64, i32 = ir.IntType(64), ir.IntType(32)
        ts_t = ir.LiteralStructType([i64, i64])         # struct timespec on 64-bit
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(i32, [i32, ts_t.as_pointer()]), "clock_gettime")
        ts = cgutils.alloca_once(builder, ts_t)
        builder.call(fn, [ir.Constant(i32, clock_id), ts])
        sec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 0))
        nsec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 1))
        return builder.add(builder.mul(sec, ir.Constant(i64, 1_000_000_000)), nsec)
    return codegen


@intrinsic
def monotonic_ns(typingctx):
    """CLOCK_MONOTONIC, in nanoseconds (int64)."""
    return types.int64(), _clock_codegen(_CLOCK_MONOTONIC)


@intrinsic
def thread_cpu_ns(typingctx):
    """The calling thread's CPU time (CLOCK_THREAD_CPUTIME_ID), in nanoseconds (int64)."""
    return types.int64(), _clock_codegen(_CLOCK_THREAD_CPUTIME_ID)
