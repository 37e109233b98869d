"""A backend at the control rate over a card at its own (:mod:`bpc_rt.multirate`).

Every input channel is decimated and every output channel interpolated, in
jitted calls around the engine's callback, which sees a card at the control
rate with blocks of ``floor(card.block / R)`` frames: identification,
control and reproduction all see the chain inside their paths.
"""

from __future__ import annotations

import time

import numpy as np

from ..kernels.engine_io import gen_primary
from ..kernels.resample import (append_columns, decimate_block, interpolate_block,
                                put_column, shift_columns, shift_rows, widen)
from ..multirate import Chain

__all__ = ["MultirateCard"]


def polyphase(h: np.ndarray, r: int) -> np.ndarray:
    """``(Q, r)`` table of :func:`~bpc_rt.kernels.resample.interpolate_block`."""
    q = -(-len(h) // r)
    hp = np.zeros(q * r)
    hp[:len(h)] = h * r
    return np.ascontiguousarray(hp.reshape(q, r)[::-1])


class MultirateCard:
    """``card`` (any backend, at ``chain.card_fs``) seen at ``chain.fs``, in control
    blocks of ``chain.block`` samples.

    A card block that is a multiple of ``R`` times the control block runs a whole
    number of control blocks; any other a varying number (the decimated inputs
    wait in a FIFO for a whole block, the outputs ``chain.hold`` control samples
    for the interpolator). The
    per-callback thread CPU time of the whole card callback (resampling and the
    engine) is kept in a preallocated ring (:meth:`cpu_percentiles`);
    ``underruns`` counts card blocks that needed a control output not yet made
    (none, by the hold's choice; checked, not assumed).

    With ``primary`` (a PrimarySignal at the card's rate) the card plays it on
    output ``pri_out`` itself, and the engine's input blocks have one more
    column: that command through the same decimator as the mics (the engine's
    reference, ``Engine(ref_column=card.n_in)``).
    """

    def __init__(self, card, chain: Chain, *, primary=None, pri_out: int = -1,
                 timing_blocks: int = 1 << 16):
        r = chain.ratio
        if card.block < r:
            raise ValueError(f"card block {card.block} is shorter than R = {r}")
        self.card = card
        self.chain = chain
        self.name = card.name
        self.fs = chain.fs
        self.block = chain.block or card.block // r
        self.n_in, self.n_out = card.n_in, card.n_out
        self._hrev = np.ascontiguousarray(chain.h[::-1])
        self._poly = polyphase(chain.h, r)
        nq = self._poly.shape[0]
        most = -(-card.block // r) + 1               # control samples a card block makes
        if self.block > card.block // r:
            raise ValueError(f"control block {self.block} is longer than a card block "
                             f"{card.block} holds at R = {r}")
        self._primary = primary if primary is not None and pri_out >= 0 else None
        self._pri_out = int(pri_out)
        n_dec = self.n_in + (1 if self._primary is not None else 0)
        self._wide = np.zeros((card.block, n_dec), np.float32)     # the card's, + command
        self._cmd = np.zeros(card.block)
        self._sig = np.zeros(2)
        if self._primary is not None:
            self._ptable = np.ascontiguousarray(self._primary.table, dtype=np.float64)
        self._dhist = np.zeros((n_dec, len(chain.h) - 1 + card.block))
        self._fin = np.zeros((self.block + most, n_dec), np.float32)
        self._fin_block = self._fin[:self.block]       # the engine's input, a fixed view
        self._yh = np.zeros((self.n_out, nq + 2 * self.block + 2 * most))
        self._out = np.zeros((self.block, self.n_out), np.float32)
        self._acc = np.zeros(r)
        self._cpu = np.zeros(timing_blocks)
        self._k = 0
        self._cb = None
        self._clock = time.thread_time
        self.underruns = 0
        self._reset()
        # compile (or load) before the stream
        self._run(np.zeros((card.block, self.n_in), np.float32),
                  np.zeros((card.block, self.n_out), np.float32), 0)
        self._reset()

    def _reset(self):
        """Stream time 0: no card sample seen, zeros before it."""
        self._dhist[:] = 0.0
        self._yh[:] = 0.0
        self._n0 = 0                        # the next card block's first card sample
        self._sig[:] = 0.0                  # the card-rate primary's phase
        self._nin = 0                       # decimated samples waiting in _fin
        nq = self._poly.shape[0]
        # column 0 of _yh is control output kbase; those before sample 0 are zeros
        self._kbase = -(nq - 1) - self.chain.hold
        self._made = 0                      # control outputs made (0 .. _made - 1)

    @property
    def realtime(self) -> bool:
        return self.card.realtime

    @property
    def latency_s(self) -> float:
        return self.card.latency_s

    @property
    def plays_primary(self) -> bool:
        """The card plays the primary at its own rate (see the class docstring)."""
        return self._primary is not None

    def _run(self, indata, outdata, status):
        r, nq = self.chain.ratio, self._poly.shape[0]
        n0, bc = self._n0, self.card.block
        s0 = (r - 1 - n0) % r
        src = indata
        if self._primary is not None:
            p = self._primary
            gen_primary(self._cmd, self._sig, p.kind, self._ptable, p.freq_norm, p.level)
            widen(indata, self._cmd, self._wide)
            src = self._wide
        self._nin += decimate_block(src, self._dhist, self._hrev, r, s0, self._fin,
                                    self._nin)
        b = self.block
        while self._nin >= b:
            if self._cb is not None:
                self._cb(self._fin_block, self._out, b, self._time_info, status)
            status = 0
            append_columns(self._yh, self._out, self._made - self._kbase)
            self._made += b
            shift_rows(self._fin, b, self._nin - b)
            self._nin -= b
        # the card samples n0 .. n0 + bc - 1 from control outputs (k + hold) r + p
        start = n0 - self.chain.hold * r
        m, p = start // r, start % r
        if (start + bc - 1) // r >= self._made:
            self.underruns += 1
        interpolate_block(self._yh, self._poly, m - self._kbase, p, outdata, self._acc)
        if self._primary is not None:
            put_column(outdata, self._pri_out, self._cmd)
        self._n0 = n0 + bc
        keep = (self._n0 - self.chain.hold * r) // r - (nq - 1)    # the oldest still needed
        drop = keep - self._kbase
        if drop > 0:
            shift_columns(self._yh, drop, self._made - keep)
            self._kbase = keep

    def _callback(self, indata, outdata, frames, time_info, status) -> None:
        u0 = self._clock()
        self._time_info = time_info
        if frames != self.card.block:
            outdata.fill(0.0)
            self._cb(self._fin_block, self._out, 0, time_info, status)   # counted bad
        else:
            self._run(indata, outdata, status)
        self._cpu[self._k % self._cpu.shape[0]] = self._clock() - u0
        self._k += 1

    def start(self, callback) -> None:
        self._cb = callback
        self._time_info = None
        self.card.start(self._callback)

    def advance(self, n_blocks, blocks_done, timeout_s=None) -> None:
        """Until ``n_blocks`` more control blocks have run (card blocks in proportion)."""
        target = blocks_done() + int(n_blocks)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while blocks_done() < target:
            need = target - blocks_done()
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return
            self.card.advance(max(1, need * self.block * self.chain.ratio // self.card.block),
                              blocks_done, left)

    def stop(self) -> None:
        self.card.stop()

    def cpu_percentiles(self) -> dict:
        """Thread CPU per card callback, ms: p50, p99, p99.9, max, and the card's period."""
        n = min(self._k, self._cpu.shape[0])
        v = self._cpu[:n] * 1e3
        period = self.card.block / self.chain.card_fs * 1e3
        if n == 0:
            return {"callbacks": 0, "period_ms": period}
        p50, p99, p999 = np.percentile(v, [50, 99, 99.9])
        return {"callbacks": int(self._k), "p50_ms": float(p50), "p99_ms": float(p99),
                "p999_ms": float(p999), "max_ms": float(v.max()), "period_ms": period}

    def describe(self) -> dict:
        d = dict(self.card.describe())
        d["multirate"] = dict(self.chain.describe(), callback_cpu=self.cpu_percentiles(),
                              underruns=self.underruns)
        return d
