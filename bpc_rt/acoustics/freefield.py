"""Free-field propagation between point monopoles, as in the paper.

G(f) = exp(-j k r) / r with k = 2 pi f / c, with no 4 pi, so that the paper's
regularisation beta = 0.9 means what it meant there.
"""

from __future__ import annotations

import numpy as np

__all__ = ["distances", "transfer_matrix", "impulse_responses"]


def distances(points: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """Distances between every point and every source.

    Parameters
    ----------
    points : (P, 3) ndarray
    sources : (S, 3) ndarray

    Returns
    -------
    r : (P, S) ndarray, float64
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    sources = np.asarray(sources, dtype=np.float64).reshape(-1, 3)
    r = np.linalg.norm(points[:, None, :] - sources[None, :, :], axis=-1)
    if (r <= 0.0).any():
        p, s = np.argwhere(r <= 0.0)[0]
        raise ValueError(f"point {p} coincides with source {s}: a monopole's field is "
                         f"infinite at the source")
    return r


def transfer_matrix(points, sources, freqs, c: float) -> np.ndarray:
    """Transfer functions from every source to every point, at every frequency.

    Parameters
    ----------
    points : (P, 3) ndarray
    sources : (S, 3) ndarray
    freqs : (F,) ndarray or float, Hz
    c : float, speed of sound, m/s

    Returns
    -------
    G : (F, P, S) ndarray, complex128
        ``G[f, p, s] = exp(-j 2 pi f r / c) / r``.
    """
    r = distances(points, sources)
    k = 2.0 * np.pi * np.atleast_1d(np.asarray(freqs, dtype=np.float64)) / c
    return np.exp(-1j * k[:, None, None] * r[None]) / r[None]


def impulse_responses(points, sources, *, fs: float, c: float, n_taps: int,
                      fft_size: int = 8192, delay_samples: float = 0.0) -> np.ndarray:
    """Impulse responses by the paper's method.

    The transfer functions are sampled on the ``fft_size`` bins of a DFT at
    ``fs`` (0 .. fs, the upper half the conjugate of the lower), brought back
    to time by an inverse FFT, and the first ``n_taps`` taps are kept. That
    inverse DFT is evaluated in closed form (a periodic sinc per path), which
    gives the FFT's numbers to 1e-14 in a tenth of the time and memory.

    ``delay_samples`` adds a pure delay to every path before the IFFT (a
    sound card's converter latency, say). A fractional delay's response is a
    sinc with a tail on both sides of its peak: what comes before tap 0 is
    lost, so with no added delay a path of 1.8 samples keeps only 2 taps of
    its precursor, and its transfer function errs by about -25 dB; 16 samples
    of delay bring that below -40 dB (measured for the paper's geometry).

    Returns
    -------
    h : (P, S, n_taps) ndarray, float64
    """
    if n_taps > fft_size:
        raise ValueError(f"n_taps ({n_taps}) must not exceed fft_size ({fft_size})")
    r = distances(points, sources)
    # The inverse DFT of the sampled exp(-j 2 pi f d / fs) / r, in closed form (a
    # periodic sinc): with u = pi (n - d) / N and the Nyquist bin's real part,
    #   N r h[n] = sin((N - 1) u) / sin(u) + cos(N u)   (N even)
    #   N r h[n] = sin(N u) / sin(u)                    (N odd),
    # the same numbers as the FFT (to 1e-14) without the (F, P, S) spectrum.
    n_fft = int(fft_size)
    d = r * (fs / c) + float(delay_samples)                      # (P, S) delays, samples
    u = np.pi / n_fft * (np.arange(n_taps) - d[..., None])       # (P, S, n_taps)
    s = np.sin(u)
    small = np.abs(s) < 1e-12
    m = n_fft - 1 if n_fft % 2 == 0 else n_fft
    with np.errstate(invalid="ignore", divide="ignore"):
        core = np.where(small, m * np.cos(m * u) / np.cos(u), np.sin(m * u) / s)
    if n_fft % 2 == 0:
        core += np.cos(n_fft * u)
    core /= n_fft * r[..., None]
    return core
