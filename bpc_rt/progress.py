"""A progress bar on the terminal (stderr), or a line every tenth when not a terminal."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, total: float, unit: str = "", stream=None, enabled=True,
                 *, eta: bool = False):
        self.label, self.total, self.unit = label, float(max(total, 1e-12)), unit
        self.eta = eta
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.enabled = enabled
        self._last_tenth = -1
        self._t0 = time.monotonic()

    def update(self, done: float) -> None:
        if not self.enabled:
            return
        frac = min(1.0, done / self.total)
        left = ""
        if self.eta and frac > 0:
            el = time.monotonic() - self._t0
            left = f", ~{el * (1.0 - frac) / frac:.0f} s left"
        if self.tty:
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            self.stream.write(f"\r{self.label} [{bar}] {100 * frac:5.1f}%  "
                              f"{done:.1f}/{self.total:.1f}{self.unit}  "
                              f"{time.monotonic() - self._t0:.1f} s{left}   ")
            self.stream.flush()
        else:
            tenth = int(10 * frac)
            if tenth > self._last_tenth:
                self._last_tenth = tenth
                self.stream.write(f"{self.label}: {100 * frac:.0f}%{left}\n")
                self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
