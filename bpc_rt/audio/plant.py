"""The simulated acoustic plant between a card's outputs and its inputs.

Built from the geometry with the paper's impulse responses (free-field point
monopoles, ``acoustics.ir_taps`` taps; in a shoebox room, ``loopback.room``,
with the image sources of :mod:`bpc_rt.acoustics.room` added): every secondary source and the
primary source to every error mic and interior mic, and the primary
source's command looped back electrically to the reference input. Every path
also carries the card's converter delay (``loopback.converter_delay``
samples), computed inside the IFFT so that the precursor of each fractional
delay survives the truncation (see ``impulse_responses``). The same
plant runs in-process (the loopback backend) and in ``bpc-rt jack-plant``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..acoustics import impulse_responses
from ..geometry import Geometry
from ..plan import Plan
from ..signals import PrimarySignal, render

__all__ = ["PlantModel", "build_plant", "model_paths"]


@dataclass(frozen=True)
class PlantModel:
    """h[in, out, t]: the response of physical input ``in`` to physical output ``out``.

    noise_rms : (n_in,) ndarray, sensor noise per input channel (0: none).
    speed_of_sound : the plant's own c (may differ from the model's).
    """
    h: np.ndarray
    noise_rms: np.ndarray
    speed_of_sound: float

    @property
    def n_in(self) -> int:
        return self.h.shape[0]

    @property
    def n_out(self) -> int:
        return self.h.shape[1]


def _responses(points, sources, room, *, fs, c, n_taps, fft_size, delay_samples):
    """Free field, or the room's image sources when ``loopback.room`` is set.

    The free-field responses of the last few calls are kept (read-only): the
    model (``model_paths``) and the plant (``build_plant``) of one run ask for
    the same paths, the model for its first ``path_taps`` taps.
    """
    if room is None:
        key = (np.asarray(points, np.float64).tobytes(), np.asarray(sources, np.float64).tobytes(),
               float(fs), float(c), int(fft_size), float(delay_samples))
        hit = _FREE_FIELD.get(key)
        if hit is None or hit.shape[-1] < n_taps:
            hit = impulse_responses(points, sources, fs=fs, c=c, n_taps=n_taps,
                                    fft_size=fft_size, delay_samples=delay_samples)
            hit.flags.writeable = False
            _FREE_FIELD[key] = hit
            while len(_FREE_FIELD) > 8:
                _FREE_FIELD.pop(next(iter(_FREE_FIELD)))
        return hit[..., :n_taps]
    from ..acoustics.room import room_impulse_responses
    return room_impulse_responses(points, sources, room, fs=fs, c=c, n_taps=n_taps,
                                  delay_samples=delay_samples)


#: The last free-field responses :func:`_responses` computed, by their inputs.
_FREE_FIELD: dict = {}


def _paths(geo: Geometry, fs, c, taps, fft_size, pre, room=None):
    kw = {"fs": fs, "c": c, "n_taps": taps, "fft_size": fft_size, "delay_samples": pre}
    sec = _responses(geo.mics, geo.sources, room, **kw)
    pri = _responses(geo.mics, geo.primary, room, **kw)
    if len(geo.interior):
        isec = _responses(geo.interior, geo.sources, room, **kw)
        ipri = _responses(geo.interior, geo.primary, room, **kw)
    else:
        isec = np.zeros((0, geo.n_sources, taps))
        ipri = np.zeros((0, len(geo.primary), taps))
    return sec, pri, isec, ipri


def build_plant(cfg, geo: Geometry, plan: Plan, primary: PrimarySignal | None = None
                ) -> PlantModel:
    """The true plant of the loopback card for this config.

    Sensor noise (``loopback.snr_db``) is white, the same on every mic
    (error and interior), at the SNR against the mean rms of the primary
    field at the error mics for the configured primary signal, in the band
    of the control rate (``0 .. fs / 2``).

    ``plan`` at the card's rate (``plan.fs == cfg.card_fs``) gives the plant
    there: ``acoustics.ir_taps`` and ``ir_fft_size`` times the ratio, the same
    length in seconds; the converter delay is in the card's samples.
    """
    ac, lb = cfg.acoustics, cfg.loopback
    c = lb.plant_speed_of_sound or ac.speed_of_sound
    r = max(1, int(round(plan.fs / cfg.fs)))
    taps = ac.ir_taps * r
    sec, pri, isec, ipri = _paths(geo, plan.fs, c, taps, ac.ir_fft_size * r,
                                  lb.converter_delay, room=lb.room)
    h = np.zeros((plan.n_in, plan.n_out, taps))
    for rows, s, p in ((plan.mic_in, sec, pri), (plan.int_in, isec, ipri)):
        for a, ch in enumerate(rows):
            h[ch, plan.src_out] = s[a]
            if plan.pri_out >= 0:
                h[ch, plan.pri_out] = p[a].sum(axis=0)
    if plan.ref_in >= 0 and plan.pri_out >= 0 and lb.converter_delay < taps:
        h[plan.ref_in, plan.pri_out, lb.converter_delay] = 1.0
    _apply_faults(h, plan, lb.faults)
    noise = np.zeros(plan.n_in)
    if lb.snr_db is not None and primary is not None and plan.pri_out >= 0:
        if r > 1:      # the primary's field at the control rate, where the signal is
            pri = _paths(geo, cfg.fs, c, ac.ir_taps, ac.ir_fft_size, lb.converter_delay / r,
                         room=lb.room)[1]
        n = int(min(8.0 * cfg.fs, 1 << 16))
        cmd = render(primary, n + ac.ir_taps)
        # np.convolve(cmd, pri[m].sum(axis=0))[ir_taps:n] for every mic, by one FFT each
        # (direct convolution took a second at 48 kHz with 1024 taps)
        size = 1 << int(np.ceil(np.log2(len(cmd) + ac.ir_taps - 1)))
        spec = np.fft.rfft(cmd, size) * np.fft.rfft(pri[:geo.n_mics].sum(axis=1), size)
        field = np.fft.irfft(spec, size)[:, ac.ir_taps:n]
        rms = float(np.mean(np.sqrt(np.mean(field ** 2, axis=1))))
        # white over the card's band: the same density, R times the power
        level = rms * 10.0 ** (-lb.snr_db / 20.0) * np.sqrt(r)
        noise[plan.mic_in] = level
        noise[plan.int_in] = level
    return PlantModel(h=h, noise_rms=noise, speed_of_sound=c)


def _apply_faults(h: np.ndarray, plan: Plan, faults) -> None:
    """Wiring faults, in place: swapped cables, dead channels, reversed polarity."""
    if len(faults.swap_mics) == 2:
        a, b = (plan.mic_in[i] for i in faults.swap_mics)
        h[[a, b]] = h[[b, a]]
    if len(faults.swap_sources) == 2:
        a, b = (plan.src_out[i] for i in faults.swap_sources)
        h[:, [a, b]] = h[:, [b, a]]
    for i in faults.dead_mics:
        h[plan.mic_in[i]] = 0.0
    for i in faults.dead_sources:
        h[:, plan.src_out[i]] = 0.0
    for i in faults.flip_mics:
        h[plan.mic_in[i]] *= -1.0
    for i in faults.flip_sources:
        h[:, plan.src_out[i]] *= -1.0


def model_paths(cfg, geo: Geometry, plan: Plan, chain=None) -> np.ndarray:
    """The ``from-plant`` secondary-path model G_hat (M, J, I).

    The plant's own impulse responses at the model's speed of sound
    (``acoustics.speed_of_sound``), with the card's converter delay in them,
    delayed by the card's block latency (``loopback.latency_blocks`` blocks),
    truncated to I = ``control.path_taps``. In a multirate run, the plant's
    responses at the card's rate seen through the chain (``chain``).
    """
    ac = cfg.acoustics
    if plan.ratio > 1:
        return _chain_model(cfg, geo, plan, chain)
    delay = cfg.loopback.latency_blocks * plan.block
    taps = plan.path_taps
    fft = max(ac.ir_fft_size, taps)
    n = max(taps, 1)
    if cfg.loopback.room is None and fft == ac.ir_fft_size:
        n = max(n, ac.ir_taps)      # the plant's own length: build_plant then finds them
    sec = _responses(geo.mics, geo.sources, cfg.loopback.room, fs=plan.fs,
                     c=ac.speed_of_sound, n_taps=n,
                     fft_size=fft,
                     delay_samples=cfg.loopback.converter_delay)
    g = np.zeros((geo.n_mics, geo.n_sources, taps))
    if delay < taps:
        g[:, :, delay:] = sec[:, :, :taps - delay]
    return g


def _chain_model(cfg, geo, plan, chain):
    """:func:`model_paths` through the multirate chain: the card-rate responses at the
    model's c, the card's block latency in them, as the decimator's control samples."""
    from ..multirate import chain_for, chain_impulse
    ac, lb = cfg.acoustics, cfg.loopback
    r = plan.ratio
    chain = chain or chain_for(cfg)
    taps = plan.path_taps
    sec = _responses(geo.mics, geo.sources, lb.room, fs=cfg.card_fs, c=ac.speed_of_sound,
                     n_taps=max(taps * r, ac.ir_taps * r),
                     fft_size=max(ac.ir_fft_size, taps) * r,
                     delay_samples=lb.converter_delay)
    return chain_impulse(chain, sec, taps, card_delay=lb.latency_blocks * cfg.audio.block)
