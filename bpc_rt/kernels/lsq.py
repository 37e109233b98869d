"""Normal equations of multichannel FIR least squares (the covariance method).

For inputs x_j and a segment [s, e) of samples, the Gram matrix of the
regressors x_j(n - i), i < I, is
    R[(j, i), (k, i')] = sum_{n=s}^{e-1} x_j(n - i) x_k(n - i').
Each (j, k) block is filled from its first row and column by the exact
recursion R[i+1, i'+1] = R[i, i'] + x_j(s-1-i) x_k(s-1-i') - x_j(e-1-i) x_k(e-1-i'),
so the whole matrix costs O(J^2 I^2) after J^2 correlations.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True)
def fill_gram(R, first, xpad, s, e, n_taps, off):
    """Fill ``R`` (J*I, J*I) from ``first[j, k, 0, i]`` = R[(j,0),(k,i)] and
    ``first[j, k, 1, i]`` = R[(j,i),(k,0)].

    ``xpad`` (J, N + off): the inputs with ``off`` zeros before sample 0, so
    that x_j(n) is ``xpad[j, n + off]`` for n >= -off.
    """
    J = xpad.shape[0]
    I = n_taps
    for j in range(J):
        for k in range(J):
            r0 = j * I
            c0 = k * I
            for i in range(I):
                R[r0, c0 + i] = first[j, k, 0, i]
                R[r0 + i, c0] = first[j, k, 1, i]
            for i in range(I - 1):
                for ip in range(I - 1):
                    a = xpad[j, s - 1 - i + off] * xpad[k, s - 1 - ip + off]
                    b = xpad[j, e - 1 - i + off] * xpad[k, e - 1 - ip + off]
                    R[r0 + i + 1, c0 + ip + 1] = R[r0 + i, c0 + ip] + a - b
