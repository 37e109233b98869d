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

from .fft import irfft, rfft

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
def _spectrum_mac(acc, a, b):
    """``acc += a * b`` elementwise over bins (complex)."""
    for f in range(acc.shape[0]):
        acc[f] += a[f] * b[f]


@njit(**JIT)
def _split(re, im, z):
    """``re, im = z.real, z.imag`` (the filtered error's loop wants separate planes)."""
    for f in range(z.shape[0]):
        v = z[f]
        re[f] = v.real
        im[f] = v.imag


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
def _mul_conj(out, ar, ai, b):
    """``out = (ar + 1j ai) * conj(b)`` elementwise."""
    for f in range(out.shape[0]):
        out[f] = complex(ar[f], ai[f]) * b[f].conjugate()


@njit(**JIT)
def _zero_c(a):
    for f in range(a.shape[0]):
        a[f] = 0.0


@njit(**JIT)
def _load_taps(buf, w, ll):
    """``buf[:L] = w``, zero beyond (the zero-padded filter)."""
    for t in range(ll):
        buf[t] = w[t]
    for t in range(ll, buf.shape[0]):
        buf[t] = 0.0


@njit(**JIT)
def _load_error(buf, e, nb):
    """The error block at the end of ``buf``, zero before it."""
    n = buf.shape[0]
    for t in range(n - nb):
        buf[t] = 0.0
    for b in range(nb):
        buf[n - nb + b] = e[b]


@njit(**JIT)
def _update(w, grad, lam, mu, ll):
    """``w = lam * w - mu * grad[:L]`` (the gradient constraint: lags ``< L`` only)."""
    for t in range(ll):
        w[t] = lam * w[t] - mu * grad[t]


def _make_fd_block():
    stamp = _fft_stamp()

    @njit(**JIT)
    def fd_block(x, e, y, xh, w, gre, gim, ere, eim, xg, xo, etr, eti, so, sg, bo, bg, xr,
                 wko, wkg, rev_o, tw_o, split_o, rev_g, tw_g, split_g, pe, psum, grp, srcs, mics,
                 par, ipar):
        """One block of the frequency-domain block FXLMS (output, then update).

        Parameters
        ----------
        x : (K, B) ndarray
            Reference block (float64 or float32).
        e : (M, B) ndarray
            Measured error block.
        y : (J, B) ndarray
            Output, overwritten.
        xh, w, ... ipar
            State, model, scratch and tables (see the module docstring).
        """
        if stamp < 0:  # never: keeps fft.py's stamp in the cache key
            return
        nb = x.shape[1]
        kk = xh.shape[0]
        ng = xh.shape[1]
        no = bo.shape[0]
        ll = ipar[I_L]
        _shift_append(xh, x, nb)
        for k in range(kk):
            rfft(xh[k, ng - no:], xo[k], wko, rev_o, tw_o, split_o)
            rfft(xh[k], xg[k], wkg, rev_g, tw_g, split_g)
        # output with the weights of the block's start
        for j in range(w.shape[0]):
            _zero_c(so)
            for k in range(kk):
                _load_taps(bo, w[j, k], ll)
                rfft(bo, sg[:so.shape[0]], wko, rev_o, tw_o, split_o)
                _spectrum_mac(so, sg[:so.shape[0]], xo[k])
            irfft(so, bo, wko, rev_o, tw_o, split_o)
            for b in range(nb):
                y[j, b] = bo[no - nb + b]
        if ipar[I_NORM] != 0:
            _power_sums(xh, xr, pe, nb, ll, ipar[I_BMAX], psum)
        alpha = par[P_ALPHA]
        for g in range(grp.shape[0]):
            s0, ns = grp[g, G_SRC0], grp[g, G_NSRC]
            m0, nm = grp[g, G_MIC0], grp[g, G_NMIC]
            p0 = grp[g, G_PAIR0]
            mu = alpha / (par[P_EPS] + psum[g] / nb) if ipar[I_NORM] != 0 else alpha
            lam = 1.0 - mu * nb * par[P_BETA]
            for ml in range(nm):
                _load_error(bg, e[mics[m0 + ml]], nb)
                rfft(bg, sg, wkg, rev_g, tw_g, split_g)
                _split(ere[m0 + ml], eim[m0 + ml], sg)
            for jl in range(ns):
                j = srcs[s0 + jl]
                _filtered_error(etr, eti, gre, gim, p0 + jl * nm, ere, eim, m0, nm)
                for k in range(kk):
                    _mul_conj(sg, etr, eti, xg[k])
                    irfft(sg, bg, wkg, rev_g, tw_g, split_g)
                    _update(w[j, k], bg, lam, mu, ll)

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
