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
The sample update's pieces (:func:`gradient_tile`, :func:`pass_row`) are
written in LLVM IR, as vectors: numba's loops cannot give them one base
address for many history rows, nor keep a tile of sums in registers.

Everything jitted for the FXLMS lives in this one module on purpose: numba's
on-disk cache is invalidated per source file, so a helper kept in another
file could leave its callers' cached machine code stale after an edit.

Parallel path: :func:`par_block` runs the caller's share of the tasks and
:func:`worker_loop` the others on worker threads, synchronised by a bounded
spin on a sequence number (release/acquire atomics); between blocks the
workers nap or sleep in Python (see :class:`bpc_rt.controller.pool._Pool`).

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

from pathlib import Path

from llvmlite import ir
from numba import njit, types, uint64
from numba.core import cgutils
from numba.extending import intrinsic

from ._atomics import load_acquire, pause, store_release
from ._stamp import files_stamp

FASTMATH = {"reassoc", "contract", "nsz"}
JIT = dict(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy", _nrt=False)
#: Small loops called per (source, sample): inlined at numba IR level, so that the
#: call costs no argument marshalling and no reference counting.
JIT_INLINE = dict(JIT, inline="always")

u = uint64

#: Columns of the filtered-reference product done per pass (keeps rows in L1/L2).
GEMM_TILE = 512


@njit(**JIT)
def fr_gemm(gt, xf, xo, nb, rk, p0, p1):
    """Filtered reference of one block: a product with a sliding window.

    ``rk[b, p] = sum_q gt[q, p] * xf[xo + b + q]`` for ``b < nb``,
    ``p0 <= p < p1``; ``gt`` (Ip, P) holds the model taps reversed, ``Ip`` a
    multiple of 8; ``rk`` (Bmax, P). Eight taps and two output rows per pass
    over a column range: the model rows are loaded aligned, the reference
    values are broadcast scalars.
    """
    ip = gt.shape[0]
    for t0 in range(p0, p1, GEMM_TILE):
        a = u(t0)
        z = u(min(p1, t0 + GEMM_TILE))
        for b in range(nb):
            o = rk[b]
            for p in range(a, z):
                o[p] = 0
        for q0 in range(0, ip, 8):
            g0, g1, g2, g3 = gt[q0], gt[q0 + 1], gt[q0 + 2], gt[q0 + 3]
            g4, g5, g6, g7 = gt[q0 + 4], gt[q0 + 5], gt[q0 + 6], gt[q0 + 7]
            b = 0
            while b + 1 < nb:
                s = u(xo + b + q0)
                x0, x1, x2, x3 = xf[s], xf[s + u(1)], xf[s + u(2)], xf[s + u(3)]
                x4, x5, x6, x7 = xf[s + u(4)], xf[s + u(5)], xf[s + u(6)], xf[s + u(7)]
                x8 = xf[s + u(8)]
                o0 = rk[b]
                o1 = rk[b + 1]
                for p in range(a, z):
                    v0, v1, v2, v3 = g0[p], g1[p], g2[p], g3[p]
                    v4, v5, v6, v7 = g4[p], g5[p], g6[p], g7[p]
                    o0[p] += (v0 * x0 + v1 * x1 + v2 * x2 + v3 * x3
                              + v4 * x4 + v5 * x5 + v6 * x6 + v7 * x7)
                    o1[p] += (v0 * x1 + v1 * x2 + v2 * x3 + v3 * x4
                              + v4 * x5 + v5 * x6 + v6 * x7 + v7 * x8)
                b += 2
            if b < nb:
                s = u(xo + b + q0)
                x0, x1, x2, x3 = xf[s], xf[s + u(1)], xf[s + u(2)], xf[s + u(3)]
                x4, x5, x6, x7 = xf[s + u(4)], xf[s + u(5)], xf[s + u(6)], xf[s + u(7)]
                o0 = rk[b]
                for p in range(a, z):
                    o0[p] += (g0[p] * x0 + g1[p] * x1 + g2[p] * x2 + g3[p] * x3
                              + g4[p] * x4 + g5[p] * x5 + g6[p] * x6 + g7[p] * x7)


@njit(**JIT_INLINE)
def _axpy8(wf, w, n, rf, s0, s1, s2, s3, s4, s5, s6, s7, a0, a1, a2, a3, a4, a5, a6, a7):
    for q in range(u(0), u(n)):
        wf[w + q] += (a0 * rf[s0 + q] + a1 * rf[s1 + q] + a2 * rf[s2 + q]
                      + a3 * rf[s3 + q] + a4 * rf[s4 + q] + a5 * rf[s5 + q]
                      + a6 * rf[s6 + q] + a7 * rf[s7 + q])


@njit(**JIT_INLINE)
def _axpy4(wf, w, n, rf, s0, s1, s2, s3, a0, a1, a2, a3):
    for q in range(u(0), u(n)):
        wf[w + q] += a0 * rf[s0 + q] + a1 * rf[s1 + q] + a2 * rf[s2 + q] + a3 * rf[s3 + q]


@njit(**JIT_INLINE)
def axpy_rows(wf, wo, n, rf, r0, rs, cf, c0, cnt, zero):
    """``wf[wo+q] += sum_i cf[c0+i] * rf[r0 + i*rs + q]``, ``q < n``, ``i < cnt``.

    Rows are taken eight at a time (one pass over the weight row each); a
    remainder of 2 to 7 rows is one 4- or 8-row pass whose missing rows have a
    zero coefficient (re-reading a row already in L1 is cheaper than another
    pass). ``wf``, ``rf``, ``cf`` are flat arrays, the other arguments element
    offsets, lengths and strides; ``zero`` is a zero of the state dtype.
    """
    w = u(wo)
    i = 0
    while i + 8 <= cnt:
        c = c0 + i
        r = r0 + i * rs
        _axpy8(wf, w, n, rf, u(r), u(r + rs), u(r + 2 * rs), u(r + 3 * rs), u(r + 4 * rs),
               u(r + 5 * rs), u(r + 6 * rs), u(r + 7 * rs), cf[c], cf[c + 1], cf[c + 2],
               cf[c + 3], cf[c + 4], cf[c + 5], cf[c + 6], cf[c + 7])
        i += 8
    rest = cnt - i
    if rest == 0:
        return
    if rest == 1:
        a0 = cf[c0 + i]
        s0 = u(r0 + i * rs)
        for q in range(u(0), u(n)):
            wf[w + q] += a0 * rf[s0 + q]
        return
    # 2..7 rows: pad with zero-coefficient copies of the first row
    r = r0 + i * rs
    c = c0 + i
    s0, s1 = u(r), u(r + rs)
    s2 = u(r + 2 * rs) if rest > 2 else s0
    s3 = u(r + 3 * rs) if rest > 3 else s0
    a0, a1 = cf[c], cf[c + 1]
    a2 = cf[c + 2] if rest > 2 else zero
    a3 = cf[c + 3] if rest > 3 else zero
    if rest <= 4:
        _axpy4(wf, w, n, rf, s0, s1, s2, s3, a0, a1, a2, a3)
        return
    s4 = u(r + 4 * rs)
    s5 = u(r + 5 * rs) if rest > 5 else s0
    s6 = u(r + 6 * rs) if rest > 6 else s0
    a4 = cf[c + 4]
    a5 = cf[c + 5] if rest > 5 else zero
    a6 = cf[c + 6] if rest > 6 else zero
    _axpy8(wf, w, n, rf, s0, s1, s2, s3, s4, s5, s6, s0, a0, a1, a2, a3, a4, a5, a6, zero)


@njit(**JIT_INLINE)
def dot(wf, wo, n, xf, xo, zero):
    """``sum_q wf[wo+q] * xf[xo+q]`` for ``q < n``."""
    w = u(wo)
    x = u(xo)
    acc = zero
    for q in range(u(0), u(n)):
        acc += wf[w + q] * xf[x + q]
    return acc


@njit(**JIT_INLINE)
def scale(wf, wo, n, lam):
    """``wf[wo+q] *= lam`` for ``q < n``."""
    w = u(wo)
    for q in range(u(0), u(n)):
        wf[w + q] *= lam


@njit(**JIT_INLINE)
def fill(wf, wo, n, value):
    """``wf[wo+q] = value`` for ``q < n``."""
    w = u(wo)
    for q in range(u(0), u(n)):
        wf[w + q] = value


@njit(**JIT_INLINE)
def shift_left(f, o, n, by):
    """``f[o+i] = f[o+by+i]`` for ``i < n`` (forward copy, ``by >= 0``)."""
    a = u(o)
    s = u(o + by)
    for i in range(u(0), u(n)):
        f[a + i] = f[s + i]


@intrinsic
def pass_row(typingctx, wf, wo, nch, xf, xo, pf, p0, lam):
    """One sample's output and update over ``nch`` chunks of ``U`` lanes, in vectors.

    For ``i < nch U``: ``acc += wf[wo+i] * xf[xo+i]`` with the weights as on
    entry, then ``wf[wo+i] = lam * wf[wo+i] + pf[p0+i]`` (one fused
    multiply-add; ``pf`` holds the sample's sum over the mics, from
    :func:`gradient_tile`). Returns ``acc`` (the lanes summed in order).
    ``xo`` and ``p0`` are multiples of ``U``; the weight row is read and written
    unaligned (it is shifted by the sample's place in its chunk).
    """
    def codegen(context, builder, sig, args):
        wfa = context.make_array(sig.args[0])(context, builder, args[0])
        xfa = context.make_array(sig.args[3])(context, builder, args[3])
        pfa = context.make_array(sig.args[5])(context, builder, args[5])
        wo_, nch_, xo_, p0_, lam_ = args[1], args[2], args[4], args[6], args[7]
        elt = context.get_value_type(sig.args[0].dtype)
        width = 512 // sig.args[0].dtype.bitwidth
        vec = ir.VectorType(elt, width)
        vptr = vec.as_pointer()
        i64, i32 = ir.IntType(64), ir.IntType(32)
        name = f"llvm.fma.v{width}f{sig.args[0].dtype.bitwidth}"
        fma = cgutils.get_or_insert_function(builder.module,
                                             ir.FunctionType(vec, [vec, vec, vec]), name)
        zeros = ir.Constant(ir.VectorType(i32, width), [0] * width)
        undef = ir.Constant(vec, ir.Undefined)

        def at(ary, off):
            return builder.bitcast(builder.gep(ary.data, [off]), vptr)

        lamv = builder.insert_element(undef, context.cast(builder, lam_, sig.args[7],
                                                          sig.args[0].dtype),
                                      ir.Constant(i32, 0))
        lamv = builder.shuffle_vector(lamv, undef, zeros)
        accp = cgutils.alloca_once_value(builder, ir.Constant(vec, [0.0] * width))
        al = sig.args[0].dtype.bitwidth // 8
        nc = context.cast(builder, nch_, sig.args[2], types.int64)
        wo64 = context.cast(builder, wo_, sig.args[1], types.int64)
        xo64 = context.cast(builder, xo_, sig.args[4], types.int64)
        p064 = context.cast(builder, p0_, sig.args[6], types.int64)
        with cgutils.for_range(builder, nc) as loop:
            lane0 = builder.mul(loop.index, ir.Constant(i64, width))
            wp = at(wfa, builder.add(wo64, lane0))
            wv = builder.load(wp, align=al)
            xv = builder.load(at(xfa, builder.add(xo64, lane0)), align=al)
            builder.store(builder.call(fma, [wv, xv, builder.load(accp)]), accp)
            pv = builder.load(at(pfa, builder.add(p064, lane0)), align=al)
            builder.store(builder.call(fma, [lamv, wv, pv]), wp, align=al)
        accv = builder.load(accp)
        out = builder.extract_element(accv, ir.Constant(i32, 0))
        for i in range(1, width):
            out = builder.fadd(out, builder.extract_element(accv, ir.Constant(i32, i)))
        return out

    return wf.dtype(wf, wo, nch, xf, xo, pf, p0, lam), codegen


def _target_features(context):
    """The CPU feature string numba compiles for (its cache is keyed on it too)."""
    try:
        return context.codegen()._get_host_cpu_features()
    except AttributeError:  # pragma: no cover - another numba's internals
        import llvmlite.binding as ll

        return ll.get_host_cpu_features().flatten()


def tile_columns(features: str) -> int:
    """Chunks per :func:`gradient_tile` pass that fit the target's vector registers.

    A pass keeps ``4 n`` sums of 512 bits and ``n`` history rows in registers,
    plus a broadcast coefficient: ``5 n v + 1`` registers, with ``v`` the
    registers a 512-bit vector takes. AVX-512 (32 registers of 512 bits)
    takes 3; AVX2 (16 of 256 bits, ``v = 2``) only 1, where 3 spilled the
    sums to the stack on every multiply-add: on an AMD EPYC (Zen 3, AVX2) the
    update stage of ``paper-broadband`` took 216-242 us a block with 3 chunks,
    173-177 with 2 and 99-100 with 1 (``tools/bench_kernel_parts.py``).
    Three is the most: it was the best on an AVX-512 machine.
    """
    feats = set(features.split(","))
    if "+avx512f" in feats:
        regs, bits = 32, 512
    elif "+avx" in feats:
        regs, bits = 16, 256
    else:
        regs, bits = 16, 128  # SSE (and NEON's 32 registers counted as 16: safe)
    v = 512 // bits
    return max(1, min(3, (regs - 1) // (5 * v)))


@intrinsic
def gradient_tile(typingctx, rf, p0, cstride, nch, cf, c0, cstep, nq, nrows, pf, q0):
    """The update's sums for up to four consecutive samples at once, in vectors.

    For sample ``q < 4`` (coefficients from ``cf[c0 + min(q, nq - 1) cstep]``:
    past ``nq`` the last sample's again, their sums unused), chunk ``c < nch``
    and lane ``l``: ``pf[q0 + (q nch + c) U + l] = sum_r cf[.. + r] * rf[p0 + c
    cstride + r U + l]`` over the ``nrows`` rows, ``r`` in order, one fused
    multiply-add each from zero: every sum is the same chain whatever the
    tiling, so the results do not depend on how a block is split.

    The samples of a tile share their chunks (their chunk boundary is the
    same), so each history vector loaded serves four samples. A pass takes
    :func:`tile_columns` chunks (3 on AVX-512: four coefficient broadcasts
    and three row loads feed twelve multiply-adds; 1 on AVX2, whose 16
    registers hold no more without spilling); the one-sample pass needed a
    load per multiply-add, and was bound by them.
    """
    def codegen(context, builder, sig, args):
        rfa = context.make_array(sig.args[0])(context, builder, args[0])
        cfa = context.make_array(sig.args[4])(context, builder, args[4])
        pfa = context.make_array(sig.args[9])(context, builder, args[9])
        i64 = ir.IntType(64)
        i32 = ir.IntType(32)
        (p0_, cs_, nch_, c0_, cst_, nq_, nr_, q0_) = (
            context.cast(builder, args[k], sig.args[k], types.int64)
            for k in (1, 2, 3, 5, 6, 7, 8, 10))
        dt = sig.args[0].dtype
        elt = context.get_value_type(dt)
        width = 512 // dt.bitwidth
        vec = ir.VectorType(elt, width)
        vptr = vec.as_pointer()
        al = dt.bitwidth // 8
        fma = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(vec, [vec, vec, vec]),
            f"llvm.fma.v{width}f{dt.bitwidth}")
        zeros = ir.Constant(ir.VectorType(i32, width), [0] * width)
        undef = ir.Constant(vec, ir.Undefined)
        zvec = ir.Constant(vec, [0.0] * width)
        W = ir.Constant(i64, width)

        def at(ary, off):
            return builder.bitcast(builder.gep(ary.data, [off]), vptr)

        def bcast(v):
            v = builder.insert_element(undef, v, ir.Constant(i32, 0))
            return builder.shuffle_vector(v, undef, zeros)

        last = builder.sub(nq_, ir.Constant(i64, 1))
        cq = []
        for q in range(4):
            qq = ir.Constant(i64, q)
            qc = builder.select(builder.icmp_signed("<", qq, last), qq, last)
            cq.append(builder.add(c0_, builder.mul(qc, cst_)))

        def tile(c_first, ncols):
            accs = [[cgutils.alloca_once_value(builder, zvec) for _ in range(ncols)]
                    for _ in range(4)]
            bases = [builder.add(p0_, builder.mul(builder.add(c_first, ir.Constant(i64, cc)),
                                                  cs_)) for cc in range(ncols)]
            with cgutils.for_range(builder, nr_) as loop:
                roff = builder.mul(loop.index, W)
                rows = [builder.load(at(rfa, builder.add(bs, roff)), align=al) for bs in bases]
                for q in range(4):
                    a = bcast(builder.load(builder.gep(cfa.data, [builder.add(cq[q],
                                                                             loop.index)])))
                    for cc in range(ncols):
                        p = accs[q][cc]
                        builder.store(builder.call(fma, [a, rows[cc], builder.load(p)]), p)
            for q in range(4):
                for cc in range(ncols):
                    col = builder.add(c_first, ir.Constant(i64, cc))
                    off = builder.add(q0_, builder.mul(
                        builder.add(builder.mul(ir.Constant(i64, q), nch_), col), W))
                    builder.store(builder.load(accs[q][cc]), at(pfa, off), align=al)

        nt = tile_columns(_target_features(context))
        n3 = builder.sdiv(nch_, ir.Constant(i64, nt))
        with cgutils.for_range(builder, n3) as loop:
            tile(builder.mul(loop.index, ir.Constant(i64, nt)), nt)
        rest0 = builder.mul(n3, ir.Constant(i64, nt))
        with cgutils.for_range(builder, builder.sub(nch_, rest0)) as loop:
            tile(builder.add(rest0, loop.index), 1)
        return context.get_dummy_value()

    return types.void(rf, p0, cstride, nch, cf, c0, cstep, nq, nrows, pf, q0), codegen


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
    size; each move is the per-block shift it replaces. (Until 2026-12 ``org``
    went back to 0 after every block that was not a multiple of ``U``, entry by
    entry: at blocks of 36, f64, 30 x 30, I = 70, L = 110, the kernel took 0.0216
    s per simulated second with that move, 0.0169 without, as at blocks of 32 and 40.)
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
    (Against one pass per sample over 16 rows at a time, bound by a load per
    multiply-add: the update stage of ``full-broadband`` went from 147 to 120
    us per block, ``paper-broadband``'s from 82.6 to 78.9,
    ``tools/bench_kernel_parts.py``, fastest rounds; before that, against one
    row per pair read unaligned, 110 to 72.5 for ``paper-broadband``.)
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


# ---------------------------------------------------------------- threads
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


def _make_pool_kernels():
    """The worker pool's kernels, which inline the atomics of ``_atomics.py``: each
    closes over that file's stamp (:mod:`bpc_rt.kernels._stamp`), so that an edit of
    the atomics recompiles them. ``par_wait`` is reached by ``par_block`` as a global
    (a dispatcher in a closure cell misses numba's cache)."""
    global _par_wait
    stamp = files_stamp(Path(__file__).with_name("_atomics.py"))

    @njit(**JIT)
    def pause_loop(n):
        """Spin ``n`` pause instructions (used to calibrate spin limits)."""
        if stamp < 0:  # never: keeps _atomics.py in the cache key
            return
        for _ in range(n):
            pause()

    @njit(**JIT)
    def par_wait(ctrl, n_workers, spins):
        """Spin until every worker finished the current block; False after ``spins`` pauses."""
        if stamp < 0:  # never: keeps _atomics.py in the cache key
            return False
        seq = ctrl[C_SEQ]
        for wk in range(n_workers):
            n = 0
            while load_acquire(ctrl, C_DONE * (wk + 1)) != seq:
                pause()
                n += 1
                if n > spins:
                    return False
        return True

    _par_wait = par_wait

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
        if stamp < 0:  # never: keeps _atomics.py in the cache key
            return False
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
        if not _par_wait(ctrl, order.shape[0] - 1, spins):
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
        if stamp < 0:  # never: keeps _atomics.py in the cache key
            return -1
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

    return pause_loop, par_wait, par_block, worker_loop


_par_wait = None
pause_loop, par_wait, par_block, worker_loop = _make_pool_kernels()


def _source_stamp() -> int:
    """A 62-bit hash of this module's, ``_simd``'s and ``_atomics``' source.

    For jitted callers in other modules (``engine_io.control_block``): numba's
    cache keys a function on its own file only, so a caller that closes over
    this stamp is recompiled when these kernels change and loaded from the
    cache otherwise (closing over the dispatcher itself missed the cache on
    every run: its pickle differs between processes).
    """
    here = Path(__file__)
    return files_stamp(here, here.with_name("_simd.py"), here.with_name("_atomics.py"))


SOURCE_STAMP = _source_stamp()
