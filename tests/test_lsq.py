"""The linear-cost least squares of identification against the brute-force normal equations."""

import numpy as np
import pytest

from bpc_rt.identification import Segment, solve_paths
from bpc_rt.kernels import lsq


def _regressors(x, start, stop, sources, I):
    """X (stop - start, J'I): X[n, (j, i)] = x_j(start + n - i), x(t) = 0 for t < 0."""
    xp = np.concatenate([np.zeros((x.shape[0], I)), x], axis=1)
    cols = [xp[j, I + start - i:I + stop - i] for j in sources for i in range(I)]
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("start,stop,sources,I", [(300, 850, [0, 2], 17), (5, 400, [1], 23),
                                                  (40, 1000, [0, 1, 2], 64)])
def test_statistics_and_operator_are_exact(start, stop, sources, I):
    rng = np.random.default_rng(I)
    x = rng.standard_normal((3, 1100))
    y = rng.standard_normal((4, 1100))
    X = _regressors(x, start, stop, sources, I)
    R, P = X.T @ X, X.T @ y[:, start:stop].T
    st = lsq.segment_stats(x, y, start, stop, sources, I, batch=3)
    scale = np.abs(R).max()
    assert np.abs(st.P.reshape(-1, 4) - P).max() < 1e-12 * scale
    assert st.trace() == pytest.approx(np.trace(R), rel=1e-12)
    op = lsq.Gram(st)
    assert np.abs(op.dense() - R).max() < 1e-12 * scale
    v = rng.standard_normal((len(sources), I, 4))
    assert np.abs(op(v).reshape(-1, 4) - R @ v.reshape(-1, 4)).max() < 1e-11 * scale


@pytest.mark.parametrize("dense_max", [0, 10**6])
def test_solve_matches_the_regularised_normal_equations(monkeypatch, dense_max):
    monkeypatch.setattr(lsq, "DENSE_MAX", dense_max)
    rng = np.random.default_rng(3)
    x = rng.standard_normal((3, 3000))
    y = rng.standard_normal((5, 3000))
    st = lsq.segment_stats(x, y, 100, 2900, [0, 1, 2], 31)
    g, info, _ = lsq.solve(st, 1e-3)
    X = _regressors(x, 100, 2900, [0, 1, 2], 31)
    R, P = X.T @ X, X.T @ y[:, 100:2900].T
    lam = 1e-3 * np.trace(R) / R.shape[0]
    ref = np.linalg.solve(R + lam * np.eye(R.shape[0]), P)
    assert info.method == ("cholesky" if dense_max else "conjugate-gradient")
    assert np.abs(g.reshape(-1, 5) - ref).max() < 1e-6 * np.abs(ref).max()


def test_solve_paths_recovers_paths_residual_and_progress():
    """Simultaneous noise in two repetitions: paths, per-repetition estimates, residual."""
    rng = np.random.default_rng(5)
    J, M, I, N = 4, 3, 40, 12000
    g_true = rng.standard_normal((M, J, I)) * np.exp(-np.arange(I) / 8.0)
    x = np.zeros((J, N))
    x[:, 500:11500] = rng.standard_normal((J, 11000))
    y = np.stack([sum(np.convolve(x[j], g_true[m, j])[:N] for j in range(J))
                  for m in range(M)])
    noise = 1e-3 * rng.standard_normal(y.shape)
    y += noise
    segs = (Segment(500, 6000, tuple(range(J)), 0), Segment(6000, 11500, tuple(range(J)), 1))
    calls, info = [], []
    g, reps, res, power = solve_paths(x, y, segs, I, J, reg=0.0, info=info,
                                      progress=lambda a, b: calls.append((a, b)))
    err = np.sum((g - g_true) ** 2, axis=-1) / np.sum(g_true ** 2, axis=-1)
    assert 10 * np.log10(err.max()) < -50
    for r in range(2):
        err_r = np.sum((reps[r] - g_true) ** 2, axis=-1) / np.sum(g_true ** 2, axis=-1)
        assert 10 * np.log10(err_r.max()) < -45
    # the residual is the noise (less the I J / N part of it the fit absorbs)
    np.testing.assert_allclose(res, np.mean(noise[:, 500:11500] ** 2, axis=1), rtol=0.05)
    np.testing.assert_allclose(power, np.mean(y[:, 500:11500] ** 2, axis=1), rtol=1e-9)
    assert [i["repetition"] for i in info] == [0, 1, None]
    done = [a for a, _ in calls]
    assert done == sorted(done) and all(a <= b + 1e-9 for a, b in calls)
    assert calls[-1][0] == pytest.approx(calls[-1][1])
