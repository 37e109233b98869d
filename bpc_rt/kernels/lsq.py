"""Multichannel FIR least squares in time and memory linear in the path length.

The covariance-method normal equations of a segment [s, e) with inputs
x_j (J', N) and outputs y_m (M, N) are ``R g_m = P_m`` with
    R[(j, i), (k, i')] = sum_{n=s}^{e-1} x_j(n - i) x_k(n - i'),
    P[(j, i), m]       = sum_{n=s}^{e-1} x_j(n - i) y_m(n),           i, i' < I.
R (J'I x J'I) is never formed for large J'I.  With u_j = x_j restricted to
the samples the regressors touch, [s - I + 1, e - 1], it is exactly
    R = T - A_h^T A_h - A_t^T A_t,
T block-Toeplitz, T[(j, i), (k, i')] = r_jk(i - i') with
r_jk(d) = sum_t u_j(t) u_k(t + d), and A_h, A_t the (I - 1)-row regressor
matrices of the rows n in [s - I + 1, s - 1] and [e, e + I - 2] that T counts
and the segment does not (they involve only the first and the last I - 1
samples of u).  The correlations r and P come from averaged, zero-padded
FFT cross-spectra of chunks of the segment (overlap-save sums, exact, in
memory O(J'(J' + M) I)); a product R v costs three FFTs of length ~2I per
right-hand side and one J' x J' product per bin.  ``solve`` runs conjugate
gradients on all M right-hand sides at once (the excitation is white and
uncorrelated between sources, so R is well conditioned and a few tens of
iterations reach 1e-8), or a Cholesky factorisation of the dense R when J'I
is small (one source at a time: sweeps can be badly conditioned).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from scipy.fft import irfft, next_fast_len, rfft
from threadpoolctl import threadpool_limits

__all__ = ["SegmentStats", "segment_stats", "Gram", "solve", "DENSE_MAX"]

DENSE_MAX = 3072  # J'I up to this: Cholesky of the dense R; above: conjugate gradients


@dataclass
class SegmentStats:
    """The sufficient statistics of one or more segments with the same sources.

    r : (J', J', 2I - 1), r[j, k, d + I - 1] = r_jk(d)
    P : (J', I, M)
    yy : (M,) sum of y_m(n)^2 over the segment(s)
    heads, tails : lists of (J', I - 1), the first / last I - 1 samples of u
    n : number of output samples summed
    """
    r: np.ndarray
    P: np.ndarray
    yy: np.ndarray
    heads: list = field(default_factory=list)
    tails: list = field(default_factory=list)
    n: int = 0

    def __add__(self, other: SegmentStats) -> SegmentStats:
        return SegmentStats(self.r + other.r, self.P + other.P, self.yy + other.yy,
                            self.heads + other.heads, self.tails + other.tails,
                            self.n + other.n)

    @property
    def n_taps(self) -> int:
        return self.P.shape[1]

    def trace(self) -> float:
        """trace(R), exactly."""
        I = self.n_taps
        t = I * float(np.trace(self.r[:, :, I - 1]))
        w = np.arange(I - 1, 0, -1)      # head sample tau counts in I-1-tau diagonal terms
        for h, q in zip(self.heads, self.tails, strict=True):
            t -= float(np.sum(h ** 2 * w[None, :]) + np.sum(q ** 2 * w[None, ::-1]))
        return t


def chunk_plan(n_taps: int) -> tuple[int, int]:
    """(nfft, L): the FFT length of the correlation chunks and the samples per chunk."""
    I = n_taps
    nfft = next_fast_len(max(8 * I, 256), real=True)
    return nfft, nfft - 2 * I + 2


def n_chunks(start: int, stop: int, n_taps: int) -> int:
    _, L = chunk_plan(n_taps)
    return -(-(stop - (start - n_taps + 1)) // L)


def segment_stats(x, y, start: int, stop: int, sources, n_taps: int, *, batch: int = 8,
                  progress=None) -> SegmentStats:
    """The statistics of the segment [start, stop) for the sources ``sources``.

    x : (J, N) excitation, y : (M, N') recordings (N' >= stop); x(t) = 0 for t < 0.
    ``progress(k)`` is called after each chunk of ``chunk_plan(n_taps)[1]`` samples.
    """
    I = n_taps
    src = list(sources)
    Jp, M = len(src), y.shape[0]
    nfft, L = chunk_plan(I)
    lo = start - I + 1                       # first sample of u
    K = n_chunks(start, stop, I)
    base = lo - (I - 1)                      # first sample of the first wide window
    width = K * L + 2 * I
    up = np.zeros((Jp, width))
    a, b = max(lo, 0), min(stop, x.shape[1])
    up[:, a - base:b - base] = x[src, a:b]
    yp = np.zeros((M, width))
    yp[:, start - base:stop - base] = y[:, start:stop]
    F = nfft // 2 + 1
    Sxx = np.zeros((F, Jp, Jp), np.complex128)
    Sxy = np.zeros((F, M, Jp), np.complex128)
    ua = np.zeros((batch, Jp, nfft))
    ub = np.zeros((batch, Jp, nfft))
    ya = np.zeros((batch, M, nfft))
    wb = L + 2 * I - 2
    for k0 in range(0, K, batch):
        nb = min(batch, K - k0)
        for q in range(nb):
            c = (k0 + q) * L + (I - 1)       # chunk start in up's index
            ua[q, :, :L] = up[:, c:c + L]
            ub[q, :, :wb] = up[:, c - I + 1:c - I + 1 + wb]
            ya[q, :, :L] = yp[:, c:c + L]
        A = rfft(ua[:nb], axis=-1).transpose(2, 1, 0).conj()   # (F, J', nb)
        B = rfft(ub[:nb], axis=-1).transpose(2, 0, 1)          # (F, nb, J')
        Y = rfft(ya[:nb], axis=-1).transpose(2, 1, 0).conj()   # (F, M, nb)
        Sxx += A @ B
        Sxy += Y @ B
        if progress:
            progress(k0 + nb)
    cxx = irfft(Sxx, nfft, axis=0)           # cxx[d', j, k] = sum_t u_j(t) u_k(t + d' - I + 1)
    r = np.ascontiguousarray(cxx[:2 * I - 1].transpose(1, 2, 0))
    cxy = irfft(Sxy, nfft, axis=0)           # cxy[d', m, j] = sum_n y_m(n) u_j(n + d' - I + 1)
    P = np.ascontiguousarray(cxy[I - 1::-1].transpose(2, 0, 1))    # [j, i, m], d' = I - 1 - i
    yy = np.sum(y[:, start:stop] ** 2, axis=1)
    head = up[:, I - 1:2 * I - 2].copy()
    tail = up[:, stop - I + 1 - base:stop - base].copy()
    return SegmentStats(r=r, P=P, yy=yy, heads=[head], tails=[tail], n=stop - start)


class Gram:
    """The exact R of a ``SegmentStats``, as an operator on (J', I, M) arrays."""

    def __init__(self, st: SegmentStats):
        I = st.n_taps
        Jp = st.r.shape[0]
        self.I, self.Jp = I, Jp
        self.nfft = next_fast_len(2 * I - 1, real=True)
        rc = np.zeros((Jp, Jp, self.nfft))
        rc[:, :, :I] = st.r[:, :, I - 1:]                 # d = 0 .. I-1
        rc[:, :, self.nfft - I + 1:] = st.r[:, :, :I - 1]  # d = -(I-1) .. -1
        self.Tf = np.ascontiguousarray(rfft(rc, axis=-1).transpose(2, 0, 1))  # (F, J', J')
        self.Hf = rfft(np.stack(st.heads), self.nfft, axis=-1).transpose(0, 2, 1)  # (S, F, J')
        self.Qf = rfft(np.stack(st.tails), self.nfft, axis=-1).transpose(0, 2, 1)
        self.st = st

    def __call__(self, v: np.ndarray) -> np.ndarray:
        """R v for v (J', I, M)."""
        I, n = self.I, self.nfft
        V = rfft(v, n, axis=1).transpose(1, 0, 2)          # (F, J', M)
        W = self.Tf @ V
        for Hf, Qf in zip(self.Hf, self.Qf, strict=True):
            for Cf, keep in ((Hf, slice(0, I - 1)), (Qf, slice(I - 1, 2 * I - 2))):
                w = irfft(np.einsum("fj,fjm->fm", Cf, V), n, axis=0)
                wk = np.zeros_like(w)
                wk[keep] = w[keep]
                Wk = rfft(wk, axis=0)                      # (F, M)
                W -= Cf.conj()[:, :, None] * Wk[:, None, :]
        return np.ascontiguousarray(irfft(W, n, axis=0)[:I].transpose(1, 0, 2))

    def dense(self) -> np.ndarray:
        """R itself, (J'I, J'I): for small J'I only."""
        I, Jp, st = self.I, self.Jp, self.st
        i = np.arange(I)
        T = st.r[:, :, i[:, None] - i[None, :] + I - 1]     # (J', J', I, I)
        R = T.transpose(0, 2, 1, 3).reshape(Jp * I, Jp * I).copy()
        nu = np.arange(I - 1)[:, None]
        for h, q in zip(st.heads, st.tails, strict=True):
            for s, mask in ((h, nu - i[None, :]), (q, nu + I - 1 - i[None, :])):
                ok = (mask >= 0) & (mask <= I - 2)
                A = np.where(ok[None], s[:, np.clip(mask, 0, I - 2)], 0.0)  # (J', I-1, I)
                A = A.transpose(1, 0, 2).reshape(I - 1, Jp * I)
                R -= A.T @ A
        return R


@dataclass
class SolveInfo:
    method: str
    iterations: int
    rel_residual: float


def solve(st: SegmentStats, reg: float, *, x0=None, tol: float = 1e-8, max_iter: int = 500,
          progress=None) -> tuple[np.ndarray, SolveInfo, Gram]:
    """g (J', I, M) minimising |y - X g|^2 + lam |g|^2, lam = reg trace(R) / (J'I).

    ``progress(frac)`` gets the fraction of the way to ``tol`` (log scale).
    """
    op = Gram(st)
    Jp, I, M = st.P.shape
    lam = reg * st.trace() / (Jp * I)
    if Jp * I <= DENSE_MAX:
        # one BLAS thread: a small factorisation is dominated by waking and syncing
        # threads (0.3-0.5 s for J'I = 200 on a loaded 2-core machine, 1 ms on one)
        with threadpool_limits(1, user_api="blas"):
            R = op.dense()
            R[np.diag_indices_from(R)] += lam
            Pm = st.P.reshape(Jp * I, M)
            try:
                sol = scipy.linalg.cho_solve(scipy.linalg.cho_factor(R, check_finite=False),
                                             Pm, check_finite=False)
            except np.linalg.LinAlgError:
                sol = scipy.linalg.lstsq(R, Pm)[0]
        if progress:
            progress(1.0)
        return sol.reshape(Jp, I, M), SolveInfo("cholesky", 0, 0.0), op
    d = np.maximum(np.diagonal(st.r[:, :, I - 1]), 1e-300)[:, None, None] + lam

    def apply(v):
        return op(v) + lam * v

    g = np.zeros_like(st.P) if x0 is None else np.array(x0, dtype=np.float64)
    res = st.P - apply(g) if x0 is not None else st.P.copy()
    pnorm = np.sqrt(np.sum(st.P ** 2, axis=(0, 1)))
    pnorm[pnorm == 0] = 1.0
    z = res / d
    p = z.copy()
    rz = np.sum(res * z, axis=(0, 1))
    rel0 = max(float(np.max(np.sqrt(np.sum(res ** 2, axis=(0, 1))) / pnorm)), tol)
    rel = rel0
    it = 0
    while rel > tol and it < max_iter:
        q = apply(p)
        pq = np.sum(p * q, axis=(0, 1))
        alpha = np.where(pq > 0, rz / np.where(pq > 0, pq, 1.0), 0.0)
        g += alpha * p
        res -= alpha * q
        z = res / d
        rz_new = np.sum(res * z, axis=(0, 1))
        beta = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1.0), 0.0)
        p = z + beta * p
        rz = rz_new
        it += 1
        rel = float(np.max(np.sqrt(np.sum(res ** 2, axis=(0, 1))) / pnorm))
        if progress:
            progress(min(1.0, np.log(rel0 / max(rel, tol)) / np.log(rel0 / tol)))
    if progress:
        progress(1.0)
    return g, SolveInfo("conjugate-gradient", it, rel), op
