"""The engine's per-block I/O kernels: card buffers in, controller arrays, card buffers out.

Plain ``@njit(**KERNEL)`` functions over arrays that the
caller owns; they allocate nothing. Indices come in as int64 arrays and
every copy is an explicit loop (no fancy indexing, which would copy).

Shared state arrays (written here, read by the main thread, or the reverse;
one writer per element):

``sig``      float64[2]: tone phase (cycles), table position
``gain``     float64[3]: current output gain, target gain, step per sample
``counters`` int64[C_*]: see the C_ constants
``rec``      float32[n_slots, K + M + Q, B]: ring of recorded blocks (x, e, interior)
``blockstat`` float64[n_slots, 2]: per recorded block, output peak and gain
``sargs``    the safety detector's arrays (see :func:`detect_block`):
             ``det`` float64[N_DET] (callback), ``detp`` float64[N_DETP] (main thread),
             ``emic`` float64[M] (callback: short-window power per mic),
             ``offmic`` float64[M] (main: control-off power per mic, relative to the
             reference's), ``ysrc`` float64[J] (callback: long-window output power per
             source), ``srcclip`` int64[J] (callback: clipped samples per source),
             ``esq`` float64[M], ``ysq`` float64[J] (callback: this block's sums),
             ``wstage`` (the controller's weight layout; main thread) for
             :data:`C_LOAD_REQ`.

Trips: the callback trips (counts ``C_TRIPS``, sets ``C_TRIP`` to a ``TRIP_*``
code, mutes its sources with a fast fade and stops adapting) on a non-finite
input or output, on sustained clipping, on an error power far above control
off (mean, or one mic), or on one lastingly above it. It stays tripped until
the main thread acknowledges (``C_TRIP_ACK = C_TRIPS``), after which it
adapts again if ``C_ADAPT`` is set. Weights are loaded between two blocks:
the main thread fills ``wstage`` and increments ``C_LOAD_REQ``; the callback
copies it in and sets ``C_LOAD_DONE``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ._jit import KERNEL
from .fdblock import fd_block
from .fxlms import fxlms_block

C_BLOCKS, C_NAN, C_CLIPPED, C_ADAPT, C_TRIP, C_XRUN, C_BADFRAMES = 0, 1, 2, 3, 4, 5, 6
# 7: the engine's first-xrun block
C_TRIPS, C_TRIP_ACK, C_TRIP_BLOCK, C_FIRST_CLIP, C_CLIP_RUN, C_SLOW_RUN = 8, 9, 10, 11, 12, 13
C_BADIN, C_OVER, C_ARMED, C_LOAD_REQ, C_LOAD_DONE, C_TRIP_CH, C_CLIP_BLOCKS, C_BADIN_CH = \
    14, 15, 16, 17, 18, 19, 20, 21
C_HOLD = 22   # main thread: outputs on, adaptation frozen (the stop's fade-out)
N_COUNTERS = 24

# trip codes (counters[C_TRIP])
# (TRIP_MAIN and TRIP_OUT are the main thread's own trips, decided once a second)
TRIP_NAN_OUT, TRIP_CLIP, TRIP_FAST, TRIP_MIC, TRIP_SLOW, TRIP_BAD_INPUT, TRIP_MAIN, TRIP_OUT = \
    1, 2, 3, 4, 5, 6, 7, 8

# det: the detector's state (callback)
D_E_SHORT, D_E_LONG, D_X_SHORT, D_X_LONG, D_Y_LONG, D_RATIO_S, D_RATIO_L = 0, 1, 2, 3, 4, 5, 6
N_DET = 8
# detp: its parameters (main thread)
(P_A_SHORT, P_A_LONG, P_OFF_RATIO, P_FAST, P_MIC, P_SLOW, P_SLOW_BLOCKS, P_CLIP_BLOCKS,
 P_TRIP_STEP, P_CEILING) = range(10)
N_DETP = 12


@njit(**KERNEL)
def gen_primary(cmd, sig, kind, table, freq_norm, level):
    """The next ``len(cmd)`` samples of the primary command (tone or looped table)."""
    nb = cmd.shape[0]
    if kind == 0:
        ph = sig[0]
        for n in range(nb):
            cmd[n] = level * math.sin(2.0 * math.pi * ph)
            ph += freq_norm
            if ph >= 1.0:
                ph -= 1.0
        sig[0] = ph
    else:
        pos = int(sig[1])
        size = table.shape[0]
        for n in range(nb):
            cmd[n] = table[pos]
            pos += 1
            if pos >= size:
                pos = 0
        sig[1] = pos


@njit(**KERNEL)
def io_in(indata, cmd, x, e, rec, counters, ref_in, mic_in, int_in,
          kind, table, sig, freq_norm, level):
    """Card input block -> reference ``x`` (1, B) and errors ``e`` (M, B); record them.

    The command of this block is generated into ``cmd`` (B,). The reference
    is the command itself (``ref_in < 0``) or input channel ``ref_in``.
    """
    nb = indata.shape[0]
    gen_primary(cmd, sig, kind, table, freq_norm, level)
    slot = counters[C_BLOCKS] % rec.shape[0]
    bad = 0
    if ref_in < 0:
        for n in range(nb):
            x[0, n] = cmd[n]
    else:
        for n in range(nb):
            v = indata[n, ref_in]
            if not math.isfinite(v):
                v = 0.0
                bad += 1
                counters[C_BADIN_CH] = -1
            x[0, n] = v
    for n in range(nb):
        rec[slot, 0, n] = x[0, n]
    nm = mic_in.shape[0]
    for m in range(nm):
        ch = mic_in[m]
        for n in range(nb):
            v = indata[n, ch]
            if not math.isfinite(v):   # never into the controller: zero, and counted
                v = 0.0
                bad += 1
                counters[C_BADIN_CH] = m
            e[m, n] = v
            rec[slot, 1 + m, n] = v
    for q in range(int_in.shape[0]):
        ch = int_in[q]
        for n in range(nb):
            v = indata[n, ch]
            rec[slot, 1 + nm + q, n] = v if math.isfinite(v) else 0.0
    counters[C_BADIN] += bad
    return bad


@njit(**KERNEL)
def io_out(outdata, y, cmd, blockstat, counters, gain, src_out, pri_out, limit, active,
           ysq, srcclip, trip_step):
    """Controller output ``y`` (J, B) and the command -> every sample of the card's output.

    The gain ramps towards its target by ``gain[2]`` per sample (fade in,
    fade out); while tripped (``C_TRIPS != C_TRIP_ACK``) the target is 0 and
    the ramp ``trip_step``. A non-finite output trips at once (``TRIP_NAN_OUT``):
    that block carries zero control output. The limiter clips at ``limit``
    (at most full scale) and counts the clipped samples, in all and per source
    (``srcclip``); ``ysq`` gets each source's sum of squared output samples.
    Any source sample over full scale after all that is counted in ``C_OVER``
    (it must stay 0). The primary command is bpc-rt's own signal, played as
    generated (its level is checked before the run). With ``active`` false the
    sources are silent.

    Returns the number of samples clipped in this block.
    """
    nb = outdata.shape[0]
    n_ch = outdata.shape[1]
    for n in range(nb):
        for c in range(n_ch):
            outdata[n, c] = 0.0
    J = src_out.shape[0]
    for j in range(J):
        ysq[j] = 0.0
    bad = False
    if active:
        for j in range(J):
            for n in range(nb):
                if not math.isfinite(y[j, n]):
                    bad = True
    if bad:
        counters[C_NAN] += 1
        _trip(counters, TRIP_NAN_OUT, -1)
    tripped = counters[C_TRIPS] != counters[C_TRIP_ACK]
    g = gain[0]
    target = 0.0 if tripped else gain[1]
    step = trip_step if tripped else gain[2]
    peak = 0.0
    clipped = 0
    over = 0
    for n in range(nb):
        if g < target:
            g = min(g + step, target)
        elif g > target:
            g = max(g - step, target)
        if active and not bad:
            for j in range(J):
                v = g * y[j, n]
                if v > limit:
                    v = limit
                    clipped += 1
                    srcclip[j] += 1
                elif v < -limit:
                    v = -limit
                    clipped += 1
                    srcclip[j] += 1
                if abs(v) > peak:
                    peak = abs(v)
                ysq[j] += v * v
                outdata[n, src_out[j]] = v
        if pri_out >= 0:
            outdata[n, pri_out] = cmd[n]
    for n in range(nb):
        for j in range(J):
            if abs(outdata[n, src_out[j]]) > 1.0:
                over += 1
    gain[0] = g
    counters[C_CLIPPED] += clipped
    counters[C_OVER] += over
    slot = counters[C_BLOCKS] % blockstat.shape[0]
    blockstat[slot, 0] = peak
    blockstat[slot, 1] = g
    counters[C_BLOCKS] += 1
    return clipped


@njit(**KERNEL)
def _trip(counters, code, channel):
    """Trip (once: a trip in force is not counted again)."""
    if counters[C_TRIPS] == counters[C_TRIP_ACK]:
        counters[C_TRIPS] += 1
        counters[C_TRIP] = code
        counters[C_TRIP_BLOCK] = counters[C_BLOCKS]
        counters[C_TRIP_CH] = channel


@njit(**KERNEL)
def detect_block(counters, nb, bad_in, clipped, x, det, detp, emic, offmic, ysrc, esq, ysq, e):
    """The divergence detector, every block: what a person would hear, in counters.

    Broadband powers, as exponential averages over a short and a long window
    (``detp[P_A_SHORT]``, ``detp[P_A_LONG]`` per block): the error power of each
    mic and their mean, the reference's, the outputs'. The error power is taken
    relative to the reference's long-window power (so a louder primary is not a
    divergence, nor a pause in a transient reference) and
    compared with its control-off value (``detp[P_OFF_RATIO]``, ``offmic``), once
    the main thread has armed the detector (``C_ARMED``). Trips:

    - ``TRIP_BAD_INPUT``: a non-finite input sample (it was zeroed);
    - ``TRIP_CLIP``: the limiter engaged ``detp[P_CLIP_BLOCKS]`` blocks running;
    - ``TRIP_FAST``: the short-window mean above control off by ``P_FAST`` (a factor);
    - ``TRIP_MIC``: one mic's short-window power above its control-off by ``P_MIC``;
    - ``TRIP_SLOW``: the long-window mean above control off by ``P_SLOW`` for
      ``P_SLOW_BLOCKS`` blocks running (a slow divergence: a wrong path sign).
    """
    M = esq.shape[0]
    J = ysq.shape[0]
    a_s = detp[P_A_SHORT]
    a_l = detp[P_A_LONG]
    xs = 0.0
    for n in range(nb):
        xs += x[0, n] * x[0, n]
    xs /= nb
    tot = 0.0
    for m in range(M):
        acc = 0.0
        for n in range(nb):
            acc += e[m, n] * e[m, n]
        esq[m] = acc / nb
        tot += esq[m]
        emic[m] += a_s * (esq[m] - emic[m])
    tot /= M
    det[D_E_SHORT] += a_s * (tot - det[D_E_SHORT])
    det[D_E_LONG] += a_l * (tot - det[D_E_LONG])
    det[D_X_SHORT] += a_s * (xs - det[D_X_SHORT])
    det[D_X_LONG] += a_l * (xs - det[D_X_LONG])
    ytot = 0.0
    for j in range(J):
        yp = ysq[j] / nb
        ysrc[j] += a_l * (yp - ysrc[j])
        ytot += yp
    det[D_Y_LONG] += a_l * (ytot - det[D_Y_LONG])
    tiny = 1e-30
    # both against the long-window reference power: a reference that pauses (a
    # transient, a boom) must not look like an error that grew
    xl = max(det[D_X_LONG], tiny)
    rs = det[D_E_SHORT] / xl
    rl = det[D_E_LONG] / xl
    det[D_RATIO_S] = rs
    det[D_RATIO_L] = rl
    if clipped > 0:
        if counters[C_CLIP_RUN] == 0 and counters[C_TRIPS] == counters[C_TRIP_ACK]:
            counters[C_FIRST_CLIP] = counters[C_BLOCKS]
        counters[C_CLIP_RUN] += 1
        counters[C_CLIP_BLOCKS] += 1
    else:
        counters[C_CLIP_RUN] = 0
    if bad_in > 0:
        _trip(counters, TRIP_BAD_INPUT, counters[C_BADIN_CH])
    if counters[C_ARMED] == 0 or counters[C_TRIPS] != counters[C_TRIP_ACK]:
        counters[C_SLOW_RUN] = 0     # not armed, or tripped already: nothing to decide
        return
    off = detp[P_OFF_RATIO]
    if counters[C_CLIP_RUN] >= detp[P_CLIP_BLOCKS]:
        _trip(counters, TRIP_CLIP, -1)
    if rs > off * detp[P_FAST]:
        _trip(counters, TRIP_FAST, -1)
    for m in range(M):
        if emic[m] / xl > offmic[m] * detp[P_MIC]:
            _trip(counters, TRIP_MIC, m)
            break
    if rl > off * detp[P_SLOW]:
        counters[C_SLOW_RUN] += 1
        if counters[C_SLOW_RUN] >= detp[P_SLOW_BLOCKS]:
            _trip(counters, TRIP_SLOW, -1)
    else:
        counters[C_SLOW_RUN] = 0


@njit(**KERNEL)
def shape_errors(counters, e, rec, tgt, egain):
    """Reproduction and weighted errors, after :func:`io_in` (same block).

    ``tgt`` (M + Q, N) is the target pressure at the error mics, then at the
    interior mics, looped with the reference table (block k reads columns
    ``k * B mod N`` on); the error is the measured pressure minus the target,
    in ``e`` and in the recording. An empty ``tgt`` (0 rows) leaves them as
    measured (noise cancellation: the target is zero). ``egain`` (M,) weighs
    each error row for the controller only (sqrt of the mic's weight in the
    cost); the recording keeps the unweighted error.
    """
    M, nb = e.shape
    slot = (counters[C_BLOCKS]) % rec.shape[0]
    rows = tgt.shape[0]
    if rows > 0:
        size = tgt.shape[1]
        pos = (counters[C_BLOCKS] * nb) % size
        Q = rec.shape[1] - 1 - M
        for m in range(min(M, rows)):
            p = pos
            for n in range(nb):
                v = e[m, n] - tgt[m, p]
                e[m, n] = v
                rec[slot, 1 + m, n] = v
                p += 1
                if p >= size:
                    p = 0
        for q in range(min(Q, rows - M)):
            p = pos
            for n in range(nb):
                rec[slot, 1 + M + q, n] -= tgt[M + q, p]
                p += 1
                if p >= size:
                    p = 0
    for m in range(M):
        gm = egain[m]
        if gm != 1.0:
            for n in range(nb):
                e[m, n] *= gm


@njit(**KERNEL)
def load_staged(counters, wstage, w):
    """Copy staged weights in, between two blocks, when the main thread asked."""
    if counters[C_LOAD_REQ] != counters[C_LOAD_DONE]:
        for i in range(w.shape[0]):
            for k in range(w.shape[1]):
                for l in range(w.shape[2]):
                    w[i, k, l] = wstage[i, k, l]
        counters[C_LOAD_DONE] = counters[C_LOAD_REQ]


@njit(**KERNEL)
def ring_read(rec, first, n, out):
    """The main thread's read of the ring: blocks ``first .. first + n - 1`` of ``rec``
    (slot = block % n_slots) into ``out`` (C, n * B) float64, in time order. One pass
    over the blocks, not numpy's three copies (a fancy index, a transpose, a float64
    cast): the ring's lines are cold after the callback's kernel work, and each copy
    met them."""
    n_slots, n_ch, nb = rec.shape
    for i in range(n):
        s = (first + i) % n_slots
        for c in range(n_ch):
            for b in range(nb):
                out[c, i * nb + b] = rec[s, c, b]


@njit(**KERNEL)
def io_play_record(indata, outdata, table, counters, src_out, rec_in, rec):
    """Identification: play the next block of ``table`` (J, N) on the sources, record.

    Past the end of the table the sources are silent. ``rec_in`` lists the
    input channels recorded into the ring ``rec`` (n_slots, len(rec_in), B).
    Every output sample is written.
    """
    nb = outdata.shape[0]
    for n in range(nb):
        for c in range(outdata.shape[1]):
            outdata[n, c] = 0.0
    pos = counters[C_BLOCKS] * nb
    size = table.shape[1]
    for j in range(src_out.shape[0]):
        ch = src_out[j]
        for n in range(nb):
            if pos + n < size:
                outdata[n, ch] = table[j, pos + n]
    slot = counters[C_BLOCKS] % rec.shape[0]
    for q in range(rec_in.shape[0]):
        ch = rec_in[q]
        for n in range(nb):
            rec[slot, q, n] = indata[n, ch]
    counters[C_BLOCKS] += 1


@njit(**KERNEL)
def block_in(indata, cmd, x, e, rec, counters, ref_in, mic_in, int_in, kind, table, sig,
             freq_norm, level, sargs, targs, w):
    """The first half of :func:`control_block`: staged weights into ``w``, the card's
    input into ``x`` and ``e``, the trip acknowledgement. Returns ``(bad_in, adapt)``."""
    wstage = sargs[8]
    load_staged(counters, wstage, w)
    bad_in = io_in(indata, cmd, x, e, rec, counters, ref_in, mic_in, int_in, kind, table,
                   sig, freq_norm, level)
    if bad_in > 0:
        _trip(counters, TRIP_BAD_INPUT, counters[C_BADIN_CH])
    shape_errors(counters, e, rec, targs[0], targs[1])
    tripped = counters[C_TRIPS] != counters[C_TRIP_ACK]
    if not tripped and counters[C_TRIP] != 0:
        counters[C_TRIP] = 0            # the main thread acknowledged
    adapt = counters[C_ADAPT] != 0 and not tripped and counters[C_HOLD] == 0
    return bad_in, adapt


@njit(**KERNEL)
def block_out(indata, outdata, y, cmd, blockstat, counters, gain, src_out, pri_out, limit, x,
              e, bad_in, sargs):
    """The second half of :func:`control_block`: the controller's output to the card,
    then the safety detector."""
    det, detp, emic, offmic, ysrc, srcclip, esq, ysq, _ = sargs
    clipped = io_out(outdata, y, cmd, blockstat, counters, gain, src_out, pri_out, limit,
                     counters[C_ADAPT], ysq, srcclip, detp[P_TRIP_STEP])
    detect_block(counters, indata.shape[0], bad_in, clipped, x, det, detp, emic, offmic,
                 ysrc, esq, ysq, e)


class BlockIO(NamedTuple):
    """What one fused block (:func:`control_block`) reads and writes besides the card's
    buffers and the controller's state: the engine's arrays, its channel plan and the
    reference's settings, all fixed for a stream but ``limit`` (rebound when it moves)."""
    cmd: np.ndarray            # (B,) the primary's command this block
    x: np.ndarray              # (1, B) the reference block
    e: np.ndarray              # (M, B) the error block
    e0: np.ndarray             # (M, B) zeros: the error while control is off or tripped
    y: np.ndarray              # (J, B) the controller's output
    rec: np.ndarray            # the ring of recorded blocks
    blockstat: np.ndarray      # the ring of per-block output peaks
    counters: np.ndarray       # the callback's counters (C_*)
    gain: np.ndarray           # the output gain ramp
    ref_in: int                # the reference's input channel, or -1 (internal)
    mic_in: np.ndarray         # the error mics' input channels
    int_in: np.ndarray         # the interior mics' input channels
    src_out: np.ndarray        # the sources' output channels
    pri_out: int               # the primary's output channel, or -1
    kind: int                  # the internal reference's kind (signals.KIND_*)
    table: np.ndarray          # its table of samples
    sig: np.ndarray            # its phase state
    freq_norm: float           # a tone's frequency over fs
    level: float               # its level
    limit: float               # the output ceiling, full scale


@njit(**KERNEL)
def control_block(indata, outdata, io, kargs, sargs, targs):
    """One whole block of the control loop in one call: inputs, controller, outputs,
    and the safety detector.

    ``io`` a :class:`BlockIO`; ``kargs`` is the serial FXLMS kernel's state tuple (its
    weights are ``kargs[4]``); ``sargs`` the detector's arrays (see the module
    docstring); ``targs`` = (target (M + Q, N), error gains (M,)) for
    :func:`shape_errors`. While control is off, or tripped, the controller runs on the
    zero error ``io.e0`` (its histories stay full; its weights only leak).
    """
    bad_in, adapt = block_in(indata, io.cmd, io.x, io.e, io.rec, io.counters, io.ref_in,
                             io.mic_in, io.int_in, io.kind, io.table, io.sig, io.freq_norm,
                             io.level, sargs, targs, kargs[4])
    if adapt:
        fxlms_block(io.x, io.e, io.y, *kargs)
    else:
        fxlms_block(io.x, io.e0, io.y, *kargs)
    block_out(indata, outdata, io.y, io.cmd, io.blockstat, io.counters, io.gain, io.src_out,
              io.pri_out, io.limit, io.x, io.e, bad_in, sargs)


@njit(**dict(KERNEL, nogil=False))
def control_block_fd(indata, outdata, io, kargs, sargs, targs):
    """:func:`control_block` with the fd-block kernel (``kargs`` its
    :class:`~bpc_rt.kernels.fdblock.FdState`).

    Compiled to keep the GIL: its block takes a millisecond or more, and a
    released GIL lets the main thread in, which the callback then waits for
    on its way out (up to the switch interval, or a whole numpy call).
    """
    bad_in, adapt = block_in(indata, io.cmd, io.x, io.e, io.rec, io.counters, io.ref_in,
                             io.mic_in, io.int_in, io.kind, io.table, io.sig, io.freq_norm,
                             io.level, sargs, targs, kargs.w3)
    if adapt:
        fd_block(io.x, io.e, io.y, kargs)
    else:
        fd_block(io.x, io.e0, io.y, kargs)
    block_out(indata, outdata, io.y, io.cmd, io.blockstat, io.counters, io.gain, io.src_out,
              io.pri_out, io.limit, io.x, io.e, bad_in, sargs)
