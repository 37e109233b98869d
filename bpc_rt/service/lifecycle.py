"""Signals, turned into requests that the supervisor acts on between blocks.

One place installs the handlers (:class:`Signals`, a context manager, main
thread only). The handlers only set flags, except for the second stop signal:

- SIGTERM / SIGINT: a stop request (fade out, save, report, exit 0);
- a second SIGTERM / SIGINT while stopping: mute the outputs at once (the
  ``emergency`` callback), wait two block periods so the card has played
  zeros, and leave with ``os._exit(128 + signum)``;
- SIGHUP: a reload request (re-read the config, apply what may change live).

The audio thread never runs any of this: Python runs signal handlers in the
main thread, between bytecodes.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

__all__ = ["Signals"]

_STOP = (signal.SIGTERM, signal.SIGINT)


class Signals:
    """``with Signals(emergency=..., mute_wait_s=...) as sig:`` then poll ``sig.stop``."""

    def __init__(self, *, emergency=None, mute_wait_s: float = 0.05, stream=None):
        self.emergency = emergency
        self.mute_wait_s = float(mute_wait_s)
        self.stream = stream or sys.stderr
        self.stop: str | None = None      # name of the first stop signal
        self.reload = False
        self._old = {}

    def _on_stop(self, signum, frame):
        name = signal.Signals(signum).name
        if self.stop is None:
            self.stop = name
            return
        # the second one: outputs to zero now, then leave without cleaning up
        if self.emergency is not None:
            try:
                self.emergency()
            except Exception:  # noqa: BLE001 - nothing may stop the exit
                pass
        time.sleep(self.mute_wait_s)
        try:
            self.stream.write(f"{name} again while stopping ({self.stop}): outputs muted, "
                              f"exiting at once\n")
            self.stream.flush()
        except Exception:  # noqa: BLE001
            pass
        os._exit(128 + signum)

    def _on_hup(self, signum, frame):
        self.reload = True

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self   # signals can only be handled in the main thread
        for s in _STOP:
            self._old[s] = signal.signal(s, self._on_stop)
        if hasattr(signal, "SIGHUP"):
            self._old[signal.SIGHUP] = signal.signal(signal.SIGHUP, self._on_hup)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()
        return False

    def take_reload(self) -> bool:
        """True once per SIGHUP received."""
        r, self.reload = self.reload, False
        return r
