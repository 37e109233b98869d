"""Batched real FFTs across channel lanes, allocation-free, for the loopback plant.

The spectra of :mod:`bpc_rt.audio.mimo_fir`'s partitioned convolution: many
channels transformed at once, each row of a 2-D array one time or frequency
index and its columns the channels (lanes, innermost, padded to the vector
width by the caller), so that every butterfly is one vectorised loop over
the lanes. Rows are addressed by index into whole arrays (never slices), so
that numba knows the rows contiguous and vectorises them.

A length-``2b`` real transform is one complex transform of length ``b`` on
the packed pairs ``z[k] = x[2k] + 1j x[2k + 1]`` and the even/odd split
(for the inverse the reverse). The complex transform is radix-2 decimation
in time taken two stages per pass (radix 4); the bit reversal is folded into
the first pass's gather, which also does the first two stages (trivial
twiddles). Tables per length (:func:`tables`): the bit reversal, per-stage
twiddles ``tw[h + k] = exp(-2j pi k / 2h)`` and the split twiddles
``exp(-1j pi k / b)``; several lengths share flat arrays at offsets ``t0``.
Checked against numpy's ``rfft``/``irfft`` in ``tests/test_lane_fft.py``.

Not for general use: :mod:`bpc_rt.kernels.fft` is the project's FFT; this
one serves the plant's layout, and the plant's kernels hash this file into
their numba cache key (``mimo_fir._lane_fft_stamp``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .. import kernels  # noqa: F401 - numba's set-up before the first @njit

__all__ = ["tables", "forward", "inverse_add"]


def tables(b: int):
    """The tables of a length-``2b`` real transform (``b`` a power of two >= 2):
    ``(rev, tw, split)``, each ``b + 1`` long (int64, complex128, complex128)."""
    b = int(b)
    if b < 2 or b & (b - 1):
        raise ValueError(f"b must be a power of two >= 2, got {b}")
    bits = b.bit_length() - 1
    idx = np.arange(b)
    rev = np.zeros(b + 1, np.int64)
    for t in range(bits):
        rev[:b] |= ((idx >> t) & 1) << (bits - 1 - t)
    tw = np.zeros(b + 1, complex)
    h = 1
    while h < b:
        tw[h:2 * h] = np.exp(-1j * np.pi * np.arange(h) / h)
        h *= 2
    split = np.exp(-1j * np.pi * np.arange(b + 1) / b)
    return rev, tw, split


@njit(cache=True, nogil=True, fastmath=True, _nrt=False)
def _cfft_from(zr, zi, m, nc, twr, twi, t0, sign, h):
    """In place, the stages ``h, 2h, ..`` of a radix-2 decimation-in-time FFT of the
    first ``m`` rows of ``zr + 1j zi`` (the stages below ``h`` done), over the first
    ``nc`` lanes of each row: two stages per pass (radix 4), a last single one
    if their number is odd.

    Stage ``h`` uses the twiddles ``twr/twi[t0 + h + k] = exp(-2j pi k / 2h)``;
    ``sign`` -1 conjugates them (the inverse transform, unscaled).
    """
    while h < m:
        if 4 * h <= m:
            for st in range(0, m, 4 * h):
                for k in range(h):
                    wr = twr[t0 + h + k]
                    wi = sign * twi[t0 + h + k]
                    vr = twr[t0 + 2 * h + k]
                    vi = sign * twi[t0 + 2 * h + k]
                    p0 = st + k
                    p1 = p0 + h
                    p2 = p1 + h
                    p3 = p2 + h
                    for c in range(nc):
                        t1r = zr[p1, c] * wr - zi[p1, c] * wi
                        t1i = zr[p1, c] * wi + zi[p1, c] * wr
                        t3r = zr[p3, c] * wr - zi[p3, c] * wi
                        t3i = zr[p3, c] * wi + zi[p3, c] * wr
                        q0r = zr[p0, c] + t1r
                        q0i = zi[p0, c] + t1i
                        q1r = zr[p0, c] - t1r
                        q1i = zi[p0, c] - t1i
                        q2r = zr[p2, c] + t3r
                        q2i = zi[p2, c] + t3i
                        q3r = zr[p2, c] - t3r
                        q3i = zi[p2, c] - t3i
                        u2r = q2r * vr - q2i * vi
                        u2i = q2r * vi + q2i * vr
                        u3r = q3r * vr - q3i * vi       # then times -1j sign
                        u3i = q3r * vi + q3i * vr
                        zr[p0, c] = q0r + u2r
                        zi[p0, c] = q0i + u2i
                        zr[p2, c] = q0r - u2r
                        zi[p2, c] = q0i - u2i
                        zr[p1, c] = q1r + sign * u3i
                        zi[p1, c] = q1i - sign * u3r
                        zr[p3, c] = q1r - sign * u3i
                        zi[p3, c] = q1i + sign * u3r
            h *= 4
        else:
            for st in range(0, m, 2 * h):
                for k in range(h):
                    wr = twr[t0 + h + k]
                    wi = sign * twi[t0 + h + k]
                    a = st + k
                    b = a + h
                    for c in range(nc):
                        br = zr[b, c] * wr - zi[b, c] * wi
                        bi = zr[b, c] * wi + zi[b, c] * wr
                        ar = zr[a, c]
                        ai = zi[a, c]
                        zr[a, c] = ar + br
                        zi[a, c] = ai + bi
                        zr[b, c] = ar - br
                        zi[b, c] = ai - bi
            h *= 2


@njit(cache=True, nogil=True, fastmath=True, _nrt=False)
def _first4(sr, si, off_r, off_i, rev, t, step, zr, zi, st, nc, sign):
    """Rows ``st .. st + 3`` of ``zr/zi``: the first two FFT stages (trivial twiddles)
    of the rows ``off + rev[t + q] * step`` (``q < 4``) of ``sr/si`` (bit-reversed
    sources: ``off_r``/``off_i`` for the real and imaginary parts)."""
    g0 = rev[t] * step
    g1 = rev[t + 1] * step
    g2 = rev[t + 2] * step
    g3 = rev[t + 3] * step
    s0 = g0 + off_i
    s1 = g1 + off_i
    s2 = g2 + off_i
    s3 = g3 + off_i
    g0 += off_r
    g1 += off_r
    g2 += off_r
    g3 += off_r
    for c in range(nc):
        q0r = sr[g0, c] + sr[g1, c]
        q0i = si[s0, c] + si[s1, c]
        q1r = sr[g0, c] - sr[g1, c]
        q1i = si[s0, c] - si[s1, c]
        q2r = sr[g2, c] + sr[g3, c]
        q2i = si[s2, c] + si[s3, c]
        q3r = sr[g2, c] - sr[g3, c]
        q3i = si[s2, c] - si[s3, c]
        zr[st, c] = q0r + q2r
        zi[st, c] = q0i + q2i
        zr[st + 2, c] = q0r - q2r
        zi[st + 2, c] = q0i - q2i
        zr[st + 1, c] = q1r + sign * q3i
        zi[st + 1, c] = q1i - sign * q3r
        zr[st + 3, c] = q1r - sign * q3i
        zi[st + 3, c] = q1i + sign * q3r


@njit(cache=True, nogil=True, fastmath=True, _nrt=False)
def forward(buf, start, b, ci, zr, zi, rev, twr, twi, spr, spi, t0, xr, xi, x0):
    """The spectrum (``b + 1`` bins x ``ci`` lanes) of the window ``buf[start:start + 2b]``
    into the rows ``x0 .. x0 + b`` of ``xr/xi``: a length-``b`` complex FFT of the
    packed pairs ``x[2k] + 1j x[2k + 1]`` (read in bit-reversed order, the first
    two stages done on the way), then the even/odd split. In the arrays' own
    float type (its constants too: float32 arrays are computed in float32)."""
    one = zr.dtype.type(1.0)
    half = zr.dtype.type(0.5)
    if b >= 4:
        for st in range(0, b, 4):
            _first4(buf, buf, start, start + 1, rev, t0 + st, 2, zr, zi, st, ci, one)
        _cfft_from(zr, zi, b, ci, twr, twi, t0, one, 4)
    else:
        for k in range(b):
            r = rev[t0 + k]
            for c in range(ci):
                zr[r, c] = buf[start + 2 * k, c]
                zi[r, c] = buf[start + 2 * k + 1, c]
        _cfft_from(zr, zi, b, ci, twr, twi, t0, one, 1)
    for c in range(ci):
        xr[x0, c] = zr[0, c] + zi[0, c]
        xi[x0, c] = 0.0
        xr[x0 + b, c] = zr[0, c] - zi[0, c]
        xi[x0 + b, c] = 0.0
    for k in range(1, b):
        sr = spr[t0 + k]
        si = spi[t0 + k]
        o = x0 + k
        for c in range(ci):
            ar = zr[k, c]
            ai = zi[k, c]
            br = zr[b - k, c]
            bi = -zi[b - k, c]
            er = half * (ar + br)
            ei = half * (ai + bi)
            orr = half * (ai - bi)          # odd = -0.5j (a - conj(z[b - k]))
            oi = -half * (ar - br)
            xr[o, c] = er + sr * orr - si * oi
            xi[o, c] = ei + sr * oi + si * orr


@njit(cache=True, nogil=True, fastmath=True, _nrt=False)
def _packed(yr, yi, y0, b, k, sr, si, c, half):
    """The inverse's packed value ``z[k] = even + 1j odd`` of the bins ``k`` and ``b - k``
    (rows ``y0 + k``, ``y0 + b - k`` of ``yr/yi``, lane ``c``; ``sr + 1j si`` the
    conjugated split twiddle of ``k``; ``half`` 0.5 in the arrays' type), as
    ``(real, imag)``."""
    ar = yr[y0 + k, c]
    ai = yi[y0 + k, c]
    br = yr[y0 + b - k, c]
    bi = -yi[y0 + b - k, c]
    dr = half * (ar - br)
    di = half * (ai - bi)
    return half * (ar + br) - (dr * si + di * sr), half * (ai + bi) + (dr * sr - di * si)


@njit(cache=True, nogil=True, fastmath=True, _nrt=False)
def inverse_add(yr, yi, y0, b, co, zr, zi, rev, twr, twi, spr, spi, t0, acc, n, lmask):
    """``acc[(n + t) & lmask] += irfft(Y)[b + t]`` for ``t < b`` (the valid half of an
    overlap-save block), ``Y`` the rows ``y0 .. y0 + b`` of ``yr/yi`` (bins; the
    ``1/b`` of the inverse is folded into the transfer functions): the packed
    sequence of the even/odd split, gathered in bit-reversed order with the
    first two stages done on the way, then the rest of the length-``b``
    inverse FFT."""
    one = zr.dtype.type(1.0)
    half = zr.dtype.type(0.5)
    if b >= 4:
        for st in range(0, b, 4):
            k0 = rev[t0 + st]
            k1 = rev[t0 + st + 1]
            k2 = rev[t0 + st + 2]
            k3 = rev[t0 + st + 3]
            c0r, c0i = spr[t0 + k0], -spi[t0 + k0]
            c1r, c1i = spr[t0 + k1], -spi[t0 + k1]
            c2r, c2i = spr[t0 + k2], -spi[t0 + k2]
            c3r, c3i = spr[t0 + k3], -spi[t0 + k3]
            for c in range(co):
                x0r, x0i = _packed(yr, yi, y0, b, k0, c0r, c0i, c, half)
                x1r, x1i = _packed(yr, yi, y0, b, k1, c1r, c1i, c, half)
                x2r, x2i = _packed(yr, yi, y0, b, k2, c2r, c2i, c, half)
                x3r, x3i = _packed(yr, yi, y0, b, k3, c3r, c3i, c, half)
                q0r = x0r + x1r
                q0i = x0i + x1i
                q1r = x0r - x1r
                q1i = x0i - x1i
                q2r = x2r + x3r
                q2i = x2i + x3i
                q3r = x2r - x3r
                q3i = x2i - x3i
                zr[st, c] = q0r + q2r
                zi[st, c] = q0i + q2i
                zr[st + 2, c] = q0r - q2r
                zi[st + 2, c] = q0i - q2i
                zr[st + 1, c] = q1r - q3i             # times +1j: the inverse
                zi[st + 1, c] = q1i + q3r
                zr[st + 3, c] = q1r + q3i
                zi[st + 3, c] = q1i - q3r
        _cfft_from(zr, zi, b, co, twr, twi, t0, -one, 4)
    else:
        for k in range(b):
            r = rev[t0 + k]
            for c in range(co):
                zr[r, c], zi[r, c] = _packed(yr, yi, y0, b, k, spr[t0 + k], -spi[t0 + k], c,
                                             half)
        _cfft_from(zr, zi, b, co, twr, twi, t0, -one, 1)
    h = b // 2
    for k in range(h, b):
        q0 = (n + 2 * k - b) & lmask
        q1 = (n + 2 * k + 1 - b) & lmask
        for c in range(co):
            acc[q0, c] += zr[k, c]
            acc[q1, c] += zi[k, c]
