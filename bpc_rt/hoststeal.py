"""The host's stolen CPU time while a run or a benchmark runs, from ``/proc/stat``.

On a virtual machine the hypervisor may run other guests on this machine's
vCPUs: the time it takes (the ``steal`` column) is neither ours nor idle, and
a thread descheduled for it stalls for milliseconds. A closed loop of two
threads that hand over blocks, or an audio callback with a 5 ms period, feels
that more than a one-thread program does, so the tools that time them print
the share of CPU time stolen while they ran beside their figures; every
supervised stream (``Supervisor.run_loop``) measures it, and the reports of
``bpc-rt control`` and ``bpc-rt identify`` carry it (``host_steal_share``)
beside their xruns and callback times: a slow run on a stealing host is the
host's, not the code's. A thread's CPU time leaves the stolen time out, its
wall time does not. ``None`` where the system has
no ``/proc/stat`` (not Linux).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["STEAL_NOTED", "StealMeter", "steal_note", "steal_text"]

# the stolen share from which a run's wall times are the host's as much as the code's
# (the figures behind it: docs/perf.md)
STEAL_NOTED = 0.01

_STAT = Path("/proc/stat")


def _cpu_times() -> list[int] | None:
    """The all-CPU line of ``/proc/stat``: user nice system idle iowait irq softirq steal..."""
    try:
        first = _STAT.read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    return [int(v) for v in first[1:]] if first and first[0] == "cpu" else None


class StealMeter:
    """The share of all CPU time stolen since it was made."""

    STEAL = 7        # the column of steal in the cpu line (after user .. softirq)

    def __init__(self):
        self._t0 = _cpu_times()

    def share(self) -> float | None:
        """Stolen / total CPU time since the start, in [0, 1]; None if unknown."""
        t1 = _cpu_times()
        n = self.STEAL + 1
        if self._t0 is None or t1 is None or min(len(self._t0), len(t1)) < n:
            return None
        # guest time (columns after steal) is already counted in user and nice
        d = [b - a for a, b in zip(self._t0[:n], t1[:n], strict=True)]
        total = sum(d)
        return d[self.STEAL] / total if total > 0 else None


def steal_text(share: float | None) -> str:
    """A :meth:`StealMeter.share` in words, for the tools' output."""
    return ("host's stolen CPU time unknown" if share is None
            else f"host's stolen CPU time {100 * share:.1f} %")


def steal_note(share: float | None) -> str:
    """:func:`steal_text` for a run's summary line, from ``STEAL_NOTED`` on ("" below it:
    a lab PC that is no virtual machine never sees it)."""
    if share is None or share < STEAL_NOTED:
        return ""
    return f"; {steal_text(share)} (wall times include it)"
