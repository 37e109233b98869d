"""The loopback backend: a simulated sound card around the free-field plant.

It drives the engine's callback with the same block contract as a real
duplex card: float32 ``(frames, channels)`` buffers, every ``block`` frames.
What the engine writes at callback k first reaches the inputs at callback
k + ``latency_blocks`` (so an identified path includes the I/O latency, as on
real hardware); the inputs are the plant's response plus white sensor noise.
The plant (:class:`~bpc_rt.audio.fir.PartitionedFir`) computes in float32 by
default (``loopback.plant_dtype``), the card's own sample format.

Unpaced, it runs as fast as the CPU allows (CI), in the caller's thread,
inside :meth:`advance`. Paced, it is a card of its own: a thread calls the
callback at the block rate in real time, as PortAudio's audio thread would,
and :meth:`advance` only waits.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from .fir import PartitionedFir
from .plant import PlantModel

__all__ = ["LoopbackBackend"]

_NOISE_BLOCKS = 997  # a prime number of pre-drawn noise blocks, cycled


class LoopbackBackend:
    """A simulated duplex card playing ``plant`` between its outputs and inputs.

    Its plant's kernel is compiled (or loaded from numba's cache) here, so that
    no block of the stream pays for it.
    """

    name = "loopback"

    def __init__(self, plant: PlantModel, *, fs: float, block: int, latency_blocks: int = 1,
                 paced: bool = False, seed: int = 1, faults=None, dtype=np.float32):
        if latency_blocks < 1:
            raise ValueError("latency_blocks must be >= 1: an output cannot reach the "
                             "input of the same callback")
        self.plant = plant
        self.fs = float(fs)
        self.block = int(block)
        self.n_in, self.n_out = plant.n_in, plant.n_out
        self.latency_blocks = int(latency_blocks)
        self.paced = bool(paced)
        # plant.h is [card input, card output, t]: the plant maps outputs to inputs
        self._fir = PartitionedFir(plant.h, self.block, dtype=dtype)
        self.dtype = self._fir.dtype
        self._indata = np.zeros((self.block, self.n_in), np.float32)
        self._outdata = np.zeros((self.block, self.n_out), np.float32)
        self._fifo = np.zeros((self.latency_blocks, self.n_out, self.block), self.dtype)
        self._field = np.zeros((self.n_in, self.block), self.dtype)
        self._fir.process(self._fifo[0], self._field)      # compile before the stream
        self._fir.reset()
        rng = np.random.default_rng(seed)
        self._noise = None
        if np.any(np.asarray(plant.noise_rms) > 0):
            self._noise = (rng.standard_normal((_NOISE_BLOCKS, self.block, self.n_in))
                           * np.asarray(plant.noise_rms)[None, None, :]).astype(np.float32)
        self.faults = faults if faults is not None and faults.any else None
        self._status = 0
        self._k = 0
        self._callback = None
        self._t0 = None
        self._thread = None
        self._running = False
        self._error = None

    @property
    def realtime(self) -> bool:
        """Stream time is wall time (paced)."""
        return self.paced

    def start(self, callback) -> None:
        self._callback = callback
        self._t0 = time.perf_counter()
        if self.paced:
            self._running = True
            self._thread = threading.Thread(target=self._card, name="bpc-loopback-card",
                                            daemon=True)
            self._thread.start()

    def _card(self) -> None:
        """The paced card's audio thread: one block per period, on the wall clock."""
        period = self.block / self.fs
        while self._running:
            wait = self._t0 + self._k * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            if not self._running:
                break
            try:
                self._one_block()
            except BaseException as exc:    # the card stops, and advance() raises it
                self._error = exc
                self._running = False
                return

    def _one_block(self) -> None:
        """The plant on the output of ``latency_blocks`` blocks ago, then the callback."""
        k, fl = self._k, self.faults
        slot = k % self.latency_blocks
        if fl is not None:
            stall = fl.stall_s(k)
            if stall > 0:
                time.sleep(stall)
                if self.paced:     # the card resumes at its own rate, after an xrun
                    self._t0 += stall
                self._status = 1
            fl.before_plant(k, self._fifo[slot])
        self._fir.process(self._fifo[slot], self._field)
        np.copyto(self._indata, self._field.T, casting="same_kind")
        if self._noise is not None:
            self._indata += self._noise[k % _NOISE_BLOCKS]
        if fl is not None:
            fl.after_plant(k, self._indata)
        status, self._status = self._status, 0
        self._callback(self._indata, self._outdata, self.block, None, status)
        self._fifo[slot] = self._outdata.T
        self._k = k + 1

    def advance(self, n_blocks: int, blocks_done=None, timeout_s: float | None = None) -> None:
        """Run ``n_blocks`` blocks (unpaced), or wait for them (paced; at most ``timeout_s``)."""
        if self._callback is None:
            raise RuntimeError("start() first")
        if not self.paced:
            for _ in range(int(n_blocks)):
                self._one_block()
            return
        target = self._k + int(n_blocks)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        period = self.block / self.fs
        while self._k < target and self._running:
            if deadline is not None and time.monotonic() >= deadline:
                return
            time.sleep(min(period, 0.005))
        if self._error is not None:         # the card's thread died (a callback raised)
            err, self._error = self._error, None
            raise RuntimeError(f"the paced loopback card stopped: {err!r}") from err

    def stop(self) -> None:
        self._running = False
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._thread = None
        self._callback = None

    @property
    def latency_s(self) -> float:
        """Round trip, output to input, before the plant: the block latency."""
        return self.latency_blocks * self.block / self.fs

    def describe(self) -> dict:
        return {"backend": "loopback", "latency_blocks": self.latency_blocks,
                "paced": self.paced, "plant_speed_of_sound_m_s": self.plant.speed_of_sound,
                "plant_taps": int(self.plant.h.shape[-1]), "plant_dtype": self.dtype.name,
                "plant_partitions": self._fir.n_parts,
                "sensor_noise_rms": float(np.max(self.plant.noise_rms, initial=0.0))}
