"""Allocation-free real FFTs of power-of-two length, for jitted per-block code.

numpy's and scipy's FFTs cannot be called from ``nopython`` code, and even
called from Python with ``out=`` they allocate scratch memory on every call.
The audio callback's kernels (frequency-domain block FXLMS, partitioned
convolution in the loopback plant) need transforms that write only into
arrays the caller owns. This module gives them:

* :func:`rfft_plan` (Python, allocates once): the tables for length ``n``;
* :func:`rfft` / :func:`irfft` (``@njit``): forward and inverse real
  transforms with numpy's conventions (``irfft(rfft(x)) == x``, no scaling on
  the forward transform, ``1/n`` on the inverse), writing into ``out`` and
  using a caller-owned ``work`` array;
* :func:`lane_plan` / :func:`rfft_lanes` / :func:`irfft_lanes`: the same
  transforms on many channels at once, the channels innermost (the fd-block
  kernel), from and to a part of the rows (the rest of the input zero).

Method: a length-``n`` real transform is one complex transform of length
``m = n/2`` on the packed sequence ``z[k] = x[2k] + 1j x[2k+1]``, followed by
the usual split into even and odd parts (and the reverse for the inverse).
The complex transform is an iterative radix-2 decimation-in-time FFT: a
bit-reversal permutation from a table, then ``log2(m)`` butterfly passes
with twiddles from a table (no trigonometry per call). Accuracy in float64 is
that of any radix-2 FFT, about ``1e-16 * log2(n)`` relative to the signal's
norm (``tests/test_fft.py`` holds it to numpy's ``rfft``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ._jit import KERNEL as _JIT

__all__ = ["RfftPlan", "rfft_plan", "rfft", "irfft", "cfft_inplace", "LanePlan", "lane_plan",
           "rfft_lanes", "irfft_lanes"]



class RfftPlan(NamedTuple):
    """Tables for real transforms of length ``n`` (see :func:`rfft_plan`).

    Attributes
    ----------
    n : int
        Transform length (a power of two, >= 4).
    rev : (n // 2,) int64 ndarray
        Bit-reversal permutation for the half-length complex transform.
    tw : (n // 4,) complex128 ndarray
        ``exp(-2j pi k / (n / 2))``, the complex transform's twiddles.
    split : (n // 2 + 1,) complex128 ndarray
        ``exp(-2j pi k / n)``, the even/odd split's twiddles.
    """

    n: int
    rev: np.ndarray
    tw: np.ndarray
    split: np.ndarray

    def work(self) -> np.ndarray:
        """A fresh work array for :func:`rfft`/:func:`irfft`, ``(n // 2,) complex128``."""
        return np.zeros(self.n // 2, dtype=np.complex128)

    def spectrum(self) -> np.ndarray:
        """A fresh spectrum array, ``(n // 2 + 1,) complex128``."""
        return np.zeros(self.n // 2 + 1, dtype=np.complex128)


def rfft_plan(n: int) -> RfftPlan:
    """Tables for real FFTs of length ``n``.

    Parameters
    ----------
    n : int
        A power of two, at least 4.

    Returns
    -------
    plan : RfftPlan
    """
    n = int(n)
    if n < 4 or n & (n - 1):
        raise ValueError(f"FFT length must be a power of two >= 4, got {n}")
    m = n // 2
    bits = m.bit_length() - 1
    idx = np.arange(m)
    rev = np.zeros(m, dtype=np.int64)
    for b in range(bits):
        rev |= ((idx >> b) & 1) << (bits - 1 - b)
    tw = np.exp(-2j * np.pi * np.arange(max(m // 2, 1)) / m)
    split = np.exp(-2j * np.pi * np.arange(m + 1) / n)
    return RfftPlan(n, rev, tw.astype(np.complex128), split.astype(np.complex128))


@njit(**_JIT)
def cfft_inplace(z, rev, tw, inverse):
    """In-place complex radix-2 FFT of ``z`` (length ``m``, a power of two).

    ``rev`` and ``tw`` are an :class:`RfftPlan`'s tables for ``n = 2 m``.
    ``inverse`` conjugates the twiddles (no ``1/m`` scaling).
    """
    m = z.shape[0]
    for i in range(m):
        j = rev[i]
        if j > i:
            t = z[i]
            z[i] = z[j]
            z[j] = t
    half = 1
    stride = m // 2
    while half < m:
        for start in range(0, m, 2 * half):
            for k in range(half):
                w = tw[k * stride]
                if inverse:
                    w = w.conjugate()
                a = z[start + k]
                b = z[start + k + half] * w
                z[start + k] = a + b
                z[start + k + half] = a - b
        half *= 2
        stride //= 2


@njit(**_JIT)
def rfft(x, out, work, rev, tw, split):
    """Real forward FFT: ``out[:] = numpy.fft.rfft(x)``.

    Parameters
    ----------
    x : (n,) float ndarray
        Input (not modified).
    out : (n // 2 + 1,) complex128 ndarray
        Written.
    work : (n // 2,) complex128 ndarray
        Scratch, overwritten.
    rev, tw, split : ndarray
        The tables of ``rfft_plan(n)``.
    """
    m = work.shape[0]
    for k in range(m):
        work[k] = complex(x[2 * k], x[2 * k + 1])
    cfft_inplace(work, rev, tw, False)
    z0 = work[0]
    out[0] = z0.real + z0.imag
    out[m] = z0.real - z0.imag
    for k in range(1, m):
        a = work[k]
        b = work[m - k].conjugate()
        even = 0.5 * (a + b)
        odd = -0.5j * (a - b)
        out[k] = even + split[k] * odd


@njit(**_JIT)
def irfft(spec, out, work, rev, tw, split):
    """Real inverse FFT: ``out[:] = numpy.fft.irfft(spec, n)``.

    Parameters
    ----------
    spec : (n // 2 + 1,) complex ndarray
        Spectrum (not modified; the imaginary parts of its first and last
        bins are ignored, as numpy does).
    out : (n,) float ndarray
        Written.
    work : (n // 2,) complex128 ndarray
        Scratch, overwritten.
    rev, tw, split : ndarray
        The tables of ``rfft_plan(n)``.
    """
    m = work.shape[0]
    for k in range(m):
        a = spec[k]
        b = spec[m - k].conjugate()
        if k == 0:
            a = complex(spec[0].real, 0.0)
            b = complex(spec[m].real, 0.0)
        even = 0.5 * (a + b)
        odd = 0.5 * (a - b) * split[k].conjugate()
        work[k] = even + 1j * odd
    cfft_inplace(work, rev, tw, True)
    scale = 1.0 / m
    for k in range(m):
        out[2 * k] = work[k].real * scale
        out[2 * k + 1] = work[k].imag * scale


# --- Lane-batched transforms (the fd-block kernel, ``bpc_rt/kernels/fdblock.py``): many
# channels ("lanes") at once, the lane axis innermost and contiguous, so that every
# butterfly is one vector loop over the lanes. Radix-2^2 passes (two radix-2 stages a pass,
# three twiddles per butterfly read from one row of a per-pass table, no strided look-up):
# half the passes over the data of a radix-2 batch (the split-plane radix-2 batch these
# replaced ran 1.6x the one-channel FFT per transform, these 2.5x). No bit-reversal pass: the
# forward transform is decimation-in-frequency (natural order in, bit-reversed out) and
# the real split reads its bins through the permutation; the inverse is the transpose
# (the unsplit writes bit-reversed, decimation-in-time brings natural order back).


class LanePlan(NamedTuple):
    """Tables for lane-batched real transforms of length ``n`` (see :func:`lane_plan`).

    Attributes
    ----------
    n : int
        Transform length (a power of two, >= 4).
    rev : (n // 2,) int64 ndarray
        Bit-reversal permutation of the half-length complex transform.
    tw4 : (n // 4, 6) float ndarray
        Per radix-2^2 pass of span ``h`` (``h = n/4, n/16, ...``), rows ``k < h/2``:
        ``w^k, w^2k, w^3k`` as (re, im) pairs, ``w = exp(-2j pi / (2 h))``; the
        passes' rows one after the other (see ``offs``).
    offs : (n_passes,) int64 ndarray
        First row of each pass in ``tw4``.
    spl : (n // 2 + 1, 2) float ndarray
        ``exp(-2j pi k / n)`` as (re, im): the even/odd split's twiddles.
    """

    n: int
    rev: np.ndarray
    tw4: np.ndarray
    offs: np.ndarray
    spl: np.ndarray

    @property
    def tables(self):
        """``(rev, tw4, offs, spl)``, the arguments of the lane transforms."""
        return self.rev, self.tw4, self.offs, self.spl


def lane_plan(n: int, dtype=np.float64) -> LanePlan:
    """Tables for :func:`rfft_lanes` / :func:`irfft_lanes` of length ``n``.

    Parameters
    ----------
    n : int
        A power of two, at least 4.
    dtype : float64 or float32
        Of the twiddles: the transforms' arithmetic (use the data's dtype).

    Returns
    -------
    plan : LanePlan
    """
    base = rfft_plan(n)
    m = n // 2
    rows, offs = [], []
    h = m // 2
    while h >= 2:
        k = np.arange(h // 2)
        w = np.exp(-2j * np.pi * k / (2 * h))
        offs.append(sum(len(r) for r in rows))
        rows.append(np.stack([w.real, w.imag, (w ** 2).real, (w ** 2).imag,
                              (w ** 3).real, (w ** 3).imag], axis=1))
        h //= 4
    tw4 = np.concatenate(rows) if rows else np.zeros((1, 6))
    spl = np.stack([base.split.real, base.split.imag], axis=1)
    return LanePlan(n, base.rev, np.ascontiguousarray(tw4, dtype=dtype),
                    np.array(offs, np.int64), np.ascontiguousarray(spl, dtype=dtype))




@njit(**_JIT, inline="always")
def _dif4(ar0, ar1, ar2, ar3, ai0, ai1, ai2, ai3, br0, br1, br2, br3, bi0, bi1, bi2, bi3, t,
          nl):
    """One radix-2^2 decimation-in-frequency butterfly on lanes ``< nl``: points ``a``
    (rows: real parts ``ar*``, imaginary ``ai*``) into ``b`` (may be the same rows);
    ``t`` the pass's twiddle row ``w^k, w^2k, w^3k`` as (re, im) pairs.

    ``t0 = a0 + a2``, ``t1 = a1 + a3``, ``t2 = a0 - a2``, ``t3 = -1j (a1 - a3)``;
    ``b0 = t0 + t1``, ``b1 = (t0 - t1) w^2k``, ``b2 = (t2 + t3) w^k``,
    ``b3 = (t2 - t3) w^3k``. Each lane is read whole before it is written.
    """
    w1r, w1i, w2r, w2i, w3r, w3i = t[0], t[1], t[2], t[3], t[4], t[5]
    for c in range(nl):
        r0, r1, r2, r3 = ar0[c], ar1[c], ar2[c], ar3[c]
        i0, i1, i2, i3 = ai0[c], ai1[c], ai2[c], ai3[c]
        t0r, t0i, t1r, t1i = r0 + r2, i0 + i2, r1 + r3, i1 + i3
        t2r, t2i, t3r, t3i = r0 - r2, i0 - i2, i1 - i3, r3 - r1
        ur, ui = t0r - t1r, t0i - t1i
        vr, vi = t2r + t3r, t2i + t3i
        xr, xi = t2r - t3r, t2i - t3i
        br0[c] = t0r + t1r
        bi0[c] = t0i + t1i
        br1[c] = ur * w2r - ui * w2i
        bi1[c] = ur * w2i + ui * w2r
        br2[c] = vr * w1r - vi * w1i
        bi2[c] = vr * w1i + vi * w1r
        br3[c] = xr * w3r - xi * w3i
        bi3[c] = xr * w3i + xi * w3r


@njit(**_JIT, inline="always")
def _dit4(ar0, ar1, ar2, ar3, ai0, ai1, ai2, ai3, br0, br1, br2, br3, bi0, bi1, bi2, bi3, t,
          scale, nl):
    """The transpose of :func:`_dif4` (conjugate twiddles), outputs times ``scale`` (of
    the rows' dtype)."""
    w1r, w1i, w2r, w2i, w3r, w3i = t[0], t[1], t[2], t[3], t[4], t[5]
    for c in range(nl):
        r0, r1, r2, r3 = ar0[c], ar1[c], ar2[c], ar3[c]
        i0, i1, i2, i3 = ai0[c], ai1[c], ai2[c], ai3[c]
        u1r, u1i = r1 * w2r + i1 * w2i, i1 * w2r - r1 * w2i
        u2r, u2i = r2 * w1r + i2 * w1i, i2 * w1r - r2 * w1i
        u3r, u3i = r3 * w3r + i3 * w3i, i3 * w3r - r3 * w3i
        t0r, t0i, t1r, t1i = r0 + u1r, i0 + u1i, r0 - u1r, i0 - u1i
        t2r, t2i, t3r, t3i = u2r + u3r, u2i + u3i, u2r - u3r, u2i - u3i
        br0[c] = (t0r + t2r) * scale
        br1[c] = (t1r - t3i) * scale
        br2[c] = (t0r - t2r) * scale
        br3[c] = (t1r + t3i) * scale
        bi0[c] = (t0i + t2i) * scale
        bi1[c] = (t1i + t3r) * scale
        bi2[c] = (t0i - t2i) * scale
        bi3[c] = (t1i - t3r) * scale


@njit(**_JIT, fastmath=True)
def _radix2_lanes(zr, zi, nl):
    """The last (first) radix-2 stage of span 1, no twiddles."""
    for s in range(0, zr.shape[0], 2):
        r0, r1, i0, i1 = zr[s], zr[s + 1], zi[s], zi[s + 1]
        for c in range(nl):
            a, b, u, v = r0[c], r1[c], i0[c], i1[c]
            r0[c] = a + b
            r1[c] = a - b
            i0[c] = u + v
            i1[c] = u - v


@njit(**_JIT, fastmath=True)
def _dif_lanes(zr, zi, nl, tw4, offs, p0):
    """Forward complex FFT along axis 0 of ``zr + 1j zi`` ((m, >= nl)), lanes ``< nl``,
    from radix-2^2 pass ``p0`` on; natural order in, bit-reversed out (no scaling)."""
    m = zr.shape[0]
    h = (m // 2) >> (2 * p0)
    p = p0
    while h >= 2:
        q = h // 2
        o = offs[p]
        for s in range(0, m, 2 * h):
            for k in range(q):
                a, b, c, d = s + k, s + k + q, s + k + h, s + k + h + q
                _dif4(zr[a], zr[b], zr[c], zr[d], zi[a], zi[b], zi[c], zi[d],
                      zr[a], zr[b], zr[c], zr[d], zi[a], zi[b], zi[c], zi[d], tw4[o + k], nl)
        h //= 4
        p += 1
    if h == 1:
        _radix2_lanes(zr, zi, nl)


@njit(**_JIT, fastmath=True)
def _dit_lanes(zr, zi, nl, tw4, offs, p1):
    """Inverse complex FFT along axis 0 (no scaling) down to radix-2^2 pass ``p1``
    (passes ``< p1`` left to the caller), the transpose of :func:`_dif_lanes`:
    bit-reversed order in, natural out."""
    m = zr.shape[0]
    one = zr.dtype.type(1.0)
    n_pass = 0
    h = m // 2
    while h >= 2:
        n_pass += 1
        h //= 4
    if h == 1:
        _radix2_lanes(zr, zi, nl)
    for p in range(n_pass - 1, p1 - 1, -1):
        h = (m // 2) >> (2 * p)
        q = h // 2
        o = offs[p]
        for s in range(0, m, 2 * h):
            for k in range(q):
                a, b, c, d = s + k, s + k + q, s + k + h, s + k + h + q
                _dit4(zr[a], zr[b], zr[c], zr[d], zi[a], zi[b], zi[c], zi[d],
                      zr[a], zr[b], zr[c], zr[d], zi[a], zi[b], zi[c], zi[d], tw4[o + k],
                      one, nl)


@njit(**_JIT, fastmath=True)
def rfft_lanes(x, outr, outi, zr, zi, nl, tables, t0, pad):
    """Real forward FFT along axis 0 of lanes ``< nl``: ``outr + 1j outi = rfft(u, axis=0)``
    where the length-``n`` input ``u`` is zero but for rows ``t0 .. t0 + len(x)`` (= ``x``).

    Parameters
    ----------
    x : (nx, >= nl) float ndarray
        The input's rows ``t0 .. t0 + nx`` (``0 <= t0``, ``t0 + nx <= n``), not modified.
    outr, outi : (n // 2 + 1, >= nl) float ndarray
        Written (lanes ``< nl``).
    zr, zi : (n // 2, >= nl) float ndarray
        Scratch; their length sets ``n``.
    nl : int
        Lanes to transform.
    tables : tuple
        ``lane_plan(n).tables``: ``(rev, tw4, offs, spl)``.
    t0 : int
        The first row of ``x`` in the input.
    pad : (1, >= nl) float ndarray
        Zeros (read for the input's zero rows).
    """
    rev, tw4, offs, spl = tables
    m = zr.shape[0]
    t1 = t0 + x.shape[0]
    zero = pad[0]
    if m < 4:
        for k in range(m):
            ra = x[2 * k - t0] if t0 <= 2 * k < t1 else zero
            ia = x[2 * k + 1 - t0] if t0 <= 2 * k + 1 < t1 else zero
            ur, ui = zr[k], zi[k]
            for c in range(nl):
                ur[c] = ra[c]
                ui[c] = ia[c]
        _dif_lanes(zr, zi, nl, tw4, offs, 0)
    else:
        # the first pass reads the input itself (even samples real, odd imaginary)
        q = m // 4
        for k in range(q):
            a, b, c, d = k, k + q, k + 2 * q, k + 3 * q
            _dif4(x[2 * a - t0] if t0 <= 2 * a < t1 else zero,
                  x[2 * b - t0] if t0 <= 2 * b < t1 else zero,
                  x[2 * c - t0] if t0 <= 2 * c < t1 else zero,
                  x[2 * d - t0] if t0 <= 2 * d < t1 else zero,
                  x[2 * a + 1 - t0] if t0 <= 2 * a + 1 < t1 else zero,
                  x[2 * b + 1 - t0] if t0 <= 2 * b + 1 < t1 else zero,
                  x[2 * c + 1 - t0] if t0 <= 2 * c + 1 < t1 else zero,
                  x[2 * d + 1 - t0] if t0 <= 2 * d + 1 < t1 else zero,
                  zr[a], zr[b], zr[c], zr[d], zi[a], zi[b], zi[c], zi[d], tw4[offs[0] + k], nl)
        _dif_lanes(zr, zi, nl, tw4, offs, 1)
    r0, i0 = zr[0], zi[0]
    for c in range(nl):
        outr[0, c] = r0[c] + i0[c]
        outi[0, c] = 0.0
        outr[m, c] = r0[c] - i0[c]
        outi[m, c] = 0.0
    half = zr.dtype.type(0.5)
    for k in range(1, m):
        # E + split[k] O, E = (z[k] + conj z[m-k]) / 2, O = -0.5j (z[k] - conj z[m-k])
        sr, si = spl[k, 0], spl[k, 1]
        ar, ai, br, bi = zr[rev[k]], zi[rev[k]], zr[rev[m - k]], zi[rev[m - k]]
        yr, yi = outr[k], outi[k]
        for c in range(nl):
            dr, di = (ai[c] + bi[c]) * half, (br[c] - ar[c]) * half
            yr[c] = (ar[c] + br[c]) * half + dr * sr - di * si
            yi[c] = (ai[c] - bi[c]) * half + dr * si + di * sr


@njit(**_JIT, fastmath=True)
def irfft_lanes(specr, speci, out, zr, zi, nl, tables, t0, pad):
    """Real inverse FFT along axis 0 of lanes ``< nl``: rows ``t0 .. t0 + len(out)`` of
    ``irfft(specr + 1j speci, n, axis=0)`` (the imaginary parts of the first and last
    bins ignored).

    Parameters
    ----------
    specr, speci : (n // 2 + 1, >= nl) float ndarray
        Spectrum, not modified.
    out : (no, >= nl) float ndarray
        Written (lanes ``< nl``): the output's rows ``t0 .. t0 + no``.
    zr, zi : (n // 2, >= nl) float ndarray
        Scratch; their length sets ``n``.
    nl : int
    tables : tuple
        ``lane_plan(n).tables``: ``(rev, tw4, offs, spl)``.
    t0 : int
    pad : (1, >= nl) float ndarray
        Scratch (written for the output rows not wanted).
    """
    rev, tw4, offs, spl = tables
    m = zr.shape[0]
    t1 = t0 + out.shape[0]
    junk = pad[0]
    half = zr.dtype.type(0.5)
    for k in range(m):
        # the inverse of the forward split: E + 1j O, O = conj(split[k]) (X[k] - conj X[m-k]) / 2
        sr, si = spl[k, 0], -spl[k, 1]
        f = zr.dtype.type(0.0 if k == 0 else 1.0)  # bin 0: imaginary parts ignored
        ra, ia, rb, ib = specr[k], speci[k], specr[m - k], speci[m - k]
        yr, yi = zr[rev[k]], zi[rev[k]]
        for c in range(nl):
            ai, bi = ia[c] * f, -ib[c] * f
            dr, di = (ra[c] - rb[c]) * half, (ai - bi) * half
            er, ei = (ra[c] + rb[c]) * half, (ai + bi) * half
            yr[c] = er - (dr * si + di * sr)
            yi[c] = ei + (dr * sr - di * si)
    scale = zr.dtype.type(1.0 / m)
    if m < 4:
        _dit_lanes(zr, zi, nl, tw4, offs, 0)
        for k in range(m):
            for r, src in ((2 * k, zr[k]), (2 * k + 1, zi[k])):
                if t0 <= r < t1:
                    dst = out[r - t0]
                    for c in range(nl):
                        dst[c] = src[c] * scale
    else:
        _dit_lanes(zr, zi, nl, tw4, offs, 1)
        # the last pass writes the output itself (even samples real, odd imaginary)
        q = m // 4
        for k in range(q):
            a, b, c, d = k, k + q, k + 2 * q, k + 3 * q
            if 2 * d + 1 < t0 or 2 * a >= t1:
                continue
            _dit4(zr[a], zr[b], zr[c], zr[d], zi[a], zi[b], zi[c], zi[d],
                  out[2 * a - t0] if t0 <= 2 * a < t1 else junk,
                  out[2 * b - t0] if t0 <= 2 * b < t1 else junk,
                  out[2 * c - t0] if t0 <= 2 * c < t1 else junk,
                  out[2 * d - t0] if t0 <= 2 * d < t1 else junk,
                  out[2 * a + 1 - t0] if t0 <= 2 * a + 1 < t1 else junk,
                  out[2 * b + 1 - t0] if t0 <= 2 * b + 1 < t1 else junk,
                  out[2 * c + 1 - t0] if t0 <= 2 * c + 1 < t1 else junk,
                  out[2 * d + 1 - t0] if t0 <= 2 * d + 1 < t1 else junk,
                  tw4[offs[0] + k], scale, nl)
