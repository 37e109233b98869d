"""Attenuation as the paper measures it: control off against control on, per microphone.

Tones: the amplitude at the tone frequency (a Hann-windowed lock-in over the
measurement window), so sensor noise outside the tone does not count.
Broadband: the power of each channel, and Welch spectra for attenuation
against frequency.
"""

from __future__ import annotations

import numpy as np

__all__ = ["tone_amplitude", "rms", "db_ratio", "welch_attenuation", "welch_psd"]

_TINY = 1e-30


def tone_amplitude(x: np.ndarray, f: float, fs: float) -> np.ndarray:
    """Amplitude of the component at ``f`` in each row of ``x`` (C, N), Hann-windowed."""
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    n = x.shape[-1]
    w = np.hanning(n)
    ph = np.exp(-2j * np.pi * f / fs * np.arange(n))
    return 2.0 * np.abs(x @ (w * ph)) / w.sum()


def rms(x: np.ndarray) -> np.ndarray:
    """Root mean square along the last axis."""
    x = np.asarray(x, dtype=np.float64)
    return np.sqrt(np.mean(x * x, axis=-1))


def db_ratio(off: np.ndarray, on: np.ndarray) -> np.ndarray:
    """20 log10(off / on), element-wise (amplitudes)."""
    return 20.0 * np.log10(np.maximum(off, _TINY) / np.maximum(on, _TINY))


def welch_attenuation(off: np.ndarray, on: np.ndarray, fs: float, nperseg: int = 256):
    """Attenuation spectrum of each channel: 10 log10(PSD_off / PSD_on).

    off, on : (C, N) arrays. Returns (frequency_hz (F,), attenuation_db (C, F)).
    """
    from scipy.signal import welch
    nper = int(min(nperseg, off.shape[-1], on.shape[-1]))
    f, p_off = welch(off, fs=fs, nperseg=nper, axis=-1)
    _, p_on = welch(on, fs=fs, nperseg=nper, axis=-1)
    return f, 10.0 * np.log10(np.maximum(p_off, _TINY) / np.maximum(p_on, _TINY))


def welch_psd(x: np.ndarray, fs: float, nperseg: int):
    """One-sided Welch power spectral density along the last axis (numpy only).

    scipy.signal.welch's defaults: a periodic Hann window, half-overlapping
    segments, each segment's mean removed, density scaling, the mean over
    segments. For the paths of the start-up, where importing scipy.signal
    would cost about a second.

    Parameters
    ----------
    x : (..., N) ndarray
    fs : float
    nperseg : int, at most N

    Returns
    -------
    f : (nperseg // 2 + 1,) ndarray, Hz
    p : (..., nperseg // 2 + 1) ndarray
    """
    x = np.asarray(x, dtype=np.float64)
    n = int(nperseg)
    step = n - n // 2
    w = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)
    starts = np.arange(0, x.shape[-1] - n + 1, step)
    seg = np.stack([x[..., s:s + n] for s in starts], axis=-2)    # (..., S, n)
    seg = seg - seg.mean(axis=-1, keepdims=True)
    p = np.abs(np.fft.rfft(seg * w, axis=-1)) ** 2 / (fs * np.sum(w * w))
    p[..., 1:(n + 1) // 2] *= 2.0          # one-sided: every bin but DC and Nyquist
    return np.fft.rfftfreq(n, 1.0 / fs), p.mean(axis=-2)
