"""PartitionedFir, the loopback plant: exact to rounding against scipy's lfilter, for any
block and any length of taps, nothing allocated per block."""

import numpy as np
import pytest
from scipy.signal import lfilter

from bpc_rt.audio.fir import PartitionedFir, tail_length


def _reference(h, x):
    return np.array([sum(lfilter(h[o, i], 1.0, x[i]) for i in range(h.shape[1]))
                     for o in range(h.shape[0])])


def _stream(fir, x):
    B = fir.block
    out = np.zeros((fir.n_out, B))
    y = np.zeros((fir.n_out, x.shape[1]))
    for k in range(x.shape[1] // B):
        fir.process(x[:, k * B:(k + 1) * B], out)
        y[:, k * B:(k + 1) * B] = out
    return y


@pytest.mark.parametrize("n_out, n_in, taps, block, head", [
    (3, 2, 50, 7, None), (2, 3, 10, 1, None), (2, 2, 5, 16, None), (4, 5, 256, 32, 0),
    (4, 5, 256, 32, 64), (1, 1, 300, 36, 72), (2, 1, 64, 64, None), (3, 2, 1000, 12, 48),
    (2, 3, 700, 16, None)])
@pytest.mark.parametrize("dtype, tol", [(np.float64, 1e-12), (np.float32, 2e-6)])
def test_streamed_blocks_equal_lfilter(n_out, n_in, taps, block, head, dtype, tol):
    """Whatever the block, the taps and the split between head and tail (forced, none,
    or chosen)."""
    rng = np.random.default_rng(taps + block)
    h = rng.standard_normal((n_out, n_in, taps))
    h[0, 0, : taps // 2] = 0.0                     # a delay: a partition of zeros
    x = rng.standard_normal((n_in, 12 * block + 3 * taps // block * block))
    fir = PartitionedFir(h, block, dtype=dtype, head=head)
    if head is not None:
        assert fir.head_taps == (head or taps)
    want = _reference(h, x)
    got = _stream(fir, x)
    assert np.abs(got - want).max() < tol * np.abs(want).max()
    fir.reset()                                     # reset: as new
    assert np.abs(_stream(fir, x) - want).max() < tol * np.abs(want).max()


def test_long_paths_get_a_tail_and_short_ones_none():
    """The split counts the arithmetic: a tail where the paths are many blocks long."""
    assert tail_length(31, 33, 256, 256) == 0                 # one partition: nothing to gain
    t = tail_length(31, 33, 4096, 256)
    assert t % 256 == 0 and 512 <= t < 4096
    assert PartitionedFir(np.ones((2, 2, 4096)), 256).head_taps == t


def test_bad_filters_and_blocks_refused():
    with pytest.raises(ValueError, match="shape"):
        PartitionedFir(np.ones((2, 3)), 8)
    with pytest.raises(ValueError, match="block"):
        PartitionedFir(np.ones((2, 3, 4)), 0)
    with pytest.raises(ValueError, match="NaN"):
        PartitionedFir(np.full((1, 1, 2), np.nan), 4)
    with pytest.raises(ValueError, match="dtype"):
        PartitionedFir(np.ones((2, 3, 4)), 8, dtype=np.float16)
    with pytest.raises(ValueError, match="multiple of the block"):
        PartitionedFir(np.ones((2, 3, 400)), 8, head=20)
    fir = PartitionedFir(np.ones((2, 3, 4)), 8)
    with pytest.raises(ValueError, match=r"\(3, 8\)"):
        fir.process(np.zeros((3, 7)), np.zeros((2, 7)))
    with pytest.raises(ValueError, match=r"\(2, 8\)"):
        fir.process(np.zeros((3, 8)), np.zeros((3, 8)))


def test_a_block_allocates_nothing(run_counting_allocations):
    """numba's runtime counts no allocation in a thousand blocks, driven from a jitted
    loop (a call from Python wraps each array argument in a meminfo, once per call)."""
    got = run_counting_allocations("""
import json
import numpy as np
from numba import njit
from numba.core.runtime import rtsys
from bpc_rt.audio.fir import PartitionedFir
from bpc_rt.kernels.fir import fir_block
fir = PartitionedFir(np.random.default_rng(0).standard_normal((5, 4, 600)), 32, head=128)
x = np.ones((4, 32), np.float32)
out = np.zeros((5, 32), np.float32)
args = (fir._head.arrays, fir._tail.arrays, fir._ahead, fir._step)

@njit
def blocks(n, x, out, args):
    for _ in range(n):
        fir_block(x, out, *args)

blocks(1, x, out, args)
a = rtsys.get_allocation_stats()
blocks(1, x, out, args)
b = rtsys.get_allocation_stats()
blocks(1000, x, out, args)
c = rtsys.get_allocation_stats()
print(json.dumps([(c.alloc - b.alloc) - (b.alloc - a.alloc), float(np.abs(out).max())]))
""")
    assert got[0] == 0 and got[1] > 0
