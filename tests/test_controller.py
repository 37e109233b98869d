"""FxlmsController's public face: checks and their messages, state handling, warm-up."""

import os
import time

import numpy as np
import pytest

from bpc_rt.controller import BlockError, FxlmsController, warm_up, working_set_bytes
from bpc_rt.errors import BpcError, ConfigError, PathModelError

G = np.random.default_rng(0).standard_normal((4, 3, 5))


def ctl(**kw):
    args = dict(n_taps=6, step=0.01, leakage=0.1, max_block=16)
    args.update(kw)
    return FxlmsController(kw.pop("g", G), **{k: v for k, v in args.items() if k != "g"})


@pytest.mark.parametrize("g,msg", [
    (np.zeros((4, 3)), r"g_hat: expected shape \(M, J, I\), got 2 dimension"),
    (np.zeros((4, 0, 5)), r"g_hat: empty dimension"),
    ("abc", r"g_hat: not a numeric array"),
    (np.where(np.arange(60).reshape(4, 3, 5) == 37, np.nan, 1.0),
     r"g_hat: non-finite value nan at \[m=2, j=1, i=2\]"),
    (np.full((2, 2, 2), np.inf), r"g_hat: non-finite value inf at \[m=0, j=0, i=0\]"),
    (np.ones((2, 2, 2), complex), r"g_hat: complex values"),
])
def test_bad_model(g, msg):
    with pytest.raises(PathModelError, match=msg):
        FxlmsController(g, n_taps=4, step=0.1, leakage=0.0)


@pytest.mark.parametrize("kw,msg", [
    (dict(n_taps=0), r"n_taps: must be >= 1, got 0"),
    (dict(n_taps=2.5), r"n_taps: expected an integer, got 2.5"),
    (dict(n_taps=True), r"n_taps: expected an integer"),
    (dict(step=-1.0), r"step: must be finite and >= 0"),
    (dict(step="fast"), r"step: expected a number, got 'fast'"),
    (dict(leakage=np.nan), r"leakage: must be finite and >= 0"),
    (dict(eps=0.0), r"eps: must be finite and > 0"),
    (dict(n_refs=0), r"n_refs: must be >= 1"),
    (dict(max_block=0), r"max_block: must be >= 1"),
    (dict(dtype="float16"), r"dtype: expected 'float64', 'float32' or 'auto', got 'float16'"),
    (dict(dtype=np.int32), r"dtype: expected 'float64', 'float32' or 'auto'"),
    (dict(dtype=[1]), r"dtype: expected 'float64', 'float32' or 'auto', got \[1\]"),
    (dict(variant="fast"), r"variant: expected 'sample' or 'block', got 'fast'"),
    (dict(parallel=True, n_threads=0), r"n_threads: must be >= 1"),
])
def test_bad_parameters(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        ctl(**kw)


@pytest.mark.parametrize("groups,msg", [
    ([], r"groups: empty list"),
    (5, r"groups: expected a list of \(mic indices, source indices\)"),
    ([([0], [0], [1])], r"groups\[0\]: expected a pair"),
    ([([0, 1], [0, 1]), ([1, 2], [2])], r"groups overlap: mic 1 is in groups\[0\] and groups\[1\]"),
    ([([0], [0, 1]), ([1], [1, 2])], r"groups overlap: source 1 is in groups\[0\] and groups\[1\]"),
    ([([0], [0, 1])], r"groups: source 2 is in no group \(1 source\(s\) unassigned\)"),
    ([([0, 4], [0, 1, 2])], r"groups\[0\] mics: index 4 out of range 0..3"),
    ([([0], [0, 1, 3])], r"groups\[0\] sources: index 3 out of range 0..2"),
    ([([0, 0], [0, 1, 2])], r"groups\[0\] mics: index 0 listed twice"),
    ([([0], [0, 1.5, 2])], r"groups\[0\] sources: indices must be integers"),
    ([([], [0, 1, 2])], r"groups\[0\]: has no mics"),
    ([([0], [0, 1, 2]), ([1], [])], r"groups\[1\]: has no sources"),
])
def test_bad_groups(groups, msg):
    with pytest.raises(ConfigError, match=msg):
        ctl(groups=groups)


def test_groups_accept_ranges_and_numpy_and_leave_mics_unused():
    c = ctl(groups=[(range(2), np.array([0, 2])), ([3], [1])])
    assert c.groups == [([0, 1], [0, 2]), ([3], [1])]


@pytest.mark.parametrize("x,e,msg", [
    (np.zeros((1, 8), np.float32), np.zeros((4, 8)), r"x: dtype float32 does not match the "
                                                     r"controller's float64"),
    (np.zeros((2, 8)), np.zeros((4, 8)), r"x: expected shape \(1, B\), got \(2, 8\)"),
    (np.zeros(8), np.zeros((4, 8)), r"x: expected shape \(1, B\), got \(8,\)"),
    ([[0.0] * 8], np.zeros((4, 8)), r"x: expected a numpy array, got list"),
    (np.zeros((1, 17)), np.zeros((4, 17)), r"x: block length 17 not in 1..max_block=16"),
    (np.zeros((1, 0)), np.zeros((4, 0)), r"x: block length 0 not in 1..max_block=16"),
    (np.zeros((1, 8)), np.zeros((3, 8)), r"e: expected shape \(4, B\), got \(3, 8\)"),
    (np.zeros((1, 8)), np.zeros((4, 9)), r"e: block length 9 differs from x's 8"),
    (np.zeros((1, 8)), np.zeros((4, 8), np.int64), r"e: dtype int64 does not match"),
])
def test_bad_blocks(x, e, msg):
    with pytest.raises(BlockError, match=msg) as info:
        ctl().process(x, e)
    assert isinstance(info.value, BpcError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize("out,msg", [
    (np.zeros((3, 8), np.float32), r"out: expected a float64 ndarray, got float32"),
    (np.zeros((3, 7)), r"out: expected shape \(J, B\) = \(3, 8\), got \(3, 7\)"),
    (np.zeros((3, 8)).view(), None),
])
def test_bad_out(out, msg):
    c = ctl()
    if msg is None:
        out.flags.writeable = False
        msg = r"out: array is read-only"
    with pytest.raises(BlockError, match=msg):
        c.process(np.zeros((1, 8)), np.zeros((4, 8)), out=out)


def test_out_is_written_in_place_and_returned():
    rng = np.random.default_rng(1)
    a, b = ctl(), ctl()
    x, e = rng.standard_normal((1, 8)), rng.standard_normal((4, 8))
    y = np.full((3, 8), np.nan)
    assert a.process(x, e, out=y) is y
    np.testing.assert_array_equal(y, b.process(x, e))


def test_non_contiguous_inputs_and_outputs_are_staged():
    rng = np.random.default_rng(2)
    a, b = ctl(), ctl()
    for _ in range(3):
        x = rng.standard_normal((8, 1)).T                 # F-ordered view
        e = rng.standard_normal((4, 16))[:, ::2]          # strided
        e_ro = e.copy()
        e_ro.flags.writeable = False                      # read-only input is fine
        y = np.zeros((8, 3)).T                            # non-contiguous output
        a.process(x, e, out=y)
        np.testing.assert_array_equal(y, b.process(np.ascontiguousarray(x), e_ro))


def test_weights_roundtrip_reset_and_checks():
    c = ctl(n_refs=2)
    w = np.random.default_rng(3).standard_normal((3, 2, 6))
    c.set_weights(w)
    np.testing.assert_array_equal(c.weights, w)
    got = c.weights
    got[:] = 0                                            # a copy
    np.testing.assert_array_equal(c.weights, w)
    c.process(np.ones((2, 4)), np.ones((4, 4)))
    assert not np.allclose(c.weights, w)
    c.reset()
    assert not c.weights.any()
    assert not c.process(np.ones((2, 4)), np.zeros((4, 4))).any()
    with pytest.raises(ConfigError, match=r"set_weights: expected shape \(J, K, L\) = "
                                          r"\(3, 2, 6\), got \(3, 6\)"):
        c.set_weights(np.zeros((3, 6)))
    with pytest.raises(ConfigError, match=r"set_weights: weights contain NaN or infinity"):
        c.set_weights(np.full((3, 2, 6), np.inf))


def test_checkpoint_resume_continues_identically():
    rng = np.random.default_rng(4)
    x, e = rng.standard_normal((1, 48)), rng.standard_normal((4, 48))
    a = ctl(leakage=0.0)
    a.process(x[:, :16], e[:, :16])
    b = ctl(leakage=0.0)
    b.set_weights(a.weights)
    # the histories differ (b starts from zero), so feed both the same fresh
    # signal after a zero reference long enough to flush them
    z = np.zeros((1, 16))
    for c in (a, b):
        c.process(z, np.zeros((4, 16)))
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.process(x[:, 16:32], e[:, 16:32]),
                                  b.process(x[:, 16:32], e[:, 16:32]))


def test_state_bytes_reported_and_float32_halves_it():
    a = ctl()
    b = ctl(dtype="float32")
    assert a.state_bytes == sum(a.memory.values()) > 0
    assert set(a.memory) == {"state", "model", "scratch"}
    assert b.state_bytes < a.state_bytes
    assert working_set_bytes(4, 3, 5, 6, max_block=16) == a.state_bytes


def test_dtype_auto_picks_float32_only_when_float64_spills_l2(monkeypatch):
    import bpc_rt.controller.time_domain as mod

    monkeypatch.setattr(mod, "_l2_bytes", lambda: 2 << 20)
    small = ctl(dtype="auto")
    assert small.dtype == np.float64
    g = np.zeros((30, 30, 256))
    big = FxlmsController(g, n_taps=256, step=1e-3, leakage=0.0, dtype="auto", max_block=256)
    assert big.dtype == np.float32


def test_dtype_attribute_compares_to_numpy_types():
    assert ctl().dtype == np.float64
    assert ctl(dtype=np.float32).dtype == np.float32


def test_parallel_partition_balances_and_keeps_groups_whole_when_normalised():
    g = np.zeros((30, 30, 9))
    two = [(range(16), range(16)), (range(16, 30), range(16, 30))]
    split = FxlmsController(g, n_taps=9, step=0.1, leakage=0.0, groups=two, parallel=True,
                            n_threads=2)
    assert len(split.tasks) == 2
    n_src = [sum(len(s) for _, s in th) for th in split.tasks]
    assert sorted(n_src) == [15, 15]                       # 16x16 and 14x14 halves
    whole = FxlmsController(g, n_taps=9, step=0.1, leakage=0.0, groups=two, parallel=True,
                            n_threads=2, normalized=True)
    assert sorted([len(s) for _, s in th] for th in whole.tasks) == [[14], [16]]
    one = FxlmsController(g, n_taps=9, step=0.1, leakage=0.0, parallel=True, n_threads=2)
    assert [[s[0] for _, s in th] for th in one.tasks] == [[0], [15]]


def test_warm_up_function_and_method():
    assert warm_up(dtypes=("float64",), variants=("sample",), parallel=(False,),
                   normalized=(False,)) == 1
    # fd-block too (its controller takes no thread arguments); parallel is skipped for it
    assert warm_up(dtypes=("float32",), variants=("fd-block",), parallel=(False, True)) == 2
    c = ctl(dtype="float32", variant="block")
    w = np.random.default_rng(5).standard_normal((3, 1, 6)).astype(np.float32)
    c.set_weights(w)
    c.warm_up()
    np.testing.assert_array_equal(c.weights, w)            # no effect on the state


def test_parallel_worker_sleeps_and_wakes_with_same_results():
    """After an idle spell the workers sleep; the next block wakes them (slow path)."""
    import time

    rng = np.random.default_rng(6)
    g = rng.standard_normal((6, 4, 5))
    kw = dict(n_taps=7, step=0.02, leakage=0.1, max_block=8,
              groups=[([0, 1, 2], [0, 1]), ([3, 4, 5], [2, 3])])
    a = FxlmsController(g, **kw)
    with FxlmsController(g, parallel=True, n_threads=2, spin_s=1e-4, **kw) as b:
        assert b.n_threads == 2
        for i in range(4):
            x, e = rng.standard_normal((1, 8)), rng.standard_normal((6, 8))
            if i % 2:
                time.sleep(0.02)                      # longer than spin_s: worker sleeps
            np.testing.assert_allclose(b.process(x, e), a.process(x, e), rtol=1e-13, atol=0)
        np.testing.assert_allclose(b.weights, a.weights, rtol=1e-13, atol=0)


def test_close_stops_the_worker_threads():
    import threading

    before = threading.active_count()
    c = FxlmsController(np.ones((4, 4, 3)), n_taps=3, step=1e-3, leakage=0.0, parallel=True,
                        n_threads=2, max_block=8)
    assert threading.active_count() == before + 1
    c.process(np.ones((1, 8)), np.ones((4, 8)))
    c.close()
    c.close()                                          # idempotent
    assert threading.active_count() == before
    serial = FxlmsController(np.ones((4, 4, 3)), n_taps=3, step=1e-3, leakage=0.0)
    serial.close()                                     # a no-op without threads


def test_nothing_compiles_after_warm_up():
    """Every path of process() (serial, parallel, parallel after an idle spell) is warm."""
    import time

    import bpc_rt.kernels.fxlms as kf
    import bpc_rt.kernels.pool as kp

    kernels = {"fxlms_block": kf.fxlms_block, "par_block": kp.par_block,
               "par_wait": kp.par_wait, "par_end": kp.par_end, "worker_loop": kp.worker_loop}
    warm_up()
    before = {n: len(k.signatures) for n, k in kernels.items()}
    rng = np.random.default_rng(7)
    for dtype in ("float64", "float32"):
        for parallel in (False, True):
            with FxlmsController(rng.standard_normal((5, 4, 7)), n_taps=9, step=1e-3,
                                 leakage=0.0, groups=[([0, 1], [0, 1]), ([2, 3], [2, 3])],
                                 dtype=dtype, parallel=parallel, n_threads=2, max_block=16,
                                 spin_s=1e-4) as c:
                for _ in range(2):
                    time.sleep(0.005)
                    c.process(rng.standard_normal((1, 16)).astype(dtype),
                              rng.standard_normal((5, 16)).astype(dtype),
                              out=np.empty((4, 16), dtype))
    assert {n: len(k.signatures) for n, k in kernels.items()} == before


def _thread_cpu_s(th):
    with open(f"/proc/self/task/{th.native_id}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="needs Linux /proc")
def test_parallel_workers_nap_between_paced_blocks_and_sleep_when_idle():
    rng = np.random.default_rng(5)
    g = rng.normal(size=(4, 4, 8)) * 0.1
    two = [([0, 1], [0, 1]), ([2, 3], [2, 3])]
    kw = dict(n_taps=8, step=1e-2, leakage=0.0, groups=two, max_block=16)
    ser = FxlmsController(g, **kw)
    par = FxlmsController(g, parallel=True, n_threads=2, **kw)
    assert par.n_threads == 2
    x = rng.normal(size=(60, 1, 16))
    e = rng.normal(size=(60, 4, 16))
    ys, yp = np.empty((4, 16)), np.empty((4, 16))
    worker = par._pool.threads[0]
    ser.warm_up()                 # compiles (a cold cache) before the pacing, not in it:
    par.warm_up()                 # blocks late by a compile come back to back, unpaced
    period = 0.01
    t_next = time.perf_counter()
    for i in range(60):
        if i == 10:
            c0, w0 = _thread_cpu_s(worker), time.perf_counter()
        t_next += period
        time.sleep(max(0.0, t_next - time.perf_counter()))
        par.process(x[i], e[i], out=yp)
        ser.process(x[i], e[i], out=ys)
        np.testing.assert_allclose(yp, ys, rtol=1e-12, atol=1e-14)
    share = (_thread_cpu_s(worker) - c0) / (time.perf_counter() - w0)
    assert par._pool.naps[0] > 30             # it napped between blocks ...
    assert share < 0.6                        # ... instead of spinning the whole period
    c0 = _thread_cpu_s(worker)
    time.sleep(0.4)                           # no blocks: it spins at most spin_s, then sleeps
    assert _thread_cpu_s(worker) - c0 <= 0.05
    assert par._pool.sleeps[0] >= 1
    par.process(x[0], e[0], out=yp)           # and wakes for the next block
    ser.process(x[0], e[0], out=ys)
    np.testing.assert_allclose(yp, ys, rtol=1e-12, atol=1e-14)
    par.close()


def test_parallel_runs_on_one_thread_when_a_block_is_not_worth_it():
    g = np.full((4, 4, 8), 0.1)
    small = FxlmsController(g, n_taps=8, step=1e-3, leakage=0.0, parallel=True, max_block=16)
    assert small.work_per_block < small.min_parallel_macs and small.n_threads == 1
    assert small.serial_kernel_args is not None
    big = FxlmsController(g, n_taps=8, step=1e-3, leakage=0.0, parallel=True, max_block=16,
                          min_parallel_macs=0.0)
    assert big.n_threads == 1 or len(os.sched_getaffinity(0)) > 1
    assert big.n_threads > 1 or len(os.sched_getaffinity(0)) == 1
    big.close()
