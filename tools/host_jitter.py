#!/usr/bin/env python
"""How often does this machine slow a fixed piece of work past an audio callback's budget?

Usage: ``python tools/host_jitter.py [--fs 48000] [--block 256] [--seconds 60]
[--cpu-ms 0.8] [--mb 0.1 1 4]``

No bpc-rt code runs: a numba loop over a fixed working set (``core_share.py``'s dot
product of two float64 arrays of ``--mb`` megabytes in all, repeated to take about
``--cpu-ms`` of CPU time) is called once per block period, paced like a JACK callback (it sleeps to
the next period's start), for ``--seconds``. Each call's thread CPU time and wall
time are read around it. The work is the same in every call, so a call that takes
longer was slowed by the machine: its CPU time grows when the core runs it slower
(another tenant on the shared cache or memory bus, the host's own faults on guest
memory), its wall time when its thread was not running (preempted, or its vCPU
stolen by the host).

For each working set the figures are the calls whose CPU time reached half the block
period (the controller's budget, ``Engine.xrun_log``'s ``"work"`` cause), whose wall
time did (``"not running"``), and whose CPU time passed 3 times the median, with the
host's stolen CPU share over the run. A controller whose callback takes the same
median CPU time cannot do better than this loop on the same machine: where the loop
reaches the budget, ``tools/jack_48k.py``'s criterion (no xrun in 60 s) is the
host's to meet, not the controller's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from core_share import _fma  # (tools/, beside this file)

from bpc_rt.hoststeal import StealMeter


def paced(a, b, reps: int, period: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` calls of ``_fma(a, b, reps)``, one per ``period``: their CPU and wall times, s."""
    cpu = np.empty(n)
    wall = np.empty(n)
    due = time.monotonic()
    for k in range(n):
        due += period
        c0 = time.thread_time()
        w0 = time.perf_counter()
        _fma(a, b, reps)
        cpu[k] = time.thread_time() - c0
        wall[k] = time.perf_counter() - w0
        left = due - time.monotonic()
        if left > 0:
            time.sleep(left)
        else:                                   # late: start the next period now
            due = time.monotonic()
    return cpu, wall


def one_set(mb: float, cpu_ms: float, period: float, seconds: float, seed: int = 0) -> dict:
    """The figures of one working set of ``mb`` megabytes (see the module's text)."""
    rng = np.random.default_rng(seed)
    n_el = max(16, int(mb * 1e6 / 16))            # two float64 arrays
    a, b = rng.random(n_el), rng.random(n_el)
    _fma(a, b, 1)                                  # compile
    c0 = time.thread_time()
    _fma(a, b, 20)
    per_rep = max(1e-9, (time.thread_time() - c0) / 20)
    reps = max(1, int(round(cpu_ms * 1e-3 / per_rep)))
    # paced calls find colder caches than back-to-back ones: scale to their median
    trial, _ = paced(a, b, reps, period, max(5, int(round(0.25 / period))))
    reps = max(1, int(round(reps * cpu_ms * 1e-3 / max(1e-9, float(np.median(trial))))))
    n = max(1, int(round(seconds / period)))
    meter = StealMeter()
    cpu, wall = paced(a, b, reps, period, n)
    med = float(np.median(cpu))
    half = 0.5 * period
    return {"mb": mb, "reps": reps, "calls": n,
            "cpu_median_ms": 1e3 * med,
            "cpu_p999_ms": 1e3 * float(np.percentile(cpu, 99.9)),
            "cpu_max_ms": 1e3 * float(cpu.max()),
            "cpu_over_half": int((cpu >= half).sum()),
            "wall_over_half": int((wall >= half).sum()),
            "cpu_over_3x_median": int((cpu > 3 * med).sum()),
            "stolen": meter.share()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fs", type=int, default=48000)
    ap.add_argument("--block", type=int, default=256, help="frames per callback")
    ap.add_argument("--seconds", type=float, default=60.0, help="per working set")
    ap.add_argument("--cpu-ms", type=float, default=0.8,
                    help="each call's CPU time on a quiet machine, ms (a callback's median)")
    ap.add_argument("--mb", type=float, nargs="+", default=[0.1, 1.0, 4.0],
                    help="working sets, MB (this machine's caches: lscpu)")
    a = ap.parse_args(argv)
    if a.fs <= 0 or a.block <= 0 or a.seconds <= 0 or a.cpu_ms <= 0 or min(a.mb) <= 0:
        ap.error("--fs, --block, --seconds, --cpu-ms and --mb must be positive")
    period = a.block / a.fs
    if a.cpu_ms * 1e-3 >= 0.5 * period:
        ap.error(f"--cpu-ms {a.cpu_ms} is not below half the block period "
                 f"({0.5e3 * period:.3f} ms): every call would reach the budget")
    print(f"a fixed loop paced at {a.block} / {a.fs} Hz = {1e3 * period:.3f} ms "
          f"(budget: half, {0.5e3 * period:.3f} ms), {a.seconds:g} s per working set")
    print(f"{'MB':>6} {'reps':>5} {'calls':>6} {'cpu p50':>8} {'p99.9':>7} {'max':>7} "
          f"{'cpu>=half':>9} {'wall>=half':>10} {'cpu>3x p50':>10} {'stolen':>7}")
    for mb in a.mb:
        f = one_set(mb, a.cpu_ms, period, a.seconds)
        stolen = "n/a" if f["stolen"] is None else f"{100 * f['stolen']:.1f} %"
        print(f"{mb:>6g} {f['reps']:>5} {f['calls']:>6} {f['cpu_median_ms']:>8.3f} "
              f"{f['cpu_p999_ms']:>7.3f} {f['cpu_max_ms']:>7.3f} {f['cpu_over_half']:>9} "
              f"{f['wall_over_half']:>10} {f['cpu_over_3x_median']:>10} {stolen:>7}",
              flush=True)
    print("cpu>=half: calls whose own CPU time reached the budget (an xrun's \"work\" cause); "
          "wall>=half: whose wall time did (\"not running\"). The work is the same in every "
          "call: these are the machine's.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
