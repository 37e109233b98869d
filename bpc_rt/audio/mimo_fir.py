"""Streaming multi-input multi-output FIR filter, exact and independent of the block size.

``MimoFir(h, max_block)`` filters ``n_in`` input channels through the FIR
matrix ``h`` of shape ``(n_out, n_in, N)`` (channels first, time last)::

    out[o, n] = sum_i sum_t h[o, i, t] * x_i(n - t)

with the input history carried across calls. It is the acoustic plant of the
in-process loopback card (``tools/jack_plant.py``, whose block is the JACK
period, uses the block method :class:`bpc_rt.audio.block_fir.BlockFir`).

Method: non-uniformly partitioned convolution scheduled by absolute sample
index, so that the output is bit-for-bit the same for any split of the input
into blocks (``np.array_equal``, not merely close; ``max_block`` only sizes
buffers):

* the first ``P`` taps of every path (``P`` = ``partition``, a power of two
  chosen from ``N`` alone, never from the card's block) are applied directly:
  each output sample gathers ``sum_t sum_i h[:, i, t] x_i(n - t)`` from the
  input ring, vectorised over the outputs, taps in fours, four samples
  sharing each read of the head taps;
* the taps from ``P`` on form levels of block ``b = P, 2P, 4P, ...`` (taps
  ``[b, 2b)``, the last level running to ``N``; ``parts = K`` partitions per
  level make the blocks grow ``K + 1`` times), each a uniformly partitioned
  overlap-save of FFT length ``2b``. At every multiple ``n`` of ``b`` the
  level's contribution to the outputs ``[n, n + b)`` is computed from the
  spectra of input windows ending at ``n``: taps ``>= b`` need only inputs
  that have arrived, so there is no added latency. The boundaries that fall
  in one card block are computed together at its start (its inputs are all
  in), reading each transfer function once for all of them, and added into
  one output ring;
* the top level is two blocks late (``MimoFir.LATE_LEVELS``): its taps
  ``[s, 2s)`` in two partitions of ``b = s / 2``, so that the output block of
  its boundary ``(m + 1) b`` needs only spectra up to ``m b``, and is computed
  at ``m b`` with that spectrum (an event a block ahead of its outputs). At a
  card block shorter than ``b`` none of its events are needed by the block
  they fall in, and they all go to the run-ahead part below.

A block's work splits in two (:func:`run_now`, :func:`run_ahead`; ``_run``
and ``process`` do both): the levels' boundaries inside the block whose
outputs it needs, and the head, and the levels' work at its last boundary
and the late level's events inside it, which only add to later outputs and
may run at any time before the next block (the loopback card runs them in a
thread beside the engine's callback).
:func:`run_now` splits again, between two threads: the levels' boundaries
inside the block (:func:`levels_now`) and the head (:func:`head`), which
reads only the input ring; :func:`combine` adds them. Where the other levels'
boundaries inside a block outweigh the head (:meth:`MimoFir.split_pays`; blocks of 36 or
48, not 32, for levels of 16, 32, ...), the smallest level's go with the head
(:func:`low_now`, into a ring of its own that :func:`combine` adds: the same bits).
Every sample receives
its terms in one order whatever the blocks: the levels' parts from the
largest level down (a sample's boundary in a larger level is never later
than in a smaller one, and a card block runs its levels largest first), then
the direct part; and every level's FFT runs at a fixed
absolute sample index on the same window with the same code. Per sample and
per path the work is ``P`` multiply-adds plus about one complex
multiply-add per level (``log2(N / P)`` levels), and the FFTs.

Layout, for the vector units: every channel axis is innermost and padded to
8 lanes. The FFTs are :mod:`bpc_rt.audio.lane_fft`'s (batched over the
channels, radix 4 with the first two stages fused into the bit-reversed
gather, per-stage twiddle tables), on 2-D arrays indexed by rows so that
numba vectorises the lanes; the spectral products are, per bin and output, dot products over the
input lanes (no stores in the inner loop). Inputs whose head taps are all
zero, and outputs whose taps in a level are all zero, are skipped.
What it costs (``tools/bench_plant.py``, figures in its docstring): at 256
taps and blocks of 32 the transfer functions (4 MB) do not fit the 2 MB L2
cache, and their streaming sets the floor of the spectral products.

Allocation: ``process`` is one jitted call (``_run``, ``_nrt=False``: numba
refuses to compile anything that would allocate) on arrays allocated here.
The kernels' numba cache key holds a hash of ``lane_fft.py`` (numba's disk
cache checks a function's own file only). Accuracy: float64 results agree
with direct convolution to about 1e-15 relative to the signals' size
(``tests/test_mimo_fir.py`` holds 1e-12); ``dtype=float32`` computes
everything in float32 (its constants too) to about 1e-7 (the test holds
2e-6), still bit-for-bit the same for any block split. Lanes are padded to
``LANE_BYTES`` (one AVX-512 vector: 8 float64 or 16 float32).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numba import njit

from ..kernels._stamp import files_stamp
from .lane_fft import forward, inverse_add, tables

__all__ = ["MimoFir", "default_partition", "check_fir", "check_block"]

LANE_BYTES = 64     # channel axes padded to a multiple of this many bytes (one AVX-512 vector)


def default_partition(n_taps: int) -> int:
    """The direct-convolution length ``P`` used for filters of ``n_taps`` taps.

    16, or a filter of at most 16 taps convolved directly as a whole (the
    power of two >= ``n_taps``). Chosen from ``tools/bench_plant.py
    --partitions 8,32`` (33 x 31 paths, mean time per block, one run, load
    1.5-2): at 256 taps and blocks of 32, P = 8, 16, 32 gave 0.217, 0.202,
    0.208 ms; at 1024 taps and blocks of 256, 2.37, 2.09, 2.22 ms (within
    about 5 % of each other in other runs).
    """
    n_taps = int(n_taps)
    return max(2, 1 << (n_taps - 1).bit_length()) if n_taps <= 16 else 16


def default_parts(n_taps: int) -> int:
    """Partitions per FFT level (each level's block grows ``parts + 1`` times): 1.

    One partition per level (blocks doubling) measured tied with 3 (blocks
    growing 4 times) at 256 and 1024 taps, within about 5 % either way
    (``MimoFir(h, B, parts=3)`` timed side by side on the plants of
    ``tools/bench_plant.py``); doubling needs no more transfer functions.
    """
    return 1


# Plans of fewer levels (N <= 64 at P = 16) keep their top level on time: not shown to
# gain. Timed part by part (tools/bench_plant.py's split_parts, 33 x 31 x 64 and x 128,
# blocks of 32, 36, 48, one run each), the noise was larger than the difference: some
# blocks' parts summed to more than their whole block timed alone (a part's call from
# Python costs 3.5 us with nothing to do).
_MIN_LEVELS = 3


def _levels(n_taps: int, p_len: int, n_part: int, late: int = 0):
    """[(block b, first tap s, partitions K)] covering taps ``[P, N)``.

    Each level's block is the largest power of two (at most ``(K + 1)`` times
    the previous one) dividing its first tap, so that it starts at a
    multiple of its own block. With one partition a level (``n_part`` 1), the
    top ``late`` levels (of at least three) are made two blocks late: ``(b, s,
    1)`` becomes ``(b / 2, s, 2)``, the same taps in partitions of half the
    block starting at twice it (``d = s / b = 2``), whose output at each
    boundary needs only the spectra of earlier ones (see :func:`_boundaries`).
    """
    out = []
    b, s = p_len, p_len
    while s < n_taps:
        k = min(n_part, -(-(n_taps - s) // b))
        out.append((b, s, k))
        s += k * b
        while 2 * b <= s and s % (2 * b) == 0 and 2 * b <= (n_part + 1) * out[-1][0]:
            b *= 2
    if n_part == 1 and len(out) >= _MIN_LEVELS:
        for i in range(max(len(out) - late, 1), len(out)):    # (every level: s == b)
            b, s, _ = out[i]
            out[i] = (b // 2, s, min(2, -(-(n_taps - s) // (b // 2))))
    return out


def check_fir(h, max_block):
    """A FIR matrix ``(n_out, n_in, N)`` of finite taps and a block bound >= 1, checked
    (ValueError); returns ``(h as an array, max_block as an int)``."""
    h = np.asarray(h)
    if h.ndim != 3 or min(h.shape) < 1:
        raise ValueError(f"h must have shape (n_out, n_in, N) with all sizes >= 1, "
                         f"got {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError("h contains NaN or inf")
    max_block = int(max_block)
    if max_block < 1:
        raise ValueError(f"max_block must be >= 1, got {max_block}")
    return h, max_block


def check_block(x, out, n_in, n_out, max_block) -> int:
    """One ``process`` call's arrays checked against the filter (ValueError): ``x`` (n_in,
    B), ``out`` (n_out, B), ``B <= max_block``; returns ``B``."""
    if x.ndim != 2 or x.shape[0] != n_in:
        raise ValueError(f"x must have shape ({n_in}, B), got {x.shape}")
    nb = x.shape[1]
    if out.shape != (n_out, nb):
        raise ValueError(f"out must have shape ({n_out}, {nb}), got {out.shape}")
    if nb > max_block:
        raise ValueError(f"block of {nb} samples exceeds max_block={max_block}")
    return nb


# --- the jitted kernels -------------------------------------------------------------------


@njit(cache=True, nogil=True, _nrt=False)
def events(n0, n1, last, b, d):
    """``(m1, n)``: the events ``m1 .. m1 + n - 1`` of a level of block ``b`` and delay ``d``
    (``s / b``) that a block of samples ``(n0, n1]`` runs: those in ``(n0, n1)`` whose
    outputs (from ``(m + d - 1) b``) start before ``n1``, which the block's own outputs
    need, or if ``last`` its others, at ``n1`` and (``d`` 2) those whose outputs start at
    ``n1`` or later. :func:`_boundaries` runs them; :meth:`MimoFir.work_units` counts them."""
    keep = (n1 - 1) // b - d + 1            # the last event whose outputs start before n1
    m1 = (max(n0 // b, keep) if last else n0 // b) + 1
    return m1, max((n1 // b if last else keep) - m1 + 1, 0)


def _lane_fft_stamp() -> int:
    """A hash of ``lane_fft.py``: recompiles the kernels when the FFT changes (numba's
    disk cache keys a function on its own file only; see ``SOURCE_STAMP`` in
    ``bpc_rt/kernels/fxlms.py``)."""
    return files_stamp(Path(__file__).with_name("lane_fft.py"))


def _make_kernels():
    global _level, _boundaries, _run_now, _run_ahead, _ingest, _head, _combine
    # ``_level`` a global, not a closure cell: numba hashes the cells into the cache
    # key and a dispatcher pickles differently in every process; the int stamp is a
    # cell in both functions, so both recompile when lane_fft.py changes
    stamp = _lane_fft_stamp()

    @njit(cache=True, nogil=True, fastmath=True, _nrt=False)
    def level(lv, m1, g_n, buf, lb, ld, lk, lr, lt, lh, lx, lio, lni, lin, hri, xr,
               xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, acc):
        """Level ``lv``'s events ``m = m1 .. m1 + g_n - 1`` (at the samples ``n = m b``), their
        outputs added into ``acc``.

        Uniformly partitioned overlap-save with FFT length ``2b``: the spectrum
        ``X_m`` of the input window ``[n - 2b, n)`` joins the level's delay line; then
        the output block of the boundary ``q = m + d - 1``, ``[q b, q b + b)``, is the
        inverse transform of ``sum_j H_j X_{q - d + 1 - j} = sum_j H_j X_{m - j}`` (``d =
        s / b >= 1``; with ``d`` 1 the block ``[n, n + b)``, with ``d`` 2 the next one:
        a level two blocks late has its outputs a block ahead). The events are done
        together, each transfer function read once for all of them; each one's sums
        run in the same order whatever their number: per bin and output, a dot
        product over the (padded) inputs, the input lanes innermost. Only the
        level's active outputs (``lin``) are computed; the others stay zero.
        """
        ci = buf.shape[1]
        co = acc.shape[1]
        cap = buf.shape[0] // 2
        lmask = acc.shape[0] - 1
        b = lb[lv]
        nbin = b + 1
        n_part = lk[lv]
        ring = lr[lv]
        d = ld[lv]
        t0 = lt[lv]
        if stamp < 0:                            # never: keeps lane_fft's stamp in the cache key
            return
        zero = hri.dtype.type(0.0)               # sums in the filter's own float type
        for g in range(g_n):
            m = m1 + g
            start = (m * b - 2 * b) & (cap - 1)
            x0 = lx[lv] + ((m - 1) % ring) * nbin
            forward(buf, start, b, ci, zr, zi, rev, twr, twi, spr, spi, t0, xr, xi, x0)
        for u in range(g_n * nbin):
            for o in range(co):
                yr[u, o] = 0.0
                yi[u, o] = 0.0
        o0 = lio[lv]
        no = lni[lv]
        s0 = (m1 - 1) % ring                      # the slot of X_m for m = m1
        for k in range(nbin):
            for oo in range(no):
                o = lin[o0 + oo]
                hrow = lh[lv] + (k * no + oo) * n_part
                for g in range(g_n):
                    sr = zero
                    si = zero
                    for j in range(n_part):
                        sl = s0 + g - j
                        if sl >= ring:
                            sl -= ring
                        elif sl < 0:
                            sl += ring
                        xs = lx[lv] + sl * nbin + k
                        hj = hrow + j
                        for i in range(ci):
                            a = hri[hj, i]
                            bb = hri[hj, ci + i]
                            c = xr[xs, i]
                            e = xi[xs, i]
                            sr += a * c - bb * e
                            si += a * e + bb * c
                    yr[g * nbin + k, o] = sr
                    yi[g * nbin + k, o] = si
        for g in range(g_n):
            inverse_add(yr, yi, g * nbin, b, co, zr, zi, rev, twr, twi, spr, spi, t0, acc,
                         (m1 + g + d - 1) * b, lmask)

    _level = level

    @njit(cache=True, nogil=True, fastmath={"contract"}, _nrt=False)
    def boundaries(n0, n1, last, lv_lo, lv_hi, buf, acc, lb, ld, lk, lr, lt, lh, lx, lio, lni,
                   lin, hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax):
        """The work of levels ``lv_lo .. lv_hi - 1`` (at most every level), largest level
        first, for a block of samples ``(n0, n1]``, into the output ring ``acc``: the events
        its own outputs need, or if ``last`` its others (:func:`events`), which may run at
        any time before the next block. Every sample receives its levels' terms largest
        level first whatever the blocks: its event in a larger level is never the later
        one, and a larger level's event is left to ``last`` only if the smaller levels'
        events for the same samples are too (their blocks divide its)."""
        n_lev = min(lv_hi, lb.shape[0]) if stamp >= 0 else 0    # (always: the stamp's use)
        for lv in range(n_lev - 1, lv_lo - 1, -1):
            b = lb[lv]
            m1, n_b = events(n0, n1, last, b, ld[lv])
            while n_b > 0:
                g = min(n_b, gmax)
                _level(lv, m1, g, buf, lb, ld, lk, lr, lt, lh, lx, lio, lni, lin, hri, xr,
                       xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, acc)
                m1 += g
                n_b -= g

    _boundaries = boundaries

    @njit(cache=True, nogil=True, fastmath={"contract"}, _nrt=False)
    def run_ahead(state, buf, acc, hz, hd, hin, lb, ld, lk, lr, lt, lh, lx, lio, lni, lin,
                  hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax):
        """The levels' work of the last block ``(state[2], state[0]]`` left to it (at its
        last sample, and a late level's events whose outputs start after the block), if
        not done yet (``state[1]``): it only adds to outputs from ``state[0]`` on, so it
        may run any time before the next block (the loopback card runs it beside the
        engine's callback)."""
        n = state[0]
        if state[1] != n:
            _boundaries(state[2], n, True, 0, lb.shape[0], buf, acc, lb, ld, lk, lr, lt, lh,
                        lx, lio, lni, lin, hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr,
                        zi, gmax)
            state[1] = n

    _run_ahead = run_ahead

    @njit(cache=True, nogil=True, _nrt=False)
    def ingest(x, state, buf):
        """The block ``x`` (n_in, B) into the (mirrored) input ring from sample ``state[0]``
        on; returns that sample index. (It may run while the last block's
        :func:`run_ahead` does: that reads the ring only before ``state[0]``, and the
        ring holds more than its largest window and a block.)"""
        n_in, nb = x.shape
        cap = buf.shape[0] // 2
        mask = cap - 1
        n0 = state[0]
        for j in range(nb):
            q = (n0 + j) & mask
            for i in range(n_in):
                v = x[i, j]
                buf[q, i] = v
                buf[q + cap, i] = v
        return n0

    _ingest = ingest

    @njit(cache=True, nogil=True, fastmath={"contract"}, _nrt=False)
    def head(n0, nb, buf, hz, hd, hin):
        """The direct part of samples ``n0 .. n0 + nb - 1``: ``hz[j, o] = sum_t sum_i
        hd[t, i, o] x_i(n0 + j - t)`` (``t < P`` in fours, then ``i``; four samples share
        each row of ``hd``, and ``hz`` has rows for ``nb`` rounded up to four: the sums of
        samples past the block unused). It reads the input ring only, so it may run
        beside the levels' work."""
        co = hz.shape[1]
        mask = buf.shape[0] // 2 - 1
        p_len = hd.shape[0]                          # P, rounded up to 4
        nh = hin.shape[0]
        for j0 in range(0, nb, 4):
            for jj in range(4):
                for o in range(co):
                    hz[j0 + jj, o] = 0.0
            for t in range(0, p_len, 4):             # taps in fours (hd zero-padded to them)
                r0 = (n0 + j0 - t - 3) & mask        # sample n - t - 3; the mirror: r0 + 6 < 2 cap
                for ii in range(nh):
                    i = hin[ii]
                    x0 = buf[r0, i]
                    x1 = buf[r0 + 1, i]
                    x2 = buf[r0 + 2, i]
                    x3 = buf[r0 + 3, i]              # sample n - t
                    x4 = buf[r0 + 4, i]
                    x5 = buf[r0 + 5, i]
                    x6 = buf[r0 + 6, i]
                    for o in range(co):
                        h0 = hd[t, ii, o]
                        h1 = hd[t + 1, ii, o]
                        h2 = hd[t + 2, ii, o]
                        h3 = hd[t + 3, ii, o]
                        hz[j0, o] += (h0 * x3 + h1 * x2) + (h2 * x1 + h3 * x0)
                        hz[j0 + 1, o] += (h0 * x4 + h1 * x3) + (h2 * x2 + h3 * x1)
                        hz[j0 + 2, o] += (h0 * x5 + h1 * x4) + (h2 * x3 + h3 * x2)
                        hz[j0 + 3, o] += (h0 * x6 + h1 * x5) + (h2 * x4 + h3 * x3)

    _head = head

    @njit(cache=True, nogil=True, _nrt=False)
    def combine(n0, out, acc, hz, acc2, two):
        """``out[o, j] = acc + hz`` for samples ``n0 + j`` (the levels' parts, then the
        direct part), and those rows of the output ring cleared; if ``two``, with the
        smallest level's in-block part in a ring of its own (:func:`low_now`): ``(acc +
        acc2) + hz``, both rings' rows cleared. The same bits as one ring: a sample's
        smallest-level term is the last of its levels' terms and comes from one boundary,
        so ``acc2`` holds ``0 + term`` (the term itself) or 0, and ``acc + acc2`` is the one
        ring's last addition."""
        n_out, nb = out.shape
        co = acc.shape[1]
        lmask = acc.shape[0] - 1
        for j in range(nb):
            q = (n0 + j) & lmask
            if two:
                for o in range(n_out):
                    out[o, j] = (acc[q, o] + acc2[q, o]) + hz[j, o]
                for o in range(co):
                    acc2[q, o] = 0.0
            else:
                for o in range(n_out):
                    out[o, j] = acc[q, o] + hz[j, o]
            for o in range(co):
                acc[q, o] = 0.0

    _combine = combine

    @njit(cache=True, nogil=True, fastmath={"contract"}, _nrt=False)
    def low_now(n0, nb, split, state, buf, acc, hz, hd, hin, lb, ld, lk, lr, lt, lh, lx,
                lio, lni, lin, hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax):
        """The smallest level's boundaries inside the block of ``nb`` samples from ``n0``
        (already in the input ring), into the ring ``split[0]`` with the scratch
        ``split[1:]`` (:attr:`MimoFir.split_args`; the rest is :attr:`MimoFir.args`, whose
        ``acc`` and scratch it leaves alone): the card's thread's share beside
        :func:`levels_now` from level 1 (see :func:`combine`). It reads the level's delay
        line, which the last :func:`run_ahead` writes: call it after that."""
        acc2, yr2, yi2, zr2, zi2 = split
        _boundaries(n0, n0 + nb, False, 0, 1, buf, acc2, lb, ld, lk, lr, lt, lh, lx, lio,
                    lni, lin, hri, xr, xi, rev, twr, twi, spr, spi, yr2, yi2, zr2, zi2, gmax)

    @njit(cache=True, nogil=True, fastmath={"contract"}, _nrt=False)
    def levels_now(nb, lv_lo, state, buf, acc, hz, hd, hin, lb, ld, lk, lr, lt, lh, lx, lio,
                   lni, lin, hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax):
        """The levels' part of :func:`run_now` for a block of ``nb`` samples already in the
        ring (:func:`ingest`): the last block's :func:`run_ahead` if pending, the
        boundaries inside the block of the levels from ``lv_lo`` (0: all; 1: the smallest
        one left to :func:`low_now`), and ``state[0]`` advanced. With :func:`head` and
        :func:`combine` (and :func:`low_now` if ``lv_lo`` is 1, with ``combine``'s two
        rings), which may run in another thread meanwhile, it is :func:`run_now`, bit for
        bit: the loopback card's plant worker runs it while the card's thread does the
        head."""
        _run_ahead(state, buf, acc, hz, hd, hin, lb, ld, lk, lr, lt, lh, lx, lio, lni, lin,
                   hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax)
        n0 = state[0]
        _boundaries(n0, n0 + nb, False, lv_lo, lb.shape[0], buf, acc, lb, ld, lk, lr, lt, lh,
                    lx, lio, lni, lin, hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi,
                    gmax)
        state[2] = n0
        state[0] = n0 + nb

    @njit(cache=True, nogil=True, fastmath={"contract"}, _nrt=False)
    def run_now(x, out, state, buf, acc, hz, hd, hin, lb, ld, lk, lr, lt, lh, lx, lio, lni,
                lin, hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax):
        """Filter ``x`` (n_in, B) into ``out`` (n_out, B), sample index ``state[0]`` on,
        leaving the work at the block's last boundary to :func:`run_ahead`.

        The last block's :func:`run_ahead` first, if it is pending; the block
        enters the input ring; the levels, largest first, add their outputs for
        the boundaries in ``(n0, n0 + B)`` (their inputs are all in) into the
        output ring ``acc``; then each output sample is its ``acc`` plus the
        direct part (:func:`head`). A level's part for a sample comes from its
        last boundary at or before the sample, and a larger level's boundary is
        never the later one, so every sample gets its terms in one order (levels
        from the largest, then the head) whatever the blocks and whenever the
        run-ahead part runs. ``fastmath`` only to contract multiply-adds (no
        reassociation), the same in every call.
        """
        nb = x.shape[1]
        _run_ahead(state, buf, acc, hz, hd, hin, lb, ld, lk, lr, lt, lh, lx, lio, lni, lin,
                   hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax)
        n0 = _ingest(x, state, buf)
        _boundaries(n0, n0 + nb, False, 0, lb.shape[0], buf, acc, lb, ld, lk, lr, lt, lh, lx,
                    lio, lni, lin, hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax)
        _head(n0, nb, buf, hz, hd, hin)
        _combine(n0, out, acc, hz, acc, False)
        state[2] = n0
        state[0] = n0 + nb

    _run_now = run_now

    @njit(cache=True, nogil=True, fastmath={"contract"}, _nrt=False)
    def run(x, out, state, buf, acc, hz, hd, hin, lb, ld, lk, lr, lt, lh, lx, lio, lni, lin,
            hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax):
        """One whole block: :func:`run_now`, then :func:`run_ahead`."""
        _run_now(x, out, state, buf, acc, hz, hd, hin, lb, ld, lk, lr, lt, lh, lx, lio, lni,
                 lin, hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax)
        _run_ahead(state, buf, acc, hz, hd, hin, lb, ld, lk, lr, lt, lh, lx, lio, lni, lin,
                   hri, xr, xi, rev, twr, twi, spr, spi, yr, yi, zr, zi, gmax)

    return run, run_now, run_ahead, ingest, head, combine, levels_now, low_now


_level = _boundaries = _run_now = _run_ahead = _ingest = _head = _combine = None
_run, run_now, run_ahead, ingest, head, combine, levels_now, low_now = _make_kernels()


class MimoFir:
    """Streaming MIMO FIR filter (partitioned, block-size independent, zero pairs skipped).

    Parameters
    ----------
    h : array_like, shape (n_out, n_in, N)
        Impulse responses, channels first, time last. Copied (as float64).
    max_block : int
        Largest block length ``B`` that ``process`` will be given (checked;
        it does not change the result).
    partition : int, optional
        The direct-convolution length ``P`` (a power of two >= 2); default
        :func:`default_partition` of ``N``. Results are bit-for-bit
        independent of the block split for any fixed ``P``; different ``P``
        agree to rounding.
    parts : int, optional
        Partitions per FFT level (``2**k - 1``); default :func:`default_parts`.
    skip_zero_pairs : bool
        Skip the (o, i) pairs whose taps are all zero, and in every
        partition the inputs whose taps there are all zero (default). False
        computes every pair everywhere (for tests).
    dtype : float32 or float64
        The arithmetic and the state (default float64); inputs and outputs
        may be either.

    Attributes
    ----------
    n_out, n_in, n_taps, max_block, partition, parts, dtype
    levels : list of (b, s, K)
        The FFT levels: block ``b``, first tap ``s``, ``K`` partitions (FFT
        length ``2b``).
    pairs : ndarray, shape (n_pairs, 2)
        The (o, i) pairs that are not all-zero.
    """

    def __init__(self, h, max_block: int, *, partition: int | None = None,
                 parts: int | None = None, skip_zero_pairs: bool = True, dtype=np.float64):
        h, max_block = check_fir(h, max_block)
        h = np.asarray(h, dtype=np.float64)
        self.dtype = dt = np.dtype(dtype)
        if dt not in (np.float32, np.float64):
            raise ValueError(f"dtype must be float32 or float64, got {dt}")
        self.n_out, self.n_in, self.n_taps = h.shape
        self.max_block = max_block
        p_len = default_partition(self.n_taps) if partition is None else int(partition)
        if p_len < 2 or p_len & (p_len - 1):
            raise ValueError(f"partition must be a power of two >= 2, got {p_len}")
        self.partition = p_len
        n_part = default_parts(self.n_taps) if parts is None else int(parts)
        if n_part < 1 or (n_part + 1) & n_part:
            raise ValueError(f"parts must be 2**k - 1 >= 1, got {n_part}")
        self.parts = n_part
        self.levels = _levels(self.n_taps, p_len, n_part, self.LATE_LEVELS)

        nz = h != 0 if skip_zero_pairs else np.ones(h.shape, bool)
        po, pi = np.nonzero(nz.any(axis=2))
        self._po = po.astype(np.int64)
        self._pi = pi.astype(np.int64)
        self.pairs = np.stack([self._po, self._pi], axis=1)
        i64 = np.int64
        ln = LANE_BYTES // dt.itemsize                  # lanes: channels padded to a vector
        ci = -(-self.n_in // ln) * ln
        co = -(-self.n_out // ln) * ln

        # direct part: taps [0, P) of the inputs with any there, (P, n_active, co)
        w = min(p_len, self.n_taps)
        self._hin = np.flatnonzero(nz[:, :, :w].any(axis=(0, 2))).astype(i64)
        hd = np.zeros((-(-p_len // 4) * 4, self._hin.size, co), dt)
        hd[:w, :, :self.n_out] = h[:, self._hin, :w].transpose(2, 1, 0)
        self._hd = hd

        # FFT levels: per bin, active output and partition the ci lanes of transfer
        # functions from the inputs, divided by b (the inverse FFT's scale)
        gmax = max([max_block // lv[0] + 1 for lv in self.levels], default=1)
        gmax = min(gmax, 16)            # boundaries done together (bounds the scratch)
        lh, lx, lt, lio, lni, lin, hr, hi = [], [], [], [], [], [], [], []
        rev, twr, twi, spr, spi = [], [], [], [], []
        hoff = xoff = toff = ioff = 0
        for b, s0, k in self.levels:
            e = min(s0 + k * b, self.n_taps)
            act = np.flatnonzero(nz[:, :, s0:e].any(axis=(1, 2)))
            lio.append(ioff)
            lni.append(act.size)
            lin.append(act)
            ioff += act.size
            seg = np.zeros((act.size, ci, k * b))
            seg[:, :self.n_in, :e - s0] = h[act, :, s0:e]
            spec = np.fft.rfft(seg.reshape(act.size, ci, k, b), n=2 * b, axis=3) / b
            spec = spec.transpose(3, 0, 2, 1)           # (b + 1, n_active, K, ci)
            lh.append(hoff)
            hoff += spec.size // ci
            hr.append(spec.real.reshape(-1, ci))
            hi.append(spec.imag.reshape(-1, ci))
            lx.append(xoff)
            xoff += (s0 // b + k - 1 + gmax) * (b + 1)
            lt.append(toff)
            toff += b + 1
            r, tw, sp = tables(b)
            rev.append(r)
            twr.append(tw.real)
            twi.append(tw.imag)
            spr.append(sp.real)
            spi.append(sp.imag)
        lev = np.array(self.levels, i64).reshape(-1, 3)
        self._lb = np.ascontiguousarray(lev[:, 0])
        self._ld = np.ascontiguousarray(lev[:, 1] // np.maximum(lev[:, 0], 1))
        self._lk = np.ascontiguousarray(lev[:, 2])
        self._lr = self._ld + self._lk - 1 + gmax
        self._lh, self._lx, self._lt = (np.array(a, i64) for a in (lh, lx, lt))
        self._lio, self._lni = np.array(lio, i64), np.array(lni, i64)

        def cat(parts, dt, lanes=0):
            if not parts:
                return np.zeros((1, lanes) if lanes else 1, dt)
            return np.ascontiguousarray(np.concatenate(parts).astype(dt))

        self._lin = cat(lin, i64)
        # one row of 2 ci lanes per (bin, output, partition): real parts, then imaginary
        self._hri = np.ascontiguousarray(np.concatenate([cat(hr, dt, ci),
                                                         cat(hi, dt, ci)], axis=1))
        self._rev = cat(rev, i64)
        self._twr, self._twi = cat(twr, dt), cat(twi, dt)
        self._spr, self._spi = cat(spr, dt), cat(spi, dt)

        bmax = max([lv[0] for lv in self.levels], default=2)
        cap = 1 << (max(2 * bmax, p_len) + max_block + 4).bit_length()
        self._buf = np.zeros((2 * cap, ci), dt)             # mirrored: windows contiguous
        # the output ring: a block and the furthest past it a level's event writes, d b = s
        ahead = max([s for _, s, _ in self.levels], default=2)
        self._acc = np.zeros((1 << (ahead + max_block).bit_length(), co), dt)
        self._hz = np.zeros((-(-max_block // 4) * 4, co), dt)   # the head's sums, a block
        self._xr = np.zeros((max(xoff, 1), ci), dt)          # the levels' delay lines
        self._xi = np.zeros((max(xoff, 1), ci), dt)
        self._yr = np.zeros((gmax * (bmax + 1), co), dt)
        self._yi = np.zeros((gmax * (bmax + 1), co), dt)
        self._zr = np.zeros((bmax, max(ci, co)), dt)
        self._zi = np.zeros((bmax, max(ci, co)), dt)
        # next sample; the last block's end whose run_ahead is done; that block's start
        self._state = np.zeros(3, np.int64)
        # the smallest level's in-block part in another thread (low_now): a ring and scratch
        b0 = self.levels[0][0] if self.levels else 2
        self._split = (np.zeros_like(self._acc), np.zeros((gmax * (b0 + 1), co), dt),
                       np.zeros((gmax * (b0 + 1), co), dt), np.zeros((b0, max(ci, co)), dt),
                       np.zeros((b0, max(ci, co)), dt))
        self._args = (self._state, self._buf, self._acc, self._hz, self._hd, self._hin,
                      self._lb, self._ld, self._lk, self._lr, self._lt, self._lh, self._lx,
                      self._lio, self._lni, self._lin, self._hri, self._xr,
                      self._xi, self._rev, self._twr, self._twi, self._spr, self._spi,
                      self._yr, self._yi, self._zr, self._zi, np.int64(gmax))

    # Levels two blocks late at the top of the plan (``_levels``): 1. Their events' outputs
    # start a block after them, so at card blocks shorter than a level's block all its
    # events wait for the run-ahead part (beside the engine's callback), and at other
    # blocks most of them; the cost, the taps of the top level in two partitions of half
    # the block, twice that level's spectral products. Measured on the 2-vCPU development
    # machine (33 x 31 plants; 2026-12-21), against 0 (the plan before) and 2:
    # - the threaded card alone beside a busy 400 us callback, beyond it (/tmp scripts,
    #   3 interleaved rounds of two runs, medians): fs 1800 and blocks of 36 (256 taps),
    #   156 us a block with none, 111 with 1, 101 with 2; at 48 kHz and blocks of 256
    #   (1024 taps, a 2.5 ms callback), 734, 733 and 728 (its top level never had
    #   boundaries inside such blocks);
    # - the closed loop (full coupling, 5 rounds): 0.0322, 0.0310 and 0.0300 s/s at
    #   blocks of 36; 0.0302, 0.0297 and 0.0292 on loopback-broadband.yaml (blocks of 32);
    # - the serial plant, the three plans interleaved block by block in one process:
    #   1.05-1.10 times the plan before with 1, 1.10-1.17 with 2.
    LATE_LEVELS = 1

    @property
    def split_args(self) -> tuple:
        """The ring and scratch of :func:`low_now` (the smallest level's in-block part run
        by another thread than :func:`levels_now`'s; see :meth:`split_pays`)."""
        return self._split

    # Relative cost of one (bin, output, partition, input lane) of a level's boundary (its
    # spectral product, the share of its transforms, its transfer function streamed) to
    # one (tap, input, output lane) multiply-add of the direct head (``work_units``).
    # Measured on the development machine (2 vCPUs, AVX-512), float32, each part timed
    # alone (``tools/bench_plant.py --split 24,32,36,40,48,64 --configs
    # /tmp/s13/ub2.yaml,loopback-48k.yaml``: 33 x 31 x 256 and x 1024; two runs): the head
    # 0.029-0.046 ns a unit, a boundary 0.65-1.53, their ratio 24-35 by block and run (the
    # model's choice and the timed parts' agreed at all 12 blocks in both); the choice
    # only moves work between threads, never the bits
    LEVEL_TO_HEAD_COST = 30.0

    def split_pays(self, block: int) -> bool:
        """Whether a card of blocks of ``block`` samples that runs the head in one thread
        and :func:`levels_now` in another gains by moving the smallest level's in-block
        boundaries to the head's thread (:func:`low_now`).

        From a cost model (``LEVEL_TO_HEAD_COST``) of one block averaged over the
        blocks' pattern against the levels' boundaries: the two threads run beside
        each other, so a block takes the longer of the two shares, and the move pays
        when the other levels' in-block work is at least the head's (then the longer
        share shrinks by the smallest level's part; otherwise the head's share grows by
        it). At blocks that divide the second level's block (16 and 32 for levels of 16
        and 32) only the smallest has boundaries inside a block, and the move never pays.
        """
        block = int(block)
        if len(self.levels) < 2 or block < 1:
            return False
        head, levels = self.work_units(block)
        rest = sum(n * u for n, u in levels[1:])
        return bool(self.LEVEL_TO_HEAD_COST * rest >= head)

    def work_units(self, block: int) -> tuple[int, list[tuple[float, int]]]:
        """The cost model's counts for blocks of ``block`` samples: the head's multiply-add
        lanes a block (samples x taps x active inputs x output lanes), and per level
        (events whose outputs a block needs, inside it, averaged over the blocks' pattern;
        (bin, output, partition, input lane) units an event). ``tools/bench_plant.py --split`` times
        the same parts."""
        block = int(block)
        ci = self._buf.shape[1]
        co = self._acc.shape[1]
        head = block * self._hd.shape[0] * self._hin.size * co
        if not self.levels:
            return head, []
        bmax = max(b for b, _, _ in self.levels)
        period = bmax // int(np.gcd(block, bmax))   # blocks before the pattern repeats
        levels = []
        for lv, (b, _, k) in enumerate(self.levels):
            n_in = sum(events(n0, n0 + block, False, b, int(self._ld[lv]))[1]
                       for n0 in range(0, period * block, block)) / period
            levels.append((n_in, (b + 1) * int(self._lni[lv]) * k * ci))
        return head, levels

    @property
    def n_pairs(self) -> int:
        return int(self._po.size)

    @property
    def samples(self) -> int:
        """Input samples filtered since construction or :meth:`reset`."""
        return int(self._state[0])

    @property
    def args(self) -> tuple:
        """The state arrays after ``(x, out)`` in ``_run``'s signature (for jitted callers)."""
        return self._args

    def reset(self) -> None:
        """Forget the input history (as if all past input were zero)."""
        for a in (self._buf, self._acc, self._xr, self._xi, self._split[0]):
            a[:] = 0.0
        self._state[:] = 0

    def process(self, x, out):
        """Filter one block: ``x`` (n_in, B) -> ``out`` (n_out, B), in place.

        ``B`` may change between calls (0 <= B <= max_block). ``x`` and ``out``
        may be any float dtype and any strides (e.g. the transpose of a
        (B, channels) audio buffer). Returns ``out``.
        """
        check_block(x, out, self.n_in, self.n_out, self.max_block)
        _run(x, out, *self._args)
        return out
