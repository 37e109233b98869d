#!/usr/bin/env python
"""Benchmark the FXLMS kernel on the paper's scenarios.

Usage: ``python tools/bench_kernel.py [--json FILE] [--quick] [--only NAME ...]``
``python tools/bench_kernel.py --parallel-sweep`` (serial against parallel, paced, by size)

One row per scenario: ``macs_per_sample`` counts the algorithm's work
(filtered reference ``sum_g Mg Jg K I``, output ``J K L``, update
``sum_g Mg Jg K L``; padding and bookkeeping are not counted),
``rtf_median`` is the median compute time of one block over the block period,
``gmacs`` the MAC rate that median implies, ``peak_gflops`` a single-thread
BLAS matrix product (float64 or float32, as the row) measured in the same run,
``efficiency`` (``eff``) the kernel's rate over the BLAS rate of the same
moments: the blocks are timed in ``ROUNDS`` short rounds (tens of
milliseconds each) with one BLAS product timed before the first, between every
two and after the last; a round's peak is the faster of the products on its
two sides, its efficiency ``2 x`` its median MAC rate over that peak, and the
row's the median over the rounds. (This host's speed drifts by tens of per
cent within a second, and unevenly: in a slow spell the kernel, bound by loads
from its caches, slows more than the matrix product, so a peak taken once,
before, pairs the kernel's slow seconds with the machine's fast ones.
``efficiency_single`` (``eff1``) is that old figure, ``2 gmacs /
peak_gflops`` with the whole run's median over one peak taken at the start,
kept for comparison; for parallel rows it is the only one, against the
one-thread peak.) ``numpy_rtf`` the real-time factor of a straightforward
vectorised numpy per-sample implementation, timed on a shorter signal.
Blocks are timed back to back (``rtf_median``, ``rtf_p99``) and then paced at
the block period with the CPU idle in between, as a stream would deliver them
(``rtf_paced_median``, ``rtf_paced_p99``).

The process limits BLAS to one thread (threadpoolctl if installed, else
``OPENBLAS_NUM_THREADS=1``/``OMP_NUM_THREADS=1`` before numpy is imported),
and drops ``OPENBLAS_CORETYPE``/``OPENBLAS_L2_SIZE`` from its own environment
before numpy is imported, so that OpenBLAS picks its kernel for the CPU it
actually runs on: the peak is then the real one, not a throttled one.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
    os.environ.pop(_v, None)
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from contextlib import nullcontext  # noqa: E402

import bpc_rt.kernels  # noqa: E402,F401  (first: numba vector width, see kernels._simd)
import numpy as np  # noqa: E402
from bpc_rt.controller import FxlmsController, make_controller  # noqa: E402
from bpc_rt.kernels import simd_status  # noqa: E402

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    threadpool_limits = None

TWO = ([list(range(16)), list(range(16))], [list(range(16, 30)), list(range(16, 30))])

SCENARIOS = [
    dict(name="paper-tonal", fs=2048, block=32, M=30, J=30, K=1, I=200, L=10, groups=TWO,
         dtype="float64", variant="sample", parallel=False),
    dict(name="paper-broadband", fs=2048, block=32, M=30, J=30, K=1, I=90, L=90, groups=TWO,
         dtype="float64", variant="sample", parallel=False),
    dict(name="paper-broadband-par", fs=2048, block=32, M=30, J=30, K=1, I=90, L=90,
         groups=TWO, dtype="float64", variant="sample", parallel=True),
    dict(name="full-broadband", fs=2048, block=32, M=30, J=30, K=1, I=90, L=90, groups=None,
         dtype="float64", variant="sample", parallel=False),       # bench_loop's "full"
    dict(name="paper-broadband-nlms", fs=2048, block=32, M=30, J=30, K=1, I=90, L=90,
         groups=TWO, dtype="float64", variant="sample", parallel=False, normalized=True),
    dict(name="full-8k", fs=8192, block=64, M=30, J=30, K=1, I=256, L=90, groups=None,
         dtype="float32", variant="sample", parallel=False),
    dict(name="48k", fs=48000, block=256, M=30, J=30, K=1, I=256, L=256, groups=TWO,
         dtype="float32", variant="block", parallel=False),
    dict(name="48k-par", fs=48000, block=256, M=30, J=30, K=1, I=256, L=256, groups=TWO,
         dtype="float32", variant="block", parallel=True),
    # the same update by FFTs (kernels/fdblock.py); its MAC/s are the block variant's
    # multiply-adds over its time, an equivalent rate, not the machine's
    dict(name="48k-fd", fs=48000, block=256, M=30, J=30, K=1, I=256, L=256, groups=TWO,
         dtype="float32", variant="fd-block", parallel=False),
    dict(name="48k-fd-nlms", fs=48000, block=256, M=30, J=30, K=1, I=256, L=256, groups=TWO,
         dtype="float64", variant="fd-block", parallel=False, normalized=True),
    # tools/jack_48k.py's controller (float32 by default there)
    dict(name="48k-fd-nlms-f32", fs=48000, block=256, M=30, J=30, K=1, I=256, L=256,
         groups=TWO, dtype="float32", variant="fd-block", parallel=False, normalized=True),
]


def macs_per_sample(sc):
    """Multiply-accumulates per sample of the algorithm (not of the implementation)."""
    groups = sc["groups"] or [(range(sc["M"]), range(sc["J"]))]
    pairs = sum(len(m) * len(s) for m, s in groups)
    K = sc["K"]
    return pairs * K * sc["I"] + sc["J"] * K * sc["L"] + pairs * K * sc["L"]


def numpy_per_sample(g_hat, x, e, n_taps, step, leakage, groups=None):
    """A straightforward vectorised numpy per-sample leaky FXLMS (the baseline).

    Shift-register histories, one numpy expression per step and per group.

    Parameters
    ----------
    g_hat : (M, J, I) ndarray
    x : (K, N) ndarray
    e : (M, N) ndarray
    n_taps : int
    step, leakage : float
    groups : list of (mics, sources), optional

    Returns
    -------
    y : (J, N) ndarray
    W : (J, K, L) ndarray
    """
    M, J, n_path = g_hat.shape
    K, N = x.shape
    L = n_taps
    dt = g_hat.dtype
    if groups is None:
        groups = [(range(M), range(J))]
    grp = [(np.array(list(m)), np.array(list(s))) for m, s in groups]
    gs = [np.ascontiguousarray(g_hat[np.ix_(m, s)]) for m, s in grp]   # (Mg, Jg, I)
    W = np.zeros((J, K, L), dt)
    xh = np.zeros((K, max(n_path, L)), dt)                           # x(n - i), newest first
    rh = [np.zeros((len(m), len(s), K, L), dt) for m, s in grp]      # R(n - l), newest first
    y = np.zeros((J, N), dt)
    for n in range(N):
        xh[:, 1:] = xh[:, :-1]
        xh[:, 0] = x[:, n]
        y[:, n] = np.einsum("jkl,kl->j", W, xh[:, :L])
        for (m, s), g, r in zip(grp, gs, rh, strict=True):
            r[..., 1:] = r[..., :-1]
            r[..., 0] = np.einsum("mji,ki->mjk", g, xh[:, :n_path])
            grad = np.einsum("mjkl,m->jkl", r, e[m, n])
            W[s] -= step * (grad + leakage * W[s])
    return y, W


ROUNDS = 24     # short kernel timing rounds, with a BLAS peak taken between every two


def peak_gflops(dtype, n=1536, repeat=5):
    """Single-thread BLAS matrix-product rate (best of ``repeat``), GFLOP/s."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(dtype)
    b = rng.standard_normal((n, n)).astype(dtype)
    c = np.empty((n, n), dtype)
    lim = threadpool_limits(1) if threadpool_limits else nullcontext()
    with lim:
        np.matmul(a, b, out=c)
        best = np.inf
        for _ in range(repeat):
            t = time.perf_counter()
            np.matmul(a, b, out=c)
            best = min(best, time.perf_counter() - t)
    return 2.0 * n ** 3 / best / 1e9


def _data(sc, n_blocks, seed=0):
    rng = np.random.default_rng(seed)
    M, J, n_path, K, B = sc["M"], sc["J"], sc["I"], sc["K"], sc["block"]
    g = rng.standard_normal((M, J, n_path)) * np.exp(-np.arange(n_path) / (n_path / 4)) * 0.1
    x = rng.standard_normal((n_blocks, K, B))
    e = rng.standard_normal((n_blocks, M, B)) * 0.1
    return g, x, e


def bench(sc, n_blocks, n_paced, serial_median=None):
    """Time one scenario; returns its JSON row."""
    B, fs = sc["block"], sc["fs"]
    pool = 16
    g, x, e = _data(sc, pool)
    dt = np.dtype(sc["dtype"])
    ctl = make_controller(g, n_taps=sc["L"], step=1e-4, leakage=1e-3, groups=sc["groups"],
                          n_refs=sc["K"], normalized=sc.get("normalized", False),
                          dtype=sc["dtype"], variant=sc["variant"], parallel=sc["parallel"],
                          max_block=B)
    ctl.warm_up()
    xs = [np.ascontiguousarray(v, dt) for v in x]
    es = [np.ascontiguousarray(v, dt) for v in e]
    y = np.empty((sc["J"], B), dt)
    for i in range(min(50, n_blocks)):
        ctl.process(xs[i % pool], es[i % pool], out=y)
    times = np.empty(n_blocks)
    clock = time.perf_counter
    # in ROUNDS short rounds with a BLAS peak between every two (and before the first and
    # after the last): the host's speed drifts by tens of per cent within a second
    edges = np.linspace(0, n_blocks, ROUNDS + 1).astype(int)
    peaks, round_med = [], []
    for r in range(ROUNDS):
        if not sc["parallel"]:
            peaks.append(peak_gflops(dt, repeat=1))
        for i in range(edges[r], edges[r + 1]):
            t0 = clock()
            ctl.process(xs[i % pool], es[i % pool], out=y)
            times[i] = clock() - t0
        round_med.append(float(np.median(times[edges[r]:edges[r + 1]])))
    if peaks:
        peaks.append(peak_gflops(dt, repeat=1))
    med = float(np.median(times))
    period = B / fs
    # paced: one block per block period, as a stream delivers them (the CPU idles between)
    paced = np.empty(n_paced)
    t_next = clock()
    for i in range(n_paced):
        t_next += period
        time.sleep(max(0.0, t_next - clock()))
        t0 = clock()
        ctl.process(xs[i % pool], es[i % pool], out=y)
        paced[i] = clock() - t0
    ctl.close()
    macs = macs_per_sample(sc)
    gmacs = macs * B / med / 1e9
    # numpy baseline on a shorter signal
    n_np = max(B, min(4 * B, 256))
    g_np = g.astype(dt)
    xn = np.concatenate(list(x), axis=1)[:, :n_np].astype(dt)
    en = np.concatenate(list(e), axis=1)[:, :n_np].astype(dt)
    np_per_sample = np.inf
    for _ in range(2):                                   # best of two: kind to numpy
        t0 = time.perf_counter()
        numpy_per_sample(g_np, xn, en, sc["L"], 1e-4, 1e-3, sc["groups"])
        np_per_sample = min(np_per_sample, (time.perf_counter() - t0) / n_np)
    row = {k: sc[k] for k in ("name", "fs", "block", "M", "J", "K", "I", "L", "dtype",
                              "variant", "parallel")}
    row["block"] = B
    row["groups"] = ([len(m) for m, _ in sc["groups"]] if sc["groups"] else [sc["M"]])
    row["normalized"] = bool(sc.get("normalized", False))
    row["macs_per_sample"] = macs
    row["rtf_median"] = med / period
    row["rtf_p99"] = float(np.percentile(times, 99)) / period
    row["rtf_paced_median"] = float(np.median(paced)) / period
    row["rtf_paced_p99"] = float(np.percentile(paced, 99)) / period
    row["block_us_median"] = med * 1e6
    row["gmacs"] = gmacs
    row["numpy_rtf"] = np_per_sample * B / period
    row["speedup_vs_numpy"] = row["numpy_rtf"] / row["rtf_median"]
    row["state_bytes"] = ctl.state_bytes
    row["memory"] = ctl.memory
    row["n_blocks"] = n_blocks
    row["threads"] = ctl.n_threads
    if serial_median is not None:
        row["speedup_vs_serial"] = serial_median / med
    if peaks:
        sides = np.maximum(peaks[:-1], peaks[1:])          # each round's faster neighbour
        eff = [2 * macs * B / m / 1e9 / p for m, p in zip(round_med, sides, strict=True)]
        row["efficiency_rounds"] = eff
        row["efficiency"] = float(np.median(eff))
        row["round_peaks_gflops"] = peaks
    return row, med


def parallel_sweep(seconds=1.0, fs=2048, block=32):
    """Serial against parallel, paced at the block period, over sizes: where is it worth it?

    Rows: M = J, one group or two, I = L; the work per block (multiply-adds),
    the paced median block time on one thread and on all, their ratio, and
    the worker's CPU share of the wall time (the cost of its spinning).
    """
    from bpc_rt.controller import work_per_block
    period = block / fs
    n = max(20, int(seconds / period))
    print(f"parallel sweep: paced at {period * 1e3:.2f} ms, {n} blocks per row")
    print(f"{'M=J':>4} {'groups':>6} {'I=L':>4} {'MAC/block':>10} {'serial_us':>9} "
          f"{'par_us':>7} {'x_ser':>5} {'worker_cpu':>10}")
    rows = []
    for mj in (4, 8, 16, 30):
        for n_groups in (1, 2):
            for taps in (16, 64, 128):
                half = mj // 2
                groups = None if n_groups == 1 else [
                    (list(range(half)), list(range(half))),
                    (list(range(half, mj)), list(range(half, mj)))]
                sc = dict(M=mj, J=mj, I=taps, K=1, block=block)
                g, x, e = _data(sc, 8)
                t = {}
                cpu = None
                for par in (False, True):
                    ctl = FxlmsController(g, n_taps=taps, step=1e-4, leakage=1e-3,
                                          groups=groups, parallel=par, max_block=block,
                                          n_threads=None if not par else os.cpu_count(),
                                          min_parallel_macs=0.0)
                    ctl.warm_up()
                    y = np.empty((mj, block))
                    times = np.empty(n)
                    th = ctl._pool.threads[0] if ctl._pool is not None else None
                    c0 = _thread_cpu(th)
                    t_next = time.perf_counter()
                    w0 = t_next
                    for i in range(n):
                        t_next += period
                        time.sleep(max(0.0, t_next - time.perf_counter()))
                        a = time.perf_counter()
                        ctl.process(x[i % 8], e[i % 8], out=y)
                        times[i] = time.perf_counter() - a
                    if th is not None:
                        cpu = (_thread_cpu(th) - c0) / (time.perf_counter() - w0)
                    ctl.close()
                    t[par] = float(np.median(times))
                macs = work_per_block(groups or [(range(mj), range(mj))], taps, taps,
                                      n_sources=mj, block=block)
                r = dict(mj=mj, groups=n_groups, taps=taps, macs_per_block=macs,
                         serial_us=t[False] * 1e6, parallel_us=t[True] * 1e6,
                         speedup=t[False] / t[True], worker_cpu=cpu)
                rows.append(r)
                print(f"{mj:>4} {n_groups:>6} {taps:>4} {macs:>10.3g} {r['serial_us']:>9.1f} "
                      f"{r['parallel_us']:>7.1f} {r['speedup']:>5.2f} "
                      f"{'-' if cpu is None else f'{cpu:.2f}':>10}", flush=True)
    return rows


def _thread_cpu(th):
    """CPU seconds a thread has used (Linux /proc), or 0."""
    if th is None or th.native_id is None:
        return 0.0
    try:
        with open(f"/proc/self/task/{th.native_id}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", metavar="FILE", help="write the rows as JSON to FILE")
    ap.add_argument("--quick", action="store_true", help="fewer blocks (a rough look)")
    ap.add_argument("--only", nargs="*", help="scenario names to run")
    ap.add_argument("--parallel-sweep", action="store_true",
                    help="only the serial/parallel sweep (where threads are worth it)")
    args = ap.parse_args(argv)
    if args.parallel_sweep:
        rows = parallel_sweep()
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"parallel_sweep": rows}, f, indent=1)
        return 0
    peaks = {d: peak_gflops(np.dtype(d)) for d in ("float64", "float32")}
    rows, serial = [], {}
    for sc in SCENARIOS:
        if args.only and sc["name"] not in args.only:
            continue
        period = sc["block"] / sc["fs"]
        budget = 1.0 if args.quick else 4.0          # seconds of compute, roughly
        n_blocks = int(np.clip(budget / (period * 0.05), 200, 4000 if args.quick else 20000))
        key = (sc["fs"], sc["block"], sc["I"], sc["L"], sc["variant"], sc["dtype"],
               sc.get("normalized", False), str(sc["groups"]))
        n_paced = int(np.clip((0.5 if args.quick else 3.0) / period, 20, 1000))
        row, med = bench(sc, n_blocks, n_paced, serial.get(key) if sc["parallel"] else None)
        if not sc["parallel"]:
            serial[key] = med
        row["peak_gflops"] = peaks[sc["dtype"]]
        row["efficiency_single"] = 2 * row["gmacs"] / row["peak_gflops"]
        if sc["parallel"]:
            row["efficiency"] = row["efficiency_single"]
        rows.append(row)
        _print_row(row, header=len(rows) == 1)
    info = {"python": sys.version.split()[0], "machine": platform.machine(),
            "processor": platform.processor(), "cpus": os.cpu_count(), "simd": simd_status(),
            "blas_threads": "threadpoolctl" if threadpool_limits else "env",
            "peak_gflops": peaks}
    print(f"\npeak (1-thread BLAS matmul): float64 {peaks['float64']:.1f} GFLOP/s, "
          f"float32 {peaks['float32']:.1f} GFLOP/s; simd: {simd_status()['reason']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"info": info, "rows": rows}, f, indent=1)
        print(f"wrote {args.json}")
    return 0


_COLS = [("name", "name", 21, "{}"), ("fs", "fs", 6, "{}"), ("block", "B", 4, "{}"),
         ("groups", "groups", 7, "{}"), ("I", "I", 4, "{}"), ("L", "L", 4, "{}"),
         ("dtype", "dtype", 7, "{}"), ("variant", "variant", 7, "{}"),
         ("parallel", "par", 4, "{}"), ("macs_per_sample", "MAC/smp", 7, "{}"),
         ("rtf_median", "rtf_med", 7, "{:.4f}"), ("rtf_paced_median", "rtf_pace", 8, "{:.4f}"),
         ("gmacs", "GMAC/s", 6, "{:.2f}"),
         ("peak_gflops", "peak", 5, "{:.1f}"), ("efficiency", "eff", 5, "{:.3f}"),
         ("efficiency_single", "eff1", 5, "{:.3f}"),
         ("numpy_rtf", "np_rtf", 7, "{:.2f}"), ("speedup_vs_numpy", "x_numpy", 7, "{:.0f}"),
         ("state_bytes", "state_B", 8, "{}"), ("speedup_vs_serial", "x_ser", 5, "{:.2f}")]


def _print_row(r, header):
    if header:
        print(" ".join(f"{h:>{w}}" if i else f"{h:<{w}}" for i, (_, h, w, _) in enumerate(_COLS)))
    out = []
    for i, (c, _, w, fmt) in enumerate(_COLS):
        v = r.get(c)
        if c == "groups":
            v = "+".join(str(n) for n in v)
        elif c == "parallel":
            v = "yes" if v else "no"
        s = "-" if v is None else fmt.format(v)
        out.append(f"{s:<{w}}" if i == 0 else f"{s:>{w}}")
    print(" ".join(out), flush=True)


if __name__ == "__main__":
    sys.exit(main())
