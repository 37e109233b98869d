"""The time-domain leaky multichannel FXLMS controller (variants sample and block).

>>> ctl = FxlmsController(g_hat, n_taps=90, step=1e-3, leakage=1e-4,
...                       groups=[(range(16), range(16)), (range(16, 30), range(16, 30))])
>>> ctl.warm_up()                 # compile before the stream opens
>>> y = np.empty((30, 32))
>>> ctl.process(x, e, out=y)      # real-time path: allocates nothing

The algorithm and its two variants are documented in :mod:`bpc_rt.kernels.fxlms`;
the frequency-domain variant is its sibling :class:`~bpc_rt.controller.fd.FdBlockController`
(both made by :func:`~bpc_rt.controller.make_controller`). All checks happen
here and in :mod:`bpc_rt.controller.base`; the kernels trust what they are given.

``parallel=True`` splits the work into one share per thread (whole groups, or
ranges of a group's sources, balanced by cost). The calling thread runs the
first share; each other share has a worker thread that waits, GIL released,
on the block sequence number: it naps between blocks and spins (at most
``spin_s``, 2 ms) from shortly before the next block is due, so it starts
within a microsecond yet leaves its core to the audio server most of the
period (:class:`~bpc_rt.controller.pool._Pool`). A block whose work is below
``min_parallel_macs`` runs on the calling thread alone. numba's own thread pool
is not used: its threads sleep between blocks and were slow to wake. See
``docs/threads.md`` for the thread count on a lab PC running JACK.
"""

from __future__ import annotations

import os
import time
import weakref

import numpy as np

from ..errors import ConfigError
from ..kernels.fxlms import I_ORG, fxlms_block
from ..kernels.pool import par_block, par_end, par_wait
from .base import ControllerBase
from .pool import _Pool
from .sizing import (_DTYPES, PARALLEL_MIN_MACS, _aligned_zeros, _ceil, _check_groups,
                     _l2_bytes, _layout, _partition, work_per_block, working_set_bytes)

__all__ = ["FxlmsController"]


class FxlmsController(ControllerBase):
    """Leaky multichannel filtered-x LMS controller, block-diagonal by groups.

    Parameters
    ----------
    g_hat : (M, J, I) array_like
        Secondary-path model, time last.
    n_taps : int
        L, the length of each control filter.
    step : float
        alpha, the step size (``>= 0``); normalised, the step before division.
    leakage : float
        beta' (``>= 0``); per sample the weights leak by ``1 - step * leakage``.
    groups : list of (mic indices, source indices), optional
        Block-diagonal sub-controllers. ``None`` is one group of everything
        (full coupling). Groups may not share mics or sources; every source must
        be in a group; a mic in no group is ignored.
    n_refs : int
        K, the number of reference signals.
    normalized : bool
        Divide the step by ``eps +`` the group's filtered-reference power
        ``sum_{(m,j) in g, k, l<L} R[m,j,k](n-l)**2`` at the current sample.
    dtype : {"float64", "float32", "auto"}
        State and arithmetic precision. ``"auto"`` takes float32 when the
        float64 working set would not fit the per-core L2 cache.
    variant : {"sample", "block"}, keyword-only
        ``"sample"``: the paper's sample-by-sample update. ``"block"``: weights
        frozen over the block and one summed update per block (a different,
        cheaper algorithm for high sampling rates). The block variant by FFTs,
        ``"fd-block"``, is :class:`~bpc_rt.controller.fd.FdBlockController`:
        :func:`~bpc_rt.controller.make_controller` picks the class by variant.
    parallel : bool, keyword-only
        Run the work on several cores: the calling thread and ``n_threads - 1``
        spinning worker threads (see the module docstring). Groups, and within
        a group ranges of sources, are independent but for the shared
        reference; with ``normalized`` a group is never split (its power is one
        sum).
    max_block : int, keyword-only
        Longest block :meth:`process` accepts (buffers are sized for it).
    eps : float, keyword-only
        Regulariser of the normalised step (``> 0``).
    n_threads : int, optional, keyword-only
        Threads for ``parallel`` (default: the CPUs this process may use, or
        one when the work per block is below ``min_parallel_macs``).
    spin_s : float, keyword-only
        With ``parallel``: the most a worker thread spins for one block. It
        naps between blocks and spins from about ``min(period / 4, spin_s /
        2)`` before the next is due; one that spun ``spin_s`` in vain sleeps
        until the next block wakes it (a wake-up can take a millisecond or
        more in a VM, see ``docs/threads.md``).
    min_parallel_macs : float, keyword-only
        With ``parallel`` and no ``n_threads``: the work per block
        (multiply-adds of a ``max_block`` block, see :func:`work_per_block`)
        below which the controller runs on one thread: there the hand-off
        costs more than it saves (``tools/bench_kernel.py --parallel-sweep``).

    Attributes
    ----------
    dtype : numpy.dtype
        float64 or float32 (also after ``dtype="auto"``).
    n_mics, n_sources, n_refs, n_path, n_taps : int
        M, J, K, I, L.
    groups : list of (list of int, list of int)
        The validated groups.
    n_threads : int
        Threads a block runs on (1 unless ``parallel``).
    step, leakage, eps, variant, normalized, parallel, max_block, spin_s
        As given.
    """

    def __init__(self, g_hat, n_taps, step, leakage, groups=None, n_refs=1, normalized=False,
                 dtype="float64", *, variant="sample", parallel=False, max_block=256,
                 eps=1e-6, n_threads=None, spin_s=2e-3,
                 min_parallel_macs=PARALLEL_MIN_MACS):
        g = self._check_common(g_hat, n_taps, n_refs, max_block, step, leakage, eps)
        if variant == "fd-block":
            raise ConfigError("variant: FxlmsController runs 'sample' or 'block'; the "
                              "fd-block variant is make_controller(..., variant='fd-block') "
                              "(an FdBlockController)")
        if variant not in ("sample", "block"):
            raise ConfigError(f"variant: expected 'sample' or 'block', got {variant!r} "
                              f"(or 'fd-block' through make_controller: the block update "
                              f"by FFTs)")
        self.variant = variant
        self.normalized = bool(normalized)
        self.parallel = bool(parallel)
        self.groups = _check_groups(groups, self.n_mics, self.n_sources)
        if dtype == "auto":
            big = working_set_bytes(self.n_mics, self.n_sources, self.n_path, self.n_taps,
                                    groups=self.groups, n_refs=self.n_refs, dtype="float64",
                                    max_block=self.max_block)
            dtype = "float32" if big > _l2_bytes() else "float64"
        try:
            name = np.dtype(dtype).name
        except TypeError:
            name = None
        if name not in _DTYPES:
            raise ConfigError(f"dtype: expected 'float64', 'float32' or 'auto', got {dtype!r}")
        self.dtype = np.dtype(_DTYPES[name])
        self.spin_s = self._check_float(spin_s, "spin_s", 0.0, False)
        self.min_parallel_macs = self._check_float(min_parallel_macs, "min_parallel_macs", 0.0,
                                                   False)
        self.work_per_block = work_per_block(self.groups, self.n_path, self.n_taps,
                                             n_refs=self.n_refs, n_sources=self.n_sources,
                                             block=self.max_block)
        if n_threads is None:
            n_threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
                else (os.cpu_count() or 1)
            if self.work_per_block < self.min_parallel_macs:
                n_threads = 1            # not worth a hand-off: the caller does it all
        self.n_threads = self._check_int(n_threads, "n_threads", 1) if self.parallel else 1
        tasks, order = _partition(self.groups, self.n_threads, not self.normalized,
                                  self.n_path, self.n_taps)
        self._g64 = g
        self._build(tasks, order)
        self.n_threads = len(order)

    # ---------------------------------------------------------------- layout
    def _build(self, tasks, order):
        dt = self.dtype
        lay = _layout(self.n_mics, self.n_sources, self.n_refs, self.n_path, self.n_taps,
                      self.groups, tasks, dt, self.max_block, self.variant)
        self._lay = lay
        self._ip, self._lp, self._h0 = lay["ip"], lay["lp"], lay["h0"]
        a = {k: _aligned_zeros(s, dt) for k, s in lay["shapes"].items()}
        srcs, mics, mic_off, trows = [], [], [], []
        for mg, _ in self.groups:
            mic_off.append(len(mics))
            mics.extend(mg)
        for t, (g, first, ns) in enumerate(tasks):
            mg, sg = self.groups[g]
            nc = _ceil(ns * len(mg), 64 // dt.itemsize)
            trows.append([g, len(srcs), ns, mic_off[g], len(mg), lay["cols"][t], nc,
                          lay["gt0"][t], lay["rout0"][t], lay["rc0"][t]])
            gtt = a["gt"][lay["gt0"][t]:lay["gt0"][t] + self._ip * nc].reshape(self._ip, nc)
            for jl in range(ns):
                j = sg[first + jl]
                srcs.append(j)
                for ml, m in enumerate(mg):
                    gtt[self._ip - self.n_path:, jl * len(mg) + ml] = self._g64[m, j, ::-1]
        self._tasks = np.array(trows, np.int64).reshape(len(tasks), 10)
        self._srcs = np.array(srcs, np.int64)
        self._mics = np.array(mics, np.int64)
        nslot = max(len(o) for o in order)
        self._order = np.full((len(order), nslot), -1, np.int64)
        for th, o in enumerate(order):
            self._order[th, :len(o)] = o
        self._par = np.array([self.step, self.leakage, self.eps, 0.0, 1.0], dt)
        self._ipar = np.array([self.n_taps, int(self.normalized), int(self.variant == "block"),
                               self._h0, self._ip, 0, -1], np.int64)
        self._a = a
        self._stage_x = np.zeros(self.n_refs * self.max_block, dt)
        self._stage_e = np.zeros(self.n_mics * self.max_block, dt)
        self._stage_y = np.zeros(self.n_sources * self.max_block, dt)
        self._args = (a["xh"], a["gt"], a["rout"], a["rh"], a["w"], a["sh"], a["cbuf"],
                      a["lamb"], self._tasks, self._srcs, self._mics, self._par, self._ipar)
        self._pool = None
        if self._order.shape[0] > 1:
            # the threads' staging: rows padded to 64 bytes so no two threads share a line
            bp = _ceil(self.max_block, 64 // dt.itemsize)
            self._sx = _aligned_zeros((self.n_refs, bp), dt)
            self._se = _aligned_zeros((self.n_mics, bp), dt)
            self._sy = _aligned_zeros((self.n_sources, bp), dt)
            self._pargs = (self._sx, self._se, self._sy) + self._args[:11] + (
                self._order, self._par, self._ipar)
            self._pool = _Pool(self._order.shape[0] - 1, self._pargs, self.spin_s)
            self._finalizer = weakref.finalize(self, self._pool.close)
            # compile (or load) the slow-path kernels now, not in the first slow block
            par_wait(self._pool.ctrl, self._pool.n_workers, 0)
            par_end(0, self._sy, self._sy, a["xh"], self._ipar)

    # ---------------------------------------------------------------- public
    @property
    def state_bytes(self):
        """Bytes of every array the per-block path touches (state, model, scratch).

        See :attr:`memory` for the split; the adaptive state proper is
        ``memory["state"]``.
        """
        return int(sum(self._lay["nbytes"].values()))

    @property
    def memory(self):
        """Bytes by role: ``state`` (histories, weights), ``model`` (G_hat), ``scratch``."""
        nb = self._lay["nbytes"]
        return {"state": nb["xh"] + nb["rh"] + nb["w"] + nb["sh"], "model": nb["gt"],
                "scratch": nb["rout"] + nb["cbuf"] + nb["lamb"]}

    @property
    def tasks(self):
        """The work split: per thread, a list of (group, first source, n sources)."""
        t = self._tasks
        return [[(int(t[i, 0]), [int(s) for s in self._srcs[t[i, 1]:t[i, 1] + t[i, 2]]])
                 for i in row if i >= 0] for row in self._order]

    @property
    def serial_kernel_args(self):
        """The state tuple of the serial kernel, for a caller that runs
        ``fxlms_block(x, e, y, *args)`` inside its own jitted code (the engine's
        one call per block); None for a parallel controller, which needs its
        thread hand-off. The caller owns the shape, dtype and contiguity checks
        that :meth:`process` would make."""
        return self._args if self._pool is None else None

    @property
    def weights(self):
        """(J, K, L) ndarray: a copy of the control filters ``W[j, k, l]``."""
        a, L = self._lay["lanes"] + self._lp, self.n_taps
        return self._a["w"][:, :, a - L:a][:, :, ::-1].copy()

    @property
    def weight_state(self):
        """The kernels' own weight array (internal layout), for a caller that loads
        packed weights into it between two blocks (see :meth:`pack_weights`)."""
        return self._a["w"]

    def pack_weights(self, weights, out=None):
        """(J, K, L) weights into the kernels' internal layout (``out``, or a new array).

        Parameters
        ----------
        weights : (J, K, L) array_like
            Finite values; cast to the controller's dtype.
        """
        w = self._check_weights(weights)
        out = np.zeros_like(self._a["w"]) if out is None else out
        a, L = self._lay["lanes"] + self._lp, self.n_taps
        out[:] = 0
        out[:, :, a - L:a] = w[:, :, ::-1]
        return out

    def reset(self):
        """Zero the weights and every history (the model is kept)."""
        for k in ("xh", "rh", "w", "sh", "rout", "cbuf", "lamb"):
            self._a[k][:] = 0
        self._ipar[I_ORG] = 0                   # the sample variant's history ring origin

    def warm_up(self):
        """Compile the kernel this controller uses (no effect on its state).

        Loading from numba's cache takes a fraction of a second; a compile
        (the first run after an install or an edit) tens of seconds, said on
        stderr once it has taken a second.
        """
        from ..progress import SlowNotice
        with SlowNotice("compiling the FXLMS kernels (first run after an install or an edit; "
                        "cached for the next runs)", after_s=2.0):
            for norm in (False, True):
                self.warm(dtype=self.dtype.name, variant=self.variant,
                          parallel=self.parallel, normalized=norm)

    def _run_block(self, x, e, target):
        """The serial kernel, or the parallel hand-off (the slow path wakes the workers)."""
        pool = self._pool
        if pool is None:
            fxlms_block(x, e, target, *self._args)
        else:
            if not pool.ready.is_set():
                pool.ready.wait()
            if pool.asleep():          # after an idle spell: wake them now, not after 2 ms
                pool.wake()
            pool.ctrl[2] = time.perf_counter_ns()    # the workers learn the block rhythm
            if not par_block(x, e, target, *self._pargs, pool.ctrl, pool.wait_spins):
                pool.finish()
                par_end(x.shape[1], target, self._sy, self._a["xh"], self._ipar)

    def close(self):
        """Stop the worker threads of a parallel controller (also done when it is collected)."""
        if self._pool is not None:
            self._finalizer()
