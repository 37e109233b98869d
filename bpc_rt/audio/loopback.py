"""The loopback backend: a simulated sound card around the free-field plant.

It drives the engine's callback with the same block contract as a real
duplex card: float32 ``(frames, channels)`` buffers, every ``block`` frames.
What the engine writes at callback k first reaches the inputs at callback
k + ``latency_blocks`` (so an identified path includes the I/O latency, as on
real hardware); the inputs are the plant's response plus white sensor noise.
Unpaced it runs as fast as the CPU allows (CI); paced, in real time.
"""

from __future__ import annotations

import time

import numpy as np

from .mimo_fir import MimoFir
from .plant import PlantModel

__all__ = ["LoopbackBackend"]

_NOISE_BLOCKS = 997  # a prime number of pre-drawn noise blocks, cycled


class LoopbackBackend:
    """A simulated duplex card playing ``plant`` between its outputs and inputs."""

    name = "loopback"

    def __init__(self, plant: PlantModel, *, fs: float, block: int, latency_blocks: int = 1,
                 paced: bool = False, seed: int = 1):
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
        self._fir = MimoFir(plant.h, max_block=self.block)
        self._indata = np.zeros((self.block, self.n_in), np.float32)
        self._outdata = np.zeros((self.block, self.n_out), np.float32)
        self._fifo = np.zeros((self.latency_blocks, self.n_out, self.block))
        self._field = np.zeros((self.n_in, self.block))
        rng = np.random.default_rng(seed)
        noisy = np.asarray(plant.noise_rms) > 0
        self._noise = None
        if noisy.any():
            self._noise = (rng.standard_normal((_NOISE_BLOCKS, self.block, self.n_in))
                           * np.asarray(plant.noise_rms)[None, None, :]).astype(np.float32)
        self._k = 0
        self._callback = None
        self._t0 = None

    def start(self, callback) -> None:
        self._callback = callback
        self._t0 = time.perf_counter()

    def _one_block(self) -> None:
        slot = self._k % self.latency_blocks
        self._fir.process(self._fifo[slot], self._field)
        np.copyto(self._indata, self._field.T, casting="same_kind")
        if self._noise is not None:
            self._indata += self._noise[self._k % _NOISE_BLOCKS]
        self._callback(self._indata, self._outdata, self.block, None, 0)
        self._fifo[slot] = self._outdata.T
        self._k += 1

    def advance(self, n_blocks: int, blocks_done=None) -> None:
        if self._callback is None:
            raise RuntimeError("start() first")
        for _ in range(int(n_blocks)):
            self._one_block()
            if self.paced:
                due = self._t0 + self._k * self.block / self.fs
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)

    def stop(self) -> None:
        self._callback = None

    def describe(self) -> dict:
        return {"backend": "loopback", "latency_blocks": self.latency_blocks,
                "paced": self.paced, "plant_speed_of_sound_m_s": self.plant.speed_of_sound,
                "plant_taps": int(self.plant.h.shape[-1]),
                "sensor_noise_rms": float(np.max(self.plant.noise_rms, initial=0.0))}
