"""The engine: one callback that every backend drives, and its preallocated state.

The callback (:meth:`Engine.callback`) is the real-time path. Its contract:

- it touches only arrays allocated here, before the stream starts;
- it makes one jitted call (``control_block``: the card's input into the
  controller's arrays, the FXLMS kernel, the output into the card's buffer,
  with explicit loops and no fancy indexing, which would copy) and writes
  every output sample of every block; a parallel controller instead runs
  between two I/O kernels through its own thread hand-off;
- it takes no lock, logs nothing, touches no file, and talks to the main
  thread only through preallocated counters and ring buffers (one writer
  per element: the callback writes ``counters``, ``rec``, ``blockstat`` and
  the timing rings; the main thread writes the adapt flag and the gain target);
- it does not raise: a bad block (wrong size) is silenced and counted.

Honest limits: a Python callback holds the GIL while it runs, and Python
itself creates small objects (floats for the clock); the numerical work is
in jitted, nogil kernels that allocate nothing.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
import time

import numpy as np

from .kernels.engine_io import (C_ADAPT, C_ARMED, C_BADFRAMES, C_BLOCKS, C_HOLD, C_LOAD_DONE,
                                 C_LOAD_REQ, C_TRIP, C_TRIP_ACK, C_TRIPS, C_XRUN, N_COUNTERS,
                                 N_DET, N_DETP, P_A_LONG, P_A_SHORT, P_CEILING, P_CLIP_BLOCKS,
                                 P_FAST, P_MIC, P_OFF_RATIO, P_SLOW, P_SLOW_BLOCKS,
                                 P_TRIP_STEP, BlockIO, control_block, control_block_fd,
                                 detect_block, io_in, io_out, load_staged, ring_read,
                                 shape_errors)
from .signals import PrimarySignal
from .plan import Plan

__all__ = ["C_BADFRAMES", "C_FIRST_XRUN", "C_XRUN", "Engine", "RingReader", "XRUN_CAUSES",
           "audio_thread_first", "xrun_cause", "xrun_causes_text"]

C_FIRST_XRUN = 7  # block of the first status flag
XRUN_LOG = 64     # the xruns whose blocks the engine keeps (Engine.xrun_log)
XRUN_CAUSES = ("work", "not running", "late wake")   # Engine.xrun_log's causes, in order


def xrun_causes_text(causes: dict) -> str:
    """``work 0, not running 3, late wake 1``: a report's ``xrun_causes`` in words."""
    return ", ".join(f"{c} {n}" for c, n in causes.items())


def xrun_cause(wall_s: float, cpu_s: float, budget_s: float) -> int:
    """Index in ``XRUN_CAUSES`` of an xrun whose two callbacks around it took at most
    ``wall_s`` of wall time and ``cpu_s`` of their thread's CPU time, against the
    callback's budget (see :meth:`Engine.xrun_log`)."""
    return 0 if cpu_s >= budget_s else 1 if wall_s >= budget_s else 2


def _main_thread_fifo(priority: int = 1):
    """Put the calling thread in SCHED_FIFO at ``priority``; return how to undo it, or None."""
    if not hasattr(os, "sched_setscheduler"):
        return None
    try:
        old_policy = os.sched_getscheduler(0)
        old_param = os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, PermissionError):
        return None
    return lambda: os.sched_setscheduler(0, old_policy, old_param)


@contextlib.contextmanager
def audio_thread_first(switch_s: float = 0.0005, realtime: bool = False):
    """While a stream runs: let the audio thread have the GIL as soon as it asks.

    A Python callback needs the GIL. The main thread holds it for up to the interpreter's
    switch interval (5 ms by default, a third of a 2048 Hz, 32-frame period), so that
    interval is cut; the cyclic garbage collector is paused (collected once before, and what
    exists then frozen, so that the supervisor's periodic ``gc.collect()`` scans only what
    the run made since); and with ``realtime`` the main thread goes to SCHED_FIFO priority 1
    (below any audio thread, above every normal process), so that it is never descheduled
    while it holds the GIL that the real-time callback waits for (priority inversion: seen
    here as JACK xruns with "client = PortAudio was not finished"). Without the right to
    real-time scheduling that last step is skipped.
    """
    old = sys.getswitchinterval()
    gc.collect()
    gc.freeze()      # what exists now is never scanned again: later collections are short
    gc.disable()
    sys.setswitchinterval(switch_s)
    undo = _main_thread_fifo() if realtime else None
    try:
        yield undo is not None
    finally:
        if undo is not None:
            with contextlib.suppress(OSError):
                undo()
        sys.setswitchinterval(old)
        gc.unfreeze()
        gc.enable()


class RingReader:
    """The main thread's side of a callback's ring of recorded blocks.

    ``rec`` (n_slots, C, B) is written by the callback, block k into slot
    k % n_slots, and ``blocks_done()`` counts the blocks written. Each
    :meth:`read` returns the blocks since the last one, oldest first; blocks
    overwritten before they were read are counted in ``lost``.
    """

    def __init__(self, rec: np.ndarray, blocks_done):
        self.rec = rec
        self.blocks_done = blocks_done
        self.next = 0
        self.lost = 0
        # compiled (or loaded) now, before the stream: the first read would otherwise load
        # it while the callback fills the ring
        ring_read(rec, 0, 0, np.empty((rec.shape[1], 0)))

    def read(self):
        """(index of the first block returned, (C, n * B) float64 array)."""
        done = self.blocks_done()
        n_slots = self.rec.shape[0]
        if done - self.next > n_slots:
            self.lost += done - self.next - n_slots
            self.next = done - n_slots
        first = self.next
        self.next = done
        C, B = self.rec.shape[1:]
        out = np.empty((C, (done - first) * B))
        ring_read(self.rec, first, done - first, out)
        return first, out


class Engine:
    """Preallocated state of a run and the callback over it.

    Parameters
    ----------
    plan : Plan
    controller : FxlmsController
        Its ``process(x, e, out=y)`` is called once per block (with a zero
        error while control is off, so that it adapts only when on).
    primary : PrimarySignal
    output_limit : float
    ring_seconds : float
        How much recorded signal the ring holds for the main thread.
    timing_seconds : float
        The callback-timing ring covers about this much of the latest stream
        (a power of two of blocks); the all-time maximum is kept beside it, so
        memory does not grow with the length of the run.
    ref_column : int, optional
        Take the reference from this input column (one past the card's channels:
        the primary a multirate card plays at its own rate, decimated like the
        mics); the engine then plays no primary.
    """

    def __init__(self, plan: Plan, controller, primary: PrimarySignal, *,
                 output_limit: float = 1.0, ring_seconds: float = 4.0,
                 timing_seconds: float = 64.0, target=None, error_gain=None,
                 play_primary: bool = True, ref_column: int | None = None):
        B = plan.block
        self._cargs = None      # control_block's arguments (``_bind``), once they all exist
        self.plan = plan
        self.ctl = controller
        self.primary = primary
        dt = np.float64 if getattr(controller, "dtype", np.float64) == np.float64 else np.float32
        self.x = np.zeros((1, B), dt)
        self.e = np.zeros((plan.n_mics, B), dt)
        self._e0 = np.zeros((plan.n_mics, B), dt)
        self.y = np.zeros((plan.n_sources, B), dt)
        self.cmd = np.zeros(B)
        self.sig = np.zeros(2)
        self.gain = np.zeros(3)
        self.counters = np.zeros(N_COUNTERS, np.int64)
        self.n_slots = max(8, int(np.ceil(ring_seconds * plan.fs / B)))
        self.n_rec = 1 + plan.n_mics + plan.n_interior
        self.rec = np.zeros((self.n_slots, self.n_rec, B), np.float32)
        self.blockstat = np.zeros((self.n_slots, 2))
        n_t = 1 << max(4, int(np.ceil(np.log2(max(16.0, timing_seconds * plan.fs / B)))))
        self.timing = np.zeros(n_t)          # seconds per callback, block k in slot k % n_t
        self.cpu_timing = np.zeros(n_t)      # the audio thread's CPU seconds in it, likewise
        self._tmask = n_t - 1
        self.tmax = np.zeros(2)              # all-time longest callback, s: wall, CPU
        # the blocks whose callback was told of an xrun (the first XRUN_LOG of them)
        self.xrun_at = np.full(XRUN_LOG, -1, np.int64)
        self.xrun_causes = np.zeros(len(XRUN_CAUSES), np.int64)   # every xrun's, counted
        # the callback's budget: half the card's period, s (a multirate card calls it one
        # or more times a card block, each call within that budget)
        self._budget = 0.5 * ((plan.card_block / plan.card_fs) if plan.ratio > 1
                              else B / plan.fs)
        # ref_column: the reference is that input column (a multirate card's decimated
        # primary, played at the card's rate), one past the card's own channels
        self.ref_in = np.int64(ref_column if ref_column is not None else
                               plan.ref_in if plan.reference == "input" else -1)
        self.n_in = plan.n_in + (1 if ref_column is not None else 0)
        self.limit = output_limit
        M, J = plan.n_mics, plan.n_sources
        self.det = np.zeros(N_DET)
        self.detp = np.zeros(N_DETP)
        self.emic = np.zeros(M)
        self.offmic = np.ones(M)
        self.ysrc = np.zeros(J)
        self.srcclip = np.zeros(J, np.int64)
        self._esq = np.zeros(M)
        self._ysq = np.zeros(J)
        ws = getattr(controller, "weight_state", None)
        self.wstage = np.zeros_like(ws) if ws is not None else np.zeros((1, 1, 1), dt)
        self._wtarget = ws if ws is not None else np.zeros((1, 1, 1), dt)
        self.set_safety()
        # reproduction: the target pressure (M + Q, N), looped with the reference table
        self.tgt = (np.zeros((0, 1)) if target is None
                    else np.ascontiguousarray(target, dtype=np.float64))
        self.egain = (np.ones(M) if error_gain is None
                      else np.ascontiguousarray(error_gain, dtype=np.float64))
        self._pri_out = np.int64(plan.pri_out if play_primary else -1)
        self._kind = np.int64(primary.kind)
        self._table = np.ascontiguousarray(primary.table, dtype=np.float64)
        self._fn = float(primary.freq_norm)
        self._lvl = float(primary.level)
        self._clock = time.perf_counter
        self._cpu_clock = time.thread_time
        self.first_status = None
        # a serial FxlmsController runs inside the engine's one jitted call; others
        # (parallel, or a stand-in) through their process() between two kernel calls
        kargs = getattr(controller, "serial_kernel_args", None)
        fused = (kargs is not None and getattr(controller, "max_block", 0) >= B
                 and dt == controller.dtype and controller.n_refs == 1)
        self._kargs = kargs if fused else None
        # the fd-block controller's kernel has its own fused call
        self._cblock = (control_block_fd if getattr(controller, "variant", None) == "fd-block"
                        else control_block)
        self._sargs = (self.det, self.detp, self.emic, self.offmic, self.ysrc, self.srcclip,
                       self._esq, self._ysq, self.wstage)
        self._targs = (self.tgt, self.egain)
        self._bind()

    def _bind(self) -> None:
        """``_cargs``: the arguments of the fused block kernel after ``indata, outdata``,
        (its scalars are fixed but the output limit, whose setter binds again)."""
        p = self.plan
        io = BlockIO(cmd=self.cmd, x=self.x, e=self.e, e0=self._e0, y=self.y, rec=self.rec,
                     blockstat=self.blockstat, counters=self.counters, gain=self.gain,
                     ref_in=self.ref_in, mic_in=p.mic_in, int_in=p.int_in, src_out=p.src_out,
                     pri_out=self._pri_out, kind=self._kind, table=self._table, sig=self.sig,
                     freq_norm=self._fn, level=self._lvl, limit=self._limit)
        self._cargs = (io, self._kargs, self._sargs, self._targs)

    # --- safety settings (main thread) -----------------------------------------
    @property
    def limit(self) -> float:
        return self._limit

    @limit.setter
    def limit(self, v) -> None:
        """The output ceiling: finite, in (0, 1] (full scale); anything else is refused."""
        v = float(v)
        if not (0.0 < v <= 1.0):
            raise ValueError(f"output limit must be in (0, 1] (full scale), got {v}")
        self._limit = v
        if self._cargs is not None:
            self._bind()

    def set_safety(self, *, short_s=0.05, long_s=1.0, fast_db=20.0, mic_db=30.0,
                   slow_db=0.0, slow_s=3.0, clip_s=0.05, trip_fade_s=0.01) -> None:
        """The detector's windows and limits (see ``kernels.engine_io.detect_block``)."""
        B, fs = self.plan.block, self.plan.fs
        d = self.detp
        d[P_A_SHORT] = min(1.0, B / (short_s * fs))
        d[P_A_LONG] = min(1.0, B / (long_s * fs))
        d[P_FAST] = 10.0 ** (fast_db / 10.0)
        d[P_MIC] = 10.0 ** (mic_db / 10.0)
        d[P_SLOW] = 10.0 ** (slow_db / 10.0)
        d[P_SLOW_BLOCKS] = max(1.0, np.ceil(slow_s * fs / B))
        d[P_CLIP_BLOCKS] = max(1.0, np.ceil(clip_s * fs / B))
        d[P_TRIP_STEP] = 1.0 / max(1.0, trip_fade_s * fs)
        d[P_CEILING] = 1.0

    def arm(self, off_ratio: float, offmic: np.ndarray) -> None:
        """Arm the detector with the control-off error power (relative to the reference's)."""
        self.detp[P_OFF_RATIO] = max(float(off_ratio), 1e-30)
        self.offmic[:] = np.maximum(offmic, 1e-30)
        self.counters[C_ARMED] = 1

    def tripped(self) -> int:
        """The callback's trip code in force (0: none)."""
        return int(self.counters[C_TRIP]) if self.counters[C_TRIPS] != \
            self.counters[C_TRIP_ACK] else 0

    def ack_trip(self) -> None:
        """The main thread has handled the trip: the callback may adapt again."""
        self.counters[C_TRIP_ACK] = self.counters[C_TRIPS]

    def stage_weights(self, weights) -> bool:
        """Have the callback load ``weights`` (J, K, L) between two blocks; False if this
        controller cannot."""
        pack = getattr(self.ctl, "pack_weights", None)
        if pack is None:
            return False
        pack(weights, out=self.wstage)
        self.counters[C_LOAD_REQ] += 1
        return True

    def weights_loaded(self) -> bool:
        return self.counters[C_LOAD_REQ] == self.counters[C_LOAD_DONE]

    def warm_up(self) -> None:
        """Compile every kernel of the callback on this run's own arrays, then reset."""
        indata = np.zeros((self.plan.block, self.n_in), np.float32)
        outdata = np.zeros((self.plan.block, self.plan.n_out), np.float32)
        self.counters[C_ADAPT] = 1
        self.callback(indata, outdata, self.plan.block, None, 0)
        self.ctl.reset()
        self.counters[:] = 0
        self.det[:] = 0.0
        self.emic[:] = 0.0
        self.ysrc[:] = 0.0
        self.srcclip[:] = 0
        self.sig[:] = 0.0
        self.gain[:] = 0.0
        self.rec[:] = 0.0
        self.y[:] = 0.0
        self.timing[:] = 0.0
        self.cpu_timing[:] = 0.0
        self.tmax[:] = 0.0
        self.xrun_at[:] = -1
        self.xrun_causes[:] = 0

    def callback(self, indata, outdata, frames, time_info, status) -> None:
        """One block: the real-time path (see the module docstring for its contract)."""
        t0 = self._clock()
        u0 = self._cpu_clock()
        c = self.counters
        if status:
            if c[C_XRUN] == 0:
                c[C_FIRST_XRUN] = c[C_BLOCKS]
                self.first_status = status
            if c[C_XRUN] < XRUN_LOG:
                self.xrun_at[c[C_XRUN]] = c[C_BLOCKS]
            c[C_XRUN] += 1
        if frames != self.plan.block:
            outdata.fill(0.0)
            c[C_BADFRAMES] += 1
            return
        p = self.plan
        # off, the controller still runs on a zero error: its reference and
        # filtered-reference histories are full when adaptation starts
        if self._kargs is not None:
            self._cblock(indata, outdata, *self._cargs)
        else:
            load_staged(c, self.wstage, self._wtarget)
            bad = io_in(indata, self.cmd, self.x, self.e, self.rec, c, self.ref_in, p.mic_in,
                        p.int_in, self._kind, self._table, self.sig, self._fn, self._lvl)
            shape_errors(c, self.e, self.rec, self.tgt, self.egain)
            tripped = bad > 0 or c[C_TRIPS] != c[C_TRIP_ACK]
            if not tripped and c[C_TRIP]:
                c[C_TRIP] = 0
            active = c[C_ADAPT]
            learn = active and not tripped and not c[C_HOLD]
            self.ctl.process(self.x, self.e if learn else self._e0, out=self.y)
            clipped = io_out(outdata, self.y, self.cmd, self.blockstat, c, self.gain, p.src_out,
                             self._pri_out, self._limit, active, self._ysq, self.srcclip,
                             self.detp[P_TRIP_STEP])
            detect_block(c, frames, bad, clipped, self.x, self.det, self.detp, self.emic,
                         self.offmic, self.ysrc, self._esq, self._ysq, self.e)
        du = self._cpu_clock() - u0
        dt = self._clock() - t0
        slot = (c[C_BLOCKS] - 1) & self._tmask
        self.timing[slot] = dt
        self.cpu_timing[slot] = du
        if dt > self.tmax[0]:
            self.tmax[0] = dt
        if du > self.tmax[1]:
            self.tmax[1] = du
        if status:                  # its cause, from this callback and the one before
            if c[C_BLOCKS] > 1:
                prev = (slot - 1) & self._tmask
                dt = max(dt, self.timing[prev])
                du = max(du, self.cpu_timing[prev])
            self.xrun_causes[xrun_cause(dt, du, self._budget)] += 1

    # --- main-thread controls -------------------------------------------------
    def blocks_done(self) -> int:
        return int(self.counters[C_BLOCKS])

    def timing_ms(self) -> dict:
        """Callback time over the timing ring (median, mean, p99, p99.9) and all time (max), ms;
        under ``"cpu"`` the same of the audio thread's CPU time in the callback. Wall time
        minus CPU time is the time the thread did not run inside its callback: preempted,
        or its (virtual) CPU stolen by the host. The CPU time is the controller's own
        work; the wall time is what the deadline sees."""
        n = min(self.blocks_done(), self.timing.shape[0])
        keep = self.timing[:n] > 0
        v, u = self.timing[:n][keep], self.cpu_timing[:n][keep]
        if v.size == 0:
            none = {"median": None, "mean": None, "p99": None, "p999": None, "max": None}
            return {**none, "window_blocks": 0, "cpu": dict(none)}

        def figures(x, top):
            ms = 1e3 * x
            return {"median": float(np.median(ms)), "mean": float(np.mean(ms)),
                    "p99": float(np.percentile(ms, 99)),
                    "p999": float(np.percentile(ms, 99.9)), "max": 1e3 * float(top)}

        out = figures(v, self.tmax[0])
        out["window_blocks"] = int(v.size)
        out["cpu"] = figures(u, self.tmax[1])
        return out

    def xrun_log(self) -> list[dict]:
        """The first ``XRUN_LOG`` xruns: for each, the block whose callback was told of it
        (PortAudio reports a missed cycle at the next callback), the wall and CPU times of
        that block's callback and of the one before it, ms (None once the timing ring has
        moved on), and its ``cause``, read from those four times against half the block
        period (the callback's budget):

        - ``"work"``: a callback's CPU time reached the budget: the controller's own work;
        - ``"not running"``: a callback's wall time reached it but its CPU time did not:
          its thread was descheduled inside it (preempted, or its CPU stolen by the host);
        - ``"late wake"``: both callbacks were short: the thread was woken late, it waited
          for the GIL before the callback's first line (a Python callback's clocks start
          there), or the server missed its cycle;
        - None: the times are gone from the ring.

        The callback counts every xrun's cause the same way, in ``xrun_causes``
        (``XRUN_CAUSES`` order), beyond the first ``XRUN_LOG`` too."""
        n_t = self.timing.shape[0]
        done = self.blocks_done()

        def ms(ring, b):
            return (1e3 * float(ring[b & self._tmask])
                    if 0 <= b < done and done - b <= n_t else None)

        out = []
        for k in self.xrun_at:
            if k < 0:
                break
            k = int(k)
            x = {"block": k, "t_s": k * self.plan.block / self.plan.fs,
                 "callback_ms_before": ms(self.timing, k - 1),
                 "callback_ms": ms(self.timing, k),
                 "cpu_ms_before": ms(self.cpu_timing, k - 1),
                 "cpu_ms": ms(self.cpu_timing, k)}
            wall = [t for t in (x["callback_ms_before"], x["callback_ms"]) if t is not None]
            cpu = [t for t in (x["cpu_ms_before"], x["cpu_ms"]) if t is not None]
            x["cause"] = (None if not wall else
                          XRUN_CAUSES[xrun_cause(1e-3 * max(wall), 1e-3 * max(cpu),
                                                 self._budget)])
            out.append(x)
        return out

    def mute(self) -> None:
        """Control outputs to zero from the next block on (no fade): the emergency stop."""
        self.gain[2] = 1.0
        self.gain[1] = 0.0
        self.gain[0] = 0.0

    def start_control(self, fade_s: float) -> None:
        """Start adapting and fade the control outputs in over ``fade_s``."""
        n = max(1.0, fade_s * self.plan.fs)
        self.gain[2] = 1.0 / n
        self.gain[1] = 1.0
        self.counters[C_ADAPT] = 1

    def hold(self, on: bool = True) -> None:
        """Freeze adaptation, outputs on (so that a fade-out does not teach the weights)."""
        self.counters[C_HOLD] = 1 if on else 0

    def fade_out(self, seconds: float = 0.05) -> None:
        self.gain[2] = 1.0 / max(1.0, seconds * self.plan.fs)
        self.gain[1] = 0.0

    def stop_control(self) -> None:
        self.counters[C_ADAPT] = 0
