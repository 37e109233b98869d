"""The controller's sizes and memory layout, and the checks of its groups: no kernel.

:func:`working_set_bytes` and :func:`work_per_block` size a controller before
anything is allocated or compiled (``bpc-rt config validate``, the preflight);
:class:`bpc_rt.controller.FxlmsController` builds its arrays from :func:`_layout`.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError

__all__ = ["PARALLEL_MIN_MACS", "RING_BLOCKS", "fd_macs_per_block", "fd_sizes", "work_per_block",
           "working_set_bytes"]

_DTYPES = {"float64": np.float64, "float32": np.float32}



def _aligned_zeros(shape, dtype, align=64):
    """Zeros whose data starts on an ``align``-byte boundary (the kernels' rows need it)."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64))
    buf = np.zeros(n * dtype.itemsize + align, np.uint8)
    off = (-buf.ctypes.data) % align
    return buf[off:off + n * dtype.itemsize].view(dtype).reshape(shape)


def _ceil(n, m):
    return -(-int(n) // int(m)) * int(m)


def _index_list(v, n, what):
    """A list of distinct ints in [0, n) from any iterable of integers."""
    try:
        arr = np.asarray(list(v))
    except TypeError:
        raise ConfigError(f"{what}: expected a list of indices, got {type(v).__name__}") from None
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not (np.issubdtype(arr.dtype, np.floating) and np.all(arr == np.round(arr))):
            raise ConfigError(f"{what}: indices must be integers, got {arr.tolist()!r}")
    arr = arr.astype(np.int64).ravel()
    bad = arr[(arr < 0) | (arr >= n)]
    if bad.size:
        raise ConfigError(f"{what}: index {int(bad[0])} out of range 0..{n - 1}")
    if np.unique(arr).size != arr.size:
        vals, counts = np.unique(arr, return_counts=True)
        raise ConfigError(f"{what}: index {int(vals[counts > 1][0])} listed twice")
    return [int(i) for i in arr]


def _check_groups(groups, n_mics, n_src):
    """Validate groups; returns a list of (mics, sources) lists of ints."""
    if groups is None:
        return [(list(range(n_mics)), list(range(n_src)))]
    try:
        groups = list(groups)
    except TypeError:
        raise ConfigError("groups: expected a list of (mic indices, source indices)") from None
    if not groups:
        raise ConfigError("groups: empty list (use None for one group of everything)")
    out = []
    mic_owner, src_owner = {}, {}
    for g, item in enumerate(groups):
        try:
            mics, srcs = item
        except (TypeError, ValueError):
            raise ConfigError(f"groups[{g}]: expected a pair (mic indices, source indices)") \
                from None
        mics = _index_list(mics, n_mics, f"groups[{g}] mics")
        srcs = _index_list(srcs, n_src, f"groups[{g}] sources")
        if not srcs:
            raise ConfigError(f"groups[{g}]: has no sources")
        if not mics:
            raise ConfigError(f"groups[{g}]: has no mics (its sources could never adapt)")
        for m in mics:
            if m in mic_owner:
                raise ConfigError(f"groups overlap: mic {m} is in groups[{mic_owner[m]}] "
                                  f"and groups[{g}]")
            mic_owner[m] = g
        for j in srcs:
            if j in src_owner:
                raise ConfigError(f"groups overlap: source {j} is in groups[{src_owner[j]}] "
                                  f"and groups[{g}]")
            src_owner[j] = g
        out.append((mics, srcs))
    missing = [j for j in range(n_src) if j not in src_owner]
    if missing:
        raise ConfigError(f"groups: source {missing[0]} is in no group "
                          f"({len(missing)} source(s) unassigned)")
    return out


def _row_passes(n_mics):
    """Rows streamed and passes over a weight row per sample in the update.

    A fused 8/4/1-row first pass, then 8 rows a pass; a remainder of 2-7 rows
    is padded to a 4- or 8-row pass (see ``axpy_rows``).
    """
    first = 8 if n_mics >= 8 else 4 if n_mics >= 4 else 1
    full, rem = divmod(n_mics - first, 8)
    last = 0 if rem == 0 else 1 if rem == 1 else 4 if rem <= 4 else 8
    return first + 8 * full + last, 1 + full + (rem > 0)


def _source_cost(n_mics, n_path, n_taps):
    """Relative time of one source of a group of ``n_mics`` mics, per sample.

    Filtered reference: ``n_mics * I``; update: the rows streamed plus the
    weight row's loads and stores, twice per pass, and a fixed cost per sample.
    """
    rows, passes = _row_passes(n_mics)
    return n_mics * n_path + (rows + 2 * passes + 4) * (n_taps + 8)


def _partition(groups, n_threads, split_groups, n_path=1, n_taps=1):
    """Split the work into tasks and give each thread a list of tasks.

    A task is a contiguous range of one group's sources. With ``split_groups``
    a group may be cut between threads (its sources' updates are independent),
    at the source that best balances :func:`_source_cost`; otherwise whole
    groups are dealt out, largest first.

    Returns
    -------
    tasks : list of (group, first source position, number of sources)
    order : list of lists of task indices, one per thread
    """
    if n_threads <= 1:
        return [(g, 0, len(s)) for g, (_, s) in enumerate(groups)], [list(range(len(groups)))]
    cost = [_source_cost(len(m), n_path, n_taps) for m, _ in groups]
    if not split_groups:
        order = [[] for _ in range(n_threads)]
        load = [0] * n_threads
        for g in sorted(range(len(groups)), key=lambda i: -cost[i] * len(groups[i][1])):
            th = int(np.argmin(load))
            order[th].append(g)
            load[th] += cost[g] * len(groups[g][1])
        return [(g, 0, len(s)) for g, (_, s) in enumerate(groups)], [o for o in order if o]
    seq = [(g, p, cost[g]) for g, (m, s) in enumerate(groups) for p in range(len(s))]
    total = sum(c for _, _, c in seq)
    bounds, acc, th = [], 0, 1
    for i, (_, _, c) in enumerate(seq):
        before = acc
        acc += c
        if th < n_threads and acc >= total * th / n_threads:
            # cut before or after this source, whichever is closer to the target
            cut = i + 1 if acc - total * th / n_threads <= total * th / n_threads - before else i
            if cut > (bounds[-1] if bounds else 0):
                bounds.append(cut)
                th += 1
    edges = [0] + bounds + [len(seq)]
    tasks, order = [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        mine = []
        i = a
        while i < b:
            g = seq[i][0]
            k = i
            while k < b and seq[k][0] == g:
                k += 1
            mine.append(len(tasks))
            tasks.append((g, seq[i][1], k - i))
            i = k
        if mine:
            order.append(mine)
    return tasks, order


#: Blocks of room in the sample variant's history ring: its kept entries move back
#: once in about this many blocks (``fxlms._ring_begin``), not after every block.
RING_BLOCKS = 4


def _layout(n_mics, n_src, n_refs, n_path, n_taps, groups, tasks, dtype, max_block,
            variant="sample"):
    """Sizes of every array of the controller (no allocation).

    The filtered-reference history ``rh`` is one row per pair for the block
    variant, and chunked per source for the sample variant (see
    ``fxlms._update_sample``): ``(sum_t ns_t mp_t, K, TR)`` elements, task
    ``t``'s at ``rc0[t]``, with ``mp_t`` its mics up to a multiple of 8.
    """
    it = np.dtype(dtype).itemsize
    lanes = 64 // it
    ip = _ceil(n_path, 8)
    lp = _ceil(n_taps, 2 * lanes)
    # the block's first sample at h0: the windows' Lp - 1 and Ip - 1 older samples before it,
    # and U more, which the sample variant's weight row, shifted by up to U - 1 into its
    # guard taps, reads against zero weights (fxlms._update_sample)
    h0 = lanes + lp - 1 + _ceil(max(ip - lp, 0), lanes)
    cols, c = [], 0
    for g, _, ns in tasks:
        cols.append(c)
        c += _ceil(ns * len(groups[g][0]), lanes)
    ncol = max(c, lanes)
    # per-task blocks of the model and of the scratch, each starting on 64 bytes
    gt0, r0 = [], []
    for t in range(len(tasks)):
        nc = (cols[t + 1] if t + 1 < len(cols) else c) - cols[t]
        gt0.append(ip * cols[t])
        r0.append(n_refs * max_block * cols[t])
        assert nc % lanes == 0
    tr = _ceil(lp + max_block + lanes, lanes)
    if variant != "block":
        tr = _ceil(lp + RING_BLOCKS * max_block + 2 * lanes, lanes)
    mmax = _ceil(max(len(m) for m, _ in groups), 8)
    rc0, rows = [], 0
    for g, _, ns in tasks:
        rc0.append(rows * n_refs * tr)
        rows += ns * _ceil(len(groups[g][0]), 8)
    shapes = {
        "xh": (n_refs, _ceil(h0 + max_block + lanes, lanes)),
        "gt": (ip * ncol,),
        "rout": (n_refs * max_block * ncol,),
        "rh": (ncol if variant == "block" else rows, n_refs, tr),
        "w": (n_src, n_refs, lp + 2 * lanes),
        "sh": (len(groups), tr),
        # the sample variant's update coefficients, then its tile of sums (4 samples)
        "cbuf": (len(tasks), _ceil(max_block * mmax, lanes)
                 + (4 * (lp + lanes) if variant != "block" else 0)),
        "lamb": (len(tasks), max_block),
    }
    nbytes = {k: int(np.prod(v)) * it for k, v in shapes.items()}
    return dict(ip=ip, lp=lp, h0=h0, tr=tr, lanes=lanes, cols=cols, gt0=gt0, rout0=r0,
                rc0=rc0, shapes=shapes, nbytes=nbytes)


def _l2_bytes():
    try:
        with open("/sys/devices/system/cpu/cpu0/cache/index2/size") as f:
            s = f.read().strip()
        mult = {"K": 1024, "M": 1024 ** 2}.get(s[-1], 1)
        return int(s.rstrip("KM")) * mult
    except (OSError, ValueError):
        return 1 << 20


def working_set_bytes(n_mics, n_sources, n_path, n_taps, *, groups=None, n_refs=1,
                      dtype="float64", max_block=256):
    """Bytes of the arrays a controller of this size touches per block.

    Parameters
    ----------
    n_mics, n_sources, n_path, n_taps : int
        M, J, I, L.
    groups : list of (mic indices, source indices), optional
    n_refs : int
    dtype : {"float64", "float32"}
    max_block : int

    Returns
    -------
    nbytes : int
    """
    groups = _check_groups(groups, n_mics, n_sources)
    tasks, _ = _partition(groups, 1, True)
    lay = _layout(n_mics, n_sources, n_refs, n_path, n_taps, groups, tasks,
                  _DTYPES[dtype], max_block)
    return sum(lay["nbytes"].values())


def work_per_block(groups, n_path, n_taps, *, n_refs=1, n_sources=None, block=1):
    """Multiply-adds of one block: filtered reference, output and update.

    ``block * K * (sum_g Mg Jg (I + L) + J L)`` (the algorithm's count, as
    ``tools/bench_kernel.py`` reports it).
    """
    pairs = sum(len(m) * len(s) for m, s in groups)
    if n_sources is None:
        n_sources = sum(len(s) for _, s in groups)
    return float(block * n_refs * (pairs * (n_path + n_taps) + n_sources * n_taps))


#: Below this many multiply-adds per block a parallel controller runs on one thread:
#: measured with ``tools/bench_kernel.py --parallel-sweep`` (paced blocks, 2 cores).
PARALLEL_MIN_MACS = 1.0e6


def _pow2(n):
    return 1 << max(2, int(n - 1).bit_length())


def fd_sizes(n_path, n_taps, max_block):
    """FFT sizes ``(N_o, N_g)`` of the output and of the gradient.

    ``N_o`` is the power of two ``>= max_block + L - 1``, ``N_g`` the one
    ``>= max_block + I + L - 2``: the shortest for which no circular
    correlation wraps, so that the update is the block variant's exactly.
    """
    return _pow2(max_block + n_taps - 1), _pow2(max_block + n_path + n_taps - 2)


def fd_macs_per_block(groups, n_sources, n_path, n_taps, max_block, *, n_refs=1,
                      normalized=True):
    """Rough multiply-adds of one fd-block block (for the pre-run real-time estimate).

    A real transform of size N counted as ``1.25 N log2 N`` multiply-adds; the
    filtered error ``2 P (N_f/2 + 1)`` (complex, as real pairs); the
    normalisation ``K (I (B + L + 3 I) + G I^2 / 2)``.

    Parameters
    ----------
    groups : list of (mics, sources)
    n_sources, n_path, n_taps, max_block : int
        J, I, L, Bmax.
    """
    no, ng = fd_sizes(n_path, n_taps, max_block)
    K, J = n_refs, n_sources
    n_mics = sum(len(m) for m, _ in groups)
    pairs = sum(len(m) * len(s) for m, s in groups)
    fft = lambda n: 1.25 * n * np.log2(n)       # noqa: E731
    nf = _pow2(max_block + n_path - 1)
    macs = (K + J + J * K) * fft(ng) + (n_mics + J) * fft(nf) + (K + J * K + J) * fft(no)
    macs += 2 * pairs * (nf // 2 + 1) + 2 * J * K * (ng // 2 + 1 + no // 2 + 1)
    if normalized:
        macs += K * (n_path * (max_block + n_taps + 3 * n_path)
                     + len(groups) * n_path ** 2 / 2)
    return float(macs)
