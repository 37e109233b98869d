"""Every piece of hand-written LLVM IR in bpc-rt's kernels: numba intrinsics.

The one module that reaches into numba's and llvmlite's code generation
(``numba.extending.intrinsic``, ``cgutils``, ``llvmlite.ir``), which is not a
stable API: it checks at import that the installed numba and llvmlite are the
versions it was written and tested against, and raises ImportError naming both
otherwise. What it gives, each inlined into its jitted callers' machine code:

* atomic loads and stores of int64 array elements (release/acquire and
  sequentially consistent), a compare-and-swap and the spin-loop ``pause``:
  the hand-overs between threads that run jitted code without the GIL (the
  FXLMS worker pool, :mod:`bpc_rt.kernels.pool`); numba has no atomics;
* :func:`pass_row` and :func:`gradient_tile`, the sample update's vector
  passes (:mod:`bpc_rt.kernels.fxlms`): numba's loops cannot give them one
  base address for many history rows, nor keep a tile of sums in registers.

Results are bit-for-bit those of the scalar arithmetic they replace, in the
order stated in each docstring.
"""

from __future__ import annotations

import platform

import llvmlite
import numba

#: The versions this IR was written and tested against (major.minor).
SUPPORTED = {"numba": "0.68", "llvmlite": "0.50"}


def _check_versions():
    have = {"numba": numba.__version__, "llvmlite": llvmlite.__version__}
    if any(not (v == SUPPORTED[k] or v.startswith(SUPPORTED[k] + "."))
           for k, v in have.items()):
        raise ImportError(
            f"bpc_rt.kernels: numba {have['numba']} and llvmlite {have['llvmlite']} are "
            f"installed; the kernels' LLVM intrinsics support numba {SUPPORTED['numba']}.x "
            f"with llvmlite {SUPPORTED['llvmlite']}.x only")


_check_versions()

from llvmlite import ir  # noqa: E402  (after the version check)
from numba import types  # noqa: E402
from numba.core import cgutils  # noqa: E402
from numba.extending import intrinsic  # noqa: E402

__all__ = ["SUPPORTED", "gradient_tile", "load_acquire", "pass_row", "pause",
           "store_release", "tile_columns"]

# ---------------------------------------------------------------- atomics

_X86 = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")


def _item_ptr(context, builder, sig, args):
    aryty = sig.args[0]
    ary = context.make_array(aryty)(context, builder, args[0])
    return cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])


def _load(ordering: str):
    @intrinsic
    def load(typingctx, arr, idx):
        def codegen(context, builder, sig, args):
            return builder.load_atomic(_item_ptr(context, builder, sig, args), ordering, 8)
        return types.int64(arr, types.intp), codegen
    load.__doc__ = f"``arr[idx]`` (int64), an atomic load with {ordering} ordering."
    return load


def _store(ordering: str):
    @intrinsic
    def store(typingctx, arr, idx, val):
        def codegen(context, builder, sig, args):
            v = context.cast(builder, args[2], sig.args[2], types.int64)
            builder.store_atomic(v, _item_ptr(context, builder, sig, args), ordering, 8)
            return context.get_dummy_value()
        return types.void(arr, types.intp, val), codegen
    store.__doc__ = f"``arr[idx] = val`` (int64), an atomic store with {ordering} ordering."
    return store


load_acquire = _load("acquire")
store_release = _store("release")


@intrinsic
def pause(typingctx):
    """The x86 ``pause`` spin-loop hint (nothing elsewhere)."""
    def codegen(context, builder, sig, args):
        if _X86:
            fn = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(ir.VoidType(), []), "llvm.x86.sse2.pause")
            builder.call(fn, [])
        return context.get_dummy_value()
    return types.void(), codegen


# ---------------------------------------------------------------- FXLMS passes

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
    takes 3; AVX2 (16 of 256 bits, ``v = 2``) only 1, where more would spill
    the sums to the stack on every multiply-add. Three is the most: it was the
    best on an AVX-512 machine.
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
