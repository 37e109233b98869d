"""The worker pool's kernels: one FXLMS block shared between the caller and worker threads.

Contract: :func:`par_block` stages the block, publishes it to the workers
(a release store of the sequence number), runs the caller's share (row 0 of
``order``) and waits, bounded, for the workers' acquire-release
acknowledgements; :func:`worker_loop` runs one worker's row for each block
it sees, spinning a bounded number of ``pause`` instructions between blocks
and never taking the GIL. Every task writes only its own rows (see
:mod:`bpc_rt.kernels.fxlms`), so the result is bit-for-bit the serial
kernel's. The Python side (naps, sleeps, wake-ups) is
:class:`bpc_rt.controller.pool._Pool`.
"""

from numba import njit

from ._llvm import load_acquire, pause, store_release
from .blas import JIT
from .fxlms import I_H0, _ring_begin, _ring_end, _x_append, _x_shift, run_task

__all__ = ["C_DONE", "C_NB", "C_SEQ", "par_block", "par_end", "par_wait", "pause_loop",
           "worker_loop"]

# The parallel path: the calling thread runs the tasks of row 0 of ``order``,
# one worker thread per other row spins (nogil) on a sequence number.
# ``ctrl`` (int64, 8 per worker + 8): [0] block sequence number (-1: stop),
# [1] block length, both written by the caller; [8 (w + 1)] the last sequence
# number worker ``w`` finished. Release/acquire ordering on the sequence
# numbers publishes the staged block and the results.
C_SEQ, C_NB, C_DONE = 0, 1, 8


@njit(**JIT)
def _run_row(th, nb, x, e, y, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics, order,
             par, ipar):
    for s in range(order.shape[1]):
        t = order[th, s]
        if t >= 0:
            run_task(t, nb, x, e, y, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics,
                     par, ipar)


@njit(**JIT)
def par_end(nb, y, sy, xh, ipar):
    """Finish a parallel block: shift the reference history, copy the output out."""
    _x_shift(xh, ipar[I_H0], nb)
    _ring_end(nb, ipar)
    for j in range(y.shape[0]):
        for b in range(nb):
            y[j, b] = sy[j, b]


@njit(**JIT)
def pause_loop(n):
    """Spin ``n`` pause instructions (used to calibrate spin limits)."""
    for _ in range(n):
        pause()


@njit(**JIT)
def par_wait(ctrl, n_workers, spins):
    """Spin until every worker finished the current block; False after ``spins`` pauses."""
    seq = ctrl[C_SEQ]
    for wk in range(n_workers):
        n = 0
        while load_acquire(ctrl, C_DONE * (wk + 1)) != seq:
            pause()
            n += 1
            if n > spins:
                return False
    return True


@njit(**JIT)
def par_block(x, e, y, sx, se, sy, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics,
              order, par, ipar, ctrl, spins):
    """One block on several threads (the caller's share, then a bounded wait).

    Stages ``x`` and ``e`` into ``sx``/``se`` (K|M, Bmax), publishes the block
    to the workers, runs row 0 of ``order`` and waits for the workers. Returns
    True when the block is complete (``y`` written); False if the workers did
    not finish within ``spins`` pauses, in which case the caller must wake
    them, :func:`par_wait` again and then call :func:`par_end`.
    """
    nb = x.shape[1]
    for k in range(x.shape[0]):
        for b in range(nb):
            sx[k, b] = x[k, b]
    for m in range(e.shape[0]):
        for b in range(nb):
            se[m, b] = e[m, b]
    _x_append(nb, sx, xh, ipar[I_H0])
    _ring_begin(nb, w, rh, ipar)
    ctrl[C_NB] = nb
    store_release(ctrl, C_SEQ, ctrl[C_SEQ] + 1)
    _run_row(0, nb, sx, se, sy, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics, order,
             par, ipar)
    if not par_wait(ctrl, order.shape[0] - 1, spins):
        return False
    par_end(nb, y, sy, xh, ipar)
    return True


@njit(**JIT)
def worker_loop(wk, ctrl, spins, spins_next, sx, se, sy, xh, gt, rout, rh, w, sh, cbuf, lamb,
                tasks, srcs, mics, order, par, ipar):
    """Worker ``wk``: run row ``wk + 1`` of ``order`` for each published block.

    Spins at most ``spins`` pauses for the first block, then at most
    ``spins_next`` for each next one, so that blocks that come back to back
    never leave this loop (nor need the GIL). Returns -1 when told to stop
    (sequence number -1), else the number of blocks run before a wait ran
    out (0: none came); the caller then naps or sleeps (``controller.pool._Pool``).
    """
    done = C_DONE * (wk + 1)
    last = ctrl[done]
    lim = spins
    count = 0
    while True:
        n = 0
        seq = load_acquire(ctrl, C_SEQ)
        while seq == last:
            pause()
            n += 1
            if n > lim:
                return count
            seq = load_acquire(ctrl, C_SEQ)
        if seq < 0:
            return -1
        _run_row(wk + 1, ctrl[C_NB], sx, se, sy, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks,
                 srcs, mics, order, par, ipar)
        store_release(ctrl, done, seq)
        last = seq
        count += 1
        lim = spins_next
