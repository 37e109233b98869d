"""Slow, obvious re-computations of the frequency-domain study, from positions only.

Independent of bpc_rt.acoustics: one frequency at a time, plain formulas.
"""

import numpy as np


def attenuation_from_positions(freqs, mics, sources, primary, points, beta, c):
    """Mean attenuation (dB) at ``points`` and at ``mics`` for each frequency."""
    mics, sources = np.asarray(mics, float), np.asarray(sources, float)
    primary, points = np.asarray(primary, float), np.asarray(points, float)
    a_pts, a_mic = [], []

    def green(a, b, k):
        r = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
        return np.exp(-1j * k * r) / r

    for f in freqs:
        k = 2 * np.pi * f / c
        G = green(mics, sources, k)
        p0 = green(mics, primary, k).sum(1)
        if beta == 0:
            u = -np.linalg.lstsq(G, p0, rcond=None)[0]
        else:
            u = -np.linalg.inv(G.conj().T @ G + beta * np.eye(G.shape[1])) @ (G.conj().T @ p0)
        pp = green(points, primary, k).sum(1)
        pt = pp + green(points, sources, k) @ u
        a_pts.append(np.mean(20 * np.log10(np.abs(pp) / np.abs(pt))))
        with np.errstate(divide="ignore"):  # exact inversion: p_tot = 0 at the mics
            a_mic.append(np.mean(20 * np.log10(np.abs(p0) / np.abs(p0 + G @ u))))
    return np.array(a_pts), np.array(a_mic)


def impulse_responses_fft(points, sources, fs, c, n_taps, fft_size, delay_samples=0.0):
    """The paper's method literally: exp(-j k r) / r on the DFT bins, inverse FFT, truncate."""
    points, sources = np.asarray(points, float), np.asarray(sources, float)
    r = np.sqrt(((points[:, None, :] - sources[None, :, :]) ** 2).sum(-1))
    f = np.fft.rfftfreq(fft_size, d=1.0 / fs)
    H = np.exp(-2j * np.pi * f[:, None, None] * (r[None] / c + delay_samples / fs)) / r[None]
    if fft_size % 2 == 0:
        H[-1] = H[-1].real
    return np.moveaxis(np.fft.irfft(H, n=fft_size, axis=0)[:n_taps], 0, -1)
