"""The frequency-domain block FXLMS controller (``variant="fd-block"``).

``make_controller(..., variant="fd-block")`` returns one of these: the same
algorithm as ``variant="block"`` (weights frozen over the block, one summed
update per block, the same normalisation and leakage), computed to float
rounding with FFTs by :mod:`bpc_rt.kernels.fdblock`. Its cost per block grows
with ``log`` of the block and filter lengths instead of their product, which
is what a 48 kHz set-up with blocks of hundreds of samples needs. A sibling of
:class:`~bpc_rt.controller.time_domain.FxlmsController` over
:class:`~bpc_rt.controller.base.ControllerBase`: the same checks and API.

Supported: any sizes, groups, ``n_refs``, and block lengths up to
``max_block`` (each call may have its own length, as for the other variants).
Refused with a :class:`ConfigError`: ``parallel=True`` (the kernel runs on the
calling thread only). The arithmetic is in ``dtype`` (float64, or float32 at
about half the memory traffic), but for the reference's history and the
normalisation, which are float64.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..kernels.fdblock import FdState, fd_block
from ..kernels.fft import lane_plan, rfft_plan
from .base import ControllerBase
from .sizing import _check_groups, _pow2, fd_macs_per_block, fd_sizes

__all__ = ["FdBlockController", "fd_macs_per_block", "fd_sizes"]


def _lanes(n):
    """``n`` rounded up to whole 512-bit vectors of float64 (8 lanes)."""
    return -(-n // 8) * 8


def power_weights(g_hat, groups):
    """``D'`` (G, I, I): the normalisation's weights, ``D'[g, i, tau] = (2 - [tau = 0])
    sum_{(m,j) in g} G[m,j,i] G[m,j,i+tau]`` (0 for ``i + tau >= I``), so that the
    block's summed power is ``sum_tau sum_i D'[g, i, tau] Z_tau(i)`` (see
    :mod:`bpc_rt.kernels.fdblock`).
    """
    _, _, n_path = g_hat.shape
    dg = np.zeros((len(groups), n_path, n_path))
    for g, (mics, srcs) in enumerate(groups):
        gm = g_hat[np.ix_(mics, srcs)].reshape(-1, n_path)
        q = gm.T @ gm
        for tau in range(n_path):
            dg[g, :n_path - tau, tau] = np.diagonal(q, tau) * (1.0 if tau == 0 else 2.0)
    return dg


def pack_power_weights(dg):
    """``D'`` (G, I, I) packed for :func:`bpc_rt.kernels.fdblock._power_sums`: per
    group, row ``i`` holds its lags ``tau < I - i`` only (the rest are zero), rows
    back to back: (G I (I+1) / 2,), half the bytes read per block."""
    n_groups, n_path, _ = dg.shape
    return np.concatenate([dg[g, i, :n_path - i] for g in range(n_groups)
                           for i in range(n_path)])


class FdBlockController(ControllerBase):
    """Leaky multichannel FXLMS, block variant, by FFTs (see the module docstring).

    Parameters and attributes are those of
    :class:`~bpc_rt.controller.time_domain.FxlmsController`, with
    ``variant="fd-block"``; ``parallel`` must be False.
    """

    def __init__(self, g_hat, n_taps, step, leakage, groups=None, n_refs=1, normalized=False,
                 dtype="float64", *, variant="fd-block", parallel=False, max_block=256,
                 eps=1e-6, n_threads=None, spin_s=0.25):
        if variant != "fd-block":
            raise ConfigError(f"variant: FdBlockController runs 'fd-block', got {variant!r}")
        if parallel:
            raise ConfigError("parallel: the fd-block variant runs on one thread "
                              "(set control.parallel: false)")
        g = self._check_common(g_hat, n_taps, n_refs, max_block, step, leakage, eps)
        self.variant = "fd-block"
        self.normalized = bool(normalized)
        self.parallel = False
        self.n_threads = 1
        self.spin_s = float(spin_s)
        self.groups = _check_groups(groups, self.n_mics, self.n_sources)
        if dtype == "auto":
            dtype = "float64"
        if dtype not in ("float64", "float32"):
            raise ConfigError(f"dtype: expected 'float64', 'float32' or 'auto', got {dtype!r}")
        self.dtype = np.dtype(dtype)
        self._g64 = g
        self._pool = None
        self._build_fd()

    def _build_fd(self):
        M, J, K, I, L = self.n_mics, self.n_sources, self.n_refs, self.n_path, self.n_taps
        B = self.max_block
        ft = self.dtype
        no, ng = fd_sizes(I, L, B)
        self.fft_sizes = (no, ng)
        po, pg = rfft_plan(no), rfft_plan(ng)
        nf = _pow2(B + I - 1)                            # the filtered errors' FFT
        lo, lf, lg = lane_plan(no, ft), lane_plan(nf, ft), lane_plan(ng, ft)
        nbo, nbf, nbg = no // 2 + 1, nf // 2 + 1, ng // 2 + 1
        grp, srcs, mics, pairs = [], [], [], []
        for mg, sg in self.groups:
            grp.append([len(srcs), len(sg), len(mics), len(mg), len(pairs)])
            for j in sg:
                for m in mg:
                    pairs.append((m, j))
            srcs.extend(sg)
            mics.extend(mg)
        qpos = np.empty(J, np.int64)
        qpos[srcs] = np.arange(J)
        qgrp = np.concatenate([np.full(len(sg), g) for g, (_, sg) in enumerate(self.groups)])
        buf = np.zeros((len(pairs), nf))
        for p, (m, j) in enumerate(pairs):
            buf[p, :I] = self._g64[m, j]
        gf = np.fft.rfft(buf, axis=1)                    # (P, nbf)
        nw, nc, ne = _lanes(K * J), _lanes(J), _lanes(len(mics))
        z = lambda *shape: np.zeros(shape, ft)           # noqa: E731
        w3 = z(L, 1, nw)
        a = {
            "xh": np.zeros((K, ng)),
            "w": w3, "wl": w3[:, 0, :],
            "wsr": z(nbo, nw), "wsi": z(nbo, nw), "osr": z(nbo, nc), "osi": z(nbo, nc),
            "ob": z(B, nc), "eb": z(B, ne), "esr": z(nbf, ne), "esi": z(nbf, ne),
            "gsr": z(nbg, nw), "gsi": z(nbg, nw), "gb": z(L, nw),
            "pad": z(2, max(nw, nc, ne)),
            "zr": z(ng // 2, max(nw, nc, ne)), "zi": z(ng // 2, max(nw, nc, ne)),
            "ere": z(len(mics), nbf), "eim": z(len(mics), nbf),
            "etr": z(J, nbf), "eti": z(J, nbf), "tsr": z(nbf, nc), "tsi": z(nbf, nc),
            "et": z(B + I - 1, nc), "ftr": z(nbg, nc), "fti": z(nbg, nc),
            "xor": z(nbo, K), "xoi": z(nbo, K), "xgr": z(nbg, K), "xgi": z(nbg, K),
            "spec": pg.spectrum(), "work": pg.work(), "xr": np.zeros(ng + B + L + 2 * I),
            "gre": np.ascontiguousarray(gf.real, dtype=ft),
            "gim": np.ascontiguousarray(gf.imag, dtype=ft),
            "lamv": z(nw), "muv": z(nw),
            "pe": (pack_power_weights(power_weights(self._g64, self.groups))
                   if self.normalized else np.zeros(len(self.groups))),
            "zq": np.zeros(3 * I if self.normalized else 3),
            "psum": np.zeros(len(self.groups)),
        }
        self._a = a
        self._qpos = qpos
        self._grp = np.array(grp, np.int64).reshape(len(self.groups), 5)
        self._mics = np.array(mics, np.int64)
        self._qgrp = qgrp.astype(np.int64)
        self._par = np.array([self.step, self.leakage, self.eps])
        self._ipar = np.array([L, int(self.normalized), I, B], np.int64)
        arrays = {k: v for k, v in a.items() if k not in ("w", "wl")}
        self._args = FdState(
            w3=a["w"], w=a["wl"], **arrays, rev_o=po.rev, tw_o=po.tw, split_o=po.split,
            rev_g=pg.rev, tw_g=pg.tw, split_g=pg.split, lp_o=lo.tables, lp_f=lf.tables,
            lp_g=lg.tables, grp=self._grp, mics=self._mics, qpos=qpos, qgrp=self._qgrp,
            par=self._par, ipar=self._ipar)
        dt = self.dtype
        self._stage_x = np.zeros(K * B, dt)
        self._stage_e = np.zeros(M * B, dt)
        self._stage_y = np.zeros(J * B, dt)

    # ---------------------------------------------------------------- public
    @property
    def memory(self):
        """Bytes by role: ``state`` (history, weights), ``model`` (spectra, power
        weights), ``scratch``."""
        a = self._a
        state = a["xh"].nbytes + a["w"].nbytes
        model = a["gre"].nbytes + a["gim"].nbytes + a["pe"].nbytes
        total = sum(v.nbytes for k, v in a.items() if k != "wl")     # wl: a view of w
        return {"state": state, "model": model, "scratch": total - state - model}

    @property
    def state_bytes(self):
        """Bytes of every array the per-block path touches."""
        return int(sum(self.memory.values()))

    @property
    def tasks(self):
        """One thread, the groups in order: [[(group, sources), ...]]."""
        return [[(g, list(s)) for g, (_, s) in enumerate(self.groups)]]

    @property
    def serial_kernel_args(self):
        """The :class:`~bpc_rt.kernels.fdblock.FdState` of ``fd_block(x, e, y, state)``,
        for the engine's one jitted call per block (``engine_io.control_block_fd``)."""
        return self._args

    @property
    def weights(self):
        """(J, K, L) ndarray: a copy of the control filters ``W[j, k, l]``."""
        J, K, L = self.n_sources, self.n_refs, self.n_taps
        w = self._a["wl"][:L, :K * J].reshape(L, K, J)[:, :, self._qpos]
        return np.ascontiguousarray(w.transpose(2, 1, 0))

    @property
    def weight_state(self):
        """The kernel's own weight array, (L, 1, lanes) in the controller's dtype:
        ``W[j, k, l]`` at ``[l, 0, k J + q(j)]`` (``q`` the source's lane), zero
        beyond ``K J`` lanes."""
        return self._a["w"]

    def pack_weights(self, weights, out=None):
        """(J, K, L) weights into the kernel's layout (``out``, or a new array)."""
        w = self._check_weights(weights)
        out = np.zeros_like(self._a["w"]) if out is None else out
        J, K, L = w.shape
        out[...] = 0
        out[:L, 0, :K * J] = w.transpose(2, 1, 0)[:, :, np.argsort(self._qpos)] \
            .reshape(L, K * J)
        return out

    def reset(self):
        """Zero the weights and the history (the model is kept)."""
        for k, v in self._a.items():
            if k not in ("gre", "gim", "pe"):
                v[...] = 0

    def warm_up(self):
        """Compile (or load) the kernel for this controller's dtype; no effect on its state."""
        from ..progress import SlowNotice
        with SlowNotice("compiling the fd-block FXLMS kernel (first run after an install or "
                        "an edit; cached for the next runs)", after_s=2.0):
            for norm in (False, True):
                self.warm(dtype=self.dtype.name, variant="fd-block", parallel=False,
                          normalized=norm)

    def _run_block(self, x, e, target):
        """The one jitted call of a block."""
        fd_block(x, e, target, self._args)
