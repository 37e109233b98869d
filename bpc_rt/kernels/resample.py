"""Polyphase decimation and interpolation of card blocks, allocation-free.

Both keep their channels' history in caller-owned arrays (see
:mod:`bpc_rt.multirate` for the sample alignment); ``h`` is the chain's
low-pass at the card's rate, ``R`` the ratio, the card's block ``R B``.
"""

from __future__ import annotations

from numba import njit

from ._jit import FAST

__all__ = ["decimate_block", "interpolate_block"]


@njit(**FAST)
def decimate_block(card, hist, hrev, r, out):
    """Low-pass and keep one sample in ``r``.

    Parameters
    ----------
    card : (R B, C) float32 ndarray
        The card's input block.
    hist : (C, N - 1 + R B) float64 ndarray
        Each channel's last ``N - 1`` samples first (kept between calls), then scratch.
    hrev : (N,) float64 ndarray
        The low-pass, reversed.
    r : int
    out : (B, C) float32 ndarray
        Written: control sample ``k`` is the filter's output at card sample ``k r + r - 1``.
    """
    nc = card.shape[0]
    ch = card.shape[1]
    n = hrev.shape[0]
    nb = out.shape[0]
    for c in range(ch):
        row = hist[c]
        for t in range(nc):
            row[n - 1 + t] = card[t, c]
        for k in range(nb):
            s = k * r + r - 1
            acc = 0.0
            for i in range(n):
                acc += hrev[i] * row[s + i]
            out[k, c] = acc
        for i in range(n - 1):
            row[i] = row[nc + i]


@njit(**FAST)
def interpolate_block(ctl, hist, poly, card):
    """Put control samples on the card's grid and low-pass them (gain ``r``).

    Parameters
    ----------
    ctl : (B, C) float32 ndarray
        The control-rate output block.
    hist : (C, Q - 1 + B) float64 ndarray
        Each channel's last ``Q - 1`` control samples first (kept), then scratch.
    poly : (r, Q) float64 ndarray
        ``poly[p, Q - 1 - q] = r h[q r + p]`` (zero past the filter's end).
    card : (r B, C) float32 ndarray
        Written: card sample ``m r + p`` is ``r sum_q h[q r + p] ctl[m - q]``.
    """
    r, nq = poly.shape
    nb = ctl.shape[0]
    ch = ctl.shape[1]
    for c in range(ch):
        row = hist[c]
        for k in range(nb):
            row[nq - 1 + k] = ctl[k, c]
        for m in range(nb):
            for p in range(r):
                acc = 0.0
                taps = poly[p]
                for q in range(nq):
                    acc += taps[q] * row[m + q]
                card[m * r + p, c] = acc
        for i in range(nq - 1):
            row[i] = row[nb + i]
