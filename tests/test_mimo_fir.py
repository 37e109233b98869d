"""MimoFir: exact streaming MIMO FIR, bit-for-bit the same for any block split, zero
pairs skipped, nothing allocated per block; BlockFir (the JACK plant's) exact too."""


import numpy as np
import pytest
from scipy.signal import lfilter

from bpc_rt.audio.block_fir import BlockFir
from bpc_rt.audio.mimo_fir import MimoFir


def reference(h, x):
    """out[o] = sum_i lfilter(h[o, i], 1, x[i])."""
    n_out, n_in, _ = h.shape
    y = np.zeros((n_out, x.shape[1]))
    for o in range(n_out):
        for i in range(n_in):
            y[o] += lfilter(h[o, i], [1.0], x[i])
    return y


def random_splits(rng, total, max_block, low=1):
    sizes = []
    while sum(sizes) < total:
        sizes.append(int(rng.integers(low, max_block + 1)))
    sizes[-1] -= sum(sizes) - total
    return [s for s in sizes if s > 0]


def run_blocks(fir, x, sizes, out_dtype=np.float64):
    y = np.zeros((fir.n_out, x.shape[1]), out_dtype)
    pos = 0
    for nb in sizes:
        fir.process(x[:, pos:pos + nb], y[:, pos:pos + nb])
        pos += nb
    assert pos == x.shape[1]
    return y


def relerr(y, yref):
    return np.abs(y - yref).max() / max(np.abs(yref).max(), 1e-300)


@pytest.mark.parametrize("seed", range(6))
def test_matches_lfilter_random_shapes_and_splits(seed):
    rng = np.random.default_rng(seed)
    n_out = int(rng.integers(1, 7))
    n_in = int(rng.integers(1, 6))
    n_taps = int(rng.integers(1, 70))
    max_block = int(rng.integers(1, 40))
    h = rng.standard_normal((n_out, n_in, n_taps))
    x = rng.standard_normal((n_in, int(rng.integers(50, 400))))
    partition = [None, 2, 4, 8][seed % 4]
    fir = MimoFir(h, max_block, partition=partition, parts=[1, 3][seed % 2])
    y = run_blocks(fir, x, random_splits(rng, x.shape[1], max_block))
    assert relerr(y, reference(h, x)) < 1e-12
    blk = BlockFir(h, max_block)
    assert relerr(run_blocks(blk, x, random_splits(rng, x.shape[1], max_block)),
                  reference(h, x)) < 1e-10


@pytest.mark.parametrize("n_taps, partition, parts, dtype", [
    (300, None, 1, "float64"), (1024, None, 1, "float64"), (77, 4, 3, "float64"),
    (16, None, 1, "float64"), (5, 8, 1, "float64"), (300, None, 1, "float32"),
    (1024, None, 1, "float32"), (77, 4, 3, "float32")])
def test_bit_for_bit_for_any_block_sizes(n_taps, partition, parts, dtype):
    """np.array_equal, not close: random sizes (0 and 1 included), other max_block; in
    float32 arithmetic too (the loopback card's), within its rounding of direct convolution."""
    rng = np.random.default_rng(n_taps)
    h = rng.standard_normal((4, 3, n_taps)) * np.exp(-np.arange(n_taps) / (n_taps / 4))
    h[1, 2] = 0.0                                            # a zero path
    x = rng.standard_normal((3, 3000))
    kw = dict(partition=partition, parts=parts, dtype=dtype)
    y_one = run_blocks(MimoFir(h, 3000, **kw), x, [3000])
    for max_block, low in ((1, 1), (7, 0), (64, 1), (256, 0), (1000, 1)):
        sizes = random_splits(rng, 3000, max_block, low)
        y = run_blocks(MimoFir(h, max_block, **kw), x, sizes)
        assert np.array_equal(y, y_one), (max_block, np.abs(y - y_one).max())
    err = relerr(y_one, reference(h, x))
    assert err < (1e-12 if dtype == "float64" else 2e-6), err
    if dtype == "float32":      # but not exact in float64: the arithmetic is float32's
        assert err > 1e-9, err


def test_block_split_changes_nothing():
    rng = np.random.default_rng(10)
    h = rng.standard_normal((5, 4, 33))
    x = rng.standard_normal((4, 640))
    y_one = run_blocks(MimoFir(h, 640), x, [640])
    y_32 = run_blocks(MimoFir(h, 32), x, [32] * 20)
    y_rand = run_blocks(MimoFir(h, 32), x, random_splits(rng, 640, 32))
    y_ones = run_blocks(MimoFir(h, 1), x, [1] * 640)
    for y in (y_32, y_rand, y_ones):
        assert np.array_equal(y, y_one)


def test_project_sizes_sparse_plant():
    """34 x 31 x 256 at B=32, with the project's sparsity pattern."""
    rng = np.random.default_rng(3)
    n_out, n_in, n_taps = 34, 31, 256
    h = np.zeros((n_out, n_in, n_taps))
    h[:32, :30] = rng.standard_normal((32, 30, n_taps)) * np.exp(-np.arange(n_taps) / 40.0)
    h[:30, 30] = rng.standard_normal((30, n_taps)) * 0.1   # primary reaches mics only
    h[32, 30, 5] = 1.0                                     # reference loopbacks:
    h[33, 30, 9] = -0.5                                    # one delayed impulse each
    fir = MimoFir(h, 32)
    assert fir.n_pairs == 32 * 30 + 30 + 2
    x = rng.standard_normal((n_in, 32 * 24))
    y = run_blocks(fir, x, [32] * 24)
    assert relerr(y, reference(h, x)) < 1e-12
    np.testing.assert_allclose(y[32, 5:], x[30, :-5], rtol=0, atol=1e-12)
    np.testing.assert_allclose(y[33, 9:], -0.5 * x[30, :-9], rtol=0, atol=1e-12)


def test_zero_pair_skipping_is_identical():
    rng = np.random.default_rng(4)
    h = rng.standard_normal((6, 5, 40))
    mask = rng.random((6, 5)) < 0.5
    h[mask] = 0.0
    h[2] = 0.0                                              # an all-zero output row
    x = rng.standard_normal((5, 300))
    sizes = random_splits(rng, 300, 25)
    skip = MimoFir(h, 25)
    full = MimoFir(h, 25, skip_zero_pairs=False)
    assert skip.n_pairs == int((~mask).sum() - (~mask[2]).sum())
    assert full.n_pairs == 30
    y_skip = run_blocks(skip, x, sizes)
    y_full = run_blocks(full, x, sizes)
    assert np.array_equal(y_skip[2], np.zeros(300))
    assert relerr(y_skip, y_full) < 1e-13
    assert relerr(y_skip, reference(h, x)) < 1e-12


def test_all_zero_h_gives_zero():
    fir = MimoFir(np.zeros((3, 2, 8)), 16)
    assert fir.n_pairs == 0
    out = np.ones((3, 16))
    fir.process(np.ones((2, 16)), out)
    assert not out.any()


def test_reset_forgets_history():
    rng = np.random.default_rng(5)
    h = rng.standard_normal((2, 3, 20))
    x = rng.standard_normal((3, 64))
    fir = MimoFir(h, 32)
    run_blocks(fir, rng.standard_normal((3, 96)), [32] * 3)
    fir.reset()
    y = run_blocks(fir, x, [32, 32])
    assert relerr(y, reference(h, x)) < 1e-10


def test_top_level_two_blocks_late_leaves_its_events_to_the_run_ahead():
    """The top FFT level is two blocks late (taps [128, 256) in partitions of 64): at a
    card block shorter than its block (36) its events inside a block add nothing to the
    outputs there (none of the block's outputs needs them), and the run-ahead part
    (``last``) runs them; at blocks of 256 the block needs two of its four. Exact all the
    same, and after a reset."""
    from bpc_rt.audio import mimo_fir as mf
    rng = np.random.default_rng(11)
    h = rng.standard_normal((3, 2, 256)) * np.exp(-np.arange(256) / 80.0)
    fir = MimoFir(h, 36)
    assert fir.levels == [(16, 16, 1), (32, 32, 1), (64, 64, 1), (64, 128, 2)]
    assert [n for n, _ in fir.work_units(36)[1]] == [2.0, 1.0, 0.5, 0.0]
    assert fir.work_units(256)[1][3][0] == 2.0
    x = rng.standard_normal((2, 36 * 40))
    out = np.zeros((3, 36))
    a = fir.args
    state, acc, top = a[0], a[2], len(fir.levels) - 1

    def top_adds(n0, last):            # the top level's call, into a copy of the ring
        ring = acc.copy()
        mf._boundaries(n0, n0 + 36, last, top, top + 1, a[1], ring, *a[6:])
        return not np.array_equal(ring, acc)

    ran = {False: 0, True: 0}
    for k in range(40):                # the blocks through run_now and run_ahead
        blk = x[:, 36 * k:36 * (k + 1)]
        n0 = mf.ingest(blk, state, a[1])           # (run_now ingests it again, the same)
        ran[False] += top_adds(n0, False)
        mf.run_now(blk, out, *a)
        ran[True] += top_adds(n0, True)
        mf.run_ahead(*a)
    assert ran[False] == 0 and ran[True] >= 20     # 40 blocks of 36: 22 events of 64
    fir.reset()
    y = run_blocks(fir, x, [36] * 40)
    assert relerr(y, reference(h, x)) < 1e-12


def test_strided_float32_io():
    """Audio buffers are (B, channels) float32; their transposes are accepted."""
    rng = np.random.default_rng(6)
    h = rng.standard_normal((4, 3, 30))
    x = rng.standard_normal((3, 32 * 8)).astype(np.float32)
    yref = reference(h, x.astype(np.float64))
    for fir in (MimoFir(h, 32), BlockFir(h, 32)):
        y = np.zeros((4, x.shape[1]))
        for b in range(8):
            indata = np.ascontiguousarray(x[:, 32 * b:32 * (b + 1)].T)   # (B, n_in)
            outdata = np.zeros((32, 4), np.float32)
            fir.process(indata.T, outdata.T)
            y[:, 32 * b:32 * (b + 1)] = outdata.T
        assert relerr(y, yref) < 1e-6


_ALLOC_SCRIPT = """
import json, os
assert os.environ["NUMBA_NRT_STATS"] == "1"
import numpy as np
from numba.core.runtime import rtsys
from bpc_rt.audio.mimo_fir import MimoFir
rng = np.random.default_rng(0)
rows = []
for n_taps, sizes in ((200, [32, 1, 17, 0, 64]), (40, [5, 64, 3])):
    fir = MimoFir(rng.standard_normal((5, 4, n_taps)), 64)
    x = rng.standard_normal((4, 64)).T.copy().T           # strided, as the card's
    out = np.zeros((5, 64))
    for nb in sizes:                                     # compile / load every layout
        fir.process(x[:, :nb], out[:, :nb])
    s0 = rtsys.get_allocation_stats()
    for k in range(300):
        nb = sizes[k % len(sizes)]
        fir.process(x[:, :nb], out[:, :nb])
    s1 = rtsys.get_allocation_stats()
    rows.append(dict(alloc=s1.alloc - s0.alloc, free=s1.free - s0.free,
                     mi_alloc=s1.mi_alloc - s0.mi_alloc))
print(json.dumps(rows))
"""


def test_process_allocates_nothing(run_counting_allocations):
    rows = run_counting_allocations(_ALLOC_SCRIPT)
    assert len(rows) == 2
    for r in rows:
        assert r == {"alloc": 0, "free": 0, "mi_alloc": 0}, r


def test_dtype_other_than_float32_or_64_refused():
    with pytest.raises(ValueError, match="float32 or float64"):
        MimoFir(np.ones((2, 3, 4)), 8, dtype=np.float16)


def test_bad_shapes_raise():
    fir = MimoFir(np.ones((2, 3, 4)), 8)
    with pytest.raises(ValueError):
        fir.process(np.zeros((2, 8)), np.zeros((2, 8)))
    with pytest.raises(ValueError):
        fir.process(np.zeros((3, 8)), np.zeros((2, 7)))
    with pytest.raises(ValueError):
        fir.process(np.zeros((3, 9)), np.zeros((2, 9)))
    with pytest.raises(ValueError):
        MimoFir(np.ones((2, 3)), 8)
    with pytest.raises(ValueError):
        MimoFir(np.ones((2, 3, 4)), 0)
    with pytest.raises(ValueError):
        MimoFir(np.full((1, 1, 2), np.nan), 4)
    with pytest.raises(ValueError, match="power of two"):
        MimoFir(np.ones((2, 3, 4)), 8, partition=6)
    with pytest.raises(ValueError, match="parts"):
        MimoFir(np.ones((2, 3, 4)), 8, parts=2)
