"""The primary signal: a tone, band-limited white noise, or a WAV file.

bpc-rt generates it and sends it to the primary output; its command signal is
the FXLMS reference (as in the paper). Tones are generated sample by sample
in the engine (a phase accumulator, continuous for ever); noise and WAV files
are tables that the engine loops. A noise table is synthesised in the
frequency domain, so it is periodic: the loop has no seam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

__all__ = ["PrimarySignal", "make_primary", "band_noise"]

KIND_TONE, KIND_TABLE = 0, 1
_NOISE_TABLE = 1 << 18   # 128 s at 2048 Hz before it repeats


@dataclass(frozen=True)
class PrimarySignal:
    """What the engine needs to generate the primary command.

    kind : 0 tone, 1 table
    table : (N,) float64 ndarray (tone: one sample, unused)
    freq_norm : tone frequency / fs (cycles per sample)
    level : tone peak; tables are already scaled
    """
    kind: int
    table: np.ndarray
    freq_norm: float
    level: float
    description: str
    is_tone: bool
    frequency_hz: float

    @property
    def power(self) -> float:
        """Mean square of the command signal."""
        if self.kind == KIND_TONE:
            return 0.5 * self.level ** 2
        return float(np.mean(self.table ** 2))


def band_noise(n: int, fs: float, band, rms: float, seed: int) -> np.ndarray:
    """Periodic white noise of ``n`` samples, flat in ``band`` (Hz), scaled to ``rms``."""
    rng = np.random.default_rng(seed)
    f = np.fft.rfftfreq(n, 1.0 / fs)
    lo, hi = band
    mask = (f >= lo) & (f <= hi)
    mask[0] = False  # no DC
    spec = np.zeros(len(f), complex)
    k = int(mask.sum())
    if k == 0:
        raise ConfigError([f"signal.band_hz: no frequency bin in {list(band)} Hz"])
    spec[mask] = np.exp(2j * np.pi * rng.random(k))
    x = np.fft.irfft(spec, n=n)
    return x * (rms / np.sqrt(np.mean(x * x)))


def _read_wav(path: str, fs: float) -> np.ndarray:
    try:
        from scipy.io import wavfile
        rate, data = wavfile.read(path)
    except (OSError, ValueError) as exc:
        raise ConfigError([f"signal.wav: cannot read {path}: {exc}"]) from None
    if rate != int(round(fs)):
        raise ConfigError([f"signal.wav: {path} is sampled at {rate} Hz, the run at {fs:g} Hz"])
    data = np.asarray(data)
    if data.ndim == 2:
        data = data[:, 0]
    if data.dtype.kind == "i":
        data = data / float(np.iinfo(data.dtype).max)
    elif data.dtype.kind == "u":
        data = (data - 128.0) / 128.0
    data = data.astype(np.float64)
    if data.size == 0 or not np.isfinite(data).all():
        raise ConfigError([f"signal.wav: {path} is empty or holds non-finite samples"])
    return data


def make_primary(sig, fs: float, table_scale: int = 1) -> PrimarySignal:
    """The PrimarySignal of a validated ``SignalConfig`` at ``fs`` (a noise table
    ``table_scale`` times the usual length: at a card's rate, the same duration)."""
    if sig.kind == "tone":
        return PrimarySignal(KIND_TONE, np.zeros(1), sig.frequency_hz / fs, sig.level,
                             f"tone {sig.frequency_hz:g} Hz, peak {sig.level:g}", True,
                             sig.frequency_hz)
    if sig.kind == "noise":
        table = band_noise(_NOISE_TABLE * int(table_scale), fs, sig.band_hz, sig.level,
                           sig.seed)
        return PrimarySignal(KIND_TABLE, table, 0.0, 1.0,
                             f"white noise {sig.band_hz[0]:g}-{sig.band_hz[1]:g} Hz, "
                             f"rms {sig.level:g}", False, 0.0)
    table = _read_wav(sig.wav, fs)
    peak = np.abs(table).max()
    if peak > 0:
        table = table * (sig.level / peak)
    return PrimarySignal(KIND_TABLE, table, 0.0, 1.0, f"WAV {sig.wav}, peak {sig.level:g}",
                         False, 0.0)


def render(p: PrimarySignal, n: int, start: int = 0) -> np.ndarray:
    """``n`` samples of the primary command from sample ``start`` (for off-line use)."""
    k = start + np.arange(n)
    if p.kind == KIND_TONE:
        return p.level * np.sin(2.0 * np.pi * p.freq_norm * k)
    return p.table[k % len(p.table)]
