"""The simulated card's acoustics: a streaming MIMO FIR filter, one block at a time.

``PartitionedFir(h, block)`` filters ``n_in`` input channels through the FIR
matrix ``h`` of shape ``(n_out, n_in, N)`` (channels first, time last)::

    out[o, n] = sum_i sum_t h[o, i, t] * x_i(n - t)

with the input history carried across calls, every call a block of exactly
``block`` samples (the card's). Partitioned overlap-save in two stages
(:mod:`bpc_rt.kernels.fir`): a head of partitions of one block, and for long
paths a tail of longer partitions run every few blocks. Exact to rounding
against direct convolution, no latency beyond the block, nothing allocated
per block.
"""

from __future__ import annotations

import numpy as np

from ..kernels.fft import rfft_plan
from ..kernels.fir import fir_block

__all__ = ["PartitionedFir", "tail_length"]


def _fft_len(p: int) -> int:
    return max(4, 1 << (2 * p - 1).bit_length())


def _flops(n_in: int, n_out: int, n_taps: int, p: int) -> float:
    """Arithmetic per step of a stage of partitions of ``p`` taps over ``n_taps`` taps:
    its transforms and its products."""
    n = _fft_len(p)
    parts = -(-n_taps // p)
    return 2.5 * n * np.log2(n) * (n_in + n_out) + 8.0 * parts * (n // 2 + 1) * n_in * n_out


def tail_length(n_in: int, n_out: int, n_taps: int, block: int) -> int:
    """The head's length ``T`` (a multiple of ``block``; the tail's partition) that needs
    the least arithmetic per block by :func:`_flops`' count, or 0: the head alone."""
    best, best_t = _flops(n_in, n_out, n_taps, block), 0
    t = 2 * block
    while t < n_taps:
        cost = (_flops(n_in, n_out, t, block)
                + _flops(n_in, n_out, n_taps - t, t) * block / t)
        if cost < best:
            best, best_t = cost, t
        t *= 2
    return best_t


class _Stage:
    """One stage's spectra, ring and scratch: partitions of ``p`` taps over ``h``."""

    def __init__(self, h, p: int, dtype):
        n_out, n_in, n_taps = h.shape
        self.n = _fft_len(p)
        nbin = self.n // 2 + 1
        k = max(1, -(-n_taps // p)) if n_taps else 0
        parts = np.zeros((k * p, n_out, n_in))
        parts[:n_taps] = np.moveaxis(h, 2, 0)
        spec = np.fft.rfft(parts.reshape(k, p, n_out, n_in), n=self.n, axis=1)
        spec = np.moveaxis(spec, 0, 2).reshape(nbin, n_out, k * n_in)
        plan = rfft_plan(self.n)
        self.arrays = (np.zeros((n_in, self.n)),                       # win
                       np.zeros((nbin, 2 * k * n_in), dtype),          # xr
                       np.zeros((nbin, 2 * k * n_in), dtype),          # xi
                       np.ascontiguousarray(spec.real, dtype),         # hr
                       np.ascontiguousarray(spec.imag, dtype),         # hi
                       np.zeros(1, np.int64),                          # ring
                       np.zeros((nbin, n_out), dtype), np.zeros((nbin, n_out), dtype),
                       plan.spectrum(), np.zeros(self.n), plan.work(),
                       plan.rev, plan.tw, plan.split)

    def reset(self) -> None:
        for a in self.arrays[:3]:
            a[:] = 0.0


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
    head : int, optional
        The head's length in taps, a multiple of ``block`` of at least twice it, or 0
        for the head alone; default :func:`tail_length`'s.
    """

    def __init__(self, h, block: int, dtype=np.float32, head: int | None = None):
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
        t = tail_length(self.n_in, self.n_out, self.n_taps, block) if head is None else head
        if t and (t % block or t < 2 * block or t >= self.n_taps):
            raise ValueError(f"head must be 0 or a multiple of the block ({block}) from "
                             f"{2 * block} to below the taps ({self.n_taps}), got {t}")
        self.head_taps = t or self.n_taps
        self._head = _Stage(h[:, :, :self.head_taps], block, self.dtype)
        self._tail = _Stage(h[:, :, t:] if t else h[:, :, :0], max(t, 1), self.dtype)
        self._ahead = np.zeros((self.n_out, max(t, 1)))
        self._step = np.zeros(1, np.int64)
        self.n_parts = -(-self.head_taps // block) + (-(-(self.n_taps - t) // t) if t else 0)

    def process(self, x, out):
        """Filter one block: ``x`` (n_in, block) -> ``out`` (n_out, block), in place;
        any float dtype and strides. Returns ``out``."""
        if x.shape != (self.n_in, self.block):
            raise ValueError(f"x must have shape ({self.n_in}, {self.block}), got {x.shape}")
        if out.shape != (self.n_out, self.block):
            raise ValueError(f"out must have shape ({self.n_out}, {self.block}), "
                             f"got {out.shape}")
        fir_block(x, out, self._head.arrays, self._tail.arrays, self._ahead, self._step)
        return out

    def reset(self) -> None:
        """Forget the input history (as if all past input were zero)."""
        self._head.reset()
        self._tail.reset()
        self._ahead[:] = 0.0
        self._step[:] = 0
