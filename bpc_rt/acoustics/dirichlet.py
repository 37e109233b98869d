"""Eigenfrequencies of the interior Dirichlet problem (where BPC fails)."""

from __future__ import annotations

import numpy as np

__all__ = ["spherical_bessel_zeros", "sphere_eigenfrequencies", "box_eigenfrequencies"]


def spherical_bessel_zeros(order: int, x_max: float) -> np.ndarray:
    """The positive zeros of j_order(x) below ``x_max``, ascending."""
    if x_max <= 0:
        return np.zeros(0)
    from scipy.special import spherical_jn

    x = np.linspace(1e-6, x_max, max(2000, int(x_max * 40)))
    # j_n has no zero below n (the first zero of a Bessel function exceeds its order)
    x = x[max(0, int(np.searchsorted(x, order)) - 1):]
    v = spherical_jn(order, x)
    exact = x[:-1][v[:-1] == 0.0]
    i = np.flatnonzero(v[:-1] * v[1:] < 0.0)
    # every sign change at once, by bisection to 1e-13 (vectorised: scipy.optimize,
    # for its brentq, would cost half a second to import at every start)
    lo, hi, flo = x[i], x[i + 1], v[i]
    while lo.size and np.max(hi - lo) > 1e-13:
        mid = 0.5 * (lo + hi)
        fm = spherical_jn(order, mid)
        left = np.sign(fm) == np.sign(flo)
        lo = np.where(left, mid, lo)
        flo = np.where(left, fm, flo)
        hi = np.where(left, hi, mid)
    roots = np.sort(np.concatenate([exact, 0.5 * (lo + hi)]))
    return roots[roots > 1e-3]


def sphere_eigenfrequencies(radius: float, c: float, f_max: float,
                            *, with_order: bool = False):
    """Dirichlet eigenfrequencies of a sphere up to ``f_max``, all orders.

    They are f = x c / (2 pi a) for every zero x of every spherical Bessel
    function j_n (n = 0 gives the paper's k c / 2a).

    Returns
    -------
    f : (N,) ndarray, Hz, ascending (with ``with_order``, also the orders n)
    """
    x_max = 2.0 * np.pi * f_max * radius / c
    out = []
    n = 0
    # the first zero of j_n is above n, so orders beyond x_max have none below it
    while n <= x_max + 1:
        for x in spherical_bessel_zeros(n, x_max):
            out.append((x * c / (2.0 * np.pi * radius), n))
        n += 1
    out.sort()
    f = np.array([o[0] for o in out])
    if with_order:
        return f, np.array([o[1] for o in out], dtype=int)
    return f


def box_eigenfrequencies(lx: float, ly: float, lz: float, c: float, f_max: float) -> np.ndarray:
    """Dirichlet eigenfrequencies of a rectangular box up to ``f_max``.

    f_lmn = c/2 sqrt((l/Lx)^2 + (m/Ly)^2 + (n/Lz)^2) for strictly positive
    integers l, m, n (the paper's formula). Returns them ascending, with
    repeats for degenerate modes.
    """
    lim = [int(np.floor(2.0 * f_max * L / c)) for L in (lx, ly, lz)]
    if min(lim) < 1:
        return np.zeros(0)
    i, j, k = np.meshgrid(*(np.arange(1, q + 1) for q in lim), indexing="ij")
    f = 0.5 * c * np.sqrt((i / lx) ** 2 + (j / ly) ** 2 + (k / lz) ** 2).ravel()
    return np.sort(f[f <= f_max])
