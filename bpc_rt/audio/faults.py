"""Faults the loopback card injects mid-run, on a schedule (``loopback.faults.events``).

What happens in real labs, to prove that the safety layer and the service
see it:

``flip_source``   the source's true paths change sign (a loudspeaker rewired backwards)
``scale_source``  the source's true paths scaled by ``factor``
``dead_mic``      the mic's input reads zero
``clip_mic``      the mic's input clips at ``level``
``nan_burst``     the mic's input reads NaN
``stall``         the card stops calling the callback for ``duration_s`` (wall time when
                  paced), then reports an xrun on the first block after
``step_spike``    the controller's step is multiplied by ``factor`` (applied by the
                  control run, not the card)

Each starts at ``at_s`` of stream time and lasts ``duration_s`` (null: to the
end). Channels count from 1, in role order (source j, mic m), as in YAML.
The card calls :meth:`FaultInjector.before_plant` on the block it is about to
play through the plant and :meth:`after_plant` on the input block it is about to
hand to the callback; both work in place on the card's own arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FaultInjector", "Scheduled"]

CARD_KINDS = ("flip_source", "scale_source", "dead_mic", "clip_mic", "nan_burst", "stall")


@dataclass(frozen=True)
class Scheduled:
    kind: str
    start: int            # first block
    stop: int | None      # first block after it (None: for good)
    channel: int          # physical channel (-1: none)
    factor: float
    level: float
    duration_s: float

    def active(self, k: int) -> bool:
        return k >= self.start and (self.stop is None or k < self.stop)


def schedule(events, *, fs: float, block: int, plan=None) -> list:
    """Scheduled events from ``loopback.faults.events`` (channel numbers to physical)."""
    out = []
    for ev in events:
        start = int(round(ev.at_s * fs / block))
        stop = None if ev.duration_s is None else start + max(1, int(np.ceil(
            ev.duration_s * fs / block)))
        ch = -1
        if ev.channel is not None and plan is not None:
            if ev.kind.endswith("_source"):
                ch = int(plan.src_out[ev.channel])
            elif ev.kind.endswith("_mic") or ev.kind == "nan_burst":
                ch = int(plan.mic_in[ev.channel])
        out.append(Scheduled(ev.kind, start, stop, ch, float(ev.factor), float(ev.level),
                             float(ev.duration_s or 0.0)))
    return out


class FaultInjector:
    """The card's side of the schedule: gains before the plant, damage after it."""

    def __init__(self, events: list, n_out: int):
        self.events = [e for e in events if e.kind in CARD_KINDS]
        self.gain = np.ones(n_out)
        self._stalled: set[int] = set()
        self.any = bool(self.events)

    def stall_s(self, k: int) -> float:
        """Seconds to stall before block ``k`` (once per stall event)."""
        for i, e in enumerate(self.events):
            if e.kind == "stall" and k == e.start and i not in self._stalled:
                self._stalled.add(i)
                return e.duration_s
        return 0.0

    def before_plant(self, k: int, out: np.ndarray) -> None:
        """Scale the card's output block ``out`` (n_out, B) by the source faults active."""
        g = self.gain
        g[:] = 1.0
        hit = False
        for e in self.events:
            if e.channel >= 0 and e.active(k):
                if e.kind == "flip_source":
                    g[e.channel] *= -1.0
                    hit = True
                elif e.kind == "scale_source":
                    g[e.channel] *= e.factor
                    hit = True
        if hit:
            out *= g[:, None]

    def after_plant(self, k: int, indata: np.ndarray) -> None:
        """Damage the input block ``indata`` (B, n_in) by the mic faults active."""
        for e in self.events:
            if e.channel < 0 or not e.active(k):
                continue
            col = indata[:, e.channel]
            if e.kind == "dead_mic":
                col[:] = 0.0
            elif e.kind == "clip_mic":
                np.clip(col, -e.level, e.level, out=col)
            elif e.kind == "nan_burst":
                col[:] = np.nan
