"""The leaky multichannel FXLMS controller: the Python face of :mod:`bpc_rt.kernels`.

>>> ctl = FxlmsController(g_hat, n_taps=90, step=1e-3, leakage=1e-4,
...                       groups=[(range(16), range(16)), (range(16, 30), range(16, 30))])
>>> ctl.warm_up()                 # compile before the stream opens
>>> y = np.empty((30, 32))
>>> ctl.process(x, e, out=y)      # real-time path: allocates nothing

The algorithm and its two variants are documented in :mod:`bpc_rt.kernels.fxlms`.
All checks happen here; the kernels trust what they are given.

``parallel=True`` splits the work into one share per thread (whole groups, or
ranges of a group's sources, balanced by cost). The calling thread runs the
first share; each other share has a worker thread that waits, GIL released,
on the block sequence number: it naps between blocks and spins (at most
``spin_s``, 2 ms) from shortly before the next block is due, so it starts
within a microsecond yet leaves its core to the audio server most of the
period (``_Pool``). A block whose work is below ``min_parallel_macs`` runs on
the calling thread alone. numba's own thread pool is not used: its threads
sleep between blocks and took milliseconds to wake here. See
``docs/threads.md`` for the thread count on a lab PC running JACK.
"""

from __future__ import annotations

import os
import threading
import time
import weakref

import numpy as np

from .errors import BpcError, ConfigError, PathModelError
from .kernels.fxlms import (I_ORG, fxlms_block, par_block, par_end, par_wait, pause_loop,
                            worker_loop)
from .sizing import (_DTYPES, PARALLEL_MIN_MACS, _aligned_zeros, _ceil, _check_groups,
                     _l2_bytes, _layout, _partition, work_per_block, working_set_bytes)

__all__ = ["FxlmsController", "BlockError", "PARALLEL_MIN_MACS", "warm_up", "work_per_block",
           "working_set_bytes"]


class BlockError(BpcError, ValueError):
    """A block handed to :meth:`FxlmsController.process` does not fit the controller."""


_PAUSE_NS = []


def _pause_ns():
    """Duration of one spin-loop ``pause``, measured once (ns)."""
    if not _PAUSE_NS:
        pause_loop(10)
        n = 200_000
        t = time.perf_counter()
        pause_loop(n)
        _PAUSE_NS.append(max((time.perf_counter() - t) / n * 1e9, 0.5))
    return _PAUSE_NS[0]


class _Pool:
    """Worker threads of a parallel controller (no reference to the controller).

    Each worker waits for a block in :func:`bpc_rt.kernels.worker_loop` (nogil),
    spinning at most ``spin_s`` each time, and runs its share; it stays there
    while the next block comes within 0.5 ms (back to back). Between blocks
    it yields the CPU: it learns the interval between blocks (the median of the
    last eight) and naps (``time.sleep``) until a quarter interval, or
    ``spin_s / 2``, before the next one is due (if that leaves a millisecond
    or more: a shorter nap may wake late), then spins for it; blocks that
    come back to back (a simulation) leave no time to nap and are caught
    spinning. A worker that spun ``spin_s`` and saw no block sleeps on a
    condition (flag ``sleeping[w]``) until the caller wakes it: the
    caller wakes sleeping workers as it publishes a block, and its own wait
    is bounded (2 ms, then it wakes them again), so a block never waits on a
    sleeping worker for long. So a worker spins at most ``spin_s`` per block.
    """

    def __init__(self, n_workers, args, spin_s):
        self.ctrl = np.zeros(8 * (n_workers + 1), np.int64)
        self.args = args
        self.n_workers = n_workers
        self.spin_s = spin_s
        per = _pause_ns()
        self.spins = max(1000, int(spin_s * 1e9 / per))
        # after a block, how long to stay in the kernel for the next (back-to-back) one
        self.follow_spins = max(100, int(min(spin_s, 5e-4) * 1e9 / per))
        self.wait_spins = max(1000, int(2e-3 * 1e9 / per))     # caller: 2 ms, then wake
        self.cond = threading.Condition()
        self.closing = False
        self.ready = threading.Event()
        self.n_ready = 0
        self.spun_s = np.zeros(n_workers)       # time spent in worker_loop without a block
        self.naps = np.zeros(n_workers, np.int64)
        self.sleeps = np.zeros(n_workers, np.int64)
        self.sleeping = [False] * n_workers
        self.threads = [threading.Thread(target=self._run, args=(w,), daemon=True,
                                         name=f"bpc-fxlms-{w + 1}") for w in range(n_workers)]
        for t in self.threads:
            t.start()

    def _run(self, w):
        stop = self.ctrl.copy()
        stop[0] = -1
        worker_loop(w, stop, 1, 1, *self.args)       # compile or load before the first block
        with self.cond:
            self.n_ready += 1
            if self.n_ready == self.n_workers:
                self.ready.set()
        ctrl = self.ctrl
        done = 8 * (w + 1)
        clock = time.perf_counter       # the caller stamps ctrl[2] with perf_counter_ns
        gaps = np.full(8, np.inf)
        n_gaps = 0
        last = None
        while not self.closing:
            t0 = clock()
            r = worker_loop(w, ctrl, self.spins, self.follow_spins, *self.args)
            if r < 0:
                return
            now = clock()
            if r > 0:
                t_pub = ctrl[2] * 1e-9           # when the caller published the last block
                if r == 1 and last is not None and t_pub > last:
                    gaps[n_gaps % 8] = t_pub - last
                    n_gaps += 1
                elif r > 1:                      # back to back: nothing to learn or nap
                    n_gaps = 0
                last = t_pub
                if n_gaps >= 3:
                    period = float(np.median(gaps[:min(n_gaps, 8)]))
                    nap = last + period - min(period / 4, self.spin_s / 2) - clock()
                    if nap > 1e-3:           # shorter naps: the wake-up may take longer
                        self.naps[w] += 1
                        time.sleep(nap)
                continue
            self.spun_s[w] += now - t0
            woken = True
            with self.cond:       # then spin again: a wake-up may come just before a block
                self.sleeping[w] = True
                if ctrl[0] == ctrl[done] and not self.closing:
                    self.sleeps[w] += 1
                    woken = self.cond.wait(0.5)
                self.sleeping[w] = False
            if not woken:         # idle for half a second: the rhythm is forgotten
                last = None
                n_gaps = 0

    def asleep(self):
        """True if a worker sleeps on the condition (it needs waking); allocates nothing."""
        return True in self.sleeping

    def wake(self):
        with self.cond:
            self.cond.notify_all()

    def finish(self, timeout=10.0):
        """Slow path of a block: wake the workers and wait for them."""
        deadline = time.monotonic() + timeout
        while not par_wait(self.ctrl, self.n_workers, self.wait_spins):
            self.wake()
            if time.monotonic() > deadline or not all(t.is_alive() for t in self.threads):
                raise BpcError("parallel FXLMS: a worker thread did not finish the block")

    def close(self):
        self.closing = True
        self.ctrl[0] = -1
        self.wake()
        for t in self.threads:
            if t is not threading.current_thread():
                t.join(timeout=5.0)


class FxlmsController:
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
    variant : {"sample", "block", "fd-block"}, keyword-only
        ``"sample"``: the paper's sample-by-sample update. ``"block"``: weights
        frozen over the block and one summed update per block (a different,
        cheaper algorithm for high sampling rates). ``"fd-block"``: the block
        variant computed by FFTs (an :class:`~bpc_rt.fd_controller.FdBlockController`,
        serial only; for long blocks and filters).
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

    def __new__(cls, *args, variant="sample", **kwargs):
        # variant "fd-block": the same block update by FFTs, its own class and state
        if cls is FxlmsController and variant == "fd-block":
            from .fd_controller import FdBlockController
            cls = FdBlockController
        return super().__new__(cls)

    def __init__(self, g_hat, n_taps, step, leakage, groups=None, n_refs=1, normalized=False,
                 dtype="float64", *, variant="sample", parallel=False, max_block=256,
                 eps=1e-6, n_threads=None, spin_s=2e-3,
                 min_parallel_macs=PARALLEL_MIN_MACS):
        g = self._check_common(g_hat, n_taps, n_refs, max_block, step, leakage, eps)
        if variant not in ("sample", "block"):
            raise ConfigError(f"variant: expected 'sample' or 'block', got {variant!r} "
                              f"(or 'fd-block': the block update by FFTs)")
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

    # ---------------------------------------------------------------- checks
    def _check_common(self, g_hat, n_taps, n_refs, max_block, step, leakage, eps):
        """Check and set what every variant shares; returns the model as float64."""
        g = self._check_model(g_hat)
        self.n_mics, self.n_sources, self.n_path = (int(s) for s in g.shape)
        self.n_taps = self._check_int(n_taps, "n_taps", 1)
        self.n_refs = self._check_int(n_refs, "n_refs", 1)
        self.max_block = self._check_int(max_block, "max_block", 1)
        self.step = self._check_float(step, "step", 0.0, False)
        self.leakage = self._check_float(leakage, "leakage", 0.0, False)
        self.eps = self._check_float(eps, "eps", 0.0, True)
        return g

    @staticmethod
    def _check_model(g_hat):
        if np.iscomplexobj(g_hat):
            raise PathModelError("g_hat: complex values (expected a real impulse response)")
        try:
            g = np.asarray(g_hat, dtype=np.float64)
        except (TypeError, ValueError):
            raise PathModelError("g_hat: not a numeric array") from None
        if g.ndim != 3:
            raise PathModelError(f"g_hat: expected shape (M, J, I), got {g.ndim} dimension(s) "
                                 f"{g.shape}")
        if min(g.shape) < 1:
            raise PathModelError(f"g_hat: empty dimension in shape (M, J, I) = {g.shape}")
        if not np.all(np.isfinite(g)):
            bad = np.argwhere(~np.isfinite(g))[0]
            raise PathModelError(f"g_hat: non-finite value {g[tuple(bad)]} at "
                                 f"[m={bad[0]}, j={bad[1]}, i={bad[2]}]")
        return np.ascontiguousarray(g)

    @staticmethod
    def _check_int(v, name, lo):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ConfigError(f"{name}: expected an integer, got {v!r}")
        if v < lo:
            raise ConfigError(f"{name}: must be >= {lo}, got {v}")
        return int(v)

    @staticmethod
    def _check_float(v, name, lo, strict):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected a number, got {v!r}") from None
        if not np.isfinite(f) or f < lo or (strict and f == lo):
            rel = ">" if strict else ">="
            raise ConfigError(f"{name}: must be finite and {rel} {lo:g}, got {v!r}")
        return f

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
        w = np.asarray(weights, dtype=np.float64)
        want = (self.n_sources, self.n_refs, self.n_taps)
        if w.shape != want:
            raise ConfigError(f"set_weights: expected shape (J, K, L) = {want}, got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ConfigError("set_weights: weights contain NaN or infinity")
        out = np.zeros_like(self._a["w"]) if out is None else out
        a, L = self._lay["lanes"] + self._lp, self.n_taps
        out[:] = 0
        out[:, :, a - L:a] = w[:, :, ::-1]
        return out

    def set_weights(self, weights):
        """Set the control filters (e.g. from a checkpoint), while no block runs.

        Parameters
        ----------
        weights : (J, K, L) array_like
            Finite values; cast to the controller's dtype.
        """
        self.pack_weights(weights, out=self._a["w"])

    def set_tunables(self, *, step=None, leakage=None):
        """Change the step and the leakage live (the kernels read them every block).

        Safe while a stream runs: two scalar writes in the kernel's parameter
        array, which the main thread owns.
        """
        if step is not None:
            self.step = self._check_float(step, "step", 0.0, False)
            self._par[0] = self.step
        if leakage is not None:
            self.leakage = self._check_float(leakage, "leakage", 0.0, False)
            self._par[1] = self.leakage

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
        from .progress import SlowNotice
        with SlowNotice("compiling the FXLMS kernels (first run after an install or an edit; "
                        "cached for the next runs)", after_s=2.0):
            warm_up(dtypes=(self.dtype.name,), variants=(self.variant,),
                    parallel=(self.parallel,))

    def _block_arg(self, a, rows, name, stage):
        if not isinstance(a, np.ndarray):
            raise BlockError(f"{name}: expected a numpy array, got {type(a).__name__}")
        if a.dtype != self.dtype:
            raise BlockError(f"{name}: dtype {a.dtype} does not match the controller's "
                             f"{self.dtype} (convert once, outside the real-time path)")
        if a.ndim != 2 or a.shape[0] != rows:
            raise BlockError(f"{name}: expected shape ({rows}, B), got {a.shape}")
        if not (a.flags.c_contiguous and a.flags.aligned and a.flags.writeable):
            v = stage[:a.size].reshape(a.shape)
            v[...] = a
            return v
        return a

    def _block_args(self, x, e, out):
        """``process``'s arguments checked and staged: ``(x, e, y, target)``, where
        the kernel writes ``target`` and the caller gets ``y`` (``out`` if given)."""
        x = self._block_arg(x, self.n_refs, "x", self._stage_x)
        nb = x.shape[1]
        if nb < 1 or nb > self.max_block:
            raise BlockError(f"x: block length {nb} not in 1..max_block={self.max_block}")
        e = self._block_arg(e, self.n_mics, "e", self._stage_e)
        if e.shape[1] != nb:
            raise BlockError(f"e: block length {e.shape[1]} differs from x's {nb}")
        if out is None:
            y = np.empty((self.n_sources, nb), self.dtype)
            target = y
        else:
            if not isinstance(out, np.ndarray) or out.dtype != self.dtype:
                raise BlockError(f"out: expected a {self.dtype} ndarray, got "
                                 f"{getattr(out, 'dtype', type(out).__name__)}")
            if out.shape != (self.n_sources, nb):
                raise BlockError(f"out: expected shape (J, B) = {(self.n_sources, nb)}, "
                                 f"got {out.shape}")
            if not out.flags.writeable:
                raise BlockError("out: array is read-only")
            y = out
            target = out if (out.flags.c_contiguous and out.flags.aligned) else \
                self._stage_y[:out.size].reshape(out.shape)
        return x, e, y, target

    def process(self, x, e, out=None):
        """Run one block: output with the current weights, then adapt.

        Parameters
        ----------
        x : (K, B) ndarray
            Reference block, in the controller's dtype.
        e : (M, B) ndarray
            Error-mic block, measured during the same samples.
        out : (J, B) ndarray, optional
            Caller-owned output; with it nothing is allocated (C-contiguous
            arrays avoid a staging copy).

        Returns
        -------
        y : (J, B) ndarray
            The secondary-source signals (``out`` if given).
        """
        x, e, y, target = self._block_args(x, e, out)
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
        if target is not y:
            y[...] = target
        return y

    def close(self):
        """Stop the worker threads of a parallel controller (also done when it is collected)."""
        if self._pool is not None:
            self._finalizer()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def warm_up(dtypes=("float64", "float32"), variants=("sample", "block"),
            parallel=(False, True), normalized=(False, True)):
    """Compile (or load from numba's disk cache) every kernel signature in use.

    Runs one tiny block through each combination; the compiled code depends
    only on the dtype and on ``parallel`` (variants and normalisation are
    run-time switches of the same kernels), so this covers controllers of any
    size. Call it before opening a stream. (A parallel controller's worker
    threads also load their kernel when it is built.)

    Parameters
    ----------
    dtypes : sequence of {"float64", "float32"}
    variants : sequence of {"sample", "block", "fd-block"}
    parallel : sequence of bool
    normalized : sequence of bool

    Returns
    -------
    n : int
        Number of combinations run.
    """
    n = 0
    g = np.full((2, 2, 3), 0.1)
    for dt in dtypes:
        for par in parallel:
            for var in variants:
                if var == "fd-block" and par:
                    continue                      # serial only
                for norm in normalized:
                    threads = dict(n_threads=2, min_parallel_macs=0.0) if par else {}
                    ctl = FxlmsController(g, n_taps=3, step=1e-3, leakage=1e-3,
                                          groups=[([0], [0]), ([1], [1])], dtype=dt,
                                          normalized=norm, variant=var, parallel=bool(par),
                                          max_block=4, **threads)
                    x = np.ones((1, 4), ctl.dtype)
                    e = np.ones((2, 4), ctl.dtype)
                    ctl.process(x, e, out=np.empty((2, 4), ctl.dtype))
                    ctl.close()
                    n += 1
    return n
