"""Leaky multichannel filtered-x LMS: one block of ``B`` samples per call.

Notation (Epain & Friot): reference ``x_k(n)``, ``k < K``; error mics
``e_m(n)``, ``m < M``; sources ``y_j(n)``, ``j < J``; control filters
``W[j, k, l]``, ``l < L``; secondary-path model ``G[m, j, i]``, ``i < I``;
filtered reference ``R[m, j, k](n) = sum_i G[m, j, i] x_k(n - i)``.

Per sample ``n`` (variant ``sample``, the paper's algorithm)::

    y_j(n)        = sum_k sum_l W[j,k,l] x_k(n-l)                 (with W(n))
    W[j,k,l]     <- W[j,k,l] - mu * (sum_{m in group(j)} R[m,j,k](n-l) e_m(n)
                                      + beta' * W[j,k,l])

with ``mu = alpha``, or, normalised, ``mu(n) = alpha / (eps + P_g(n))`` where
``P_g(n) = sum_{(m,j) in group g} sum_k sum_{l<L} R[m,j,k](n-l)**2`` is the
power of the group's filtered reference over the filter length at the current
sample (computed exactly each sample from a per-sample power history, no
running estimate, so no drift).

Variant ``block`` (a different algorithm, for high sampling rates): the
weights are frozen over the block; the output uses ``W(n0)`` for every sample
and, at the end of the block, ``W <- W - mu * (sum_b grad(n0+b) + B beta' W)``,
i.e. the sum of the per-sample updates taken at the frozen weights. Normalised,
``mu = alpha / (eps + mean_b P_g(n0+b))``.

These functions are the per-block path: they only read and write the arrays
they are given (compiled without numba's runtime, so they cannot allocate),
release the GIL and take float64 or float32 state (``par`` and every state
array share one dtype). Every inner loop runs over a contiguous range with an
unsigned index, so that numba emits no negative-index wrap-around code and
LLVM vectorises it; ``fastmath`` allows re-association and fused
multiply-adds but keeps NaN/infinity semantics (a diverging filter still
shows as NaN). Helpers take element offsets into flat views of the arrays.
The sample update's pieces (:func:`~bpc_rt.kernels._llvm.gradient_tile`,
:func:`~bpc_rt.kernels._llvm.pass_row`) are written in LLVM IR, as vectors
(:mod:`bpc_rt.kernels._llvm`); the loops over flat rows are in
:mod:`bpc_rt.kernels.blas`. This module holds the task passes (filtered
reference, histories, step sizes, the two updates) and the serial
:func:`fxlms_block`. Its contract: every task writes only its own rows of the
shared arrays, so that a block's result does not depend on how its tasks are
spread over threads.

Parallel path (:mod:`bpc_rt.kernels.pool`): ``par_block`` runs the caller's
share of the tasks and ``worker_loop`` the others on worker threads,
synchronised by a bounded spin on a sequence number (release/acquire atomics);
between blocks the workers nap or sleep in Python (see
:class:`bpc_rt.controller.pool._Pool`).

Internal layouts (set up by :class:`bpc_rt.controller.FxlmsController`)
-----------------------------------------------------------------------
``U`` is the number of elements in 64 bytes (8 or 16). ``Ip`` is ``I``
rounded up to 8, ``Lp`` is ``L`` rounded up to ``2U``.

* ``xh`` (K, HX): reference history; ``xh[k, H0 + b]`` is block sample ``b``,
  ``xh[k, H0 - d]`` is ``d`` samples before the block; ``H0 >= max(Ip, Lp) - 1 +
  U`` with ``H0 - Lp + 1`` a multiple of ``U`` (the ``U`` extra: the sample
  variant's weight row, shifted into its guard taps, reads up to ``U - 1``
  samples before its window, against zero weights).
* Work is split in *tasks*, each a contiguous range of one group's sources;
  task ``t`` owns the pairs ``c0 + jl * nm + ml`` (mic ``ml``, source ``jl``
  of the task), ``nc`` columns once rounded up to ``U``.
* ``gt`` flat; task ``t``'s block at ``gt0`` is (Ip, nc):
  ``gt[q, c] = G[m, j, Ip - 1 - q]`` (zero beyond ``I``) for its pair ``c``.
* ``rout`` flat; task ``t``'s block at ``rout0`` is (K, Bmax, nc): scratch, the
  filtered reference of the block. Per-task blocks keep the threads' written
  memory apart (no false sharing, not even through the prefetchers).
* ``rh``: filtered-reference history. Block variant: (P, K, TR), one row
  per pair, ``rh[p, k, Lp - 1 + b]`` is block sample ``b`` (``TR >= Lp +
  Bmax + U``), moved back by the block after each. Sample variant: chunked
  per source (see :func:`_update_sample`), task ``t``'s ``n_src * mp`` rows
  (``mp``: its mics up to a multiple of 8, the extra rows zero) from flat
  offset ``rc0``, each a ring of ``TR >= Lp + 4 Bmax + 2U`` entries: sample
  ``b`` at ``org + Lp - 1 + b`` (see :func:`_ring_begin`).
* ``w`` (J, K, Lp + 2U): weights, taps reversed behind ``U`` guard entries:
  ``w[j, k, U + q] = W[j, k, Lp-1-q]``; the guards and the ``Lp - L`` padding
  taps ``q < Lp - L`` are kept at zero.
* ``sh`` (G, TS): per-group power history (normalised variant),
  ``sh[g, Lp - 1 + b] = sum_{p in g, k} R_p,k(n0+b)**2``.
* ``cbuf`` (T, Bmax * Mmax rounded up to ``U``, plus ``4 (Lp + U)`` in the
  sample variant), ``lamb`` (T, Bmax): per-task scratch (``Mmax`` the largest
  group's mics up to a multiple of 8): the update's coefficients (sample
  variant: sample ``b``'s at ``b mp``; the entries beyond a task's mics stay
  zero, read as zero coefficients), then the sample variant's tile of sums.
* ``tasks`` (T, 10) int64: ``group, src_off, n_src, mic_off, n_mic, c0, nc,
  gt0, rout0, rc0``; ``srcs``/``mics`` list global source/mic indices.
* ``order`` (n_threads, n_slots) int64: tasks per thread, ``-1`` = none.
* ``par`` (5,): ``alpha, beta', eps, 0, 1`` (in the state dtype); ``ipar`` (7,)
  int64: ``L, normalised, block_variant, H0, Ip``, and the sample
  variant's history ring: ``org`` (the origin, advanced by the kernel each
  block) and ``move`` (set for one block when the ring wraps).
"""

from numba import njit

from ._llvm import gradient_tile, pass_row
from .blas import JIT, JIT_INLINE, axpy_rows, dot, fill, fr_gemm, scale, shift_left

# ipar slots
I_L, I_NORM, I_BLOCK, I_H0, I_IP, I_ORG, I_MOVE = 0, 1, 2, 3, 4, 5, 6
# tasks columns
T_GROUP, T_SRC0, T_NSRC, T_MIC0, T_NMIC, T_COL0, T_NCOL, T_GT0, T_ROUT0, T_RC0 = range(10)
# par slots
P_ALPHA, P_BETA, P_EPS, P_ZERO, P_ONE = 0, 1, 2, 3, 4


@njit(**JIT)
def _task_views(t, gt, rout, tasks, ipar, kk, bmax):
    """The task's model block (Ip, nc) and filtered-reference scratch (K, Bmax, nc)."""
    ip = ipar[I_IP]
    nc = tasks[t, T_NCOL]
    g0 = tasks[t, T_GT0]
    r0 = tasks[t, T_ROUT0]
    gtt = gt[g0:g0 + ip * nc].reshape((ip, nc))
    rt = rout[r0:r0 + kk * bmax * nc].reshape((kk, bmax, nc))
    return gtt, rt


@njit(**JIT)
def _filtered_reference(nb, xh, gtt, rt, h0):
    """Compute the task's filtered reference for the block into ``rt``."""
    kk = xh.shape[0]
    hx = xh.shape[1]
    ip = gtt.shape[0]
    xf = xh.reshape(xh.size)
    for k in range(kk):
        fr_gemm(gtt, xf, k * hx + h0 - (ip - 1), nb, rt[k], 0, gtt.shape[1])


@njit(**JIT_INLINE)
def _lane_bits(itemsize):
    """``log2(U)`` for elements of ``itemsize`` bytes (chunk arithmetic by shifts, not
    divisions: the lane count is not a compile-time constant to numba)."""
    return 3 if itemsize == 8 else 4


@njit(**JIT_INLINE)
def _entry(ro, n, lb, cs):
    """Flat offset of history entry ``n`` of mic 0 in the chunked block at ``ro`` (chunks
    of ``cs`` elements, ``2**lb`` lanes; mic ``ml`` is ``ml * 2**lb`` further)."""
    return ro + (n >> lb) * cs + (n & ((1 << lb) - 1))


@njit(**JIT_INLINE)
def _padded_mics(nm):
    """Rows per source in the sample variant's chunked history: ``nm`` up to a multiple of 8."""
    return (nm + 7) // 8 * 8


@njit(**JIT)
def _append_history(t, nb, lp, rt, rh, tasks, ipar):
    """The block's filtered reference into the task's history (layout by variant).

    Block variant: ``rh[c0 + c, k, lp - 1 + b] = rt[k, b, c]``. Sample variant:
    the chunked layout of :func:`_update_sample`.
    """
    kk = rt.shape[0]
    c0 = tasks[t, T_COL0]
    nj = tasks[t, T_NSRC]
    nm = tasks[t, T_NMIC]
    rf = rh.reshape(rh.size)
    if ipar[I_BLOCK] != 0:
        tr = rh.shape[2]
        for c in range(nj * nm):
            for k in range(kk):
                o = ((c0 + c) * kk + k) * tr + lp - 1
                rk = rt[k]
                for b in range(nb):
                    rf[o + b] = rk[b, c]
        return
    lanes = 64 // rh.itemsize
    lb = _lane_bits(rh.itemsize)
    mp = _padded_mics(nm)
    cs = mp * lanes
    tr = rh.shape[2]
    r0 = tasks[t, T_RC0]
    org = ipar[I_ORG]
    for jl in range(nj):
        for k in range(kk):
            ro = r0 + (jl * kk + k) * tr * mp
            rk = rt[k]
            for b in range(nb):
                n = org + lp - 1 + b
                o = _entry(ro, n, lb, cs)
                rb = rk[b]
                for ml in range(nm):
                    rf[o + ml * lanes] = rb[jl * nm + ml]


@njit(**JIT)
def _shift_history(t, nb, lp, rh, sh, tasks, ipar):
    """Drop the block's oldest ``nb`` samples from the task's histories.

    Block variant: the rows move back by ``nb``. Sample variant: nothing moves
    (its history is a ring, see :func:`_ring_begin`). The normalised
    variant's power history moves back by ``nb``.
    """
    if ipar[I_BLOCK] != 0:
        c0 = tasks[t, T_COL0]
        kk = rh.shape[1]
        tr = rh.shape[2]
        rf = rh.reshape(rh.size)
        for p in range(c0, c0 + tasks[t, T_NSRC] * tasks[t, T_NMIC]):
            for k in range(kk):
                shift_left(rf, (p * kk + k) * tr, lp - 1, nb)
    if ipar[I_NORM] != 0:
        g = tasks[t, T_GROUP]
        shift_left(sh[g], 0, lp - 1, nb)


@njit(**JIT)
def _ring_begin(nb, w, rh, ipar):
    """Start a block on the sample variant's history ring (the calling thread, before
    any task runs).

    The block's sample ``b`` goes to entry ``org + Lp - 1 + b``; ``org`` is any
    entry (it moves on by each block): the windows' chunks and the weight row's
    shift follow ``org + b`` (:func:`_update_sample`), and the results do not
    depend on where the ring stands. A window reads up to entry ``org + nb + Lp
    + U - 1``; when that would pass the row's end ``TR``, the kept ``Lp - 1``
    entries go back to the row's first chunk (``ipar[I_MOVE]`` = where they
    are: every task moves its own rows, :func:`_ring_move`), ``org`` keeping its
    place in its chunk (``org mod U``), so that the move is of whole chunks. With
    ``TR >= Lp + R Bmax + 2U`` that happens once in about ``R`` blocks, of any
    size; each move is the per-block shift it replaces, so a block length that
    is not a multiple of ``U`` costs no more than one that is.
    """
    ipar[I_MOVE] = -1
    if ipar[I_BLOCK] != 0:
        return
    lanes = 64 // w.itemsize
    lp = w.shape[2] - 2 * lanes
    org = ipar[I_ORG]
    if org + nb + lp + lanes > rh.shape[2]:
        ipar[I_MOVE] = org
        ipar[I_ORG] = org & (lanes - 1)


@njit(**JIT)
def _ring_end(nb, ipar):
    """End a block on the ring (the calling thread, after every task): the origin moves
    on by ``nb``."""
    if ipar[I_BLOCK] == 0:
        ipar[I_ORG] += nb


@njit(**JIT)
def _ring_move(t, lp, rh, tasks, ipar):
    """Move the task's kept history entries back to their rows' first chunk (see
    :func:`_ring_begin`): from entry ``old`` to ``old mod U``, whole chunks."""
    old = ipar[I_MOVE]
    if old < 0:
        return
    lanes = 64 // rh.itemsize
    lb = _lane_bits(rh.itemsize)
    mp = _padded_mics(tasks[t, T_NMIC])
    cs = mp * lanes
    by = (old >> lb) * cs
    if by == 0:
        return
    n_chunks = ((old & (lanes - 1)) + lp - 1 + lanes - 1) >> lb
    tr = rh.shape[2]
    rf = rh.reshape(rh.size)
    r0 = tasks[t, T_RC0]
    for q in range(tasks[t, T_NSRC] * rh.shape[1]):
        shift_left(rf, r0 + q * tr * mp, n_chunks * cs, by)


@njit(**JIT)
def _steps(t, nb, lp, e, rt, sh, cbuf, lamb, tasks, mics, par, ipar):
    """Per-sample step sizes, leak factors and scaled errors of one task.

    Sample variant: ``lamb[t, b] = 1 - mu_b beta'`` and ``cbuf[t, b*Mmax + ml]
    = -mu_b e_m(b)``. Block variant: ``lamb[t, 0] = 1 - mu B beta'`` and
    ``cbuf[t, ml*Bmax + b] = -mu e_m(b)``.
    """
    zero = par[P_ZERO]
    one = par[P_ONE]
    alpha = par[P_ALPHA]
    beta = par[P_BETA]
    eps = par[P_EPS]
    ll = ipar[I_L]
    normalized = ipar[I_NORM] != 0
    block = ipar[I_BLOCK] != 0
    mo = tasks[t, T_MIC0]
    nm = tasks[t, T_NMIC]
    nc = tasks[t, T_NCOL]
    g = tasks[t, T_GROUP]
    kk = rt.shape[0]
    bmax = lamb.shape[1]
    pwb = lamb[t]  # holds the power P_g(n0+b), then the leak factors
    if normalized:
        s = sh[g]
        for b in range(nb):
            acc = zero
            for k in range(kk):
                rk = rt[k, b]
                for c in range(nc):
                    acc += rk[c] * rk[c]
            s[lp - 1 + b] = acc
        for b in range(nb):
            pw = zero
            for i in range(lp - ll + b, lp + b):
                pw += s[i]
            pwb[b] = pw
    cf = cbuf[t]
    if block:
        mu = alpha
        nbt = zero
        for _ in range(nb):
            nbt += one
        if normalized:
            pw = zero
            for b in range(nb):
                pw += pwb[b]
            mu = alpha / (eps + pw / nbt)
        for ml in range(nm):
            m = mics[mo + ml]
            for b in range(nb):
                cf[ml * bmax + b] = -mu * e[m, b]
        lamb[t, 0] = one - mu * nbt * beta
    else:
        mp = _padded_mics(nm)           # the task's own stride (rows past nm stay zero)
        for b in range(nb):
            mu = alpha / (eps + pwb[b]) if normalized else alpha
            for ml in range(nm):
                cf[b * mp + ml] = -mu * e[mics[mo + ml], b]
            pwb[b] = one - mu * beta


@njit(**JIT)
def _update_sample(t, nb, y, xh, rh, w, cbuf, lamb, tasks, srcs, par, ipar):
    """Sample-exact output and update for the task's sources.

    The history is chunked: for source ``jl`` of the task and reference
    ``k``, entry ``n`` (``n < TR``) of mic ``ml`` sits at ``ro + (n // U) *
    mp U + ml U + n % U`` (``mp`` = the task's mics up to a multiple of 8,
    the extra rows kept at zero), so one chunk of ``U`` entries of all ``mp``
    mics is ``mp`` aligned vectors at constant offsets from one address.
    Samples go in tiles of up to four (an aligned four of the ring position
    ``e = org + b``, any ``org``: they share their chunk boundary ``e - e mod
    U``). For a tile, :func:`gradient_tile` first forms each sample's sum over
    the mics, ``sum_m c_m(b) r_m``, over the ``Lp + U`` entries from that
    boundary, each history vector loaded once for the four samples; then,
    sample by sample, a one-row :func:`pass_row` gives the output with the
    weights as on entry and the update ``w = lambda_b w + sum``, the weight row
    shifted by ``e mod U`` into its guard taps (read and written unaligned). The guard and
    padding taps are zeroed again after each sample (they are zero whenever
    an output is computed). Each sum is one chain of fused multiply-adds over
    the mics in order whatever the tiling, so a block's split changes no bit.
    (The tiles exist because one pass per sample was bound by a load per
    multiply-add.)
    """
    zero = par[P_ZERO]
    ll = ipar[I_L]
    h0 = ipar[I_H0]
    tr = rh.shape[2]
    kk = xh.shape[0]
    hx = xh.shape[1]
    wl = w.shape[2]
    lanes = 64 // w.itemsize
    lb = _lane_bits(w.itemsize)
    lp = wl - 2 * lanes
    so = tasks[t, T_SRC0]
    nj = tasks[t, T_NSRC]
    nm = tasks[t, T_NMIC]
    r0 = tasks[t, T_RC0]
    org = ipar[I_ORG]
    mp = _padded_mics(nm)
    cs = mp * lanes
    nch = lp // lanes + 1
    pq0 = cbuf.shape[1] - 4 * (lp + lanes)      # the tile's sums, after the coefficients
    xf = xh.reshape(xh.size)
    rf = rh.reshape(rh.size)
    wf = w.reshape(w.size)
    cf = cbuf[t]
    lam = lamb[t]
    for jl in range(nj):
        j = srcs[so + jl]
        yj = y[j]
        for b in range(nb):
            yj[b] = zero
        for k in range(kk):
            base = (j * kk + k) * wl
            xo = k * hx + h0 - (lp - 1)
            ro = r0 + (jl * kk + k) * tr * mp
            b = 0
            while b < nb:
                # a tile: up to 4 samples of one aligned four of the ring's entries (so
                # they share their chunk boundary), their sums over the mics first
                be = min(nb, b + 4 - ((org + b) & 3))
                p = ro + ((org + b) >> lb) * cs
                gradient_tile(rf, p, cs, nch, cf, b * mp, mp, be - b, mp, cf, pq0)
                for bb in range(b, be):
                    sh = (org + bb) & (lanes - 1)
                    acc = pass_row(wf, base + lanes - sh, nch, xf, xo + bb - sh, cf,
                                   pq0 + (bb - b) * nch * lanes, lam[bb])
                    fill(wf, base, lanes + lp - ll, zero)
                    fill(wf, base + lanes + lp, lanes, zero)
                    yj[bb] += acc
                b = be


@njit(**JIT)
def _update_block(t, nb, y, xh, rh, w, cbuf, lamb, tasks, srcs, par, ipar):
    """Block-update variant: output with frozen weights, one update per block."""
    zero = par[P_ZERO]
    ll = ipar[I_L]
    h0 = ipar[I_H0]
    kk = xh.shape[0]
    hx = xh.shape[1]
    tr = rh.shape[2]
    wl = w.shape[2]
    lanes = 64 // w.itemsize
    lp = wl - 2 * lanes
    npad = lp - ll
    so = tasks[t, T_SRC0]
    nj = tasks[t, T_NSRC]
    nm = tasks[t, T_NMIC]
    c0 = tasks[t, T_COL0]
    bmax = lamb.shape[1]
    xf = xh.reshape(xh.size)
    rf = rh.reshape(rh.size)
    wf = w.reshape(w.size)
    cf = cbuf[t]
    lam = lamb[t, 0]
    for jl in range(nj):
        j = srcs[so + jl]
        yj = y[j]
        for b in range(nb):
            yj[b] = zero
        pb = c0 + jl * nm
        for k in range(kk):
            wo = (j * kk + k) * wl + lanes
            xo = k * hx + h0 - (lp - 1)
            for b in range(nb):
                yj[b] += dot(wf, wo, lp, xf, xo + b, zero)
            scale(wf, wo, lp, lam)
            for ml in range(nm):
                ro = ((pb + ml) * kk + k) * tr
                axpy_rows(wf, wo, lp, rf, ro, 1, cf, ml * bmax, nb, zero)
            fill(wf, wo, npad, zero)


@njit(**JIT)
def run_task(t, nb, x, e, y, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics, par,
             ipar):
    """Process one task (a contiguous range of one group's sources) for one block."""
    lp = w.shape[2] - 2 * (64 // w.itemsize)
    h0 = ipar[I_H0]
    gtt, rt = _task_views(t, gt, rout, tasks, ipar, xh.shape[0], lamb.shape[1])
    _filtered_reference(nb, xh, gtt, rt, h0)
    if ipar[I_BLOCK] == 0:
        _ring_move(t, lp, rh, tasks, ipar)
    _append_history(t, nb, lp, rt, rh, tasks, ipar)
    _steps(t, nb, lp, e, rt, sh, cbuf, lamb, tasks, mics, par, ipar)
    if ipar[I_BLOCK] != 0:
        _update_block(t, nb, y, xh, rh, w, cbuf, lamb, tasks, srcs, par, ipar)
    else:
        _update_sample(t, nb, y, xh, rh, w, cbuf, lamb, tasks, srcs, par, ipar)
    _shift_history(t, nb, lp, rh, sh, tasks, ipar)


@njit(**JIT)
def _x_append(nb, x, xh, h0):
    for k in range(xh.shape[0]):
        for b in range(nb):
            xh[k, h0 + b] = x[k, b]


@njit(**JIT)
def _x_shift(xh, h0, nb):
    for k in range(xh.shape[0]):
        shift_left(xh[k], 0, h0, nb)


@njit(**JIT)
def fxlms_block(x, e, y, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics, par, ipar):
    """Run one block through every task, one after the other.

    Parameters
    ----------
    x : (K, B) ndarray
        Reference block.
    e : (M, B) ndarray
        Measured error block.
    y : (J, B) ndarray
        Output, overwritten: the secondary-source signals of the block.
    xh, gt, rout, rh, w, sh, cbuf, lamb : ndarray
        State, model and scratch arrays (see the module docstring).
    tasks, srcs, mics : ndarray of int64
        Work description.
    par : (5,) ndarray
        ``alpha, beta', eps, 0, 1`` in the state dtype.
    ipar : (7,) ndarray of int64
        ``L, normalised, block_variant, H0, Ip, org, move`` (the last two
        written here).
    """
    nb = x.shape[1]
    h0 = ipar[I_H0]
    _x_append(nb, x, xh, h0)
    _ring_begin(nb, w, rh, ipar)
    for t in range(tasks.shape[0]):
        run_task(t, nb, x, e, y, xh, gt, rout, rh, w, sh, cbuf, lamb, tasks, srcs, mics, par,
                 ipar)
    _x_shift(xh, h0, nb)
    _ring_end(nb, ipar)
