"""The real-time callback: NaN guard, limiter, fades, and no allocation per block."""

import subprocess
import sys
import textwrap
import time

import numpy as np

from bpc_rt.config import loads_config
from bpc_rt.geometry import build_geometry
from bpc_rt.kernels.engine_io import C_CLIPPED, C_NAN, C_TRIP
from bpc_rt.engine import Engine
from bpc_rt.plan import make_plan
from bpc_rt.signals import make_primary


class _Ctl:
    """A stand-in controller for the engine's own test: writes a set value."""
    dtype = np.float64

    def __init__(self, value):
        self.value = value

    def process(self, x, e, out):
        out[...] = self.value

    def reset(self):
        pass


def _engine(value, limit=1.0):
    cfg = loads_config("geometry: {n_mics: 4, mic_layout: fibonacci}\naudio: {block: 8}")
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    eng = Engine(plan, _Ctl(value), make_primary(cfg.signal, plan.fs), output_limit=limit)
    ind = np.zeros((8, plan.n_in), np.float32)
    outd = np.full((8, plan.n_out), 7.0, np.float32)
    return eng, plan, ind, outd


def test_off_then_fade_in_and_limit():
    eng, plan, ind, outd = _engine(0.9, limit=0.5)
    eng.callback(ind, outd, 8, None, 0)
    assert np.all(outd[:, plan.src_out] == 0.0)          # control off: silent sources
    assert outd[1, plan.pri_out] != 0.0                  # the primary plays
    eng.start_control(fade_s=16 / plan.fs)               # 16-sample fade
    eng.callback(ind, outd, 8, None, 0)
    g = outd[:, plan.src_out[0]] / 0.9
    np.testing.assert_allclose(g, np.arange(1, 9) / 16, rtol=1e-6)
    for _ in range(3):
        eng.callback(ind, outd, 8, None, 0)
    assert np.all(outd[:, plan.src_out] == 0.5)          # clipped at the limit
    assert eng.counters[C_CLIPPED] > 0


def test_nan_guard_silences_sources():
    eng, plan, ind, outd = _engine(np.nan)
    eng.start_control(0.0)
    eng.callback(ind, outd, 8, None, 0)
    assert eng.counters[C_NAN] == 1 and eng.counters[C_TRIP] == 1
    assert np.all(outd[:, plan.src_out] == 0.0) and np.isfinite(outd).all()


def test_wrong_frame_count_is_counted_not_raised():
    eng, plan, ind, outd = _engine(0.1)
    eng.callback(ind[:4], outd[:4], 4, None, 0)
    assert np.all(outd[:4] == 0.0)
    assert eng.counters[6] == 1


def test_xrun_log_names_the_blocks_and_their_callback_times():
    eng, plan, ind, outd = _engine(0.1)
    flags = [0, 0, 1, 0, 0, 0, 2, 0]                    # told at blocks 2 and 6
    for f in flags:
        eng.callback(ind, outd, 8, None, f)
    log = eng.xrun_log()
    assert [x["block"] for x in log] == [2, 6]
    assert log[0]["t_s"] == 2 * 8 / plan.fs
    for x in log:
        k = x["block"]
        assert x["callback_ms"] == 1e3 * eng.timing[k & eng._tmask] > 0.0
        assert x["callback_ms_before"] == 1e3 * eng.timing[(k - 1) & eng._tmask] > 0.0
        assert x["cpu_ms"] == 1e3 * eng.cpu_timing[k & eng._tmask] > 0.0
        assert x["cpu_ms"] <= x["callback_ms"]          # the CPU clock read inside the wall's
    eng.warm_up()                                        # a reset forgets them
    assert eng.xrun_log() == []


class _SlowCtl(_Ctl):
    """A stand-in whose ``process`` sleeps or works for a set time in chosen blocks."""

    def __init__(self):
        super().__init__(0.1)
        self.k = 0
        self.plan = {}          # block -> ("sleep" | "work", seconds)

    def process(self, x, e, out):
        how, s = self.plan.get(self.k, ("", 0.0))
        self.k += 1
        if how == "sleep":
            time.sleep(s)
        elif how == "work":
            u = time.thread_time()
            while time.thread_time() - u < s:
                pass
        out[...] = self.value


def test_callback_cpu_time_tells_work_from_not_running():
    # the callback times itself on the wall clock and on its thread's CPU clock; an
    # xrun is put down to the controller's work only when a callback's CPU time reached
    # half the period, to the thread not running when only its wall time did
    cfg = loads_config("geometry: {n_mics: 4, mic_layout: fibonacci}\naudio: {block: 8}")
    plan = make_plan(cfg, build_geometry(cfg.geometry))
    ctl = _SlowCtl()
    eng = Engine(plan, ctl, make_primary(cfg.signal, plan.fs))
    half = 0.5 * plan.block / plan.fs
    ind = np.zeros((8, plan.n_in), np.float32)
    outd = np.zeros((8, plan.n_out), np.float32)
    eng.callback(ind, outd, 8, None, 0)                  # compiles the I/O kernels
    eng.warm_up()
    ctl.k = 0
    ctl.plan = {4: ("sleep", 2.0 * half), 7: ("work", 1.5 * half)}
    flags = [0, 0, 1, 0, 0, 1, 0, 0, 1, 0]               # told at blocks 2, 5 and 8
    for f in flags:
        eng.callback(ind, outd, 8, None, f)
    log = eng.xrun_log()
    assert [x["block"] for x in log] == [2, 5, 8]
    assert [x["cause"] for x in log] == ["late wake", "not running", "work"]
    assert list(eng.xrun_causes) == [1, 1, 1]          # counted by the callback too
    slept, worked = log[1], log[2]
    assert slept["callback_ms_before"] >= 2e3 * half > 10 * slept["cpu_ms_before"]
    assert worked["cpu_ms_before"] >= 1.5e3 * half
    t = eng.timing_ms()
    assert t["cpu"]["max"] >= 1.5e3 * half and t["max"] >= 2e3 * half
    for k in ("median", "mean", "p99", "p999", "max"):
        assert 0.0 < t["cpu"][k] <= t[k]
    assert t["median"] < t["mean"] < t["max"]        # the two slow blocks pull the mean up


def test_io_kernels_allocate_nothing_per_block():
    # Driven from a jitted loop (the kernels' own allocations), then as the callback
    # calls it, from Python (where numba with its runtime on would wrap each array
    # argument in a meminfo: a malloc each).
    code = textwrap.dedent("""
        import os
        os.environ["NUMBA_NRT_STATS"] = "1"
        import numpy as np
        from numba.core.runtime import rtsys
        from bpc_rt.kernels.engine_io import (N_COUNTERS, N_DET, N_DETP, BlockIO, control_block,
                                              detect_block, io_in, io_out)
        from bpc_rt.controller import FxlmsController
        B, nin, nout, M, Q = 32, 34, 31, 30, 2
        ind = np.zeros((B, nin), np.float32); outd = np.zeros((B, nout), np.float32)
        cmd = np.zeros(B); x = np.zeros((1, B)); e = np.zeros((M, B)); y = np.ones((M, B))
        rec = np.zeros((64, 1 + M + Q, B), np.float32); bs = np.zeros((64, 2))
        c = np.zeros(N_COUNTERS, np.int64); g = np.array([0.0, 1.0, 0.01]); sig = np.zeros(2)
        det = np.zeros(N_DET); detp = np.ones(N_DETP); emic = np.zeros(M); offm = np.ones(M)
        ysrc = np.zeros(M); sclip = np.zeros(M, np.int64); esq = np.zeros(M); ysq = np.zeros(M)
        mic = np.arange(1, 31, dtype=np.int64); inner = np.arange(31, 33, dtype=np.int64)
        src = np.arange(30, dtype=np.int64); table = np.zeros(1)
        from numba import njit

        @njit
        def blocks(n, ind, outd, cmd, x, e, y, rec, bs, c, g, sig, mic, inner, src, table,
                   det, detp, emic, offm, ysrc, sclip, esq, ysq):
            for _ in range(n):
                bad = io_in(ind, cmd, x, e, rec, c, -1, mic, inner, 0, table, sig, 0.1, 0.5)
                cl = io_out(outd, y, cmd, bs, c, g, src, 30, 1.0, 1, ysq, sclip, 0.01)
                detect_block(c, B, bad, cl, x, det, detp, emic, offm, ysrc, esq, ysq, e)
        args = (ind, outd, cmd, x, e, y, rec, bs, c, g, sig, mic, inner, src, table,
                det, detp, emic, offm, ysrc, sclip, esq, ysq)
        blocks(1, *args)
        s0 = rtsys.get_allocation_stats()
        blocks(1, *args)
        s1 = rtsys.get_allocation_stats()
        blocks(1000, *args)
        s2 = rtsys.get_allocation_stats()
        assert c[0] == 1002
        # and the engine's one call, with a serial FXLMS controller inside
        ctl = FxlmsController(np.random.default_rng(0).standard_normal((M, M, 20)) * 0.1,
                              n_taps=4, step=1e-4, leakage=1e-3, max_block=B,
                              groups=[(list(range(15)), list(range(15))),
                                      (list(range(15, 30)), list(range(15, 30)))])
        e0 = np.zeros((M, B))
        c[3] = 1

        @njit
        def fused(n, ind, outd, io, kargs, sargs, targs):
            for _ in range(n):
                control_block(ind, outd, io, kargs, sargs, targs)
        sargs = (det, detp, emic, offm, ysrc, sclip, esq, ysq, np.zeros_like(ctl.weight_state))
        targs = (np.ones((M + Q, 100)), np.full(M, 0.5))      # reproduction, weighted errors
        io = BlockIO(cmd=cmd, x=x, e=e, e0=e0, y=y, rec=rec, blockstat=bs, counters=c, gain=g,
                     ref_in=-1, mic_in=mic, int_in=inner, src_out=src, pri_out=30, kind=0,
                     table=table, sig=sig, freq_norm=0.1, level=0.5, limit=1.0)
        fargs = (ind, outd, io, ctl._args, sargs, targs)
        fused(1, *fargs)
        f0 = rtsys.get_allocation_stats()
        fused(1, *fargs)
        f1 = rtsys.get_allocation_stats()
        fused(1000, *fargs)
        f2 = rtsys.get_allocation_stats()
        assert f2.alloc - f1.alloc <= f1.alloc - f0.alloc, (f1.alloc - f0.alloc,
                                                             f2.alloc - f1.alloc)
        p0 = rtsys.get_allocation_stats()
        for _ in range(100):
            control_block(*fargs)
        p1 = rtsys.get_allocation_stats()
        assert p1.alloc == p0.alloc and p1.mi_alloc == p0.mi_alloc, (p0, p1)
        print(s1.alloc - s0.alloc, s2.alloc - s1.alloc)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    one, thousand = (int(v) for v in r.stdout.split())
    assert thousand <= one


def test_fused_block_equals_controller_process():
    """The one-call path (serial controller inside control_block) is the same loop."""
    from bpc_rt.controller import FxlmsController
    cfg = loads_config("geometry: {n_mics: 6, mic_layout: fibonacci}\naudio: {block: 16}")
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    rng = np.random.default_rng(3)
    g = rng.standard_normal((6, 6, 12)) * 0.3
    ind = rng.standard_normal((16, plan.n_in)).astype(np.float32)
    outs = []
    for fused in (True, False):
        ctl = FxlmsController(g, n_taps=4, step=1e-3, leakage=1e-3, max_block=16)
        eng = Engine(plan, ctl, make_primary(cfg.signal, plan.fs))
        if not fused:
            eng._kargs = None
        else:
            assert eng._kargs is not None
        eng.start_control(0.0)
        outd = np.zeros((16, plan.n_out), np.float32)
        rec = []
        for _ in range(20):
            eng.callback(ind, outd, 16, None, 0)
            rec.append(outd.copy())
        outs.append((np.array(rec), ctl.weights))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])
    assert np.abs(outs[0][1]).max() > 0


def test_ring_reader_returns_the_blocks_in_order_across_the_wrap():
    from bpc_rt.engine import RingReader
    rng = np.random.default_rng(3)
    S, C, B = 8, 5, 4
    rec = np.zeros((S, C, B), np.float32)
    done = [0]
    r = RingReader(rec, lambda: done[0])
    written = []
    for n in (3, 6, 0, 7, 11):                  # 11 > 8 slots: 3 blocks lost
        for _ in range(n):
            blk = rng.standard_normal((C, B)).astype(np.float32)
            rec[done[0] % S] = blk
            written.append(blk)
            done[0] += 1
        first, got = r.read()
        kept = written[first:]
        assert got.dtype == np.float64 and got.shape == (C, len(kept) * B)
        want = np.concatenate(kept, axis=1) if kept else np.zeros((C, 0))
        assert np.array_equal(got, want)
        assert first == done[0] - len(kept)
    assert r.lost == 3
