"""A progress bar on the terminal (stderr), or a line every tenth when not a terminal."""

from __future__ import annotations

import sys
import time


class Progress:
    """A bar of ``done`` out of ``total``; with ``eta``, the time left.

    The time left comes from the rate since the first update, not since the bar
    was made: what ran before the first unit of work (a stream opening, kernels
    loading from numba's cache) is not a rate of that work. Timed from the bar's
    making, the first line of a 10 s solve said "~45 s left" and the measurement's
    "~46 s" with 4 s to go. The first update has no rate yet, so it gives no time.
    ``clock``: seconds (``time.monotonic``; tests give their own).
    """

    def __init__(self, label: str, total: float, unit: str = "", stream=None, enabled=True,
                 *, eta: bool = False, clock=time.monotonic):
        self.label, self.total, self.unit = label, float(max(total, 1e-12)), unit
        self.eta = eta
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.enabled = enabled
        self._last_tenth = -1
        self._clock = clock
        self._t0 = clock()
        self._first = None          # (time, fraction) of the first update

    def left_s(self, frac: float, now: float) -> float | None:
        """Seconds left at ``frac`` done, from the rate since the first update; None
        without a rate (no update yet, or no progress since the first)."""
        if self._first is None:
            return None
        t1, f1 = self._first
        if frac <= f1:
            return None
        return (now - t1) * (1.0 - frac) / (frac - f1)

    def update(self, done: float) -> None:
        if not self.enabled:
            return
        frac = min(1.0, done / self.total)
        now = self._clock()
        if self._first is None:
            self._first = (now, frac)
        left = ""
        if self.eta:
            s = self.left_s(frac, now)
            if s is not None:
                left = f", ~{s:.0f} s left"
        if self.tty:
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            self.stream.write(f"\r{self.label} [{bar}] {100 * frac:5.1f}%  "
                              f"{done:.1f}/{self.total:.1f}{self.unit}  "
                              f"{now - self._t0:.1f} s{left}   ")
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


class SlowNotice:
    """A with-block that says what it is doing if it takes longer than ``after_s``.

    For work that is usually quick but sometimes long with nothing to count,
    e.g. loading compiled kernels from numba's cache (fast) or compiling them
    (the first run after an install or an edit: tens of seconds): a line when
    ``after_s`` has passed, one every ``every_s`` after, and the time taken at
    the end, so that a cold start is never silent.  Nothing is printed when the
    block finishes within ``after_s``.
    """

    def __init__(self, label: str, *, after_s: float = 1.0, every_s: float = 5.0,
                 stream=None):
        import threading
        self.label, self.after_s, self.every_s = label, after_s, every_s
        self.stream = stream or sys.stderr
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.spoke = False

    def _run(self):
        t0 = time.monotonic()
        wait = self.after_s
        while not self._done.wait(wait):
            self.spoke = True
            self.stream.write(f"{self.label} ({time.monotonic() - t0:.0f} s so far)\n")
            self.stream.flush()
            wait = self.every_s

    def __enter__(self):
        self._t0 = time.monotonic()
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._done.set()
        self._thread.join()
        if self.spoke:
            self.stream.write(f"{self.label}: done in {time.monotonic() - self._t0:.1f} s\n")
            self.stream.flush()
