"""The one backend protocol that the engine drives.

A backend owns a duplex stream of ``block``-frame buffers, float32,
``(frames, channels)`` like sounddevice's, and calls the engine's callback
``callback(indata, outdata, frames, time_info, status)`` once per block:
from PortAudio's audio thread (device) or from the simulated card
(loopback). The engine never knows which.
"""

from __future__ import annotations

from typing import Protocol
from collections.abc import Callable

__all__ = ["AudioBackend", "Callback"]

Callback = Callable[..., None]


class AudioBackend(Protocol):
    name: str
    fs: float
    block: int
    n_in: int
    n_out: int

    def start(self, callback: Callback) -> None:
        """Open the stream and start calling ``callback`` once per block."""

    realtime: bool   # stream time is wall time (a device, a paced loopback)

    def advance(self, n_blocks: int, blocks_done: Callable[[], int],
                timeout_s: float | None = None) -> None:
        """Return once ``n_blocks`` more blocks have run (``blocks_done`` counts them),
        or once ``timeout_s`` of wall time has passed (a stalled stream)."""

    def stop(self) -> None:
        """Stop and close the stream (idempotent)."""

    def describe(self) -> dict:
        """What this backend is, for reports."""
