"""The simulated card's acoustics: a streaming MIMO FIR filter, one block at a time.

``PartitionedFir(h, block)`` filters ``n_in`` input channels through the FIR
matrix ``h`` of shape ``(n_out, n_in, N)`` (channels first, time last)::

    out[o, n] = sum_i sum_t h[o, i, t] * x_i(n - t)

with the input history carried across calls, every call a block of exactly
``block`` samples (the card's). Uniformly partitioned overlap-save with the
block as partition (:mod:`bpc_rt.kernels.fir`): exact to rounding against
direct convolution, no added latency, nothing allocated per block.
"""

from __future__ import annotations

import numpy as np

from ..kernels.fft import rfft_plan
from ..kernels.fir import fir_block

__all__ = ["PartitionedFir"]


class PartitionedFir:
    """A streaming MIMO FIR of fixed block length (see the module docstring).

    Parameters
    ----------
    h : array_like, shape (n_out, n_in, N)
        Impulse responses, finite. Copied.
    block : int
        The samples of every :meth:`process` call, >= 1.
    dtype : float32 (default) or float64
        Of the spectra and their products (the FFTs are in float64).
    """

    def __init__(self, h, block: int, dtype=np.float32):
        h = np.asarray(h, dtype=np.float64)
        if h.ndim != 3 or min(h.shape) < 1:
            raise ValueError(f"h must have shape (n_out, n_in, N) with all sizes >= 1, "
                             f"got {h.shape}")
        if not np.all(np.isfinite(h)):
            raise ValueError("h contains NaN or inf")
        block = int(block)
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype}")
        self.n_out, self.n_in, self.n_taps = h.shape
        self.block = block
        self.n_parts = -(-self.n_taps // block)
        self.nfft = max(4, 1 << (2 * block - 1).bit_length())
        nbin = self.nfft // 2 + 1
        parts = np.zeros((self.n_parts * block, self.n_out, self.n_in))
        parts[:self.n_taps] = np.moveaxis(h, 2, 0)
        parts = parts.reshape(self.n_parts, block, self.n_out, self.n_in)
        spec = np.fft.rfft(parts, n=self.nfft, axis=1)          # (K, nbin, n_out, n_in)
        spec = np.moveaxis(spec, 0, 2).reshape(nbin, self.n_out, self.n_parts * self.n_in)
        self._hr = np.ascontiguousarray(spec.real, self.dtype)  # (nbin, n_out, K n_in)
        self._hi = np.ascontiguousarray(spec.imag, self.dtype)
        plan = rfft_plan(self.nfft)
        self._tables = (plan.rev, plan.tw, plan.split)
        self._win = np.zeros((self.n_in, self.nfft))
        self._xr = np.zeros((nbin, 2 * self.n_parts * self.n_in), self.dtype)
        self._xi = np.zeros_like(self._xr)
        self._head = np.zeros(1, np.int64)
        self._yr = np.zeros((nbin, self.n_out), self.dtype)
        self._yi = np.zeros_like(self._yr)
        self._spec = plan.spectrum()
        self._frame = np.zeros(self.nfft)
        self._work = plan.work()

    def process(self, x, out):
        """Filter one block: ``x`` (n_in, block) -> ``out`` (n_out, block), in place;
        any float dtype and strides. Returns ``out``."""
        if x.shape != (self.n_in, self.block):
            raise ValueError(f"x must have shape ({self.n_in}, {self.block}), got {x.shape}")
        if out.shape != (self.n_out, self.block):
            raise ValueError(f"out must have shape ({self.n_out}, {self.block}), "
                             f"got {out.shape}")
        fir_block(x, out, self._win, self._xr, self._xi, self._hr, self._hi,
                  self._head, self._yr, self._yi, self._spec, self._frame, self._work,
                  *self._tables)
        return out

    def reset(self) -> None:
        """Forget the input history (as if all past input were zero)."""
        self._win[:] = 0.0
        self._xr[:] = 0.0
        self._xi[:] = 0.0
