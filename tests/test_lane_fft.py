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


@pytest.mark.parametrize("lanes, dtype", [(1, "float64"), (8, "float64"), (13, "float64"),
                                          (16, "float32"), (13, "float32")])
def test_forward_and_inverse_match_numpy(lanes, dtype):
    """In float64 to 1e-13; in float32 (computed in float32: its error is float32's) to 1e-6."""
    rng = np.random.default_rng(lanes)
    sizes = [2, 4, 8, 16, 32, 128]
    offs, rev, tw, sp = packed_tables(sizes)
    dt = np.dtype(dtype)
    tw_r, tw_i, sp_r, sp_i = (np.ascontiguousarray(a, dt) for a in
                              (tw.real, tw.imag, sp.real, sp.imag))
    tol_f, tol_i = (1e-13, 1e-12) if dt == np.float64 else (1e-6, 1e-6)
    for b in sizes:
        t0 = offs[b]
        buf = rng.standard_normal((2 * b + 5, lanes)).astype(dt)
        zr, zi = np.zeros((b, lanes), dt), np.zeros((b, lanes), dt)
        xr, xi = np.zeros((b + 4, lanes), dt), np.zeros((b + 4, lanes), dt)
        forward(buf, 3, b, lanes, zr, zi, rev, tw_r, tw_i, sp_r, sp_i, t0, xr, xi, 2)
        ref = np.fft.rfft(buf[3:3 + 2 * b].astype(np.float64), axis=0)
        err = np.abs(xr[2:b + 3] + 1j * xi[2:b + 3] - ref).max() / np.abs(ref).max()
        assert err < tol_f, (b, err)
        if dt == np.float32 and b >= 8:
            assert err > 1e-10, (b, err)         # float32 arithmetic, not float64's

        spec = np.fft.rfft(rng.standard_normal((2 * b, lanes)), axis=0)
        yr, yi = np.zeros((b + 3, lanes), dt), np.zeros((b + 3, lanes), dt)
        yr[1:b + 2], yi[1:b + 2] = spec.real, spec.imag
        acc = rng.standard_normal((4 * b, lanes)).astype(dt)
        before = acc.astype(np.float64)
        n = 3 * b - 1                                 # wraps around the ring
        inverse_add(yr, yi, 1, b, lanes, zr, zi, rev, tw_r, tw_i, sp_r, sp_i, t0, acc, n,
                    4 * b - 1)
        want = before.copy()
        q = (n + np.arange(b)) & (4 * b - 1)
        spec_in = yr[1:b + 2].astype(np.float64) + 1j * yi[1:b + 2]
        want[q] += b * np.fft.irfft(spec_in, n=2 * b, axis=0)[b:]   # unscaled by 1/b
        assert np.abs(acc - want).max() < tol_i * np.abs(want).max()


def test_tables_check_their_length():
    with pytest.raises(ValueError, match="power of two"):
        tables(6)
    with pytest.raises(ValueError, match="power of two"):
        tables(1)
