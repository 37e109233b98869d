"""The multirate chain: the card streams at its rate, the controller runs at its own.

A card rate ``card_fs`` and a control rate ``fs`` with an integer ratio
``R = card_fs / fs``. Every input is low-pass filtered and kept one sample in
``R`` (decimation), every output is put back on the card's grid with zeros
between and low-pass filtered (interpolation, gain ``R``). Both filters are
the same minimum-phase FIR, designed once at start (:func:`design_chain`):
flat to ``passband_hz`` (the control band's top must lie below it), at least
``atten_db`` down from ``fs - passband_hz`` upwards, so that nothing the card
carries folds into the band and no image of it reaches the loudspeakers.

Sample alignment (card samples numbered from the stream's start): control
sample ``k`` of an input is the decimation filter's output at card sample
``k R + R - 1``, the last of its group; control sample ``k`` of an output
enters the interpolation filter at card sample ``(k + D) R``. With the card's
block a multiple of ``R`` every card block is one control block and ``D = 0``:
both instants fall inside the same card block, which is whole before its
outputs are played, so the alignment costs no latency. Otherwise the control
block ``B`` (:func:`control_block_size`) is short, a card block completes a varying
number of them, and the outputs wait ``D = B`` control samples (the
``hold``), the least that never lets the interpolator run ahead of the
controller.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

__all__ = ["Chain", "HOLD_S", "band_top", "causality_margin", "chain_for", "chain_impulse",
           "control_block_size",
           "design_chain", "margin_for", "margin_line", "valid_control_rates"]


@dataclass(frozen=True)
class Chain:
    """A designed chain (see :func:`design_chain`).

    Attributes
    ----------
    card_fs, fs : float
        The card's rate and the control rate, Hz.
    ratio : int
        ``card_fs / fs``.
    h : (N,) float64 ndarray
        The minimum-phase low-pass, unity gain at DC, at the card's rate.
    passband_hz, stopband_hz : float
        Its band edges.
    atten_db : float
        Its worst attenuation from ``stopband_hz`` to ``card_fs / 2`` (measured).
    ripple_db : float
        Its largest deviation from 0 dB over the passband (measured).
    delay_s : float
        Card input to card output through decimator and interpolator (a wire for a
        controller), the group delay averaged over the control band (``band_hz``):
        the two filters', less the ``R - 1`` card samples the alignment gains, plus
        the hold.
    hold : int
        ``D``, control samples the outputs wait (0 when every card block is a whole
        number of control blocks).
    block : int
        The control block, samples.
    band_hz : (float, float)
        The control band the delay was averaged over.
    """

    card_fs: float
    fs: float
    ratio: int
    h: np.ndarray
    passband_hz: float
    stopband_hz: float
    atten_db: float
    ripple_db: float
    delay_s: float
    band_hz: tuple
    hold: int = 0
    block: int = 0

    @property
    def filter_delay_s(self) -> float:
        """One filter's group delay averaged over the band, s."""
        return ((self.delay_s * self.card_fs + self.ratio - 1 - self.hold * self.ratio) / 2
                / self.card_fs)

    def describe(self) -> dict:
        """For reports and the start-up line."""
        return {"card_fs": self.card_fs, "fs": self.fs, "ratio": self.ratio,
                "filter_taps": len(self.h), "passband_hz": self.passband_hz,
                "stopband_hz": self.stopband_hz, "atten_db": round(self.atten_db, 1),
                "ripple_db": round(self.ripple_db, 4), "delay_ms": round(self.delay_s * 1e3, 3),
                "hold_samples": self.hold, "band_hz": list(self.band_hz)}

    def line(self) -> str:
        """One line for the start-up print."""
        return (f"multirate: card {self.card_fs:g} Hz, control {self.fs:g} Hz (R = "
                f"{self.ratio}); decimator and interpolator {len(self.h)} taps each, "
                f"minimum phase, flat to {self.passband_hz:g} Hz, {self.atten_db:.1f} dB "
                f"down from {self.stopband_hz:g} Hz; chain delay {self.delay_s * 1e3:.2f} ms "
                f"over {self.band_hz[0]:g}-{self.band_hz[1]:g} Hz"
                + (f" (of it, a hold of {self.hold} control samples: the card's block is not "
                   f"a multiple of R x the control block {self.block})" if self.hold else ""))


def band_top(cfg) -> tuple[float, float]:
    """The control band of a config's signal, Hz: a tone's frequency, a noise's band."""
    s = cfg.signal
    if s.kind == "tone":
        return (s.frequency_hz, s.frequency_hz)
    lo, hi = s.band_hz
    return (max(lo, 0.0), min(hi, cfg.fs / 2))


def chain_for(cfg) -> Chain | None:
    """The chain of a config (None when the card runs at the control rate)."""
    if cfg.ratio == 1 and cfg.card_fs == cfg.fs:
        return None
    return _designed(cfg.card_fs, cfg.fs, band_top(cfg), cfg.audio.passband_hz,
                     cfg.audio.block, cfg.audio.control_block)


@functools.lru_cache(maxsize=8)
def _designed(card_fs, fs, band, passband_hz, block, control):
    return design_chain(card_fs, fs, band, passband_hz=passband_hz, block=block,
                        control_block=control)


#: The longest default hold, s: the control block when the card's is not a multiple
#: of R (shorter blocks, more engine calls a card block; a longer hold, more delay).
HOLD_S = 0.002


def control_block_size(card_block: int, r: int, fs: float, control=None) -> int:
    """The control block: ``control`` if given, else ``card_block / r`` when ``r``
    divides it, else the longest block of at most ``HOLD_S`` (and at least 1)."""
    if control:
        return int(control)
    if card_block % r == 0:
        return card_block // r
    return max(1, min(card_block // r, int(HOLD_S * fs)))


def valid_control_rates(card_fs: float, band_hz: float, fraction: float, block: int,
                        around: float, n: int = 3) -> list[float]:
    """Control rates ``card_fs / R`` (``2 <= R <= block``) whose passband (``fraction``
    of the rate) holds ``band_hz``, the ``n`` nearest ``around``."""
    ok = [card_fs / r for r in range(2, block + 1) if band_hz <= fraction * card_fs / r]
    return sorted(ok, key=lambda f: abs(f - around))[:n]


def design_chain(card_fs: float, fs: float, band_hz=(0.0, 0.0), *, passband_hz=None,
                 atten_db: float = 60.0, block: int | None = None,
                 control_block: int | None = None) -> Chain:
    """The chain between ``card_fs`` and ``fs``, or ConfigError in one line.

    Parameters
    ----------
    card_fs, fs : float
        Hz; ``card_fs / fs`` must be an integer ``R >= 2``.
    band_hz : (lo, hi)
        The control band: its top must lie at or below the passband edge.
    passband_hz : float, optional
        The passband's edge (default ``0.4 fs``); below ``fs / 2``.
    atten_db : float
        Attenuation required from ``fs - passband_hz`` up to ``card_fs / 2``.
    block : int, optional
        The card's block (at least ``R``).
    control_block : int, optional
        The control block (default :func:`control_block_size`); unless the card's block
        is a multiple of ``R`` times it, the outputs wait one control block
        (``Chain.hold``).
    """
    import scipy.signal as ss
    ratio = card_fs / fs
    r = int(round(ratio))
    frac = (passband_hz / fs) if passband_hz else 0.4
    near = ", ".join(f"{f:g}" for f in valid_control_rates(card_fs, band_hz[1], frac,
                                                          max(block or 0, 4 * r), fs))
    if abs(ratio - r) > 1e-9 * ratio or r < 2:
        raise ConfigError([f"fs: the card's rate {card_fs:g} Hz over the control rate "
                           f"{fs:g} Hz is {ratio:g}, not an integer >= 2; nearest valid "
                           f"control rates: {near}"])
    if block is not None and block < r:
        raise ConfigError([f"audio.block: the card's block {block} is shorter than R = {r} "
                           f"({card_fs:g} Hz / {fs:g} Hz): no whole control sample a block"])
    b = control_block_size(block or r, r, fs, control_block)
    if block is not None and b * r > block:
        raise ConfigError([f"audio.control_block: {b} control samples are more than the "
                           f"card's block {block} holds at R = {r}"])
    hold = 0 if block is None or block % (r * b) == 0 else b
    fp = float(passband_hz) if passband_hz else 0.4 * fs
    if not 0 < fp < fs / 2:
        raise ConfigError([f"audio.passband_hz: {fp:g} Hz must lie in (0, fs / 2 = "
                           f"{fs / 2:g} Hz)"])
    if band_hz[1] > fp:
        raise ConfigError([f"signal: the control band's top {band_hz[1]:g} Hz is above the "
                           f"decimator's passband {fp:g} Hz (card {card_fs:g} Hz, control "
                           f"{fs:g} Hz, R = {r}); nearest valid control rates: {near}"])
    fstop = fs - fp
    width = (fstop - fp) / (card_fs / 2)
    # the homomorphic minimum phase has the square root of the linear-phase magnitude:
    # design for twice the attenuation, then lengthen until the measured one holds
    n, beta = ss.kaiserord(2 * atten_db + 6, width)
    for _ in range(12):
        n |= 1
        lin = ss.firwin(n, (fp + fstop) / 2, window=("kaiser", beta), fs=card_fs)
        h = ss.minimum_phase(lin, method="homomorphic")
        h = h / h.sum()
        w, resp = ss.freqz(h, worN=max(1 << 14, 8 * len(h)), fs=card_fs)
        mag = 20 * np.log10(np.maximum(np.abs(resp), 1e-300))
        att = -float(mag[w >= fstop].max())
        rip = float(np.abs(mag[w <= fp]).max())
        if att >= atten_db:
            break
        n = int(n * 1.1) + 2
    else:
        raise ConfigError([f"audio: no chain filter reaches {atten_db:g} dB between "
                           f"{fp:g} and {fstop:g} Hz at {card_fs:g} Hz"])
    lo, hi = band_hz
    grid = np.linspace(max(lo, fs / 1000), max(hi, lo, fs / 1000), 64)
    both = np.convolve(h, h)
    _, gd = ss.group_delay((both, [1.0]), w=grid, fs=card_fs)
    return Chain(card_fs=float(card_fs), fs=float(fs), ratio=r, h=h, passband_hz=fp,
                 stopband_hz=fstop, atten_db=att, ripple_db=rip,
                 delay_s=(float(np.mean(gd)) - (r - 1) + hold * r) / card_fs,
                 band_hz=(float(lo), float(hi)), hold=hold, block=b)


def chain_impulse(chain: Chain, h_card: np.ndarray, n_taps: int,
                  card_delay: int = 0) -> np.ndarray:
    """Control-rate impulse responses of card-rate paths seen through the chain.

    ``h_card`` (..., T) at the card's rate (output of the interpolator to input of
    the decimator), delayed by ``card_delay`` more card samples (the card's
    latency); the result (..., n_taps): a unit impulse at control sample 0 of an
    output, as the decimator's control samples of the input.
    """
    r = chain.ratio
    g = np.asarray(h_card, dtype=np.float64)
    n_card = g.shape[-1] + 2 * len(chain.h)
    size = 1 << int(np.ceil(np.log2(n_card)))
    spec = np.fft.rfft(g, size) * (r * np.fft.rfft(np.convolve(chain.h, chain.h), size))
    full = np.fft.irfft(spec, size)
    idx = np.arange(n_taps) * r + r - 1 - chain.hold * r - int(card_delay)
    out = np.zeros(g.shape[:-1] + (n_taps,))
    ok = (idx >= 0) & (idx < size)
    out[..., ok] = full[..., idx[ok]]
    return out


def causality_margin(cfg, geo, chain: Chain | None, card_latency_s: float,
                     reference_decimated: bool | None = None) -> dict:
    """The primary's lead over the controller's way to the mics, s.

    ``primary_s``: the primary's flight to the nearest error mic; against it the
    output's way there: the interpolator's delay, the card's
    round-trip latency (``card_latency_s``, as the backend reports it), and the
    flight from that mic's nearest source. A reference that passes the
    decimator (an input, or the primary a multirate card plays at its rate;
    ``reference_decimated``, default: an input reference) adds its delay.
    ``margin_s`` negative: a broadband primary cannot be cancelled there (a tone
    still can).
    """
    c = cfg.acoustics.speed_of_sound
    d_pri = np.linalg.norm(geo.mics[:, None, :] - geo.primary[None, :, :], axis=-1).min(axis=1)
    m = int(np.argmin(d_pri))
    d_sec = float(np.linalg.norm(geo.sources - geo.mics[m], axis=-1).min())
    if reference_decimated is None:
        reference_decimated = cfg.signal.reference == "input"
    if chain is None:
        half = 0.0
    else:       # the interpolator's filter; a decimated reference's decimator as well
        half = chain.filter_delay_s * (2 if reference_decimated else 1)
    parts = {"primary_s": float(d_pri[m] / c), "chain_s": half,
             "card_latency_s": float(card_latency_s), "secondary_s": d_sec / c}
    parts["margin_s"] = (parts["primary_s"] - parts["chain_s"] - parts["card_latency_s"]
                         - parts["secondary_s"])
    parts["mic"] = m + 1
    return parts


def margin_line(parts: dict) -> str:
    """The causality margin in one line (a warning when negative)."""
    ms = {k: v * 1e3 for k, v in parts.items() if k.endswith("_s")}
    head = "causality margin" if ms["margin_s"] >= 0 else "WARNING: negative causality margin"
    return (f"{head}: {ms['margin_s']:+.2f} ms at mic {parts['mic']} (primary's flight "
            f"{ms['primary_s']:.2f} ms against chain {ms['chain_s']:.2f} + card "
            f"{ms['card_latency_s']:.2f} + secondary flight {ms['secondary_s']:.2f} ms)"
            + ("; broadband noise cannot be cancelled there" if ms["margin_s"] < 0 else ""))


def margin_for(cfg, geo, backend) -> dict:
    """:func:`causality_margin` of a run on ``backend`` (its reported latency; the
    loopback card's converter delay added, which a real card's report includes)."""
    lat = float(getattr(backend, "latency_s", 0.0) or 0.0)
    if cfg.audio.backend == "loopback":
        lat += cfg.loopback.converter_delay / cfg.card_fs
    return causality_margin(cfg, geo, getattr(backend, "chain", None), lat,
                            cfg.signal.reference == "input"
                            or bool(getattr(backend, "plays_primary", False)))
