"""The systemd notify protocol, spoken directly: one datagram on a Unix socket.

``$NOTIFY_SOCKET`` names the socket (a path, or ``@name`` in the abstract
namespace); each message is newline-separated ``KEY=value`` lines. With no
``$NOTIFY_SOCKET`` (not run by systemd with ``Type=notify``) every call is a
no-op. ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``, if set, naming this
process) asks for ``WATCHDOG=1`` at least that often; bpc-rt pings at half
the interval, and only while the audio callback's heartbeat moves (the
supervisor decides; this module only sends).
"""

from __future__ import annotations

import os
import socket
import time

__all__ = ["Notifier"]


class Notifier:
    """sd_notify for one process.

    Parameters
    ----------
    env : mapping, optional
        Where to read ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID``
        (default: the process environment).
    """

    def __init__(self, env=None):
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET") or None
        if addr and addr.startswith("@"):
            addr = "\0" + addr[1:]
        self.address = addr
        self._sock = None
        self.watchdog_s = None
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        if usec and (not pid or pid == str(os.getpid())):
            try:
                v = int(usec)
            except ValueError:
                v = 0
            if v > 0:
                self.watchdog_s = v / 1e6
        self.sent: list[str] = []   # the last few messages, for the status file and tests
        self._last_ping = None
        self._stopping = False          # STOPPING=1 sent: keepalive() sends nothing

    @property
    def enabled(self) -> bool:
        return self.address is not None

    @property
    def ping_interval_s(self) -> float | None:
        """How often to send WATCHDOG=1 (a third of WatchdogSec: a late tick under load
        still leaves a margin), or None."""
        return None if self.watchdog_s is None else self.watchdog_s / 3.0

    def send(self, *lines: str) -> bool:
        """Send one datagram of ``lines``; False if there is no socket or it failed."""
        if self.address is None:
            return False
        msg = "\n".join(lines)
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)
            self._sock.sendto(msg.encode("utf-8", "replace"), self.address)
        except OSError:
            return False
        self.sent = (self.sent + [msg])[-8:]
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={text}")

    def watchdog(self) -> bool:
        self._last_ping = time.monotonic()
        return self.send("WATCHDOG=1")

    def keepalive(self) -> bool:
        """WATCHDOG=1 if a quarter of the watchdog interval has passed since the last ping.

        For the work outside the stream that can outlast ``WatchdogSec`` (a solve, a
        plot, large files): call it whenever that work makes progress, so that the
        pings stop when it stalls. Nothing after :meth:`stopping`. False when nothing was
        sent."""
        if self.watchdog_s is None or self._stopping:
            return False
        now = time.monotonic()
        if self._last_ping is not None and now - self._last_ping < self.watchdog_s / 4.0:
            return False
        return self.watchdog()

    def reloading(self) -> bool:
        """RELOADING=1 (with the monotonic time systemd asks for); send ready() after."""
        usec = int(time.clock_gettime(time.CLOCK_MONOTONIC) * 1e6)
        return self.send("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def stopping(self, status: str | None = None) -> bool:
        self._stopping = True
        return self.send("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
