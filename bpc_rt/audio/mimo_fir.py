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
  each input sample, in time order, is multiplied by the ``(n_out, P)`` head
  matrix (inputs in a fixed order) and added into the next ``P`` outputs;
* the taps from ``P`` on form levels of block ``b = P, 2P, 4P, ...`` (taps
  ``[b, 2b)``, the last level running to ``N``; ``parts = K`` partitions per
  level make the blocks grow ``K + 1`` times), each a uniformly partitioned
  overlap-save of FFT length ``2b``. At every multiple ``n`` of ``b`` the
  level's contribution to the outputs ``[n, n + b)`` is computed from the
  spectra of input windows ending at ``n``: taps ``>= b`` need only inputs
  that have arrived, so there is no added latency. The boundaries that fall
  in one card block are computed together at its start (its inputs are all
  in), reading each transfer function once for all of them.

Each output sample is the direct part plus each level's part, in level
order, and every level's FFT runs at a fixed absolute sample index on the
same window with the same code, so neither the block size nor its changes
affect a bit. Per sample and per path the work is ``P`` multiply-adds plus
about one complex multiply-add per level (``log2(N / P)`` levels), and the
FFTs: more than the block method's ``(N + B) / 2B`` complex multiply-adds
when the card's block ``B`` is large, the price of exactness with zero
latency (``tools/bench_plant.py``, figures in its docstring: at 256 taps
and blocks of 32 about the block method's cost, 0.8-1.6x; at 1024 taps and
blocks of 256, 3x).
Inputs whose paths are all zero, in the head or in a level, are skipped; for
the others the products run over all outputs, padded to 8 vector lanes.

Allocation: ``process`` is one jitted call (``_run``, ``_nrt=False``: numba
refuses to compile anything that would allocate) on arrays allocated here,
with the batched allocation-free FFTs of :mod:`bpc_rt.kernels.fft`.
Accuracy: float64 results agree with direct convolution to about 1e-15
relative to the signals' size (``tests/test_mimo_fir.py`` holds 1e-12).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from numba import njit

from ..kernels.fft import irfft_planes, rfft_plan, rfft_planes

__all__ = ["MimoFir", "default_partition", "check_fir"]


def default_partition(n_taps: int) -> int:
    """The direct-convolution length ``P`` used for filters of ``n_taps`` taps.

    16, or a filter of at most 16 taps convolved directly as a whole (the
    power of two >= ``n_taps``). Chosen from ``tools/bench_plant.py
    --partitions 4,8,16``: at 256 taps 8 and 16 tie, at 1024 taps 16 is best.
    """
    n_taps = int(n_taps)
    return max(2, 1 << (n_taps - 1).bit_length()) if n_taps <= 16 else 16


def default_parts(n_taps: int) -> int:
    """Partitions per FFT level (each level's block grows ``parts + 1`` times): 1.

    One partition per level (blocks doubling) measured best or tied against
    3 at 256 and 1024 taps (``tools/bench_plant.py``).
    """
    return 1


def _fft_stamp() -> int:
    """A hash of ``kernels/fft.py``: recompiles ``_run`` when the FFT changes.

    numba's disk cache keys a function on its own file only (see
    ``SOURCE_STAMP`` in ``bpc_rt/kernels/fxlms.py``).
    """
    src = Path(__file__).resolve().parents[1] / "kernels" / "fft.py"
    return int(hashlib.sha256(src.read_bytes()).hexdigest()[:15], 16)


def _make_kernels():
    global _level
    # ``_level`` a global, not a closure cell: numba hashes the cells into the cache
    # key and a dispatcher pickles differently in every process; the int stamp is a
    # cell in both functions, so both recompile when fft.py changes
    stamp = _fft_stamp()

    @njit(cache=True, nogil=True, fastmath=True, _nrt=False)
    def level(lv, m1, n_b, buf, lb, ld, lk, lr, lrev, ltw, lsp, lh, lx, lact, hr, hi,
              xr, xi, rev, tw, split, lout, yr, yi, zin, zjn, zout, zjout, tmp):
        """Level ``lv``'s outputs for the boundaries ``n = m b``, ``m = m1 .. m1 + n_b - 1``.

        Uniformly partitioned overlap-save with FFT length ``2b``: the spectra
        of the input windows ``[n - 2b, n)`` join the level's delay line; the
        output block ``[n, n + b)`` is the inverse transform of
        ``sum_j H_j X_{m - d - j}`` (``d = s / b >= 1``: spectra already in the
        line). All the boundaries of one card block are done together, each
        transfer function read once for all of them; each boundary's sums run
        in the same order whatever their number. The products skip the inputs
        whose paths are all zero in this level (``lact``); for the others they
        run over all outputs, padded to the vector width.
        """
        n_in = buf.shape[1]
        n_out = lout.shape[2]
        cap = buf.shape[0] // 2
        lmask = lout.shape[1] - 1
        n_pad = yr.shape[2]
        b = lb[lv]
        nbin = b + 1
        n_part = lk[lv]
        ring = lr[lv]
        if stamp < 0:  # never: keeps the FFT's stamp in the cache key
            return
        rv = rev[lrev[lv]:lrev[lv] + b]
        tv = tw[ltw[lv]:ltw[lv] + max(b // 2, 1)]
        sv = split[lsp[lv]:lsp[lv] + b + 1]
        for g in range(n_b):
            m = m1 + g
            start = (m * b - 2 * b) & (cap - 1)
            x0 = lx[lv] + ((m - 1) % ring) * nbin * n_in
            rfft_planes(buf[start:start + 2 * b], yr[g, :nbin, :n_in], yi[g, :nbin, :n_in],
                        zin[:b], zjn[:b], rv, tv, sv)
            for k in range(nbin):
                for i in range(n_in):
                    xr[x0 + k * n_in + i] = yr[g, k, i]
                    xi[x0 + k * n_in + i] = yi[g, k, i]
            for k in range(nbin):
                for o in range(n_pad):
                    yr[g, k, o] = 0.0
                    yi[g, k, o] = 0.0
        r0 = lv * n_in
        d = ld[lv]
        for j in range(n_part):
            s0 = (m1 - d - j) % ring          # the slot of X_{m - d - j} for the first m
            for k in range(nbin):
                hrow = lh[lv] + (j * nbin + k) * n_in * n_pad
                for i in range(n_in):
                    if lact[r0 + i] == 0:
                        continue
                    h0 = hrow + i * n_pad
                    hrv = hr[h0:h0 + n_pad]
                    hiv = hi[h0:h0 + n_pad]
                    for g in range(n_b):
                        sl = s0 + g
                        if sl >= ring:
                            sl -= ring
                        xs = lx[lv] + (sl * nbin + k) * n_in + i
                        c = xr[xs]
                        e = xi[xs]
                        ry = yr[g, k]
                        iy = yi[g, k]
                        for o in range(n_pad):
                            a = hrv[o]
                            bb = hiv[o]
                            ry[o] += a * c - bb * e
                            iy[o] += a * e + bb * c
        for g in range(n_b):
            n = (m1 + g) * b
            irfft_planes(yr[g, :nbin, :n_out], yi[g, :nbin, :n_out], tmp[:2 * b], zout[:b],
                         zjout[:b], rv, tv, sv)
            for t in range(b):
                q = (n + t) & lmask
                for o in range(n_out):
                    lout[lv, q, o] = tmp[b + t, o]

    _level = level

    @njit(cache=True, nogil=True, _nrt=False)
    def _run(x, out, state, buf, acc, z, w, hd, dact, lb, ld, lk, lr, lrev, ltw, lsp, lh,
             lx, lact, hr, hi, xr, xi, rev, tw, split, lout, yr, yi, zin, zjn,
             zout, zjout, tmp):
        """Filter ``x`` (n_in, B) into ``out`` (n_out, B), sample index ``state[0]`` on.

        First the block enters the input ring and every level computes its
        outputs for the boundaries in ``(n0, n0 + B]`` (their inputs are all
        in). Then the direct part: for each input sample in time order,
        ``z = H_head x(m)`` (inputs in a fixed order), added into the next
        ``P`` outputs of ``acc`` (2P, n_out), so that every output gets its
        terms in the same order whatever the blocks; each output sample is
        that plus each level's, in level order. Not ``fastmath``: no fused
        multiply-adds that a loop of another length would not also have.
        """
        n_in, nb = x.shape
        n_out = out.shape[0]
        cap = buf.shape[0] // 2
        mask = cap - 1
        lmask = lout.shape[1] - 1
        p_len = acc.shape[0] // 2
        n_lev = lb.shape[0] if stamp >= 0 else 0   # (always: the stamp's use)
        n0 = state[0]
        for j in range(nb):
            q = (n0 + j) & mask
            for i in range(n_in):
                v = x[i, j]
                buf[q, i] = v
                buf[q + cap, i] = v
        for lv in range(n_lev):
            b = lb[lv]
            m1 = n0 // b + 1
            n_b = (n0 + nb) // b - m1 + 1
            while n_b > 0:
                g = min(n_b, yr.shape[0])
                _level(lv, m1, g, buf, lb, ld, lk, lr, lrev, ltw, lsp, lh, lx, lact, hr,
                       hi, xr, xi, rev, tw, split, lout, yr, yi, zin, zjn, zout, zjout, tmp)
                m1 += g
                n_b -= g
        n = n0
        pos = 0
        nz = z.shape[1]
        while pos < nb:
            c = min(nb - pos, p_len - n % p_len)     # never crosses a multiple of P
            r = n % p_len
            for j0 in range(0, c, 4):           # four samples share each head row read
                g = min(4, c - j0)
                for jj in range(4):
                    for u in range(nz):
                        z[jj, u] = 0.0
                for i in range(n_in):
                    if dact[i] == 0:
                        continue
                    if g == 4:
                        a0 = x[i, pos + j0]
                        a1 = x[i, pos + j0 + 1]
                        a2 = x[i, pos + j0 + 2]
                        a3 = x[i, pos + j0 + 3]
                        for u in range(nz):
                            hv = hd[i, u]
                            z[0, u] += hv * a0
                            z[1, u] += hv * a1
                            z[2, u] += hv * a2
                            z[3, u] += hv * a3
                    else:                         # the same sums, one sample at a time
                        for jj in range(g):
                            a = x[i, pos + j0 + jj]
                            for u in range(nz):
                                z[jj, u] += hd[i, u] * a
                for jj in range(g):
                    j = j0 + jj
                    for o in range(n_out):
                        for t in range(p_len):
                            acc[r + j + t, o] += z[jj, o * p_len + t]
            for j in range(c):
                t = r + j
                for o in range(n_out):
                    w[o] = acc[t, o]
                q = (n + j) & lmask
                for lv in range(n_lev):
                    for o in range(n_out):
                        w[o] += lout[lv, q, o]
                for o in range(n_out):
                    out[o, pos + j] = w[o]
            n += c
            pos += c
            if r + c == p_len:
                for t in range(p_len):
                    for o in range(n_out):
                        acc[t, o] = acc[p_len + t, o]
                        acc[p_len + t, o] = 0.0
        state[0] = n

    return _run


_level = None
_BATCH = 16          # boundaries of one level done together (bounds the scratch)
_run = _make_kernels()


def _levels(n_taps: int, p_len: int, n_part: int):
    """[(block b, first tap s, partitions K)] covering taps ``[P, N)``.

    Each level's block is the largest power of two (at most ``(K + 1)`` times
    the previous one) dividing its first tap, so that it starts at a
    multiple of its own block.
    """
    out = []
    b, s = p_len, p_len
    while s < n_taps:
        k = min(n_part, -(-(n_taps - s) // b))
        out.append((b, s, k))
        s += k * b
        while 2 * b <= s and s % (2 * b) == 0 and 2 * b <= (n_part + 1) * out[-1][0]:
            b *= 2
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
    skip_zero_pairs : bool
        Skip the (o, i) pairs whose taps are all zero, and in every
        partition the pairs whose taps there are all zero (default). False
        computes every pair everywhere (for tests).

    Attributes
    ----------
    n_out, n_in, n_taps, max_block, partition
    levels : list of (b, s, e, F)
        The FFT levels: block ``b``, taps ``[s, e)``, FFT length ``F``.
    pairs : ndarray, shape (n_pairs, 2)
        The (o, i) pairs that are not all-zero, the only ones computed.
    """

    def __init__(self, h, max_block: int, *, partition: int | None = None,
                 parts: int | None = None, skip_zero_pairs: bool = True):
        h, max_block = check_fir(h, max_block)
        h = np.asarray(h, dtype=np.float64)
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
        self.levels = _levels(self.n_taps, p_len, n_part)

        nz = h != 0 if skip_zero_pairs else np.ones(h.shape, bool)
        po, pi = np.nonzero(nz.any(axis=2))
        self._po = po.astype(np.int64)
        self._pi = pi.astype(np.int64)
        self.pairs = np.stack([self._po, self._pi], axis=1)
        i64 = np.int64

        n_pad = -(-self.n_out // 8) * 8                     # outputs padded to 8 lanes
        # direct part: taps [0, P) of the inputs with any there
        w = min(p_len, self.n_taps)
        self._dact = nz[:, :, :w].any(axis=(0, 2)).astype(i64)
        hd = np.zeros((self.n_in, self.n_out, p_len))
        hd[:, :, :w] = h[:, :, :w].transpose(1, 0, 2)
        self._hd = hd.reshape(self.n_in, self.n_out * p_len)

        # FFT levels: per partition and bin the (n_in, n_out) matrix of transfer functions
        # a level's delay line: d + K - 1 spectra, plus one batch of boundaries (at
        # most _BATCH: they share each read of the transfer functions)
        gmax = min(_BATCH, max([max_block // lv[0] + 1 for lv in self.levels], default=1))
        lh, lx, lact, hr, hi = [], [], [], [], []
        rev, tw, split, lrev, ltw, lsp = [], [], [], [], [], []
        hoff = xoff = roff = toff = soff = 0
        for b, s0, k in self.levels:
            e = min(s0 + k * b, self.n_taps)
            lact.append(nz[:, :, s0:e].any(axis=(0, 2)).astype(i64))
            seg = np.zeros((n_pad, self.n_in, k * b))
            seg[:self.n_out, :, :e - s0] = h[:, :, s0:e]
            spec = np.fft.rfft(seg.reshape(n_pad, self.n_in, k, b), n=2 * b, axis=3)
            spec = spec.transpose(2, 3, 1, 0)               # (K, nbin, n_in, n_pad)
            lh.append(hoff)
            hoff += spec.size
            hr.append(spec.real.ravel())
            hi.append(spec.imag.ravel())
            lx.append(xoff)
            xoff += (s0 // b + k - 1 + gmax) * self.n_in * (b + 1)
            plan = rfft_plan(2 * b)
            lrev.append(roff)
            ltw.append(toff)
            lsp.append(soff)
            roff += plan.rev.size
            toff += plan.tw.size
            soff += plan.split.size
            rev.append(plan.rev)
            tw.append(plan.tw)
            split.append(plan.split)
        lev = np.array(self.levels, i64).reshape(-1, 3)
        self._lb = np.ascontiguousarray(lev[:, 0])
        self._ld = np.ascontiguousarray(lev[:, 1] // np.maximum(lev[:, 0], 1))
        self._lk = np.ascontiguousarray(lev[:, 2])
        self._lr = self._ld + self._lk - 1 + gmax
        self._lh, self._lx = np.array(lh, i64), np.array(lx, i64)
        self._lrev, self._ltw, self._lsp = (np.array(a, i64) for a in (lrev, ltw, lsp))

        def cat(parts, dt):
            return np.concatenate(parts).astype(dt) if parts else np.zeros(1, dt)

        self._lact = cat(lact, i64)
        self._hr, self._hi = cat(hr, np.float64), cat(hi, np.float64)
        self._rev = cat(rev, i64)
        self._tw, self._split = cat(tw, np.complex128), cat(split, np.complex128)

        bmax = max([lv[0] for lv in self.levels], default=2)
        nch = max(self.n_in, n_pad)
        cap = 1 << (2 * bmax + max_block - 1).bit_length()  # ring: a block + 2 bmax before
        self._buf = np.zeros((2 * cap, self.n_in))        # mirrored: windows contiguous
        self._acc = np.zeros((2 * p_len, self.n_out))
        self._z = np.zeros((4, self.n_out * p_len))
        self._w = np.zeros(self.n_out)
        self._xr = np.zeros(max(xoff, 1))
        self._xi = np.zeros(max(xoff, 1))
        lring = 1 << (bmax + max_block - 1).bit_length()   # levels' outputs, by sample
        self._lout = np.zeros((max(len(self.levels), 1), lring, self.n_out))
        self._yr = np.zeros((gmax, bmax + 1, nch))
        self._yi = np.zeros((gmax, bmax + 1, nch))
        self._zin = np.zeros((bmax, self.n_in))
        self._zjn = np.zeros((bmax, self.n_in))
        self._zout = np.zeros((bmax, self.n_out))
        self._zjout = np.zeros((bmax, self.n_out))
        self._tmp = np.zeros((2 * bmax, self.n_out))
        self._state = np.zeros(1, np.int64)
        self._args = (self._state, self._buf, self._acc, self._z, self._w, self._hd,
                      self._dact, self._lb, self._ld, self._lk, self._lr, self._lrev,
                      self._ltw, self._lsp, self._lh, self._lx, self._lact, self._hr,
                      self._hi, self._xr, self._xi, self._rev, self._tw, self._split,
                      self._lout, self._yr, self._yi, self._zin, self._zjn, self._zout,
                      self._zjout, self._tmp)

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
        for a in (self._buf, self._acc, self._xr, self._xi, self._lout):
            a[:] = 0.0
        self._state[0] = 0

    def process(self, x, out):
        """Filter one block: ``x`` (n_in, B) -> ``out`` (n_out, B), in place.

        ``B`` may change between calls (0 <= B <= max_block). ``x`` and ``out``
        may be any float dtype and any strides (e.g. the transpose of a
        (B, channels) audio buffer). Returns ``out``.
        """
        if x.ndim != 2 or x.shape[0] != self.n_in:
            raise ValueError(f"x must have shape ({self.n_in}, B), got {x.shape}")
        nb = x.shape[1]
        if out.shape != (self.n_out, nb):
            raise ValueError(f"out must have shape ({self.n_out}, {nb}), got {out.shape}")
        if nb > self.max_block:
            raise ValueError(f"block of {nb} samples exceeds max_block={self.max_block}")
        _run(x, out, *self._args)
        return out
