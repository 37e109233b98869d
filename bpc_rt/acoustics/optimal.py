"""Frequency-domain optimal control (the paper's section 2.3) and its metrics."""

from __future__ import annotations

import numpy as np

__all__ = ["optimal_command", "total_pressure", "mean_attenuation_db"]


def optimal_command(G: np.ndarray, p0: np.ndarray, beta: float) -> np.ndarray:
    """The regularised optimal command u = -(G^H G + beta I)^-1 G^H p0.

    Parameters
    ----------
    G : (F, M, J) ndarray, complex
        Secondary paths to the error mics, at each frequency.
    p0 : (F, M) ndarray, complex
        Primary pressure at the mics.
    beta : float
        Tikhonov regularisation (0: the plain least-squares inverse).

    Returns
    -------
    u : (F, J) ndarray, complex
    """
    GH = np.conj(np.swapaxes(G, -1, -2))
    A = GH @ G
    if beta:
        A = A + beta * np.eye(G.shape[-1])
    b = GH @ p0[..., None]
    if beta == 0.0 and G.shape[-2] == G.shape[-1]:
        # square and unregularised: solve G u = -p0 directly (better conditioned
        # than the normal equations)
        return -np.linalg.solve(G, p0[..., None])[..., 0]
    return -np.linalg.solve(A, b)[..., 0]


def total_pressure(p_pri: np.ndarray, H: np.ndarray, u: np.ndarray) -> np.ndarray:
    """p_tot = p_pri + H u at observation points.

    p_pri : (F, N), H : (F, N, J), u : (F, J) -> (F, N)
    """
    return p_pri + (H @ u[..., None])[..., 0]


def mean_attenuation_db(p_off: np.ndarray, p_on: np.ndarray, axis: int = -1) -> np.ndarray:
    """The paper's mean attenuation: mean over points of 20 log10 |p_off / p_on| (dB).

    The reproduction error is its opposite, E = -A.
    """
    tiny = np.finfo(np.float64).tiny
    return np.mean(20.0 * np.log10(np.maximum(np.abs(p_off), tiny)
                                   / np.maximum(np.abs(p_on), tiny)), axis=axis)
