"""BLAS-like loops over flat arrays for the FXLMS kernels, and their compile options.

Contract: each function reads and writes only the arrays it is given, at the
element offsets it is given (flat views, unsigned indices so that numba emits
no negative-index wrap-around and LLVM vectorises the contiguous inner loops);
it allocates nothing and checks nothing (the controller did). ``fastmath``
allows re-association and fused multiply-adds but keeps NaN and infinity
semantics. The small loops are ``inline="always"``: inlined at numba IR level
into their callers in :mod:`bpc_rt.kernels.fxlms`, so that a call per
(source, sample) costs no argument marshalling.
"""

from numba import njit, uint64

from ._jit import FAST as JIT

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

