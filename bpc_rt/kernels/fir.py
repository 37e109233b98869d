"""The loopback plant's kernel: a MIMO FIR by uniformly partitioned overlap-save.

One call filters one block of ``B`` samples of every input through the FIR
matrix ``h[o, i, t]``. The taps are cut into ``K`` partitions of ``B`` taps;
partition ``k``'s spectrum multiplies the spectrum of the input window of
``k`` blocks ago, the products of all partitions and inputs are summed per
output, and one inverse transform gives the block's output. The FFT length is
a power of two of at least ``2 B``, so the last ``B`` samples of the circular
convolution are the linear one: the output is exact to rounding, with no
latency beyond the block.

The input spectra are kept newest first in a ring written twice (slots ``p``
and ``p + K``), so that the ``K`` most recent are one contiguous run and each
output's bin is one dot product of length ``K n_in``, which the compiler
vectorises.
"""

from __future__ import annotations

from numba import njit

from .fft import irfft, rfft

__all__ = ["fir_block"]


@njit(cache=True, nogil=True, fastmath=True)
def _products(yr, yi, xr, xi, hr, hi, p):
    """``y[b, o] = sum_j h[b, o, j] x[b, p n_in + j]`` (complex, as split planes)."""
    nbin, n_out, nj = hr.shape
    for b in range(nbin):
        ur, ui = xr[b, p:], xi[b, p:]
        for o in range(n_out):
            gr, gi = hr[b, o], hi[b, o]
            sr = gr[0] * 0          # of the planes' own dtype
            si = sr
            for j in range(nj):
                sr += gr[j] * ur[j] - gi[j] * ui[j]
                si += gr[j] * ui[j] + gi[j] * ur[j]
            yr[b, o] = sr
            yi[b, o] = si


@njit(cache=True, nogil=True)
def fir_block(x, out, win, xr, xi, hr, hi, head, yr, yi, spec, frame, work, rev, tw, split):
    """Filter one block: ``x`` (n_in, B) in, ``out`` (n_out, B) written.

    ``win`` (n_in, n): the last ``n`` input samples of every input (``n`` the FFT
    length). ``xr``, ``xi`` (n // 2 + 1, 2 K n_in): the ring of their spectra, by bin,
    the newest first from slot ``head[0]`` (this call moves it back one slot).
    ``hr``, ``hi`` (n // 2 + 1, n_out, K n_in): the partitions' spectra, partition
    major. ``yr``, ``yi`` (n // 2 + 1, n_out), ``spec``, ``frame``, ``work``: scratch;
    ``rev``, ``tw``, ``split``: the tables of ``rfft_plan(n)``.
    """
    n_in, nb = x.shape
    n_out = out.shape[0]
    n = win.shape[1]
    nbin = n // 2 + 1
    n_parts = hr.shape[2] // n_in
    p = head[0] - 1
    if p < 0:
        p += n_parts
    head[0] = p
    for i in range(n_in):
        w = win[i]
        for j in range(n - nb):
            w[j] = w[j + nb]
        for j in range(nb):
            w[n - nb + j] = x[i, j]
        rfft(w, spec, work, rev, tw, split)
        for b in range(nbin):
            re, im = spec[b].real, spec[b].imag
            xr[b, p * n_in + i] = re
            xi[b, p * n_in + i] = im
            xr[b, (p + n_parts) * n_in + i] = re
            xi[b, (p + n_parts) * n_in + i] = im
    _products(yr, yi, xr, xi, hr, hi, p * n_in)
    for o in range(n_out):
        for b in range(nbin):
            spec[b] = complex(yr[b, o], yi[b, o])
        irfft(spec, frame, work, rev, tw, split)
        for j in range(nb):
            out[o, j] = frame[n - nb + j]
