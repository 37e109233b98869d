"""The engine's per-block I/O kernels: card buffers in, controller arrays, card buffers out.

Plain ``@njit(cache=True, nogil=True)`` functions over arrays that the
caller owns; they allocate nothing. Indices come in as int64 arrays and
every copy is an explicit loop (no fancy indexing, which would copy).

Shared state arrays (written here, read by the main thread, or the reverse;
one writer per element):

``sig``      float64[2]: tone phase (cycles), table position
``gain``     float64[3]: current output gain, target gain, step per sample
``counters`` int64[C_*]: see the C_ constants
``rec``      float32[n_slots, K + M + Q, B]: ring of recorded blocks (x, e, interior)
``blockstat`` float64[n_slots, 2]: per recorded block, output peak and gain
"""

from __future__ import annotations

import math

from numba import njit

C_BLOCKS, C_NAN, C_CLIPPED, C_ADAPT, C_TRIP, C_XRUN, C_BADFRAMES = 0, 1, 2, 3, 4, 5, 6
N_COUNTERS = 8


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def io_in(indata, cmd, x, e, rec, counters, ref_in, mic_in, int_in,
          kind, table, sig, freq_norm, level):
    """Card input block -> reference ``x`` (1, B) and errors ``e`` (M, B); record them.

    The command of this block is generated into ``cmd`` (B,). The reference
    is the command itself (``ref_in < 0``) or input channel ``ref_in``.
    """
    nb = indata.shape[0]
    gen_primary(cmd, sig, kind, table, freq_norm, level)
    slot = counters[C_BLOCKS] % rec.shape[0]
    if ref_in < 0:
        for n in range(nb):
            x[0, n] = cmd[n]
    else:
        for n in range(nb):
            x[0, n] = indata[n, ref_in]
    for n in range(nb):
        rec[slot, 0, n] = x[0, n]
    nm = mic_in.shape[0]
    for m in range(nm):
        ch = mic_in[m]
        for n in range(nb):
            v = indata[n, ch]
            e[m, n] = v
            rec[slot, 1 + m, n] = v
    for q in range(int_in.shape[0]):
        ch = int_in[q]
        for n in range(nb):
            rec[slot, 1 + nm + q, n] = indata[n, ch]


@njit(cache=True, nogil=True)
def io_out(outdata, y, cmd, blockstat, counters, gain, src_out, pri_out, limit, active):
    """Controller output ``y`` (J, B) and the command -> every sample of the card's output.

    The gain ramps towards its target by ``gain[2]`` per sample (fade in,
    fade out on a trip). A non-finite output trips the NaN guard: that block
    and every later one carry zero control output. The limiter clips at
    ``limit`` and counts the clipped samples. With ``active`` false (control
    off) the sources are silent and ``y`` is not read.
    """
    nb = outdata.shape[0]
    n_ch = outdata.shape[1]
    for n in range(nb):
        for c in range(n_ch):
            outdata[n, c] = 0.0
    J = src_out.shape[0]
    bad = False
    if active:
        for j in range(J):
            for n in range(nb):
                if not math.isfinite(y[j, n]):
                    bad = True
    if bad:
        counters[C_NAN] += 1
        counters[C_TRIP] = 1
        gain[0] = 0.0
        gain[1] = 0.0
    g = gain[0]
    target = gain[1]
    step = gain[2]
    peak = 0.0
    clipped = 0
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
                elif v < -limit:
                    v = -limit
                    clipped += 1
                if abs(v) > peak:
                    peak = abs(v)
                outdata[n, src_out[j]] = v
        if pri_out >= 0:
            outdata[n, pri_out] = cmd[n]
    gain[0] = g
    counters[C_CLIPPED] += clipped
    slot = counters[C_BLOCKS] % blockstat.shape[0]
    blockstat[slot, 0] = peak
    blockstat[slot, 1] = g
    counters[C_BLOCKS] += 1


@njit(cache=True, nogil=True)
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


_fxlms_block = None  # the FXLMS kernel, set by _make_control_block


def _make_control_block():
    global _fxlms_block
    # imported here: the kernels package's set-up runs before this module is imported
    from .fxlms import SOURCE_STAMP, fxlms_block
    # a global, not a closure cell: numba hashes the cells into the cache key, and a
    # dispatcher pickles differently in every process (the cache never hit); the
    # stamp recompiles control_block when fxlms.py changes (issue 14)
    _fxlms_block = fxlms_block
    stamp = SOURCE_STAMP

    @njit(cache=True, nogil=True)
    def control_block(indata, outdata, cmd, x, e, e0, y, rec, blockstat, counters, gain,
                      ref_in, mic_in, int_in, src_out, pri_out, kind, table, sig, freq_norm,
                      level, limit, kargs):
        """One whole block of the control loop in one call: inputs, controller, outputs.

        ``kargs`` is the serial FXLMS kernel's state tuple (FxlmsController._args).
        While control is off the controller runs on the zero error ``e0``.
        """
        io_in(indata, cmd, x, e, rec, counters, ref_in, mic_in, int_in, kind, table, sig,
              freq_norm, level)
        active = counters[C_ADAPT]
        if stamp < 0:  # never: keeps the stamp in the cache key
            return
        if active:
            _fxlms_block(x, e, y, *kargs)
        else:
            _fxlms_block(x, e0, y, *kargs)
        io_out(outdata, y, cmd, blockstat, counters, gain, src_out, pri_out, limit, active)

    return control_block


control_block = _make_control_block()
