"""The FXLMS kernel against the slow per-sample references (tests/reference.py).

Behaviour only: equality with the equations on odd shapes and groupings,
block-size invariance, exact leakage, the normalised and block variants, and
that the per-block path allocates nothing. No timing here.
"""

import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference import fxlms_block_reference, fxlms_reference

from bpc_rt.controller import FxlmsController, make_controller

SETTINGS = dict(deadline=None, max_examples=25,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def rel(a, b):
    """max |a - b| / max |b| (0 when both vanish)."""
    scale = np.max(np.abs(b))
    return 0.0 if scale == 0 else float(np.max(np.abs(np.asarray(a) - b)) / scale)


@st.composite
def problems(draw, max_blocks=4, max_block=9):
    """A random problem: sizes, a valid grouping, block sizes, data seed."""
    M = draw(st.integers(1, 5))
    J = draw(st.integers(1, 4))
    K = draw(st.integers(1, 2))
    n_path = draw(st.integers(1, 12))
    L = draw(st.integers(1, 20))
    blocks = draw(st.lists(st.integers(1, max_block), min_size=1, max_size=max_blocks))
    n_groups = draw(st.integers(1, min(M, J)))
    if n_groups == 1 and draw(st.booleans()):
        groups = None
    else:
        src_of = draw(st.permutations(list(range(J))))
        cuts = sorted(draw(st.sets(st.integers(1, J - 1), min_size=n_groups - 1,
                                   max_size=n_groups - 1))) if n_groups > 1 else []
        srcs = np.split(np.array(src_of), cuts)
        mic_perm = draw(st.permutations(list(range(M))))
        # every group gets one mic, the rest go to a random group or to none
        mics = [[mic_perm[g]] for g in range(n_groups)]
        for m in mic_perm[n_groups:]:
            g = draw(st.integers(-1, n_groups - 1))
            if g >= 0:
                mics[g].append(m)
        groups = [(mg, [int(j) for j in sg]) for mg, sg in zip(mics, srcs, strict=True)]
    step = draw(st.floats(1e-3, 0.1))
    leak = draw(st.floats(0.0, 1.0))
    seed = draw(st.integers(0, 2 ** 31))
    return dict(M=M, J=J, K=K, I=n_path, L=L, blocks=blocks, groups=groups, step=step,
                leak=leak, seed=seed)


def data(p):
    rng = np.random.default_rng(p["seed"])
    N = sum(p["blocks"])
    g = rng.standard_normal((p["M"], p["J"], p["I"])) * 0.5
    x = rng.standard_normal((p["K"], N))
    e = rng.standard_normal((p["M"], N))
    return g, x, e


def run(ctl, x, e, blocks):
    """Feed the signal block by block; returns y (J, N)."""
    out, n0 = [], 0
    for B in blocks:
        xb = np.ascontiguousarray(x[:, n0:n0 + B], dtype=ctl.dtype)
        eb = np.ascontiguousarray(e[:, n0:n0 + B], dtype=ctl.dtype)
        y = np.empty((ctl.n_sources, B), ctl.dtype)
        ctl.process(xb, eb, out=y)
        out.append(y)
        n0 += B
    return np.concatenate(out, axis=1)


def make(p, g, **kw):
    kw.setdefault("max_block", max(p["blocks"]))
    return make_controller(g, n_taps=p["L"], step=p["step"], leakage=p["leak"],
                           groups=p["groups"], n_refs=p["K"], **kw)


@given(problems())
@settings(**SETTINGS)
def test_sample_kernel_equals_reference(p):
    g, x, e = data(p)
    ctl = make(p, g)
    y = run(ctl, x, e, p["blocks"])
    yr, wr = fxlms_reference(g, x, e, p["L"], p["step"], p["leak"], p["groups"])
    assert rel(y, yr) < 1e-10
    assert rel(ctl.weights, wr) < 1e-10


@given(problems(), st.data())
@settings(**SETTINGS)
def test_block_sizes_change_nothing(p, draw):
    g, x, e = data(p)
    N = x.shape[1]
    other = []
    while sum(other) < N:
        other.append(min(draw.draw(st.integers(1, 9)), N - sum(other)))
    a = make(p, g, max_block=9)
    b = make(p, g, max_block=9)
    ya = run(a, x, e, p["blocks"])
    yb = run(b, x, e, other)
    assert rel(ya, yb) < 1e-12
    assert rel(a.weights, b.weights) < 1e-12


@given(problems())
@settings(**SETTINGS)
def test_normalised_kernel_equals_reference(p):
    g, x, e = data(p)
    ctl = make(p, g, normalized=True, eps=1e-3)
    y = run(ctl, x, e, p["blocks"])
    yr, wr = fxlms_reference(g, x, e, p["L"], p["step"], p["leak"], p["groups"],
                             normalized=True, eps=1e-3)
    assert rel(y, yr) < 1e-10
    assert rel(ctl.weights, wr) < 1e-10


@given(problems(), st.booleans())
@settings(**SETTINGS)
def test_block_variant_equals_its_reference(p, normalized):
    g, x, e = data(p)
    ctl = make(p, g, variant="block", normalized=normalized, eps=1e-3)
    y = run(ctl, x, e, p["blocks"])
    yr, wr = fxlms_block_reference(g, x, e, p["L"], p["step"], p["leak"], p["blocks"],
                                   p["groups"], normalized=normalized, eps=1e-3)
    assert rel(y, yr) < 1e-10
    assert rel(ctl.weights, wr) < 1e-10


@given(problems(), st.sampled_from(["sample", "block"]), st.booleans())
@settings(**dict(SETTINGS, max_examples=15))
def test_parallel_equals_serial(p, variant, normalized):
    g, x, e = data(p)
    a = make(p, g, variant=variant, normalized=normalized)
    b = make(p, g, variant=variant, normalized=normalized, parallel=True, n_threads=2)
    assert rel(run(b, x, e, p["blocks"]), run(a, x, e, p["blocks"])) < 1e-13
    assert rel(b.weights, a.weights) < 1e-13


@given(problems(), st.sampled_from(["sample", "block"]))
@settings(**dict(SETTINGS, max_examples=15))
def test_float32_tracks_float64(p, variant):
    g, x, e = data(p)
    a = make(p, g, variant=variant)
    b = make(p, g, variant=variant, dtype="float32")
    assert b.weights.dtype == np.float32
    assert rel(run(b, x, e, p["blocks"]), run(a, x, e, p["blocks"])) < 1e-4
    assert rel(b.weights, a.weights) < 1e-4


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("blocks", [[1] * 7, [7, 3, 16, 5], [31]])
def test_leakage_with_zero_error_is_exactly_geometric(dtype, blocks):
    rng = np.random.default_rng(3)
    M, J, K, L = 4, 3, 2, 13
    step, leak = 0.01, 2.5
    ctl = FxlmsController(rng.standard_normal((M, J, 7)), n_taps=L, step=step, leakage=leak,
                          groups=[([0, 2], [1]), ([1, 3], [0, 2])], n_refs=K, dtype=dtype,
                          max_block=max(blocks))
    w0 = rng.standard_normal((J, K, L)).astype(dtype)
    ctl.set_weights(w0)
    dt = np.dtype(dtype).type
    lam = dt(1) - dt(step) * dt(leak)
    expect = w0.copy()
    for B in blocks:
        x = rng.standard_normal((K, B)).astype(dtype)
        ctl.process(x, np.zeros((M, B), dtype))
        for _ in range(B):                      # one rounding per sample, as specified
            expect = (expect * lam).astype(dtype)
    np.testing.assert_array_equal(ctl.weights, expect)
    n = sum(blocks)
    np.testing.assert_allclose(ctl.weights, w0 * (1 - step * leak) ** n,
                               rtol=1e-12 if dtype == "float64" else 1e-5)


def test_block_variant_is_a_different_algorithm():
    """Same data, same step: the block variant differs from the sample one."""
    rng = np.random.default_rng(5)
    g = rng.standard_normal((3, 2, 6))
    x, e = rng.standard_normal((1, 64)), rng.standard_normal((3, 64))
    kw = dict(n_taps=8, step=0.05, leakage=0.1, max_block=16)
    a = FxlmsController(g, **kw)
    b = make_controller(g, variant="block", **kw)
    ya, yb = run(a, x, e, [16] * 4), run(b, x, e, [16] * 4)
    assert not yb[:, :16].any()          # weights frozen at zero over the first block
    assert ya[:, 1:16].any()             # ... while the sample variant adapts at once
    assert rel(yb, ya) > 1e-3


def test_ignored_mic_has_no_effect():
    rng = np.random.default_rng(9)
    g = rng.standard_normal((4, 2, 5))
    x, e = rng.standard_normal((1, 40)), rng.standard_normal((4, 40))
    groups = [([0, 2], [0, 1])]
    a = FxlmsController(g, n_taps=6, step=0.05, leakage=0.0, groups=groups, max_block=8)
    ya = run(a, x, e, [8] * 5)
    e2 = e.copy()
    e2[[1, 3]] = 1e6
    b = FxlmsController(g, n_taps=6, step=0.05, leakage=0.0, groups=groups, max_block=8)
    np.testing.assert_array_equal(run(b, x, e2, [8] * 5), ya)


def test_zero_reference_gives_zero_output_and_no_adaptation():
    ctl = FxlmsController(np.ones((2, 2, 3)), n_taps=4, step=0.1, leakage=0.0, max_block=8)
    y = ctl.process(np.zeros((1, 8)), np.ones((2, 8)))
    assert not y.any() and not ctl.weights.any()


_ALLOC_SCRIPT = textwrap.dedent("""
    import json, os
    assert os.environ["NUMBA_NRT_STATS"] == "1"
    import numpy as np
    from bpc_rt.controller import make_controller
    from numba.core.runtime import rtsys
    rng = np.random.default_rng(0)
    out = []
    for dtype in ("float64", "float32"):
        for parallel in (False, True):
            for variant in ("sample", "block"):
                for normalized in (False, True):
                    ctl = make_controller(rng.standard_normal((5, 4, 9)), n_taps=11, step=1e-3,
                                          leakage=1e-2, groups=[([0, 1], [0, 3]), ([3, 4], [1, 2])],
                                          dtype=dtype, parallel=parallel, variant=variant,
                                          normalized=normalized, max_block=16, n_threads=2)
                    x = rng.standard_normal((1, 16)).astype(dtype)
                    e = rng.standard_normal((5, 16)).astype(dtype)
                    y = np.empty((4, 16), dtype)
                    ctl.process(x, e, out=y)                 # compile / load
                    s0 = rtsys.get_allocation_stats()
                    ctl.process(x, e, out=y)
                    s1 = rtsys.get_allocation_stats()
                    for _ in range(1000):
                        ctl.process(x, e, out=y)
                    s2 = rtsys.get_allocation_stats()
                    out.append(dict(case=[dtype, parallel, variant, normalized],
                                    one=s1.alloc - s0.alloc, many=s2.alloc - s1.alloc,
                                    mi_one=s1.mi_alloc - s0.mi_alloc,
                                    mi_many=s2.mi_alloc - s1.mi_alloc))
    print(json.dumps(out))
""")


def test_per_block_path_allocates_nothing(run_counting_allocations):
    rows = run_counting_allocations(_ALLOC_SCRIPT)
    assert len(rows) == 16
    for r in rows:
        assert r["many"] <= r["one"], r
        assert r["mi_many"] <= r["mi_one"], r


@pytest.mark.parametrize("variant", ["sample", "block"])
@pytest.mark.parametrize("parallel", [False, True])
def test_larger_odd_problem_equals_reference(variant, parallel):
    """Sizes past the vector widths and tiles: 9 mics, 7 sources, K=3, I=37, L=45."""
    rng = np.random.default_rng(11)
    M, J, K, n_path, L = 9, 7, 3, 37, 45
    blocks = [33, 1, 40, 17, 8]
    groups = [([8, 0, 3, 5], [6, 0, 2]), ([1, 7], [1, 3, 4, 5])]     # mics 2, 4, 6 unused
    g = rng.standard_normal((M, J, n_path)) * 0.3
    N = sum(blocks)
    x, e = rng.standard_normal((K, N)), rng.standard_normal((M, N))
    c = make_controller(g, n_taps=L, step=0.003, leakage=0.3, groups=groups, n_refs=K,
                        variant=variant, parallel=parallel, n_threads=2, max_block=40)
    y = run(c, x, e, blocks)
    if variant == "sample":
        yr, wr = fxlms_reference(g, x, e, L, 0.003, 0.3, groups)
    else:
        yr, wr = fxlms_block_reference(g, x, e, L, 0.003, 0.3, blocks, groups)
    assert rel(y, yr) < 1e-10
    assert rel(c.weights, wr) < 1e-10


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_more_pairs_than_one_product_tile(dtype):
    """A task of 24 x 24 = 576 pairs spans two column tiles of the filtered reference."""
    rng = np.random.default_rng(12)
    M = J = 24
    g = rng.standard_normal((M, J, 9)) * 0.3
    x, e = rng.standard_normal((1, 21)), rng.standard_normal((M, 21))
    c = FxlmsController(g, n_taps=5, step=0.01, leakage=0.2, dtype=dtype, max_block=8)
    y = run(c, x, e, [8, 8, 5])
    yr, wr = fxlms_reference(g, x, e, 5, 0.01, 0.2)
    tol = 1e-10 if dtype == "float64" else 1e-4
    assert rel(y, yr) < tol
    assert rel(c.weights, wr) < tol


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("parallel", [False, True])
def test_history_ring_wraps_and_moves_exactly(parallel, dtype):
    """The sample variant's history ring over many blocks: it wraps and moves back by
    whole chunks, with its origin on a chunk or off it (after odd blocks), the same bits
    whatever the blocks; 20 mics in one group (a 16-row and an 8-row pass), 3 in another
    (one 8-row pass), K = 2; in float64 (chunks of 8) and float32 (of 16)."""
    rng = np.random.default_rng(13)
    M, J, K, n_path, L = 23, 4, 2, 9, 21
    blocks = [16] * 12 + [5, 16, 16, 3] + [8] * 9 + [1, 16, 16, 16, 16, 16, 2]
    groups = [(list(range(20)), [0, 1, 2]), ([20, 21, 22], [3])]
    g = rng.standard_normal((M, J, n_path)) * 0.3
    N = sum(blocks)
    x, e = rng.standard_normal((K, N)), rng.standard_normal((M, N)) * 0.2
    c = FxlmsController(g, n_taps=L, step=0.002, leakage=0.3, groups=groups, n_refs=K,
                        parallel=parallel, n_threads=2, max_block=16, dtype=dtype)
    y = run(c, x, e, blocks)
    yr, wr = fxlms_reference(g, x, e, L, 0.002, 0.3, groups)
    tol = 1e-10 if dtype == "float64" else 1e-4
    assert rel(y, yr) < tol
    assert rel(c.weights, wr) < tol
    # the same signal in blocks of 16 only: the same numbers to the last bit
    d = FxlmsController(g, n_taps=L, step=0.002, leakage=0.3, groups=groups, n_refs=K,
                        parallel=parallel, n_threads=2, max_block=16, dtype=dtype)
    n16 = N - N % 16
    a = run(d, x[:, :n16], e[:, :n16], [16] * (n16 // 16))
    b = FxlmsController(g, n_taps=L, step=0.002, leakage=0.3, groups=groups, n_refs=K,
                        max_block=64, dtype=dtype)
    np.testing.assert_array_equal(run(b, x[:, :n16], e[:, :n16], [32, 16, 64, 16] * 2 +
                                      [16] * ((n16 - 256) // 16)), a)
    # and the odd blocks' run, whose ring stood off its chunks: the same bits too
    np.testing.assert_array_equal(y[:, :n16], a)
    # the ring's origin goes on past a block of 5 (not back to the row's start, entry by
    # entry, after every block that is not a multiple of the lanes)
    from bpc_rt.kernels.fxlms import I_ORG
    c.reset()
    run(c, x[:, :10], e[:, :10], [5, 5])
    assert c._ipar[I_ORG] == 10


def test_gradient_tile_fits_the_target_registers():
    """3 chunks a pass on AVX-512 (32 x 512 bit), 1 on AVX2 (16 x 256) and below."""
    from bpc_rt.kernels._llvm import tile_columns

    assert tile_columns("+sse2,+avx,+avx2,+fma,+avx512f,+avx512bw") == 3
    assert tile_columns("+sse2,+avx,+avx2,+fma,-avx512f") == 1
    assert tile_columns("+sse2,-avx") == 1
    assert tile_columns("") == 1
