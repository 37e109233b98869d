"""Slow, obvious per-sample references of the leaky multichannel FXLMS.

Written straight from the equations (Epain & Friot notation), with loops,
float64, and no knowledge of the kernels' layouts:

    R[m,j,k](n) = sum_i G[m,j,i] x_k(n-i)                (x_k(n) = 0 for n < 0)
    y_j(n)      = sum_k sum_l W[j,k,l] x_k(n-l)          (with W(n))
    W[j,k,l]   <- W[j,k,l] - mu (sum_{m in group(j)} R[m,j,k](n-l) e_m(n) + beta' W[j,k,l])

``mu = alpha``, or normalised ``mu = alpha / (eps + P_g(n))`` with
``P_g(n) = sum_{m,j in g} sum_k sum_{l<L} R[m,j,k](n-l)**2``. (``lag`` is ``l``
in the code.)

Block variant: per block ``[n0, n0+B)`` the output uses ``W(n0)`` throughout,
then ``W <- W - mu (sum_b grad(n0+b) + B beta' W)`` with, normalised,
``mu = alpha / (eps + mean_b P_g(n0+b))``.
"""

import numpy as np


def _groups(groups, M, J):
    if groups is None:
        return [(list(range(M)), list(range(J)))]
    return [(list(m), list(s)) for m, s in groups]


def filtered_reference(g_hat, x):
    """R[m, j, k, n] for the whole signal, by the definition (zero history).

    Parameters
    ----------
    g_hat : (M, J, I) ndarray
    x : (K, N) ndarray

    Returns
    -------
    R : (M, J, K, N) ndarray
    """
    M, J, n_path = g_hat.shape
    K, N = x.shape
    R = np.zeros((M, J, K, N))
    for n in range(N):
        for i in range(min(n_path, n + 1)):
            R[:, :, :, n] += g_hat[:, :, i, None] * x[None, None, :, n - i]
    return R


def _past(R, m, j, k, n, L):
    """R[m, j, k](n - l) for l < L as a vector (zero before the start)."""
    out = np.zeros(L)
    for lag in range(L):
        if n - lag >= 0:
            out[lag] = R[m, j, k, n - lag]
    return out


def _power(R, mics, srcs, n, L):
    p = 0.0
    K = R.shape[2]
    for m in mics:
        for j in srcs:
            for k in range(K):
                p += float(np.sum(_past(R, m, j, k, n, L) ** 2))
    return p


def fxlms_reference(g_hat, x, e, n_taps, step, leakage, groups=None, normalized=False,
                    eps=1e-6, w0=None):
    """Sample-by-sample leaky FXLMS over a whole signal.

    Parameters
    ----------
    g_hat : (M, J, I) ndarray
    x : (K, N) ndarray
    e : (M, N) ndarray
        The measured errors (given, not simulated).
    n_taps : int
    step, leakage, eps : float
    groups : list of (mics, sources), optional
    normalized : bool
    w0 : (J, K, L) ndarray, optional
        Initial weights (default zero).

    Returns
    -------
    y : (J, N) ndarray
    W : (J, K, L) ndarray
        The weights after the last sample.
    """
    g_hat = np.asarray(g_hat, np.float64)
    x = np.asarray(x, np.float64)
    e = np.asarray(e, np.float64)
    M, J, _ = g_hat.shape
    K, N = x.shape
    L = n_taps
    W = np.zeros((J, K, L)) if w0 is None else np.array(w0, np.float64)
    R = filtered_reference(g_hat, x)
    y = np.zeros((J, N))
    grp = _groups(groups, M, J)
    for n in range(N):
        for j in range(J):
            for k in range(K):
                for lag in range(L):
                    if n - lag >= 0:
                        y[j, n] += W[j, k, lag] * x[k, n - lag]
        for mics, srcs in grp:
            mu = step / (eps + _power(R, mics, srcs, n, L)) if normalized else step
            for j in srcs:
                for k in range(K):
                    grad = np.zeros(L)
                    for m in mics:
                        grad += _past(R, m, j, k, n, L) * e[m, n]
                    W[j, k] = W[j, k] - mu * (grad + leakage * W[j, k])
    return y, W


def fxlms_block_reference(g_hat, x, e, n_taps, step, leakage, blocks, groups=None,
                          normalized=False, eps=1e-6, w0=None):
    """Block-update leaky FXLMS: weights frozen per block, one summed update.

    Parameters
    ----------
    blocks : sequence of int
        Block lengths, summing to N.
    (others as in :func:`fxlms_reference`)

    Returns
    -------
    y : (J, N) ndarray
    W : (J, K, L) ndarray
    """
    g_hat = np.asarray(g_hat, np.float64)
    x = np.asarray(x, np.float64)
    e = np.asarray(e, np.float64)
    M, J, _ = g_hat.shape
    K, N = x.shape
    assert sum(blocks) == N
    L = n_taps
    W = np.zeros((J, K, L)) if w0 is None else np.array(w0, np.float64)
    R = filtered_reference(g_hat, x)
    y = np.zeros((J, N))
    grp = _groups(groups, M, J)
    n0 = 0
    for B in blocks:
        for n in range(n0, n0 + B):
            for j in range(J):
                for k in range(K):
                    for lag in range(L):
                        if n - lag >= 0:
                            y[j, n] += W[j, k, lag] * x[k, n - lag]
        new = W.copy()
        for mics, srcs in grp:
            if normalized:
                pw = np.mean([_power(R, mics, srcs, n, L) for n in range(n0, n0 + B)])
                mu = step / (eps + pw)
            else:
                mu = step
            for j in srcs:
                for k in range(K):
                    grad = np.zeros(L)
                    for n in range(n0, n0 + B):
                        for m in mics:
                            grad += _past(R, m, j, k, n, L) * e[m, n]
                    new[j, k] = W[j, k] - mu * (grad + B * leakage * W[j, k])
        W = new
        n0 += B
    return y, W

