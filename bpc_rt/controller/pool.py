"""The worker threads of a parallel time-domain controller.

:class:`_Pool` owns the threads that run the other shares of a parallel
:class:`~bpc_rt.controller.FxlmsController`'s block in
:func:`bpc_rt.kernels.pool.worker_loop` (nogil), and the control array
they share with the caller. It holds no reference to the controller, so
that the controller can be collected (its finaliser closes the pool). The
promise: a worker spins at most ``spin_s`` per block, naps between blocks
when it has learnt their rhythm, and sleeps on a condition when idle; the
caller's wait on it is bounded.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ..errors import BpcError
from ..kernels.pool import par_wait, pause_loop, worker_loop

__all__ = ["_Pool"]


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

    Each worker waits for a block in :func:`bpc_rt.kernels.pool.worker_loop` (nogil),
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
