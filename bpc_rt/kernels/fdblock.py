"""Frequency-domain block FXLMS: the ``block`` variant's exact update, by FFTs.

The algorithm is the time-domain ``block`` variant of :mod:`bpc_rt.kernels.fxlms`
(notation there), per block ``[n0, n0 + B)`` and group ``g``::

    y_j(n0+b)  = sum_k sum_{l<L} W[j,k,l] x_k(n0+b-l)                 (W frozen)
    grad[j,k,l] = sum_{b<B} sum_{m in g} R[m,j,k](n0+b-l) e_m(n0+b)
    W          <- (1 - mu B beta') W - mu grad
    mu          = alpha, or alpha / (eps + mean_b P_g(n0+b))

computed to float rounding (not approximated) with real FFTs of three
power-of-two sizes (:mod:`bpc_rt.kernels.fft`):

* Output, overlap-save: ``N_o >= Bmax + L - 1``; the spectrum of the last
  ``N_o`` reference samples times that of ``W[j, k]`` (zero-padded), summed
  over ``k``; the last ``B`` samples of the inverse transform are the block.
* Gradient, filtered error: swapping the sums over ``i`` (the model's taps) and
  ``b``, ``grad[j,k,l] = sum_t e~_j(t) x_k(t-l)`` with the filtered error
  ``e~_j(t) = sum_{m in g} sum_i G[m,j,i] e_m(t+i)`` (``B + I - 1`` samples). In
  the frequency domain ``E~_j = sum_m conj(G_f[m,j]) E_m`` at ``N_f >= Bmax + I
  - 1``, where that correlation does not wrap; back to time, and to the spectrum
  at ``N_g >= Bmax + I + L - 2``, where ``grad = irfft(E~_j conj(X_k))`` does not
  wrap either, so that the gradient constraint is exact: the first ``L`` lags of
  the inverse transform are kept, the rest discarded. No filtered reference is
  formed at all.
* Normalisation, without the filtered reference either:
  ``sum_b P_g(n0+b) = sum_tau sum_i D'_g[i, tau] Z_tau(i)`` with ``D'_g[i, tau] =
  (2 - [tau = 0]) sum_{(m,j) in g} G[m,j,i] G[m,j,i+tau]`` (from the model alone)
  and ``Z_tau(i) = sum_{b<B} sum_{l<L} x(T-i-b-l) x(T-i-b-l-tau)`` (``T`` the
  block's last sample), a banded quadratic form in the reference. ``Z`` comes
  from sliding sums over ``i``, all lags at once (vectors over ``tau``), for any
  block length ``B <= Bmax``. Cost per block and reference about ``I (B + L + 3 I)
  + G I^2 / 2`` multiply-adds, reading ``D'`` (G, I, I), against ``M_g J_g``
  transforms for the filtered reference itself.

Layout: every stage runs over all its channels at once, the channels ("lanes")
innermost and contiguous, padded to whole vectors (:func:`fft.rfft_lanes`):
the weights' and the gradients' lanes are ``c = k J + q``, the outputs' ``q``,
``q`` a source's position in the groups' order (``qpos``), the errors' ``r``, a
mic's position (``mics``). The filtered error alone runs with the bins innermost
(long vector loops over the model spectra, which are the largest array read per
block), on the error spectra transposed once.

Cost per block: ``K`` forward transforms of size ``N_g`` and ``N_o``
(reference, one at a time), and, batched over lanes: ``M_g`` forward and ``J``
inverse of size ``N_f`` (errors, filtered errors), ``J`` forward and ``J K``
inverse of size ``N_g`` (filtered errors, gradients), ``J K`` forward and ``J``
inverse of size ``N_o`` (output); ``sum_g M_g J_g (N_f/2 + 1)`` complex
multiply-adds (the filtered errors). The model spectra at ``N_f`` rather than
``N_g`` halve the largest array read per block (at 30 x 30, I = L = B = 256:
1.9 MB in float64 instead of 3.7) for two more batched transforms. The
arithmetic is in the controller's dtype (float64 or float32), but for the
reference's history and spectra and the normalisation, which are float64.

Only :data:`fd_block` calls the FFTs; the helpers it calls here never call
another file's jitted code (numba's cache, keyed on every kernel file by
:mod:`bpc_rt.jitcache`, recompiles it when ``fft.py`` changes). Compiled
without numba's runtime: nothing can allocate.

State (set up by :class:`bpc_rt.controller.FdBlockController`; ``nbg =
N_g/2 + 1``, ``nbo = N_o/2 + 1``, ``P`` the number of (mic, source) pairs in
groups, ``Mg`` the number of mics in groups, ``C``, ``Jc``, ``Mc`` the lanes
of ``K J``, ``J``, ``Mg`` rounded up to 8; ``ft`` the controller's dtype)
----------------------------------------------------------------------------
``xh`` (K, N_g) float64 reference history, newest sample last; ``w3`` (L, 1, C)
the weights (``w`` its (L, C) view); ``wsr, wsi`` (nbo, C), ``osr, osi`` (nbo,
Jc), ``esr, esi`` (nbf, Mc), ``gsr, gsi`` (nbg, C) spectra (weights, outputs,
errors, gradients), real and imaginary planes; ``ob`` (Bmax, Jc), ``eb``
(Bmax, Mc), ``gb`` (L, C) time rows (output, errors, gradients); ``zr, zi``
(N_g/2, max lanes) FFT scratch; ``ere, eim`` (Mg, nbg) the error spectra and
``etr, eti`` (J, nbg) the filtered errors', bins innermost; ``xor, xoi`` (nbo,
K), ``xgr, xgi`` (K, nbg) the reference's spectra; ``spec``, ``work`` complex
scratch of the reference's transform, ``xr`` (N_g + Bmax + L + 2 I,) float64
scratch; ``gre, gim`` (P, nbf) the model spectra, pair ``p = pair0[g] + jl *
n_mic + ml``; ``lamv, muv`` (C,) per-lane leak and step; ``pe`` = ``D'`` packed (G I (I+1)
/ 2,) float64 (:func:`_power_sums`), ``zq`` (3 I,) float64 scratch; ``psum`` (G,) float64;
the plans' tables (scalar ``rfft_plan`` for N_o and N_g, then the ``lane_plan`` tables of
N_o, N_f, N_g as tuples); ``pad`` (2, max lanes) ft scratch; ``grp`` (G, 5) int64:
``src_off, n_src, mic_off, n_mic, pair0``; ``mics`` global mic indices; ``qpos`` (J,),
``qgrp`` (J,) int64: each source's lane, each lane's group; ``par`` (3,) float64 ``alpha,
beta', eps``; ``ipar`` (4,) int64 ``L, normalised, I, Bmax``.
"""

from typing import NamedTuple

import numpy as np
from numba import njit, uint64

from ._jit import FAST as JIT
from .fft import irfft_lanes, rfft, rfft_lanes

# grp columns
G_SRC0, G_NSRC, G_MIC0, G_NMIC, G_PAIR0 = range(5)
# par / ipar slots
P_ALPHA, P_BETA, P_EPS = range(3)
I_L, I_NORM, I_I, I_BMAX = range(4)

u = uint64  # unsigned offsets: no negative-index wrap in the vector loops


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
def _power_sums(xh, xr, dg, zq, nb, ll, ii, psum):
    """``psum[g] = sum_b P_g(n0+b)`` from the reference history (see the module doc).

    ``sum_tau sum_i D'_g[i, tau] Z_tau(i)`` with ``Z_tau(i) = sum_{b<B, l<L}
    p_tau(i+b+l)``, ``p_tau(u) = x(T-u) x(T-u-tau)``: ``Z`` by sliding sums over
    ``i``, all lags at once (``zq`` (3 I,): ``q(i)``, ``q(i+L)``, ``Z(i)`` with ``q(a) =
    sum_{b<B} p(a+b)``). ``dg`` is ``D'`` packed (G I (I+1) / 2,): group ``g``'s row
    ``i`` (its lags ``tau < I - i``) at ``g I (I+1) / 2 + i I - i (i-1) / 2``.

    Flat arrays and unsigned offsets: the three sums as rows of one flat array, the
    history as another, indexed by unsigned offsets (signed index sums make numba
    wrap negative indices, which LLVM turns into gathers). The loops before, on rows
    and slices of 2-D arrays, compiled to scalar multiply-adds (seen in the assembly).
    """
    kk, n = xh.shape
    n_groups = psum.shape[0]
    tri = ii * (ii + 1) // 2
    lo, hi, zo = u(0), u(ii), u(2 * ii)
    for g in range(n_groups):
        psum[g] = 0.0
    for k in range(kk):
        row = xh[k]
        for t in range(n):
            xr[t] = row[n - 1 - t]
        for t in range(n, xr.shape[0]):
            xr[t] = 0.0
        for tau in range(u(0), u(3 * ii)):
            zq[tau] = 0.0
        for b in range(nb):                    # q(0)
            a, sb = xr[b], u(b)
            for tau in range(u(0), u(ii)):
                zq[lo + tau] += a * xr[sb + tau]
        for tau in range(u(0), u(ii)):
            zq[hi + tau] = zq[lo + tau]
        for l in range(ll):                    # Z(0) = sum_{l<L} q(l); q(L)
            c, d_ = xr[l + nb], xr[l]
            sc, sd = u(l + nb), u(l)
            for tau in range(u(0), u(ii)):
                zq[zo + tau] += zq[hi + tau]
                zq[hi + tau] += c * xr[sc + tau] - d_ * xr[sd + tau]
        for i in range(ii):
            m = u(ii - i)
            for g in range(n_groups):
                r0 = u(g * tri + i * ii - i * (i - 1) // 2)
                acc = 0.0
                for tau in range(u(0), m):
                    acc += dg[r0 + tau] * zq[zo + tau]
                psum[g] += acc
            if i + 1 < ii:
                a, b = xr[i + nb], xr[i]
                c, d_ = xr[i + ll + nb], xr[i + ll]
                sa, sb, sc, sd = u(i + nb), u(i), u(i + ll + nb), u(i + ll)
                for tau in range(u(0), u(ii)):
                    zq[zo + tau] += zq[hi + tau] - zq[lo + tau]
                    zq[lo + tau] += a * xr[sa + tau] - b * xr[sb + tau]
                    zq[hi + tau] += c * xr[sc + tau] - d_ * xr[sd + tau]


@njit(**JIT)
def _ref_spectra(xh, n, xsr, xsi, spec, work, rev, tw, split, lanes):
    """The spectra of the last ``n`` reference samples: (nbins, K) planes if ``lanes``,
    else (K, nbins)."""
    ng = xh.shape[1]
    for k in range(xh.shape[0]):
        rfft(xh[k, ng - n:], spec, work, rev, tw, split)
        for f in range(n // 2 + 1):
            if lanes:
                xsr[f, k] = spec[f].real
                xsi[f, k] = spec[f].imag
            else:
                xsr[k, f] = spec[f].real
                xsi[k, f] = spec[f].imag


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
def _load_errors(eb, e, mics, nb):
    """``eb[b, r] = e[mics[r], b]``: the error block on lanes (mic lane ``r``)."""
    for r in range(mics.shape[0]):
        src = e[mics[r]]
        for b in range(nb):
            eb[b, r] = src[b]


@njit(**JIT)
def _transpose(dst, src, n):
    """``dst[r, f] = src[f, r]`` for rows ``r < n`` of ``dst``."""
    for f0 in range(0, src.shape[0], 8):
        f1 = min(f0 + 8, src.shape[0])
        for r in range(n):
            d = dst[r]
            for f in range(f0, f1):
                d[f] = src[f, r]


@njit(**JIT)
def _filtered_error(etr, eti, gre, gim, p0, ere, eim, m0, nm):
    """``E~ = sum_{ml < nm} conj(G_f[p0 + ml]) E_f[m0 + ml]``, real and imaginary planes.

    Two mics a pass, so that the accumulators are loaded and stored half as often.
    """
    nf = etr.shape[0]
    for f in range(nf):
        etr[f] = 0.0
        eti[f] = 0.0
    ml = 0
    while ml + 1 < nm:
        ga, gb = gre[p0 + ml], gim[p0 + ml]
        gc, gd = gre[p0 + ml + 1], gim[p0 + ml + 1]
        ea, eb = ere[m0 + ml], eim[m0 + ml]
        ec, ed = ere[m0 + ml + 1], eim[m0 + ml + 1]
        for f in range(nf):
            etr[f] += ga[f] * ea[f] + gb[f] * eb[f] + gc[f] * ec[f] + gd[f] * ed[f]
            eti[f] += ga[f] * eb[f] - gb[f] * ea[f] + gc[f] * ed[f] - gd[f] * ec[f]
        ml += 2
    if ml < nm:
        ga, gb = gre[p0 + ml], gim[p0 + ml]
        ea, eb = ere[m0 + ml], eim[m0 + ml]
        for f in range(nf):
            etr[f] += ga[f] * ea[f] + gb[f] * eb[f]
            eti[f] += ga[f] * eb[f] - gb[f] * ea[f]


@njit(**JIT)
def _to_lanes(dst, src, n):
    """``dst[f, r] = src[r, f]`` for rows ``r < n`` of ``src`` (eight bins a tile)."""
    nf = dst.shape[0]
    for f0 in range(0, nf, 8):
        f1 = min(f0 + 8, nf)
        for r in range(n):
            row = src[r]
            for f in range(f0, f1):
                dst[f, r] = row[f]


@njit(**JIT)
def _gradient_spectra(gsr, gsi, ftr, fti, xsr, xsi, nj):
    """``Grad[f, k nj + q] = E~[f, q] conj(X[f, k])``: the gradients' spectra, lanes."""
    kk = xsr.shape[1]
    for f in range(gsr.shape[0]):
        ar, ai, outr, outi = ftr[f], fti[f], gsr[f], gsi[f]
        for k in range(kk):
            xr, xi = xsr[f, k], xsi[f, k]
            for q in range(nj):
                outr[k * nj + q] = ar[q] * xr + ai[q] * xi
                outi[k * nj + q] = ai[q] * xr - ar[q] * xi


@njit(**JIT)
def _update(w, gb, lamv, muv, ll):
    """``w = lam * w - mu * grad`` on the first ``L`` rows (the gradient constraint)."""
    nc = w.shape[1]
    for t in range(ll):
        wr, gr = w[t], gb[t]
        for c in range(nc):
            wr[c] = lamv[c] * wr[c] - muv[c] * gr[c]


class FdState(NamedTuple):
    """Everything :func:`fd_block` reads and writes besides its block's signals: the
    controller's state, its model, scratch and tables (built by
    :class:`~bpc_rt.controller.fd.FdBlockController`; the module docstring gives the
    arithmetic). Weights are ``w3`` ((L, 1, lanes), ``w`` its 2-D view)."""
    xh: np.ndarray                 # (K, N_g) reference history, newest last
    w3: np.ndarray                 # (L, 1, lanes) the weights
    w: np.ndarray                  # (L, lanes) a view of w3
    wsr: np.ndarray                # weight spectra at N_o (re, im)
    wsi: np.ndarray
    osr: np.ndarray                # output spectra at N_o
    osi: np.ndarray
    ob: np.ndarray                 # (B, lanes) the output block by lane
    eb: np.ndarray                 # (B, mic lanes) the error block by lane
    esr: np.ndarray                # error spectra at N_f
    esi: np.ndarray
    gsr: np.ndarray                # gradient spectra at N_g
    gsi: np.ndarray
    gb: np.ndarray                 # (L, lanes) the gradient
    zr: np.ndarray                 # FFT scratch (re, im)
    zi: np.ndarray
    ere: np.ndarray                # error spectra by mic
    eim: np.ndarray
    etr: np.ndarray                # filtered-error spectra by source
    eti: np.ndarray
    tsr: np.ndarray                # the same by lane
    tsi: np.ndarray
    et: np.ndarray                 # (B + I - 1, lanes) filtered errors in time
    ftr: np.ndarray                # their spectra at N_g
    fti: np.ndarray
    xor: np.ndarray                # reference spectra at N_o
    xoi: np.ndarray
    xgr: np.ndarray                # reference spectra at N_g
    xgi: np.ndarray
    spec: np.ndarray               # one-channel FFT scratch
    work: np.ndarray
    xr: np.ndarray                 # the power sums' scratch
    gre: np.ndarray                # model spectra at N_f, pair by bin (re, im)
    gim: np.ndarray
    lamv: np.ndarray               # (lanes,) leak factors of the block
    muv: np.ndarray                # (lanes,) steps of the block
    pe: np.ndarray                 # packed power weights (normalised) or zeros
    zq: np.ndarray                 # the power sums' ring
    psum: np.ndarray               # (groups,) power sums of the block
    rev_o: np.ndarray              # one-channel tables at N_o ...
    tw_o: np.ndarray
    split_o: np.ndarray
    rev_g: np.ndarray              # ... and at N_g
    tw_g: np.ndarray
    split_g: np.ndarray
    lp_o: tuple                    # lane tables (LanePlan.tables) at N_o, N_f, N_g
    lp_f: tuple
    lp_g: tuple
    pad: np.ndarray                # (2, lanes): a zero row and a junk row
    grp: np.ndarray                # (groups, 5) the groups (G_*)
    mics: np.ndarray               # the error mics by group order
    qpos: np.ndarray               # each source's lane
    qgrp: np.ndarray               # each lane's group
    par: np.ndarray                # (P_*) alpha, beta, eps
    ipar: np.ndarray               # (I_*) L, normalised, I, Bmax


@njit(**JIT)
def fd_block(x, e, y, s):
    """One block of the frequency-domain block FXLMS (output, then update).

    Parameters
    ----------
    x : (K, B) ndarray
        Reference block (float64 or float32).
    e : (M, B) ndarray
        Measured error block.
    y : (J, B) ndarray
        Output, overwritten.
    s : FdState
        State, model, scratch and tables.
    """
    nb = x.shape[1]
    nc = s.ob.shape[1]
    no = 2 * (s.wsr.shape[0] - 1)
    ng = 2 * (s.gsr.shape[0] - 1)
    nj = s.qpos.shape[0]
    nw = s.w.shape[1]
    ll = s.ipar[I_L]
    _shift_append(s.xh, x, nb)
    _ref_spectra(s.xh, no, s.xor, s.xoi, s.spec[:no // 2 + 1], s.work[:no // 2], s.rev_o, s.tw_o,
                 s.split_o, True)
    _ref_spectra(s.xh, ng, s.xgr, s.xgi, s.spec, s.work, s.rev_g, s.tw_g, s.split_g, True)
    # output with the weights of the block's start
    mo = no // 2
    rfft_lanes(s.w, s.wsr, s.wsi, s.zr[:mo], s.zi[:mo], nw, s.lp_o, 0,
               s.pad[:1])
    _output_spectra(s.osr, s.osi, s.wsr, s.wsi, s.xor, s.xoi, nj)
    irfft_lanes(s.osr, s.osi, s.ob[:nb], s.zr[:mo], s.zi[:mo], nc, s.lp_o, no - nb, s.pad[1:])
    for j in range(nj):
        q = s.qpos[j]
        for b in range(nb):
            y[j, b] = s.ob[b, q]
    # the update
    if s.ipar[I_NORM] != 0:
        _power_sums(s.xh, s.xr, s.pe, s.zq, nb, ll, s.ipar[I_I], s.psum)
    alpha = s.par[P_ALPHA]
    for c in range(nw):
        s.lamv[c] = 1.0
        s.muv[c] = 0.0
    for k in range(s.xh.shape[0]):
        for q in range(nj):
            g = s.qgrp[q]
            mu = alpha / (s.par[P_EPS] + s.psum[g] / nb) if s.ipar[I_NORM] != 0 else alpha
            s.lamv[k * nj + q] = 1.0 - mu * nb * s.par[P_BETA]
            s.muv[k * nj + q] = mu
    _load_errors(s.eb, e, s.mics, nb)
    # the filtered errors, exact at N_f >= Bmax + I - 1 (half the model spectra of N_g)
    ne = s.eb.shape[1]
    nf = 2 * (s.esr.shape[0] - 1)
    mf = nf // 2
    ni = s.ipar[I_I]
    rfft_lanes(s.eb[:nb], s.esr, s.esi, s.zr[:mf], s.zi[:mf], ne, s.lp_f, nf - nb, s.pad[:1])
    nm = s.mics.shape[0]
    _transpose(s.ere, s.esr, nm)
    _transpose(s.eim, s.esi, nm)
    for g in range(s.grp.shape[0]):
        s0, ns = s.grp[g, G_SRC0], s.grp[g, G_NSRC]
        m0, nmg = s.grp[g, G_MIC0], s.grp[g, G_NMIC]
        for jl in range(ns):
            _filtered_error(s.etr[s0 + jl], s.eti[s0 + jl], s.gre, s.gim,
                            s.grp[g, G_PAIR0] + jl * nmg, s.ere, s.eim, m0, nmg)
    _to_lanes(s.tsr, s.etr, nj)
    _to_lanes(s.tsi, s.eti, nj)
    # e~ in time (its nb + I - 1 samples), then its spectrum at N_g
    nt = nb + ni - 1
    irfft_lanes(s.tsr, s.tsi, s.et[:nt], s.zr[:mf], s.zi[:mf], nc, s.lp_f, nf - nt, s.pad[1:])
    rfft_lanes(s.et[:nt], s.ftr, s.fti, s.zr, s.zi, nc, s.lp_g, ng - nt,
               s.pad[:1])
    _gradient_spectra(s.gsr, s.gsi, s.ftr, s.fti, s.xgr, s.xgi, nj)
    irfft_lanes(s.gsr, s.gsi, s.gb, s.zr, s.zi, nw, s.lp_g, 0, s.pad[1:])
    _update(s.w, s.gb, s.lamv, s.muv, ll)

