"""The Plan: what a run needs, resolved once from the Config and the Geometry.

Channel maps (physical channel -> role), counts, filter sizes and groups,
all as 0-based int64 arrays ready for the jitted engine.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .geometry import Geometry

__all__ = ["Plan", "make_plan"]


@dataclass(frozen=True)
class Plan:
    """Channel maps and sizes of a run (0-based physical channels; -1: none).

    Attributes
    ----------
    fs : float
    block : int
    n_in, n_out : int
        Physical channels opened on the card.
    ref_in : int
        Input channel of the reference, -1 if the reference is internal only.
    mic_in : (M,) int64 ndarray
    int_in : (Q,) int64 ndarray
        Interior (measurement) mics, in the order of ``interior_names``.
    src_out : (J,) int64 ndarray
    pri_out : int
        Output channel driving the primary source, -1 if none.
    reference : str
        ``internal`` (the command signal) or ``input`` (read from ``ref_in``).
    groups : tuple of ((mics,), (sources,))
    path_taps, filter_taps : int
        I and L.
    interior_names : tuple of str
    card_fs : float
        The card's rate (``fs`` but in a multirate run, :mod:`bpc_rt.multirate`).
    ratio : int
        ``card_fs / fs``.
    card_block : int
        The card's frames per callback (``block`` but in a multirate run).
    """
    fs: float
    block: int
    n_in: int
    n_out: int
    ref_in: int
    mic_in: np.ndarray
    int_in: np.ndarray
    src_out: np.ndarray
    pri_out: int
    reference: str
    groups: tuple
    path_taps: int
    filter_taps: int
    interior_names: tuple
    card_fs: float = 0.0
    ratio: int = 1
    card_block: int = 0

    @property
    def n_mics(self) -> int:
        return len(self.mic_in)

    @property
    def n_sources(self) -> int:
        return len(self.src_out)

    @property
    def n_interior(self) -> int:
        return len(self.int_in)

    def card_plan(self) -> Plan:
        """This plan at the card's rate and block (itself at one rate): what the card
        and its simulated plant run at in a multirate run."""
        if self.ratio == 1:
            return self
        return dataclasses.replace(self, fs=self.card_fs, block=self.card_block)

    def describe(self) -> dict:
        """The channel maps as a user reads them (numbered from 1)."""
        def one(v):
            return None if v < 0 else int(v) + 1
        return {"inputs": {"reference": one(self.ref_in),
                           "error_mics": [int(v) + 1 for v in self.mic_in],
                           "interior_mics": [int(v) + 1 for v in self.int_in]},
                "outputs": {"sources": [int(v) + 1 for v in self.src_out],
                            "primary": one(self.pri_out)},
                "channels_in": self.n_in, "channels_out": self.n_out,
                "card_fs": self.card_fs or self.fs, "fs": self.fs, "ratio": self.ratio}


def make_plan(cfg, geo: Geometry) -> Plan:
    """Resolve channel maps; empty maps take the standard layout.

    Standard layout: inputs 1 = reference, 2..M+1 = error mics, then the
    interior mics; outputs 1..J = sources, J+1 = primary.
    """
    from .positions import check_counts
    check_counts(cfg, geo)
    a = cfg.audio
    J, Q = geo.n_sources, len(geo.interior)
    M = geo.n_physical if geo.n_physical is not None else geo.n_mics
    ins, outs = a.inputs, a.outputs
    ref = ins.reference if ins.reference is not None else (0 if not ins.error_mics else -1)
    mic = ins.error_mics or tuple(range(1, M + 1))
    inner = ins.interior_mics or (tuple(range(M + 1, M + 1 + Q)) if not ins.error_mics else ())
    # interior mics with a weight in the cost are error mics too, read on their own channel
    mic = tuple(mic) + tuple(inner[i] for i in geo.weighted_interior if i < len(inner))
    src = outs.sources or tuple(range(J))
    pri = outs.primary if outs.primary is not None else (J if not outs.sources else -1)
    used_in = [ref, *mic, *inner]
    used_out = [*src, pri]
    n_in = a.channels_in or (max(used_in) + 1)
    n_out = a.channels_out or (max(used_out) + 1)
    return Plan(fs=float(cfg.fs), block=int(cfg.block), n_in=int(n_in), n_out=int(n_out),
                ref_in=int(ref), mic_in=np.array(mic, np.int64), int_in=np.array(inner, np.int64),
                src_out=np.array(src, np.int64), pri_out=int(pri),
                reference=cfg.signal.reference, groups=geo.groups,
                path_taps=int(cfg.control.path_taps), filter_taps=int(cfg.control.filter_taps),
                interior_names=tuple(geo.interior_names)[:len(inner)],
                card_fs=float(cfg.card_fs), ratio=int(cfg.ratio),
                card_block=int(cfg.audio.block))
