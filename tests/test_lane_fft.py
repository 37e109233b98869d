"""The loopback plant's lane-batched FFTs (bpc_rt/audio/lane_fft.py) against numpy's."""

import numpy as np
import pytest

from bpc_rt.audio.lane_fft import forward, inverse_add, tables


def packed_tables(sizes):
    """Flat tables of several lengths, as MimoFir lays them out: {b: t0}, rev, tw, split."""
    offs, rev, tw, sp, t0 = {}, [], [], [], 0
    for b in sizes:
        r, w, s = tables(b)
        offs[b] = t0
        t0 += b + 1
        rev.append(r)
        tw.append(w)
        sp.append(s)
    rev, tw, sp = (np.concatenate(a) for a in (rev, tw, sp))
    return offs, rev, tw, sp


@pytest.mark.parametrize("lanes", [1, 8, 13])
def test_forward_and_inverse_match_numpy(lanes):
    rng = np.random.default_rng(lanes)
    sizes = [2, 4, 8, 16, 32, 128]
    offs, rev, tw, sp = packed_tables(sizes)
    for b in sizes:
        t0 = offs[b]
        buf = rng.standard_normal((2 * b + 5, lanes))
        zr, zi = np.zeros((b, lanes)), np.zeros((b, lanes))
        xr, xi = np.zeros((b + 4, lanes)), np.zeros((b + 4, lanes))
        forward(buf, 3, b, lanes, zr, zi, rev, tw.real.copy(), tw.imag.copy(), sp.real.copy(),
                sp.imag.copy(), t0, xr, xi, 2)
        ref = np.fft.rfft(buf[3:3 + 2 * b], axis=0)
        assert np.abs(xr[2:b + 3] + 1j * xi[2:b + 3] - ref).max() < 1e-13 * np.abs(ref).max()

        spec = np.fft.rfft(rng.standard_normal((2 * b, lanes)), axis=0)
        yr, yi = np.zeros((b + 3, lanes)), np.zeros((b + 3, lanes))
        yr[1:b + 2], yi[1:b + 2] = spec.real, spec.imag
        acc = rng.standard_normal((4 * b, lanes))
        before = acc.copy()
        n = 3 * b - 1                                 # wraps around the ring
        inverse_add(yr, yi, 1, b, lanes, zr, zi, rev, tw.real.copy(), tw.imag.copy(),
                    sp.real.copy(), sp.imag.copy(), t0, acc, n, 4 * b - 1)
        want = before.copy()
        q = (n + np.arange(b)) & (4 * b - 1)
        want[q] += b * np.fft.irfft(spec, n=2 * b, axis=0)[b:]   # unscaled by 1/b
        assert np.abs(acc - want).max() < 1e-12 * np.abs(want).max()


def test_tables_check_their_length():
    with pytest.raises(ValueError, match="power of two"):
        tables(6)
    with pytest.raises(ValueError, match="power of two"):
        tables(1)
