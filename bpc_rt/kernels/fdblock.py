"""Frequency-domain block FXLMS: the ``block`` variant's exact update, by FFTs.

The algorithm is the time-domain ``block`` variant of :mod:`bpc_rt.kernels.fxlms`
(notation there), per block ``[n0, n0 + B)`` and group ``g``::

    y_j(n0+b)  = sum_k sum_{l<L} W[j,k,l] x_k(n0+b-l)                 (W frozen)
    grad[j,k,l] = sum_{b<B} sum_{m in g} R[m,j,k](n0+b-l) e_m(n0+b)
    W          <- (1 - mu B beta') W - mu grad
    mu          = alpha, or alpha / (eps + mean_b P_g(n0+b))

computed to float rounding (not approximated) with real FFTs of two
power-of-two sizes (:mod:`bpc_rt.kernels.fft`):

* Output, overlap-save: ``N_o >= Bmax + L - 1``; the spectrum of the last
  ``N_o`` reference samples times that of ``W[j, k]`` (zero-padded), summed
  over ``k``; the last ``B`` samples of the inverse transform are the block.
* Gradient, filtered error: swapping the sums over ``i`` (the model's taps) and
  ``b``, ``grad[j,k,l] = sum_t e~_j(t) x_k(t-l)`` with the filtered error
  ``e~_j(t) = sum_{m in g} sum_i G[m,j,i] e_m(t+i)``. In the frequency domain
  ``E~_j = sum_m conj(G_f[m,j]) E_m`` and ``grad = irfft(E~_j conj(X_k))``; with
  ``N_g >= Bmax + I + L - 2`` neither correlation wraps, and the gradient
  constraint is exact: the first ``L`` lags of the inverse transform are kept,
  the rest discarded. No filtered reference is formed at all.
* Normalisation, without the filtered reference either:
  ``sum_b P_g(n0+b) = sum_tau sum_u x(T-u) x(T-u-tau) F_g,tau(u)`` (``T`` the
  block's last sample), a banded quadratic form in the reference whose weights
  ``F`` follow from the group's model alone: with ``D_tau(i) = sum_{(m,j) in g}
  G[m,j,i] G[m,j,i+tau]`` and ``E_tau = (2 - [tau = 0]) D_tau * box_L``,
  ``F_tau = E_tau * box_B``, kept as the running sums ``pe`` of ``E_tau`` so that
  any block length ``B <= Bmax`` reads ``F_tau(u) = pe(u) - pe(u - B)``. Cost
  per block and reference about ``G I (Bmax + L + I)`` multiply-adds, against
  ``M_g J_g`` transforms for the filtered reference itself.

Cost per block: ``K + M_g`` forward transforms of size ``N_g`` (reference,
errors), ``J K`` inverse ones (gradients); ``K + J K`` forward and ``J`` inverse
of size ``N_o`` (output); ``sum_g M_g J_g (N_g/2 + 1)`` complex multiply-adds
(the filtered errors). Everything is float64 inside, whatever the dtype of the
blocks.

Only :data:`fd_block` calls the FFTs: it is a closure over the source stamp of
``fft.py`` (numba's cache checks only a function's own file; see
``fxlms._source_stamp``), and the helpers it calls here never call another
file's jitted code. Compiled without numba's runtime: nothing can allocate.

State (set up by :class:`bpc_rt.fd_controller.FdBlockController`; ``nbg =
N_g/2 + 1``, ``nbo = N_o/2 + 1``, ``P`` the number of (mic, source) pairs in
groups, ``Mg`` the number of mics in groups)
----------------------------------------------------------------------------
``xh`` (K, N_g) reference history, newest sample last; ``w`` (J, K, L)
weights; ``gre``, ``gim`` (P, nbg) the model spectra's real and imaginary
parts, pair ``p = pair0[g] + jl * n_mic + ml``; ``ere``, ``eim`` (Mg, nbg) the
errors', ``etr``, ``eti`` (nbg,) the filtered error's; ``xg`` (K, nbg), ``xo``
(K, nbo), ``so`` (nbo,), ``sg`` (nbg,) complex scratch; ``bo`` (N_o,), ``bg``
(N_g,), ``xr`` (N_g,) float scratch; ``wko`` (N_o/2,), ``wkg`` (N_g/2,)
complex FFT work; the two plans' tables; ``pe`` (G, I, 2 Bmax + L + I - 2);
``psum`` (G,) float; ``grp`` (G, 5) int64: ``src_off, n_src, mic_off, n_mic,
pair0``; ``srcs``, ``mics`` global indices; ``par`` (3,) float64 ``alpha,
beta', eps``; ``ipar`` (4,) int64 ``L, normalised, I, Bmax``.
"""

import hashlib
from pathlib import Path

from numba import njit

from .fft import irfft_lanes, rfft, rfft_lanes

FASTMATH = {"reassoc", "contract", "nsz"}
JIT = dict(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy", _nrt=False)

# grp columns
G_SRC0, G_NSRC, G_MIC0, G_NMIC, G_PAIR0 = range(5)
# par / ipar slots
P_ALPHA, P_BETA, P_EPS = range(3)
I_L, I_NORM, I_I, I_BMAX = range(4)


@njit(**JIT)
def _shift_append(xh, x, nb):
    """Drop the ``nb`` oldest samples of ``xh`` (K, N) and append ``x`` (K, nb)."""
    n = xh.shape[1]
    for k in range(xh.shape[0]):
        row = xh[k]
        for t in range(n - nb):
            row[t] = row[t + nb]
        for b in range(nb):
            row[n - nb + b] = x[k, b]


@njit(**JIT)
def _power_sums(xh, xr, pe, nb, ll, bmax, psum):
    """``psum[g] = sum_b P_g(n0+b)`` from the reference history (see the module doc)."""
    kk, n = xh.shape
    n_groups, ii, _ = pe.shape
    for g in range(n_groups):
        psum[g] = 0.0
    for k in range(kk):
        row = xh[k]
        for u in range(n):
            xr[u] = row[n - 1 - u]
        for g in range(n_groups):
            acc = 0.0
            for tau in range(ii):
                f = pe[g, tau]
                top = ll + ii - 1 - tau + nb - 1
                s = 0.0
                for u in range(top):
                    s += xr[u] * xr[u + tau] * (f[bmax + u] - f[bmax + u - nb])
                acc += s
            psum[g] += acc


@njit(**JIT)
def _ref_spectra(xh, n, xsr, xsi, spec, work, rev, tw, split):
    """The spectra of the last ``n`` reference samples, (nbins, K) planes."""
    ng = xh.shape[1]
    for k in range(xh.shape[0]):
        rfft(xh[k, ng - n:], spec, work, rev, tw, split)
        for f in range(xsr.shape[0]):
            xsr[f, k] = spec[f].real
            xsi[f, k] = spec[f].imag


@njit(**JIT)
def _output_spectra(osr, osi, wsr, wsi, xsr, xsi, nj):
    """``O[f, q] = sum_k W[f, k nj + q] X[f, k]`` (lanes ``q < nj``)."""
    kk = xsr.shape[1]
    for f in range(osr.shape[0]):
        ar, ai, wr, wi = osr[f], osi[f], wsr[f], wsi[f]
        for q in range(nj):
            ar[q] = 0.0
            ai[q] = 0.0
        for k in range(kk):
            xr, xi = xsr[f, k], xsi[f, k]
            for q in range(nj):
                ar[q] += wr[k * nj + q] * xr - wi[k * nj + q] * xi
                ai[q] += wr[k * nj + q] * xi + wi[k * nj + q] * xr


@njit(**JIT)
def _load_errors(eb, e, mics, nb, bmax):
    """The error block at the end of ``eb`` (N_g, lanes), mic lane ``r`` = ``mics[r]``; zero
    before it (rows before ``N_g - bmax`` are never written)."""
    n = eb.shape[0]
    for t in range(max(0, n - bmax), n - nb):
        row = eb[t]
        for r in range(row.shape[0]):
            row[r] = 0.0
    for r in range(mics.shape[0]):
        src = e[mics[r]]
        for b in range(nb):
            eb[n - nb + b, r] = src[b]


@njit(**JIT)
def _gradient_spectra(gsr, gsi, tr, ti, gre, gim, esr, esi, xsr, xsi, grp, nj):
    """Per bin: the filtered errors ``E~[q] = sum_{m in g(q)} conj(G_f[m, q]) E_f[m]``
    (lanes: sources in group order), then ``Grad[k nj + q] = E~[q] conj(X[k])``."""
    kk = xsr.shape[1]
    nq = tr.shape[0]
    for f in range(gsr.shape[0]):
        for q in range(nq):
            tr[q] = 0.0
            ti[q] = 0.0
        gr, gi, er, ei = gre[f], gim[f], esr[f], esi[f]
        for g in range(grp.shape[0]):
            s0, ns = grp[g, G_SRC0], grp[g, G_NSRC]
            m0, nm = grp[g, G_MIC0], grp[g, G_NMIC]
            p0 = grp[g, G_PAIR0]
            for ml in range(nm):
                a, b = er[m0 + ml], ei[m0 + ml]
                base = p0 + ml * ns
                for jl in range(ns):
                    u, v = gr[base + jl], gi[base + jl]
                    tr[s0 + jl] += u * a + v * b
                    ti[s0 + jl] += u * b - v * a
        outr, outi = gsr[f], gsi[f]
        for k in range(kk):
            xr, xi = xsr[f, k], xsi[f, k]
            for q in range(nj):
                outr[k * nj + q] = tr[q] * xr + ti[q] * xi
                outi[k * nj + q] = ti[q] * xr - tr[q] * xi


@njit(**JIT)
def _update(w, gb, lamv, muv, ll):
    """``w = lam * w - mu * grad`` on the first ``L`` rows (the gradient constraint)."""
    nc = w.shape[1]
    for t in range(ll):
        wr, gr = w[t], gb[t]
        for c in range(nc):
            wr[c] = lamv[c] * wr[c] - muv[c] * gr[c]


def _make_fd_block():
    stamp = _fft_stamp()

    @njit(**JIT)
    def fd_block(x, e, y, xh, w3, w, wsr, wsi, osr, osi, ob, eb, esr, esi, gsr, gsi, gb, zr,
                 zi, tr, ti, xor, xoi, xgr, xgi, spec, work, xr, gre, gim, lamv, muv, pe,
                 psum, rev_o, tw_o, split_o, rev_g, tw_g, split_g, lp_o, lp_g, grp, mics,
                 qpos, qgrp, par, ipar):
        """One block of the frequency-domain block FXLMS (output, then update).

        Parameters
        ----------
        x : (K, B) ndarray
            Reference block (float64 or float32).
        e : (M, B) ndarray
            Measured error block.
        y : (J, B) ndarray
            Output, overwritten.
        xh, w3, ... ipar
            State, model, scratch and tables (see the module docstring).
        """
        if stamp < 0:  # never: keeps fft.py's stamp in the cache key
            return
        nb = x.shape[1]
        no, nc = ob.shape
        ng = eb.shape[0]
        nj = qpos.shape[0]
        nw = w.shape[1]
        ll = ipar[I_L]
        _shift_append(xh, x, nb)
        _ref_spectra(xh, no, xor, xoi, spec[:no // 2 + 1], work[:no // 2], rev_o, tw_o,
                     split_o)
        _ref_spectra(xh, ng, xgr, xgi, spec, work, rev_g, tw_g, split_g)
        # output with the weights of the block's start
        rfft_lanes(w, wsr, wsi, zr[:no // 2], zi[:no // 2], nw, lp_o[0], lp_o[1], lp_o[2],
                   lp_o[3])
        _output_spectra(osr, osi, wsr, wsi, xor, xoi, nj)
        irfft_lanes(osr, osi, ob, zr[:no // 2], zi[:no // 2], nc, lp_o[0], lp_o[1], lp_o[2],
                    lp_o[3])
        for j in range(nj):
            q = qpos[j]
            for b in range(nb):
                y[j, b] = ob[no - nb + b, q]
        # the update
        if ipar[I_NORM] != 0:
            _power_sums(xh, xr, pe, nb, ll, ipar[I_BMAX], psum)
        alpha = par[P_ALPHA]
        for c in range(nw):
            lamv[c] = 1.0
            muv[c] = 0.0
        for k in range(xh.shape[0]):
            for q in range(nj):
                g = qgrp[q]
                mu = alpha / (par[P_EPS] + psum[g] / nb) if ipar[I_NORM] != 0 else alpha
                lamv[k * nj + q] = 1.0 - mu * nb * par[P_BETA]
                muv[k * nj + q] = mu
        _load_errors(eb, e, mics, nb, ipar[I_BMAX])
        ne = eb.shape[1]
        rfft_lanes(eb, esr, esi, zr, zi, ne, lp_g[0], lp_g[1], lp_g[2], lp_g[3])
        _gradient_spectra(gsr, gsi, tr, ti, gre, gim, esr, esi, xgr, xgi, grp, nj)
        irfft_lanes(gsr, gsi, gb, zr, zi, nw, lp_g[0], lp_g[1], lp_g[2], lp_g[3])
        _update(w, gb, lamv, muv, ll)

    return fd_block


def _fft_stamp() -> int:
    """A 62-bit hash of ``fft.py``'s source (the only other file :data:`fd_block` uses)."""
    return int(hashlib.sha256(Path(__file__).with_name("fft.py").read_bytes())
               .hexdigest()[:15], 16)


def _source_stamp() -> int:
    """A 62-bit hash of this module's and ``fft.py``'s source, for jitted callers in
    other modules (``engine_io.control_block_fd``), as ``fxlms.SOURCE_STAMP``."""
    h = hashlib.sha256()
    for f in (Path(__file__), Path(__file__).with_name("fft.py")):
        h.update(f.read_bytes())
    return int(h.hexdigest()[:15], 16)


fd_block = _make_fd_block()
SOURCE_STAMP = _source_stamp()
