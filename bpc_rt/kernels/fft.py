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
  using a caller-owned ``work`` array.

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

__all__ = ["RfftPlan", "rfft_plan", "rfft", "irfft", "cfft_inplace", "cfft_planes", "rfft_planes",
           "irfft_planes"]

# ``_nrt=False``: numba refuses to compile anything here that would allocate.
_JIT = dict(cache=True, nogil=True, _nrt=False)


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


# --- Batched transforms on split real/imaginary planes (added for the loopback plant,
# ``bpc_rt/audio/mimo_fir.py``): many channels at once, the channel axis innermost, so
# every butterfly is one vectorised loop over the channels. Same tables, same
# conventions as :func:`rfft`/:func:`irfft` above.


@njit(**_JIT, fastmath=True)
def cfft_planes(zr, zi, rev, tw, inverse):
    """In-place complex radix-2 FFT along axis 0 of ``zr + 1j zi`` (both (m, batch)).

    ``rev`` and ``tw`` are an :class:`RfftPlan`'s tables for ``n = 2 m``;
    ``inverse`` conjugates the twiddles (no scaling).
    """
    m, nb = zr.shape
    for i in range(m):
        j = rev[i]
        if j > i:
            for c in range(nb):
                t = zr[i, c]
                zr[i, c] = zr[j, c]
                zr[j, c] = t
                t = zi[i, c]
                zi[i, c] = zi[j, c]
                zi[j, c] = t
    sign = -1.0 if inverse else 1.0
    half = 1
    stride = m // 2
    while half < m:
        for start in range(0, m, 2 * half):
            for k in range(half):
                w = tw[k * stride]
                wr = w.real
                wi = sign * w.imag
                a = start + k
                b = a + half
                for c in range(nb):
                    br = zr[b, c] * wr - zi[b, c] * wi
                    bi = zr[b, c] * wi + zi[b, c] * wr
                    ar = zr[a, c]
                    ai = zi[a, c]
                    zr[a, c] = ar + br
                    zi[a, c] = ai + bi
                    zr[b, c] = ar - br
                    zi[b, c] = ai - bi
        half *= 2
        stride //= 2


@njit(**_JIT, fastmath=True)
def rfft_planes(x, outr, outi, zr, zi, rev, tw, split):
    """Real forward FFT along axis 0 of ``x`` (n, batch): ``outr + 1j outi = rfft(x, axis=0)``.

    ``outr``/``outi`` are (n // 2 + 1, batch), ``zr``/``zi`` (n // 2, batch)
    scratch; ``rev, tw, split`` the tables of ``rfft_plan(n)``.
    """
    m, nb = zr.shape
    for k in range(m):
        for c in range(nb):
            zr[k, c] = x[2 * k, c]
            zi[k, c] = x[2 * k + 1, c]
    cfft_planes(zr, zi, rev, tw, False)
    for c in range(nb):
        outr[0, c] = zr[0, c] + zi[0, c]
        outi[0, c] = 0.0
        outr[m, c] = zr[0, c] - zi[0, c]
        outi[m, c] = 0.0
    for k in range(1, m):
        sr = split[k].real
        si = split[k].imag
        for c in range(nb):
            ar = zr[k, c]
            ai = zi[k, c]
            br = zr[m - k, c]
            bi = -zi[m - k, c]
            er = 0.5 * (ar + br)
            ei = 0.5 * (ai + bi)
            orr = 0.5 * (ai - bi)       # odd = -0.5j (a - b)
            oi = -0.5 * (ar - br)
            outr[k, c] = er + sr * orr - si * oi
            outi[k, c] = ei + sr * oi + si * orr


@njit(**_JIT, fastmath=True)
def irfft_planes(specr, speci, out, zr, zi, rev, tw, split):
    """Real inverse FFT along axis 0: ``out = irfft(specr + 1j speci, n, axis=0)``.

    ``specr``/``speci`` are (n // 2 + 1, batch) (the imaginary parts of the
    first and last bins ignored), ``out`` (n, batch), ``zr``/``zi``
    (n // 2, batch) scratch; ``rev, tw, split`` the tables of ``rfft_plan(n)``.
    """
    m, nb = zr.shape
    for k in range(m):
        sr = split[k].real
        si = -split[k].imag                 # conj(split[k])
        for c in range(nb):
            ar = specr[k, c]
            ai = speci[k, c]
            br = specr[m - k, c]
            bi = -speci[m - k, c]
            if k == 0:
                ai = 0.0
                bi = 0.0
            er = 0.5 * (ar + br)
            ei = 0.5 * (ai + bi)
            dr = 0.5 * (ar - br)
            di = 0.5 * (ai - bi)
            orr = dr * sr - di * si
            oi = dr * si + di * sr
            zr[k, c] = er - oi              # even + 1j odd
            zi[k, c] = ei + orr
    cfft_planes(zr, zi, rev, tw, True)
    scale = 1.0 / m
    for k in range(m):
        for c in range(nb):
            out[2 * k, c] = zr[k, c] * scale
            out[2 * k + 1, c] = zi[k, c] * scale
