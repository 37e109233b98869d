#!/usr/bin/env python
"""Do two threads of floating-point work slow each other down on this machine?

Usage: ``python tools/core_share.py [--rounds N]``

A thread that spins through a vectorised multiply-add loop on arrays in L1 is
timed alone, then beside a second thread running the same loop on its own arrays.
The same is done for a loop that sums an 8 MB array (bound by memory, not by
arithmetic). The figure is the time of two threads at once over the time of one
alone, per round: about 1.0 on two real cores, up to 2.0 where the two CPUs the
process may use are one core's two hardware threads, which share its arithmetic
units (a virtual machine's vCPUs may be, whatever the guest's ``lscpu`` says).
Such a machine gains little from the loopback card's plant worker or a parallel
controller, and slows the callback that either runs beside (``docs/threads.md``).
"""

from __future__ import annotations

import argparse
import os
import threading
import time

import numpy as np
from numba import njit


@njit(nogil=True, fastmath=True, cache=False)
def _fma(a, b, n):
    s = 0.0
    for _ in range(n):
        for i in range(a.shape[0]):
            s += a[i] * b[i]
    return s


@njit(nogil=True, fastmath=True, cache=False)
def _sum(a, n):
    s = 0.0
    for _ in range(n):
        for i in range(a.shape[0]):
            s += a[i]
    return s


def _ratio(fn, make, n) -> float:
    """Two threads at once over one thread alone, for ``fn(*make(), n)``."""
    args = make()
    fn(*args, 1)                                    # compile
    t = time.perf_counter()
    fn(*args, n)
    one = time.perf_counter() - t
    threads = [threading.Thread(target=fn, args=(*make(), n)) for _ in range(2)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return (time.perf_counter() - t) / one


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"CPUs this process may use: {cpus}")
    if (cpus or 1) < 2:
        print("one CPU: nothing to compare")
        return 0
    arith = [_ratio(_fma, lambda: (rng.random(2048), rng.random(2048)), 400_000)
             for _ in range(a.rounds)]
    memory = [_ratio(_sum, lambda: (rng.random(1 << 20),), 200) for _ in range(a.rounds)]
    print("two threads at once / one alone (1.0: independent cores; 2.0: one core shared)")
    print(f"  multiply-adds in L1: {', '.join(f'{r:.2f}' for r in arith)}  "
          f"(median {np.median(arith):.2f})")
    print(f"  sum of an 8 MB array: {', '.join(f'{r:.2f}' for r in memory)}  "
          f"(median {np.median(memory):.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
