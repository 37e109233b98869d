"""The loopback plant's kernel: a MIMO FIR by partitioned overlap-save, in two stages.

One call filters one block of ``B`` samples of every input through the FIR
matrix ``h[o, i, t]``. A stage cuts its taps into ``K`` partitions of ``P``
taps; partition ``k``'s spectrum multiplies the spectrum of the input window of
``k`` steps ago, the products of all partitions and inputs are summed per
output, and one inverse transform gives ``P`` output samples. The FFT length
is a power of two of at least ``2 P``, so those samples of the circular
convolution are the linear one: exact to rounding.

The head stage (``P = B``, taps ``[0, T)``) runs every block and gives the
block's output with no latency. The tail stage (``P = T = m B``, taps ``[T,
N)``) runs once every ``m`` blocks, at the block that completes ``T`` new
samples, and gives the next ``T`` output samples ahead of time (they need
inputs ``T`` or more samples old only); each block adds its share. A long
path so costs far fewer products per sample than with the head's partitions
alone.

A stage keeps its input spectra newest first in a ring written twice (slots
``p`` and ``p + K``), so that the ``K`` most recent are one contiguous run and
each output's bin is one dot product of length ``K n_in``, which the compiler
vectorises.
"""

from __future__ import annotations

from numba import njit

from ._jit import KERNEL
from .fft import irfft, rfft

__all__ = ["fir_block"]


@njit(**KERNEL, fastmath=True)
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


@njit(**KERNEL)
def _push(win, x):
    """Shift every row of ``win`` left by ``x``'s length and append ``x``'s row."""
    n_in, nb = x.shape
    n = win.shape[1]
    for i in range(n_in):
        w = win[i]
        for j in range(n - nb):
            w[j] = w[j + nb]
        for j in range(nb):
            w[n - nb + j] = x[i, j]


@njit(**KERNEL)
def _stage(win, xr, xi, hr, hi, ring, yr, yi, spec, frame, work, rev, tw, split, out):
    """One step of a stage: the window's spectra into the ring (moving ``ring[0]`` back
    a slot), the products, and the last ``out.shape[1]`` samples of each output's
    inverse transform into ``out``."""
    n_in, n = win.shape
    nbin = n // 2 + 1
    n_parts = hr.shape[2] // n_in
    p = ring[0] - 1
    if p < 0:
        p += n_parts
    ring[0] = p
    for i in range(n_in):
        rfft(win[i], spec, work, rev, tw, split)
        for b in range(nbin):
            re, im = spec[b].real, spec[b].imag
            xr[b, p * n_in + i] = re
            xi[b, p * n_in + i] = im
            xr[b, (p + n_parts) * n_in + i] = re
            xi[b, (p + n_parts) * n_in + i] = im
    _products(yr, yi, xr, xi, hr, hi, p * n_in)
    n_out, m = out.shape
    for o in range(n_out):
        for b in range(nbin):
            spec[b] = complex(yr[b, o], yi[b, o])
        irfft(spec, frame, work, rev, tw, split)
        for j in range(m):
            out[o, j] = frame[n - m + j]


@njit(**KERNEL)
def fir_block(x, out, head, tail, ahead, step):
    """Filter one block: ``x`` (n_in, B) in, ``out`` (n_out, B) written.

    ``head`` and ``tail``: each stage's ``(win, xr, xi, hr, hi, ring, yr, yi, spec,
    frame, work, rev, tw, split)``: ``win`` (n_in, n) its last ``n`` input samples
    (``n`` its FFT length), ``xr``, ``xi`` (n // 2 + 1, 2 K n_in) the ring of their
    spectra by bin, newest first from slot ``ring[0]``, ``hr``, ``hi`` (n // 2 + 1,
    n_out, K n_in) its partitions' spectra, partition major, then scratch and the
    tables of ``rfft_plan(n)``. A tail of no partitions is not run. ``ahead`` (n_out,
    T): the tail's outputs for the blocks to come; ``step[0]`` the block's index
    within them, which this call advances.
    """
    nb = x.shape[1]
    _push(head[0], x)
    _stage(*head, out)
    if tail[3].shape[2] == 0:
        return
    _push(tail[0], x)
    k = step[0]
    for o in range(out.shape[0]):
        for j in range(nb):
            out[o, j] += ahead[o, k * nb + j]
    k += 1
    if k * nb == ahead.shape[1]:
        _stage(*tail, ahead)
        k = 0
    step[0] = k
