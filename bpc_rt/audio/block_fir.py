"""Streaming MIMO FIR filter by blocks: the real-time plant of ``tools/jack_plant.py``.

This was ``MimoFir`` until issue 14; :class:`bpc_rt.audio.mimo_fir.MimoFir`
replaced it in the loopback card because its output depends on the block
size (through ``nfft``) and its FFT allocates. It stays for the JACK plant,
whose block is the JACK period (fixed for a run), where it costs less than
the zero-latency partitioned filter at large blocks (one FFT of about
``N + B`` per block against one per level; ``tools/bench_plant.py``).

``BlockFir(h, max_block)`` filters ``n_in`` input channels through the FIR
matrix ``h`` of shape ``(n_out, n_in, N)`` (channels first, time last)::

    out[o, n] = sum_i sum_t h[o, i, t] * x_i(n - t)

with the input history carried across calls, so that splitting a signal
into blocks of any sizes (each ``<= max_block``) gives the same output as
filtering it in one piece.  It is the acoustic plant of the in-process
loopback simulation and of ``tools/jack_plant.py``.

Method: overlap-save with one FFT partition.  Every block the last
``nfft`` input samples of each channel (``nfft`` = the smallest fast FFT
length ``>= N + max_block - 1``) are transformed, multiplied by the
precomputed transfer matrix in the frequency domain, and transformed back;
the last ``B`` samples of the inverse transform are the exact linear
convolution output.  (o, i) pairs whose taps are all zero are skipped.

Measured on the development machine (2-core Xeon with AVX-512, numpy 2.4
FFT, numba 0.68) at ``n_out=34, n_in=31, N=256, B=32``, float64, median time
per block: this method 0.15-0.16 ms with all 1054 pairs active, 0.14-0.15 ms with
the project's sparsity (992 pairs), about 1 % of the 15.6 ms block period at
2048 Hz (``python -m bpc_rt.audio.block_fir`` repeats this measurement).  In
prototypes at the same sizes, direct time-domain numba kernels took 3.9 to
5.4 ms (25-34 % of the period), a numba Toeplitz fill plus one BLAS product
0.45 ms, and this method with interleaved complex arithmetic and nfft=512
0.36 ms.  The cost is dominated by streaming the frequency-domain transfer
matrix (``n_pairs * (nfft // 2 + 1)`` complex values, 2.4 MB here) through
the cache; float32 (``dtype=np.float32``) measured 0.10 ms.

Allocation: the numba kernels (shift-in, complex multiply-accumulate,
copy-out) write into arrays preallocated here and in the caller's ``out``;
the FFTs are numpy's (``numpy.fft.rfft``/``irfft`` with ``out=``), which
write into preallocated arrays too but allocate pocketfft's internal scratch
memory on each call, and, as any Python code, create small Python objects.
So ``process`` allocates no array data of its own per block, but it is not
strictly allocation-free.  Accuracy: float64 results agree with direct
convolution to about 1e-15 relative to the size of the signals in the
current ``nfft``-sample window.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .. import kernels  # noqa: F401 - numba's set-up before the first @njit
from scipy.fft import next_fast_len

from .mimo_fir import check_block, check_fir

__all__ = ["BlockFir"]


@njit(cache=True, nogil=True)
def _push(win, x, nb):
    """Shift each row of ``win`` left by ``nb`` and append ``x[:, :nb]``."""
    n_in, nfft = win.shape
    keep = nfft - nb
    for i in range(n_in):
        for j in range(keep):
            win[i, j] = win[i, j + nb]
        for j in range(nb):
            win[i, keep + j] = x[i, j]


@njit(cache=True, nogil=True, fastmath=True)
def _cmac(hr, hi, xf, xr, xi, yr, yi, yf, po, pi):
    """yf[o] = sum over active pairs (o, i) of H[o, i] * xf[i], bin by bin.

    ``hr``/``hi`` hold the transfer matrix split into real and imaginary
    planes (n_pairs, K); ``xr``/``xi``/``yr``/``yi`` are scratch planes.
    """
    n_in, nbin = xf.shape
    for i in range(n_in):
        for k in range(nbin):
            xr[i, k] = xf[i, k].real
            xi[i, k] = xf[i, k].imag
    yr[:, :] = 0.0
    yi[:, :] = 0.0
    for p in range(po.size):
        o = po[p]
        i = pi[p]
        for k in range(nbin):
            a = hr[p, k]
            b = hi[p, k]
            c = xr[i, k]
            d = xi[i, k]
            yr[o, k] += a * c - b * d
            yi[o, k] += a * d + b * c
    for o in range(yf.shape[0]):
        for k in range(nbin):
            yf[o, k] = yr[o, k] + 1j * yi[o, k]


@njit(cache=True, nogil=True)
def _tail(yb, out, nb):
    """out[:, :nb] = the last ``nb`` samples of each row of ``yb``."""
    n_out, nfft = yb.shape
    off = nfft - nb
    for o in range(n_out):
        for j in range(nb):
            out[o, j] = yb[o, off + j]


class BlockFir:
    """Streaming MIMO FIR filter by blocks (overlap-save FFT, zero pairs skipped).

    Parameters
    ----------
    h : array_like, shape (n_out, n_in, N)
        Impulse responses, channels first, time last.  Copied.
    max_block : int
        Largest block length ``B`` that ``process`` will be given.
    dtype : numpy float dtype
        Precision of the computation: float64 (default) or float32.
    skip_zero_pairs : bool
        Skip the (o, i) pairs whose taps are all zero (default).  False
        computes every pair; the result is the same (for tests).

    Attributes
    ----------
    n_out, n_in, n_taps, max_block, dtype
    nfft : int
        FFT length used (>= n_taps + max_block - 1).
    pairs : ndarray, shape (n_pairs, 2)
        The (o, i) pairs that are not all-zero, the only ones computed.
    """

    def __init__(self, h, max_block: int, dtype=np.float64, skip_zero_pairs: bool = True):
        h, max_block = check_fir(h, max_block)
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
            raise ValueError(f"dtype must be float64 or float32, got {self.dtype}")
        cdtype = np.complex128 if self.dtype == np.float64 else np.complex64

        self.n_out, self.n_in, self.n_taps = h.shape
        self.max_block = max_block
        self.nfft = next_fast_len(self.n_taps + max_block - 1, real=True)
        nbin = self.nfft // 2 + 1

        active = np.any(h != 0, axis=2) if skip_zero_pairs else np.ones(h.shape[:2], bool)
        po, pi = np.nonzero(active)
        self._po = po.astype(np.int64)
        self._pi = pi.astype(np.int64)
        self.pairs = np.stack([self._po, self._pi], axis=1)
        hf = np.fft.rfft(np.asarray(h, dtype=np.float64)[po, pi], n=self.nfft, axis=-1)
        self._hr = np.ascontiguousarray(hf.real, dtype=self.dtype)
        self._hi = np.ascontiguousarray(hf.imag, dtype=self.dtype)

        self._win = np.zeros((self.n_in, self.nfft), self.dtype)
        self._xf = np.zeros((self.n_in, nbin), cdtype)
        self._xr = np.zeros((self.n_in, nbin), self.dtype)
        self._xi = np.zeros((self.n_in, nbin), self.dtype)
        self._yr = np.zeros((self.n_out, nbin), self.dtype)
        self._yi = np.zeros((self.n_out, nbin), self.dtype)
        self._yf = np.zeros((self.n_out, nbin), cdtype)
        self._yb = np.zeros((self.n_out, self.nfft), self.dtype)

    @property
    def n_pairs(self) -> int:
        return int(self._po.size)

    def reset(self) -> None:
        """Forget the input history (as if all past input were zero)."""
        self._win[:] = 0.0

    def process(self, x, out):
        """Filter one block: ``x`` (n_in, B) -> ``out`` (n_out, B), in place.

        ``B`` may change between calls (1 <= B <= max_block).  ``x`` and
        ``out`` may be any float dtype and any strides (e.g. the transpose of
        a (B, channels) audio buffer).  Returns ``out``.
        """
        nb = check_block(x, out, self.n_in, self.n_out, self.max_block)
        if nb == 0:
            return out
        _push(self._win, x, nb)
        if self._po.size == 0:
            out[...] = 0.0
            return out
        np.fft.rfft(self._win, axis=1, out=self._xf)
        _cmac(self._hr, self._hi, self._xf, self._xr, self._xi, self._yr, self._yi,
              self._yf, self._po, self._pi)
        np.fft.irfft(self._yf, n=self.nfft, axis=1, out=self._yb)
        _tail(self._yb, out, nb)
        return out


def _benchmark(n_blocks: int = 2000) -> None:
    """Median time per block at the project's sizes (34 x 31 x 256, B = 32)."""
    import time

    n_out, n_in, n_taps, block, fs = 34, 31, 256, 32, 2048.0
    rng = np.random.default_rng(1)
    sparse = np.zeros((n_out, n_in, n_taps))
    sparse[:32, :30] = rng.standard_normal((32, 30, n_taps))
    sparse[:30, 30] = rng.standard_normal((30, n_taps))
    sparse[32, 30, 3] = sparse[33, 30, 7] = 1.0
    cases = [("dense", rng.standard_normal((n_out, n_in, n_taps))), ("sparse", sparse)]
    x = rng.standard_normal((n_in, block))
    out = np.zeros((n_out, block))
    for name, h in cases:
        for dtype in (np.float64, np.float32):
            fir = BlockFir(h, block, dtype=dtype)
            fir.process(x, out)
            t = np.empty(n_blocks)
            for k in range(n_blocks):
                t0 = time.perf_counter()
                fir.process(x, out)
                t[k] = time.perf_counter() - t0
            med = np.median(t) * 1e3
            print(f"{name:6s} {np.dtype(dtype).name}: {fir.n_pairs} pairs, nfft {fir.nfft}: "
                  f"median {med:.3f} ms, p99 {np.percentile(t, 99) * 1e3:.3f} ms per block "
                  f"({100 * med / (1e3 * block / fs):.1f} % of the block period)")


if __name__ == "__main__":
    _benchmark()
