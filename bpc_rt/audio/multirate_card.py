"""A backend at the control rate over a card at its own (:mod:`bpc_rt.multirate`).

Every input channel is decimated and every output channel interpolated, in
two jitted calls around the engine's callback, which sees a card at the
control rate with blocks of ``card.block / R`` frames: identification,
control and reproduction all see the chain inside their paths.
"""

from __future__ import annotations

import time

import numpy as np

from ..kernels.resample import decimate_block, interpolate_block
from ..multirate import Chain

__all__ = ["MultirateCard"]


def polyphase(h: np.ndarray, r: int) -> np.ndarray:
    """``(r, Q)`` table of :func:`~bpc_rt.kernels.resample.interpolate_block`."""
    q = -(-len(h) // r)
    hp = np.zeros(q * r)
    hp[:len(h)] = h * r
    return np.ascontiguousarray(hp.reshape(q, r).T[:, ::-1])


class MultirateCard:
    """``card`` (any backend, at ``chain.card_fs``) seen at ``chain.fs``.

    The per-callback thread CPU time of the whole card callback (resampling and
    the engine) is kept in a preallocated ring (:meth:`cpu_percentiles`).
    """

    def __init__(self, card, chain: Chain, *, timing_blocks: int = 1 << 16):
        r = chain.ratio
        if card.block % r:
            raise ValueError(f"card block {card.block} is not a multiple of R = {r}")
        self.card = card
        self.chain = chain
        self.name = card.name
        self.fs = chain.fs
        self.block = card.block // r
        self.n_in, self.n_out = card.n_in, card.n_out
        self._hrev = np.ascontiguousarray(chain.h[::-1])
        self._poly = polyphase(chain.h, r)
        self._dhist = np.zeros((self.n_in, len(chain.h) - 1 + card.block))
        self._ihist = np.zeros((self.n_out, self._poly.shape[1] - 1 + self.block))
        self._in = np.zeros((self.block, self.n_in), np.float32)
        self._out = np.zeros((self.block, self.n_out), np.float32)
        self._cpu = np.zeros(timing_blocks)
        self._k = 0
        self._cb = None
        self._clock = time.thread_time
        # compile (or load) before the stream
        self._run(np.zeros((card.block, self.n_in), np.float32),
                  np.zeros((card.block, self.n_out), np.float32))
        self._dhist[:] = 0.0
        self._ihist[:] = 0.0

    @property
    def realtime(self) -> bool:
        return self.card.realtime

    @property
    def latency_s(self) -> float:
        return self.card.latency_s

    def _run(self, indata, outdata):
        decimate_block(indata, self._dhist, self._hrev, self.chain.ratio, self._in)
        if self._cb is not None:
            self._cb(self._in, self._out, self.block, self._time_info, self._status)
        interpolate_block(self._out, self._ihist, self._poly, outdata)

    def _callback(self, indata, outdata, frames, time_info, status) -> None:
        u0 = self._clock()
        self._time_info, self._status = time_info, status
        if frames != self.card.block:
            outdata.fill(0.0)
            self._cb(self._in, self._out, 0, time_info, status)   # counted as a bad block
        else:
            self._run(indata, outdata)
        self._cpu[self._k % self._cpu.shape[0]] = self._clock() - u0
        self._k += 1

    def start(self, callback) -> None:
        self._cb = callback
        self._time_info, self._status = None, 0
        self.card.start(self._callback)

    def advance(self, n_blocks, blocks_done, timeout_s=None) -> None:
        self.card.advance(n_blocks, blocks_done, timeout_s)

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
        d["multirate"] = dict(self.chain.describe(), callback_cpu=self.cpu_percentiles())
        return d
