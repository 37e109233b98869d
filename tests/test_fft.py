"""The allocation-free FFTs of bpc_rt.kernels.fft against numpy's."""

import os
import subprocess
import sys

import numpy as np
import pytest

from bpc_rt.kernels.fft import irfft, irfft_lanes, lane_plan, rfft, rfft_lanes, rfft_plan


@pytest.mark.parametrize("n", [4, 8, 16, 64, 512, 4096])
def test_rfft_matches_numpy_and_inverts(n):
    rng = np.random.default_rng(n)
    plan = rfft_plan(n)
    x = rng.standard_normal(n)
    spec, work, back = plan.spectrum(), plan.work(), np.empty(n)
    rfft(x, spec, work, plan.rev, plan.tw, plan.split)
    ref = np.fft.rfft(x)
    assert np.max(np.abs(spec - ref)) <= 1e-13 * np.linalg.norm(x) * np.log2(n)
    noisy = spec + 1j * rng.standard_normal() * np.eye(1, n // 2 + 1, 0)[0]  # ignored imag of DC
    irfft(noisy, back, work, plan.rev, plan.tw, plan.split)
    assert np.max(np.abs(back - x)) <= 1e-13 * np.linalg.norm(x)
    assert np.max(np.abs(back - np.fft.irfft(noisy, n))) <= 1e-13 * np.linalg.norm(x)


@pytest.mark.parametrize("n", [0, 2, 3, 12, 100])
def test_plan_refuses_lengths_that_are_not_powers_of_two(n):
    with pytest.raises(ValueError, match="power of two"):
        rfft_plan(n)


_ALLOC_SCRIPT = """
import os
assert os.environ["NUMBA_NRT_STATS"] == "1"
import numpy as np
from numba import njit
from numba.core.runtime import rtsys
from bpc_rt.kernels.fft import irfft, irfft_lanes, lane_plan, rfft, rfft_lanes, rfft_plan

@njit
def loop(x, spec, back, work, rev, tw, split, n):
    for _ in range(n):
        rfft(x, spec, work, rev, tw, split)
        irfft(spec, back, work, rev, tw, split)

plan = rfft_plan(256)
x = np.random.default_rng(0).standard_normal(256)
args = (x, plan.spectrum(), np.empty(256), plan.work(), plan.rev, plan.tw, plan.split)
loop(*args, 1)
s0 = rtsys.get_allocation_stats()
loop(*args, 1)
s1 = rtsys.get_allocation_stats()
loop(*args, 1000)
s2 = rtsys.get_allocation_stats()
print((s2.alloc - s1.alloc) - (s1.alloc - s0.alloc), np.max(np.abs(args[2] - x)))
"""


def test_transforms_allocate_nothing():
    env = dict(os.environ, NUMBA_NRT_STATS="1")
    res = subprocess.run([sys.executable, "-c", _ALLOC_SCRIPT], env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    extra, err = res.stdout.split()
    assert int(extra) == 0          # 1000 round trips allocate no more than one call
    assert float(err) < 1e-12


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("n", [4, 8, 16, 32, 128, 1024])
def test_lane_transforms_match_numpy_and_invert(n, dtype):
    """Every lane < nl transformed (odd lane counts, unused lanes left alone), from and to
    a part of the rows (the rest of the input zero)."""
    rng = np.random.default_rng(n)
    plan = lane_plan(n, dtype)
    nl, width = 11, 13
    tol = (1e-13 if dtype == np.float64 else 1e-5) * np.log2(n)
    zr, zi = np.zeros((2, n // 2, width), dtype)
    pad = np.zeros((1, width), dtype)
    for t0, t1 in [(0, n), (0, n // 2), (n - n // 4 - 1, n), (1, 3)]:
        x = np.zeros((n, width), dtype)
        x[t0:t1] = rng.standard_normal((t1 - t0, width))
        outr, outi = np.full((2, n // 2 + 1, width), 7.0, dtype)
        rfft_lanes(x[t0:t1].copy(), outr, outi, zr, zi, nl, plan.tables, t0, pad)
        assert not pad.any()
        ref = np.fft.rfft(x.astype(np.float64), axis=0)[:, :nl]
        assert np.abs(outr[:, :nl] + 1j * outi[:, :nl] - ref).max() <= tol * np.abs(ref).max()
        assert (outr[:, nl:] == 7.0).all()
        outi[0] += 3.0                  # the imaginary parts of DC and Nyquist are ignored
        outi[-1] -= 2.0
        back = np.zeros((t1 - t0, width), dtype)
        irfft_lanes(outr, outi, back, zr, zi, nl, plan.tables, t0, pad)
        assert np.abs(back[:, :nl] - x[t0:t1, :nl]).max() <= tol * np.abs(x).max()
        assert not back[:, nl:].any()
        pad[...] = 0
