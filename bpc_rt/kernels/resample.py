"""Polyphase decimation and interpolation of card blocks, allocation-free.

The histories live in caller-owned arrays (see :mod:`bpc_rt.multirate` for
the sample alignment and :mod:`bpc_rt.audio.multirate_card` for the
bookkeeping); ``h`` is the chain's low-pass at the card's rate, ``r`` the
ratio. A card block need not be a multiple of ``r``: the first kept sample
of a block is at offset ``s0``, and interpolation starts at any phase.
"""

from __future__ import annotations

from numba import njit

from ._jit import FAST

__all__ = ["append_columns", "decimate_block", "interpolate_block", "put_column",
           "shift_columns", "shift_rows", "widen"]


@njit(**FAST)
def decimate_block(card, hist, hrev, r, s0, out, at):
    """Low-pass ``card`` and keep the samples at offsets ``s0, s0 + r, ...``.

    Parameters
    ----------
    card : (T, C) float32 ndarray
        The card's input block.
    hist : (C, N - 1 + T) float64 ndarray
        Each channel's last ``N - 1`` samples first (kept between calls), then scratch.
    hrev : (N,) float64 ndarray
        The low-pass, reversed.
    r, s0 : int
        The ratio; the block offset of the first sample kept.
    out : (K, C) float32 ndarray
        Rows ``at, at + 1, ...`` written, one per sample kept.

    Returns
    -------
    n : int
        Samples kept (rows written).
    """
    nc, ch = card.shape
    n = hrev.shape[0]
    count = 0 if s0 >= nc else (nc - 1 - s0) // r + 1
    for c in range(ch):
        row = hist[c]
        for t in range(nc):
            row[n - 1 + t] = card[t, c]
        for k in range(count):
            s = s0 + k * r
            w = row[s:s + n]          # a view: its index needs no wrap-around, and vectorises
            acc = 0.0
            for i in range(n):
                acc += hrev[i] * w[i]
            out[at + k, c] = acc
        for i in range(n - 1):
            row[i] = row[nc + i]
    return count


@njit(**FAST)
def interpolate_block(yh, poly, col, p0, card, acc):
    """Card samples from control samples: ``card[j] = r sum_q h[q r + p] y[m - q]``
    for the ``j``-th card sample at phase ``p`` after control sample ``m``.

    Parameters
    ----------
    yh : (C, W) float64 ndarray
        Control samples by channel, oldest first (not modified).
    poly : (Q, r) float64 ndarray
        ``poly[Q - 1 - q, p] = r h[q r + p]`` (zero past the filter's end).
    col, p0 : int
        The column of ``m`` and the phase ``p`` of the block's first card sample
        (``col >= Q - 1``); ``m`` advances when ``p`` wraps to 0.
    card : (T, C) float32 ndarray
        Written.
    acc : (r,) float64 ndarray
        Scratch: the ``r`` phases of one ``m``, summed together.
    """
    nq, r = poly.shape
    nt, ch = card.shape
    for c in range(ch):
        row = yh[c]
        j, m, p = 0, col, p0
        while j < nt:
            w = row[m - (nq - 1):m + 1]
            for k in range(r):
                acc[k] = 0.0
            for q in range(nq):
                v = w[q]
                taps = poly[q]
                for k in range(r):
                    acc[k] += taps[k] * v
            while p < r and j < nt:
                card[j, c] = acc[p]
                p += 1
                j += 1
            p = 0
            m += 1


@njit(**FAST)
def append_columns(yh, block, col):
    """``yh[:, col + i] = block[i, :]`` for every row ``i`` of ``block`` ((B, C))."""
    for i in range(block.shape[0]):
        for c in range(block.shape[1]):
            yh[c, col + i] = block[i, c]


@njit(**FAST)
def shift_columns(yh, s, n):
    """Columns ``s .. s + n`` of ``yh`` moved to ``0 .. n`` (the rest left as it was)."""
    for c in range(yh.shape[0]):
        row = yh[c]
        for i in range(n):
            row[i] = row[s + i]


@njit(**FAST)
def shift_rows(a, s, n):
    """Rows ``s .. s + n`` of ``a`` moved to ``0 .. n``."""
    for i in range(n):
        for c in range(a.shape[1]):
            a[i, c] = a[s + i, c]


@njit(**FAST)
def widen(card, col, out):
    """``out[:, :C] = card`` ((T, C)) and ``out[:, C] = col`` ((T,))."""
    nt, ch = card.shape
    for t in range(nt):
        for c in range(ch):
            out[t, c] = card[t, c]
        out[t, ch] = col[t]


@njit(**FAST)
def put_column(out, k, col):
    """``out[:, k] = col``."""
    for t in range(out.shape[0]):
        out[t, k] = col[t]
