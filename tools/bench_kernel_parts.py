#!/usr/bin/env python
"""Where one block of the time-domain FXLMS kernel spends its time, stage by stage.

Usage: ``python tools/bench_kernel_parts.py [--only NAME ...] [--reps N] [--rounds R]``

For each scenario of ``tools/bench_kernel.py`` (default ``paper-broadband``
and ``full-8k``; serial only) the controller is built as there, and each stage
of :func:`bpc_rt.kernels.fxlms.run_task` is timed on its own, over every task,
inside one jitted loop of ``--reps`` blocks (no Python per block), ``--rounds``
times; the figure is the fastest round (on a shared machine the least
disturbed one), next to the whole block timed the same way:

* ``filtered reference``: ``fr_gemm``, the block's ``R = G * x`` (``pairs K I``
  multiply-adds per sample);
* ``history append``: the block's filtered reference copied into the
  per-pair history rows (a transposition);
* ``steps``: step sizes, leak factors and scaled errors (and, normalised, the
  power history);
* ``update``: output and weight update (sample or block variant; ``pairs K L
  + J K L`` multiply-adds per sample);
* ``history shift``: the histories moved back by one block (block
  variant, and the normalised power history); for the sample variant, whose
  history is a ring, one move of its kept entries to the row's start, which
  happens once in about ``controller.RING_BLOCKS`` blocks (timed here as if
  every block, an upper bound).

Printed per stage: microseconds per block, its share of the sum of stages,
the multiply-adds it does, its GMAC/s, and that rate over the same-run
single-thread BLAS peak (``2 GMAC/s / peak GFLOP/s``, bench_kernel's
efficiency). The stages run on the state the warm-up left, repeatedly; the
update's weights drift over the repetitions, which changes no timing (no
denormals: the data are of order 0.1).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import bpc_rt.kernels  # noqa: E402,F401  (first: numba vector width)
import numpy as np  # noqa: E402
from bpc_rt.controller import make_controller  # noqa: E402
from bpc_rt.kernels import fxlms as F  # noqa: E402
from numba import njit  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_kernel import SCENARIOS, _data, peak_gflops  # noqa: E402

JIT = dict(F.JIT, cache=False)


@njit(**JIT)
def _fr(reps, nb, xh, gt, rout, tasks, ipar, lamb):
    for _ in range(reps):
        for t in range(tasks.shape[0]):
            gtt, rt = F._task_views(t, gt, rout, tasks, ipar, xh.shape[0], lamb.shape[1])
            F._filtered_reference(nb, xh, gtt, rt, ipar[F.I_H0])


@njit(**JIT)
def _append(reps, nb, xh, gt, rout, rh, w, tasks, ipar, lamb):
    lp = w.shape[2] - 2 * (64 // w.itemsize)
    for _ in range(reps):
        for t in range(tasks.shape[0]):
            gtt, rt = F._task_views(t, gt, rout, tasks, ipar, xh.shape[0], lamb.shape[1])
            F._append_history(t, nb, lp, rt, rh, tasks, ipar)


@njit(**JIT)
def _steps(reps, nb, e, xh, gt, rout, w, sh, cbuf, lamb, tasks, mics, par, ipar):
    lp = w.shape[2] - 2 * (64 // w.itemsize)
    for _ in range(reps):
        for t in range(tasks.shape[0]):
            gtt, rt = F._task_views(t, gt, rout, tasks, ipar, xh.shape[0], lamb.shape[1])
            F._steps(t, nb, lp, e, rt, sh, cbuf, lamb, tasks, mics, par, ipar)


@njit(**JIT)
def _update(reps, nb, y, xh, rh, w, cbuf, lamb, tasks, srcs, par, ipar):
    for _ in range(reps):
        for t in range(tasks.shape[0]):
            if ipar[F.I_BLOCK] != 0:
                F._update_block(t, nb, y, xh, rh, w, cbuf, lamb, tasks, srcs, par, ipar)
            else:
                F._update_sample(t, nb, y, xh, rh, w, cbuf, lamb, tasks, srcs, par, ipar)


@njit(**JIT)
def _shift(reps, nb, rh, w, sh, tasks, ipar):
    lp = w.shape[2] - 2 * (64 // w.itemsize)
    for _ in range(reps):
        for t in range(tasks.shape[0]):
            F._shift_history(t, nb, lp, rh, sh, tasks, ipar)
            if ipar[F.I_BLOCK] == 0:
                F._ring_move(t, lp, rh, tasks, ipar)


@njit(**JIT)
def _whole(reps, x, e, y, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics, par, ipar):
    for _ in range(reps):
        F.fxlms_block(x, e, y, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics, par,
                      ipar)


def parts(sc, reps: int, rounds: int, peak: float) -> list[tuple]:
    """Time the stages of one scenario; rows ``(stage, us_per_block, macs_per_block)``."""
    B, dt = sc["block"], np.dtype(sc["dtype"])
    g, x, e = _data(sc, 4)
    ctl = make_controller(g, n_taps=sc["L"], step=1e-4, leakage=1e-3, groups=sc["groups"],
                          n_refs=sc["K"], normalized=sc.get("normalized", False),
                          dtype=sc["dtype"], variant=sc["variant"], parallel=False,
                          max_block=B)
    ctl.warm_up()
    xb, eb = np.ascontiguousarray(x[0], dt), np.ascontiguousarray(e[0], dt)
    for _ in range(8):
        ctl.process(xb, eb)
    xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics, par, ipar = ctl._args[:13]
    y = np.zeros((sc["J"], B), dt)
    groups = sc["groups"] or [(range(sc["M"]), range(sc["J"]))]
    pairs = sum(len(m) * len(s) for m, s in groups)
    K, I, L, J = sc["K"], sc["I"], sc["L"], sc["J"]
    stages = [
        ("filtered reference", lambda n: _fr(n, B, xh, gt, rout, tasks, ipar, lamb),
         pairs * K * I * B),
        ("history append", lambda n: _append(n, B, xh, gt, rout, rh, w, tasks, ipar, lamb), 0),
        ("steps", lambda n: _steps(n, B, eb, xh, gt, rout, w, sh, cbuf, lamb, tasks, mics,
                                   par, ipar), 0),
        ("update", lambda n: _update(n, B, y, xh, rh, w, cbuf, lamb, tasks, srcs, par, ipar),
         (pairs * K * L + J * K * L) * B),
        ("history shift", lambda n: _shift(n, B, rh, w, sh, tasks, ipar), 0),
        ("whole block", lambda n: _whole(n, xb, eb, y, xh, gt, rout, rh, w, sh, cbuf, lamb,
                                         tasks, srcs, mics, par, ipar),
         (pairs * K * (I + L) + J * K * L) * B),
    ]
    lanes = 64 // dt.itemsize
    lp = w.shape[2] - 2 * lanes
    wrap_at = 0                                    # the origin at which the ring wraps
    while wrap_at + 2 * B + lp + lanes <= rh.shape[2]:
        wrap_at += B

    def ready(name):
        """A valid ring origin for the stages called without the block's own start."""
        F._ring_begin(B, w, rh, ipar)
        if name == "history shift":
            ipar[F.I_MOVE] = wrap_at               # force the ring's move each repetition
        elif name != "whole block":
            ipar[F.I_MOVE] = -1

    for name, f, _ in stages:
        ready(name)
        f(1)                                  # compile
    best = {name: np.inf for name, _, _ in stages}
    for _ in range(rounds):
        for name, f, _ in stages:
            ready(name)
            t0 = time.perf_counter()
            f(reps)
            best[name] = min(best[name], (time.perf_counter() - t0) / reps)
    ctl.close()
    return [(name, best[name] * 1e6, macs) for name, _, macs in stages]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="+", default=["paper-broadband", "full-8k"])
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=15)
    args = ap.parse_args(argv)
    by_name = {s["name"]: s for s in SCENARIOS if not s["parallel"]}
    unknown = [n for n in args.only if n not in by_name or by_name[n]["variant"] == "fd-block"]
    if unknown:
        ap.error(f"not a serial time-domain scenario of bench_kernel.py: {', '.join(unknown)}")
    for name in args.only:
        sc = by_name[name]
        peak = peak_gflops(sc["dtype"])
        rows = parts(sc, args.reps, args.rounds, peak)
        total = sum(us for st, us, _ in rows if st != "whole block")
        period_us = sc["block"] / sc["fs"] * 1e6
        print(f"{name}: B = {sc['block']}, I = {sc['I']}, L = {sc['L']}, {sc['dtype']}, "
              f"{sc['variant']}; peak {peak:.1f} GFLOP/s (1-thread BLAS, same run); "
              f"fastest of {args.rounds} rounds of {args.reps} blocks")
        print(f"  {'stage':20s} {'us/block':>9s} {'share':>6s} {'MAC/block':>10s} "
              f"{'GMAC/s':>7s} {'eff':>6s}")
        for st, us, macs in rows:
            share = "" if st == "whole block" else f"{us / total:6.1%}"
            rate = macs / us / 1e3 if macs else 0.0
            eff = f"{2 * rate / peak:6.3f}" if macs else ""
            print(f"  {st:20s} {us:9.1f} {share:>6s} {macs:10d} "
                  f"{rate if macs else float('nan'):7.2f} {eff:>6s}")
        print(f"  sum of stages {total:.1f} us; the block period {period_us:.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
