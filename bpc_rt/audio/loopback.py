"""The loopback backend: a simulated sound card around the free-field plant.

It drives the engine's callback with the same block contract as a real
duplex card: float32 ``(frames, channels)`` buffers, every ``block`` frames.
What the engine writes at callback k first reaches the inputs at callback
k + ``latency_blocks`` (so an identified path includes the I/O latency, as on
real hardware); the inputs are the plant's response plus white sensor noise.
The plant computes in float32 by default (``loopback.plant_dtype``), the
card's own sample format: its rounding stays below 1e-6 of the signal
(``tests/test_loopback.py``), and it streams half the transfer-function bytes
of float64, which bounds the plant's speed (``tools/bench_plant.py``);
float64 is there for studies that want the plant exact to 1e-15.
Unpaced it runs as fast as the CPU allows (CI), in the caller's thread, inside
:meth:`advance` (with ``plant_thread``, a worker thread plays the plant: on
each request it runs the levels' part of the block's inputs while the card's
thread runs the direct part, then the rest of the block's plant work, about
three quarters of it at blocks of 32, beside the callback: ``_PlantWorker``);
where the callback is the engine's one jitted call, a run of blocks is one
jitted loop of the card's blocks and the callback (``run_blocks``), the same
bits as block by block in Python. Paced, it is a card of its own: a thread
calls the callback at the block rate in real time, as PortAudio's audio thread
would, and :meth:`advance` only waits.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
from numba import njit

from ..kernels._atomics import cas_seqcst, load_seqcst, pause, store_seqcst
from ..kernels._clock import monotonic_ns, thread_cpu_ns
from ..kernels.engine_io import C_BLOCKS
from ..kernels._stamp import files_stamp
from . import mimo_fir
from .mimo_fir import MimoFir
from .plant import PlantModel

__all__ = ["LoopbackBackend"]

_NOISE_BLOCKS = 997  # a prime number of pre-drawn noise blocks, cycled


# --- the plant worker: a thread that plays the card's acoustics beside the CPU -------------
# ``ctrl`` (int64, N_CTRL): [R_REQ] the block requested, [R_N0], [R_NB] its first sample and
# length, [R_DONE] the block whose levels' part is done, [R_ASLEEP] 1 while the worker blocks
# in Python, [R_STOP] 1: end, [R_CLAIM] the last block whose levels' part a thread took,
# [R_AHEAD] the last block whose run-ahead part is done, [R_TAKEN] the blocks the card's
# thread took over, [R_HEAD], [R_LOW] the last block whose head, whose smallest level's
# in-block part (a split card) the card's thread has run (its own, plain stores).
# Sequentially consistent loads and stores (the request and the worker's asleep flag are a
# Dekker pair); a block's part goes to the thread that wins the claim.
R_REQ, R_DONE, R_ASLEEP, R_STOP = 0, 8, 9, 10
R_N0, R_NB, R_HEAD, R_LOW = 4, 5, 6, 7
R_CLAIM, R_AHEAD, R_TAKEN = 12, 13, 14
N_CTRL = 16       # the flags' array (R_REQ and R_DONE on cache lines of their own)


def _make_card_kernels():
    """The card's jitted functions: ``card_block`` and the plant worker's hand-over.

    Each closes over one stamp, a hash of every file whose jitted code they
    inline (the plant's kernels and FFTs, the atomics): numba's disk cache
    keys a function on its own file only, and hashes closure cells into the
    key, so an edit of those files recompiles them. The plant's kernels and
    ``card_block`` are reached as globals (a dispatcher in a closure cell
    misses numba's cache)."""
    global _fir_run, _card_block, _store_out, _to_indata
    global _fir_ingest, _fir_head, _fir_combine, _fir_levels, _fir_low
    _fir_run = mimo_fir._run
    _fir_ingest, _fir_head = mimo_fir.ingest, mimo_fir.head
    _fir_combine, _fir_levels = mimo_fir.combine, mimo_fir.levels_now
    _fir_low = mimo_fir.low_now
    here = Path(mimo_fir.__file__)
    stamp = files_stamp(here, here.with_name("lane_fft.py"),
                        here.parent.parent / "kernels" / "_atomics.py",
                        here.parent.parent / "kernels" / "_clock.py")

    @njit(cache=True, nogil=True, _nrt=False)
    def store_out(fifo, slot_out, outdata):
        """The engine's last output block (``outdata``, (B, n_out) float32) into the
        latency FIFO at ``slot_out`` (if >= 0)."""
        n_blk, n_o = outdata.shape
        if slot_out >= 0 and stamp >= 0:
            for j in range(n_blk):
                for o in range(n_o):
                    fifo[slot_out, o, j] = outdata[j, o]

    @njit(cache=True, nogil=True, _nrt=False)
    def to_indata(field, indata, noise, k_noise):
        """``indata`` (B, n_in) float32 = the ``field`` (n_in, B) plus the sensor noise block
        ``k_noise`` (if ``noise`` has blocks), rounded as numpy's ``copyto`` and ``+=``
        would."""
        n_i, n_blk = field.shape
        for j in range(n_blk):
            for i in range(n_i):
                indata[j, i] = np.float32(field[i, j])
        if noise.shape[0] > 0 and stamp >= 0:
            for j in range(n_blk):
                for i in range(n_i):
                    indata[j, i] += noise[k_noise, j, i]

    _store_out, _to_indata = store_out, to_indata

    @njit(cache=True, nogil=True, _nrt=False)
    def card_block(fifo, slot_out, outdata, slot_in, field, indata, noise, k_noise, fir_args):
        """The card's block around the engine's callback, in one call: the last output
        into the FIFO, the whole plant on the FIFO's ``slot_in`` into ``field`` (n_in, B),
        then ``indata``."""
        _store_out(fifo, slot_out, outdata)
        _fir_run(fifo[slot_in], field, *fir_args)
        _to_indata(field, indata, noise, k_noise)

    _card_block = card_block

    @njit(cache=True, nogil=True, _nrt=False)
    def ctrl_get(ctrl, i):
        return load_seqcst(ctrl, i) if stamp >= 0 else 0

    @njit(cache=True, nogil=True, _nrt=False)
    def ctrl_set(ctrl, i, v):
        if stamp >= 0:
            store_seqcst(ctrl, i, v)

    @njit(cache=True, nogil=True, _nrt=False)
    def post(ctrl, k, fifo, slot_out, outdata, slot_in, fir_args):
        """The card's side of block ``k``, first half: the last output into the FIFO, the
        FIFO's ``slot_in`` into the plant's input ring, then the request (the worker runs
        the levels' boundaries inside the block); returns 1 if the worker is asleep (the
        caller then wakes it)."""
        _store_out(fifo, slot_out, outdata)
        ctrl[R_N0] = _fir_ingest(fifo[slot_in], fir_args[0], fir_args[1])
        ctrl[R_NB] = outdata.shape[0]
        if stamp >= 0:
            store_seqcst(ctrl, R_REQ, k)
        return load_seqcst(ctrl, R_ASLEEP)

    @njit(cache=True, nogil=True, _nrt=False)
    def finish(ctrl, k, spins, field, indata, noise, k_noise, fir_args, split_args, split):
        """The card's side of block ``k``, second half: the plant's direct part (its head,
        beside the worker's levels) and, if ``split`` (1), the smallest level's boundaries
        inside the block (``mimo_fir.low_now``, once the last block's run-ahead is done:
        it writes that level's delay line), a spin (nogil) until the worker's part is
        done (False after ``spins`` pauses: call again; the parts done are not redone),
        then ``field`` = the two, and ``indata``. A worker that has not taken the block
        by the end of the card's own part (it takes a request within a microsecond when
        it runs: here it is descheduled, or asleep) and has finished the last block's
        run-ahead loses the block: the card's thread runs its levels' part, and after
        ``indata`` its run-ahead part too, as the serial card does (the same functions,
        so the same bits)."""
        n0 = ctrl[R_N0]
        nb = field.shape[1]
        if ctrl[R_HEAD] != k:
            _fir_head(n0, nb, fir_args[1], fir_args[3], fir_args[4], fir_args[5])
            ctrl[R_HEAD] = k
        n = 0 if stamp >= 0 else spins
        if split and ctrl[R_LOW] != k:
            while load_seqcst(ctrl, R_AHEAD) < k - 1:   # (the worker may be past it)
                pause()
                n += 1
                if n > spins:
                    return False
            _fir_low(n0, nb, split_args, *fir_args)
            ctrl[R_LOW] = k
        taken = False
        while load_seqcst(ctrl, R_DONE) != k:
            if (load_seqcst(ctrl, R_CLAIM) == k - 1 and load_seqcst(ctrl, R_AHEAD) == k - 1
                    and cas_seqcst(ctrl, R_CLAIM, k - 1, k)):
                _fir_levels(ctrl[R_NB], split, *fir_args)   # the worker's part, here
                taken = True
                break
            pause()
            n += 1
            if n > spins:
                return False
        _fir_combine(n0, field, fir_args[2], fir_args[3], split_args[0], split != 0)
        _to_indata(field, indata, noise, k_noise)
        if taken:
            _fir_ahead(*fir_args)
            store_seqcst(ctrl, R_DONE, k)
            store_seqcst(ctrl, R_AHEAD, k)
            ctrl[R_TAKEN] += 1
        return True

    @njit(cache=True, nogil=True, _nrt=False)
    def serve(ctrl, idle_ns, fir_args, lv_lo):
        """The worker's loop (nogil): for each requested block it wins the claim of (see
        ``finish``), the plant's levels inside it from level ``lv_lo`` (1 on a split
        card: the smallest is the card's thread's; ``mimo_fir.levels_now``), then
        ``done``, then the run-ahead part while the engine's callback runs. Returns -1
        on stop, 0 after ``idle_ns`` of spinning with no new request (the clock read every
        256 pauses; the caller then blocks until woken). A request counts when it is seen,
        whichever thread plays it: a card's thread whose own part is shorter than the
        worker's reaction takes blocks over, and the worker went to sleep 20 ms into such
        a stream (a 9 x 7 plant of 128 taps at blocks of 16, callbacks 3 ms apart), its
        idle time counted from the last block it had played."""
        n = 0 if stamp >= 0 else 1
        idle_since = -1                 # when the worker last found nothing to do
        seen = -2                       # the last request it saw
        while True:
            if load_seqcst(ctrl, R_STOP) != 0:
                return -1
            req = load_seqcst(ctrl, R_REQ)
            if req != seen:             # a block since the last look: the card streams,
                seen = req              # whichever thread plays it
                idle_since = -1
            if req != load_seqcst(ctrl, R_DONE):
                n = 0
                if load_seqcst(ctrl, R_CLAIM) == req:       # the card's thread took it
                    pause()
                elif cas_seqcst(ctrl, R_CLAIM, req - 1, req):
                    _fir_levels(ctrl[R_NB], lv_lo, *fir_args)
                    store_seqcst(ctrl, R_DONE, req)
                    _fir_ahead(*fir_args)
                    store_seqcst(ctrl, R_AHEAD, req)
                idle_since = -1
                continue
            if idle_since < 0:
                idle_since = monotonic_ns()
            pause()
            n += 1
            if n >= 256:
                n = 0
                if monotonic_ns() - idle_since > idle_ns:
                    return 0

    return card_block, ctrl_get, ctrl_set, post, finish, serve


_fir_run = _card_block = _store_out = _to_indata = None
_fir_ingest = _fir_head = _fir_combine = _fir_levels = _fir_low = None
_fir_ahead = mimo_fir.run_ahead
card_block, _ctrl_get, _ctrl_set, _post, _finish, _serve = _make_card_kernels()


def _make_block_loop():
    """``run_blocks``: the unpaced card's blocks and the engine's callback in one jitted
    loop (per block: the card's half before the callback, ``engine_io.control_block``
    timed as the engine's callback times itself, then the output pending for the FIFO).
    In Python each block cost three dispatches (about 12 us of argument unboxing for
    their 60-odd arrays) and the Python around them; here a run of blocks costs one.
    It closes over the stamp of every file whose jitted code it links (see
    ``_make_card_kernels``)."""
    global _control_block
    from ..kernels import engine_io
    _control_block = engine_io.control_block
    here = Path(mimo_fir.__file__)
    kern = here.parent.parent / "kernels"
    stamp = files_stamp(here, here.with_name("lane_fft.py"),
                        *(kern / f for f in ("_atomics.py", "_clock.py", "engine_io.py",
                                             "fxlms.py", "_simd.py")))

    @njit(cache=True, nogil=True)
    def run_blocks(n, k0, kw0, posted, lat, ctrl, spins, fifo, pending, outdata, field,
                   indata, noise, fir_args, split_args, split, eng_args, times):
        """Blocks ``k0 .. k0 + n - 1`` of the card, each with the engine's callback.

        With a plant worker (``ctrl`` its hand-over flags, ``kw0`` its number of block
        ``k0``; an empty ``ctrl``: the serial card), a block is posted to it and
        finished as ``_PlantWorker.block`` does. Returns (blocks done, posted): posted
        is True when block ``k0 + done`` is posted but its worker is asleep or late (the
        caller wakes it and calls again with ``posted``, which skips that post)."""
        timing, cpu_timing, tmax = times
        tmask = timing.shape[0] - 1
        counters = eng_args[7]
        threaded = ctrl.shape[0] > 0
        for i in range(n):
            k = k0 + i
            slot = k % lat
            kn = k % _NOISE_BLOCKS
            if threaded:
                if not (posted and i == 0):
                    if _post(ctrl, kw0 + i, fifo, pending, outdata, slot, fir_args):
                        return i, True
                if not _finish(ctrl, kw0 + i, spins, field, indata, noise, kn, fir_args,
                               split_args, split):
                    return i, True
            else:
                _card_block(fifo, pending, outdata, slot, field, indata, noise, kn, fir_args)
            t0 = monotonic_ns()
            u0 = thread_cpu_ns()
            _control_block(indata, outdata, *eng_args)
            du = (thread_cpu_ns() - u0) * 1e-9
            dt = (monotonic_ns() - t0) * 1e-9
            ts = (counters[C_BLOCKS] - 1) & tmask
            timing[ts] = dt
            cpu_timing[ts] = du
            if dt > tmax[0] and stamp >= 0:
                tmax[0] = dt
            if du > tmax[1]:
                tmax[1] = du
            pending = slot
        return n, False

    return run_blocks


_control_block = None
run_blocks = _make_block_loop()
_NO_CTRL = np.zeros(0, np.int64)


def _new_ctrl() -> np.ndarray:
    """A plant worker's hand-over flags before its first block: nothing requested, done,
    claimed or run."""
    ctrl = np.zeros(N_CTRL, np.int64)
    ctrl[[R_REQ, R_DONE, R_CLAIM, R_AHEAD, R_HEAD, R_LOW]] = -1
    return ctrl


def _warm_worker(dtype) -> None:
    """Load (or compile) the plant worker's jitted functions, on scratch arrays of the
    card's types: each is a dispatcher of its own, loaded from numba's cache at its first
    call, and that first call was in the stream: the worker's ``serve`` took 14 ms (and the
    GIL) after its thread started, while the card's thread took the blocks over (11-18
    takeovers in bench_loop's first round, 0-5 in later ones; 2-3 with this warm-up)."""
    fir = MimoFir(np.ones((1, 1, 2)), 1, dtype=dtype)
    args = fir.args
    ctrl = _new_ctrl()
    ctrl[R_DONE] = 0                                # block 0's part is done
    fifo = np.zeros((1, 1, 1), fir.dtype)
    field = np.zeros((1, 1), fir.dtype)
    outdata = np.zeros((1, 1), np.float32)
    indata = np.zeros((1, 1), np.float32)
    noise = np.zeros((0, 1, 1), np.float32)
    _post(ctrl, 0, fifo, -1, outdata, 0, args)
    _finish(ctrl, 0, 0, field, indata, noise, 0, args, fir.split_args, 1)
    _ctrl_set(ctrl, R_STOP, 1)
    _ctrl_get(ctrl, R_STOP)
    _serve(ctrl, np.int64(0), args, 1)              # returns at once: stopped


class _PlantWorker:
    """A thread that runs the card's plant while the engine's callback runs, as a real
    card's acoustics run beside the CPU. A block is split between the card's thread and
    the worker: the card's thread stores the last output and feeds the plant's input
    ring, then requests the block; the worker runs the levels' boundaries inside the
    block (``mimo_fir.levels_now``) while the card's thread runs the direct head
    (``mimo_fir.head``) and, on a split card (``split``, where
    ``MimoFir.split_pays``), the smallest level's boundaries inside the block
    (``mimo_fir.low_now``, into a ring of its own); the card's thread adds the parts
    when the worker reports its part done, and the worker goes on with the run-ahead
    part (``mimo_fir.run_ahead``: the levels' work at the block's last boundary, and the
    late level's events inside it) beside the callback. The levels' data stay in the
    worker's core's cache, away from the controller's. A worker that has not taken a
    block by the time the card's thread has run its part (descheduled: a virtual
    machine's stolen time, or asleep) loses it to the card's thread, which runs the
    block's whole plant as the serial card does, instead of waiting (``finish``); the
    results are bit-for-bit the serial card's either way.

    Hand-overs are atomic flags, spun on for a bounded time, after which the worker
    blocks on an event (set by the next request): ``IDLE_S`` with no request
    (``IDLE_S_PACED`` on a paced card, whose blocks come a period apart), ``SPINS``
    pauses for the card's thread waiting on the worker's part before it returns to
    Python (to wake the worker, or see it dead). The unpaced bound is long on purpose.
    At 1.5 ms (the 50,000 pauses it was, at 30 ns a pause tonight) the worker on the
    2-vCPU development machine fell into a cycle: asleep, each request woke it on the
    card's thread's own CPU, where its spinning took turns with the block; the block
    outlasted the spin, the worker slept again, and the next block found it asleep.
    The full loop of an unseen set-up (fs 1800, blocks of 36; 412 blocks) then had
    380-395 takeovers and 356-386 wakes, and ran at 0.066-0.104 s/s against 0.031-0.046
    for the serial card in the same processes (the host stealing 0.2-1.4 %). A bound
    longer than any block leaves no sleep to wake from while the card streams: 20 ms,
    in seconds, not pauses, whose length moves (19-20 ns on this machine one day, 30-31
    the next, ``fxlms.pause_loop``) and differs between processors (Intel's optimization
    manual: about 140 cycles from Skylake on, about 10 before)."""

    SPINS = 50_000      # pauses: 1.0-1.5 ms on the development machine (fxlms.pause_loop)
    IDLE_S = 0.020      # the worker's spin with no request, unpaced
    IDLE_S_PACED = 0.001

    def __init__(self, fifo, outdata, field, indata, noise, fir_args, split_args,
                 split: bool, paced: bool = False):
        self.ctrl = _new_ctrl()
        self._card = (fifo, outdata, field, indata, noise, fir_args)
        self.split_args = split_args
        self.split = int(bool(split))
        self.idle_ns = int(1e9 * (self.IDLE_S_PACED if paced else self.IDLE_S))
        self.sleeps = 0             # times it blocked in Python, idle (then woken)
        self._wake = threading.Event()
        self._k = -1
        self._thread = threading.Thread(target=self._loop, name="bpc-loopback-plant",
                                        daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        ctrl, fir_args = self.ctrl, self._card[-1]
        while True:
            if _serve(ctrl, self.idle_ns, fir_args, self.split) < 0:
                return
            self._wake.clear()
            _ctrl_set(ctrl, R_ASLEEP, 1)
            if (_ctrl_get(ctrl, R_REQ) == _ctrl_get(ctrl, R_DONE)
                    and _ctrl_get(ctrl, R_STOP) == 0):
                self.sleeps += 1
                self._wake.wait()
            _ctrl_set(ctrl, R_ASLEEP, 0)

    def block(self, slot_out, slot_in, k_noise) -> None:
        """Make the next block's inputs, the worker running its share (it then goes on
        with the run-ahead part of the plant)."""
        self._k += 1
        fifo, outdata, field, indata, noise, fir_args = self._card
        if _post(self.ctrl, self._k, fifo, slot_out, outdata, slot_in, fir_args):
            self.nudge()
        while not _finish(self.ctrl, self._k, self.SPINS, field, indata, noise, k_noise,
                          fir_args, self.split_args, self.split):
            self.nudge()

    def nudge(self) -> None:
        """Wake the worker (asleep, or late for a block); raise if its thread died."""
        if not self._thread.is_alive():
            raise RuntimeError("the loopback card's plant worker died")
        self._wake.set()

    def close(self) -> None:
        _ctrl_set(self.ctrl, R_STOP, 1)
        self._wake.set()
        self._thread.join(timeout=5.0)


class LoopbackBackend:
    """A simulated duplex card playing ``plant`` between its outputs and inputs."""

    name = "loopback"
    BLOCK_LOOP = True   # unpaced runs of blocks in one jitted call (``run_blocks``)

    def __init__(self, plant: PlantModel, *, fs: float, block: int, latency_blocks: int = 1,
                 paced: bool = False, seed: int = 1, faults=None, dtype=np.float32,
                 plant_thread: bool = False, plant_split: bool | None = None):
        if latency_blocks < 1:
            raise ValueError("latency_blocks must be >= 1: an output cannot reach the "
                             "input of the same callback")
        self.plant = plant
        self.fs = float(fs)
        self.block = int(block)
        self.n_in, self.n_out = plant.n_in, plant.n_out
        self.latency_blocks = int(latency_blocks)
        self.paced = bool(paced)
        # plant.h is [card input, card output, t]: the plant maps outputs to inputs
        self._fir = MimoFir(plant.h, max_block=self.block, dtype=dtype)
        self.dtype = self._fir.dtype
        self._indata = np.zeros((self.block, self.n_in), np.float32)
        self._outdata = np.zeros((self.block, self.n_out), np.float32)
        self._fifo = np.zeros((self.latency_blocks, self.n_out, self.block), self.dtype)
        self._field = np.zeros((self.n_in, self.block), self.dtype)
        rng = np.random.default_rng(seed)
        noisy = np.asarray(plant.noise_rms) > 0
        self._noise = None
        if noisy.any():
            self._noise = (rng.standard_normal((_NOISE_BLOCKS, self.block, self.n_in))
                           * np.asarray(plant.noise_rms)[None, None, :]).astype(np.float32)
        # the jitted card's noise: the blocks, or none (no blocks)
        self._card_noise = (self._noise if self._noise is not None
                            else np.zeros((0, self.block, self.n_in), np.float32))
        self._pending = -1          # the FIFO slot the last callback's output goes to
        self._k = 0
        self._callback = None
        self._t0 = None
        self._thread = None
        self._running = False
        self.faults = faults if faults is not None and faults.any else None
        self._status = 0
        # the run-ahead part of the plant beside the callback (not with faults, whose
        # hooks act on the plant's input between blocks: there the card stays serial)
        self.plant_thread = bool(plant_thread) and self.faults is None
        # and the smallest level's in-block part in the card's thread, where it pays
        # (``MimoFir.split_pays``; ``plant_split`` True or False: as told, for tests)
        split = self._fir.split_pays(self.block) if plant_split is None else plant_split
        self.plant_split = self.plant_thread and bool(split)
        self._worker = None
        self._error = None
        # unpaced, with no faults: runs of blocks in one jitted call with the engine's
        # callback (``run_blocks``), where the callback is the engine's one call
        self.block_loop = self.BLOCK_LOOP and self.faults is None and not self.paced
        self._jit = None
        self.loop_blocks = 0        # blocks run in the jitted loop
        self.loop_wakes = 0         # its returns to Python to wake the plant worker
        self.plant_takeovers = 0    # blocks whose worker's part the card's thread ran

    @property
    def realtime(self) -> bool:
        """Stream time is wall time (paced)."""
        return self.paced

    def _jit_block(self, callback):
        """The engine's ``jit_block`` behind ``callback`` (its bound ``callback``), or None."""
        if not self.block_loop:
            return None
        owner = getattr(callback, "__self__", None)
        get = getattr(owner, "jit_block", None)
        if get is None or getattr(callback, "__func__", None) is not type(owner).callback:
            return None
        return get if get() is not None else None

    def prepare(self, callback) -> None:
        """Compile (or load from numba's cache) every kernel the card will run for
        ``callback``'s engine before the stream starts, so that no block pays for it: the
        jitted block loop (a run of no blocks, which touches nothing), or else one block
        of silence through the plant (which is then reset); and the plant worker's
        functions (:func:`_warm_worker`)."""
        if self.plant_thread:
            _warm_worker(self.dtype)
        get = self._jit_block(callback)
        if get is not None:
            eng_args, times = get()
            run_blocks(0, 0, 0, False, self.latency_blocks, _NO_CTRL, 0, self._fifo, -1,
                       self._outdata, self._field, self._indata, self._card_noise,
                       self._fir.args, self._fir.split_args, 0, eng_args, times)
            return
        if self.faults is None:
            card_block(self._fifo, -1, self._outdata, 0, self._field, self._indata,
                       self._card_noise, 0, self._fir.args)
        else:
            self._fir.process(self._fifo[0], self._field)
        self._fir.reset()
        self._field[:] = 0.0
        self._indata[:] = 0.0

    def start(self, callback) -> None:
        self._callback = callback
        self._t0 = time.perf_counter()
        if self.plant_thread and self._worker is None:
            self._worker = _PlantWorker(self._fifo, self._outdata, self._field, self._indata,
                                        self._card_noise, self._fir.args,
                                        self._fir.split_args, self.plant_split,
                                        self.paced)
        self._jit = self._jit_block(callback)
        if self.paced:
            self._running = True
            self._thread = threading.Thread(target=self._card, name="bpc-loopback-card",
                                            daemon=True)
            self._thread.start()

    def _card(self) -> None:
        """The paced card's audio thread: one block per period, on the wall clock."""
        period = self.block / self.fs
        while self._running:
            due = self._t0 + self._k * period
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            if not self._running:
                break
            try:
                self._one_block()
            except BaseException as exc:    # the card stops, and advance() raises it
                self._error = exc
                self._running = False
                return

    def _one_block(self) -> None:
        slot = self._k % self.latency_blocks
        fl = self.faults
        if fl is None:          # one jitted call around the callback (issue 14)
            w = self._worker
            if w is None:
                card_block(self._fifo, self._pending, self._outdata, slot, self._field,
                           self._indata, self._card_noise, self._k % _NOISE_BLOCKS,
                           self._fir.args)
            else:                           # the inputs made with the worker, which then
                w.block(self._pending, slot, self._k % _NOISE_BLOCKS)   # goes on alone
            self._callback(self._indata, self._outdata, self.block, None, 0)
            self._pending = slot
            self._k += 1
            return
        self._flush()
        if fl is not None:
            stall = fl.stall_s(self._k)
            if stall > 0:
                time.sleep(stall)
                if self.paced:     # the card resumes at its own rate, after an xrun
                    self._t0 += stall
                self._status = 1
            fl.before_plant(self._k, self._fifo[slot])
        self._fir.process(self._fifo[slot], self._field)
        np.copyto(self._indata, self._field.T, casting="same_kind")
        if self._noise is not None:
            self._indata += self._noise[self._k % _NOISE_BLOCKS]
        if fl is not None:
            fl.after_plant(self._k, self._indata)
        status, self._status = self._status, 0
        self._callback(self._indata, self._outdata, self.block, None, status)
        self._fifo[slot] = self._outdata.T
        self._k += 1

    def _run_blocks(self, n: int) -> None:
        """``n`` blocks in the jitted loop (``run_blocks``), the same bits as ``n`` calls of
        :meth:`_one_block`; back in Python only to wake the plant worker."""
        eng_args, times = self._jit()
        w = self._worker
        # the card's share of a split block follows the worker's (one flag for both)
        ctrl, spins, split = (_NO_CTRL, 0, 0) if w is None else (w.ctrl, w.SPINS, w.split)
        posted = False
        while n > 0:
            kw = 0 if w is None else w._k + 1
            done, posted = run_blocks(n, self._k, kw, posted, self.latency_blocks, ctrl,
                                      spins, self._fifo, self._pending, self._outdata,
                                      self._field, self._indata, self._card_noise,
                                      self._fir.args, self._fir.split_args, split,
                                      eng_args, times)
            if done:
                self._k += done
                self._pending = (self._k - 1) % self.latency_blocks
                if w is not None:
                    w._k += done
            n -= done
            self.loop_blocks += done
            if posted:                  # the worker is asleep, or late: wake it
                self.loop_wakes += 1
                w.nudge()

    def _flush(self) -> None:
        """Store the last callback's output if the jitted path left it pending."""
        if self._pending >= 0:
            self._fifo[self._pending] = self._outdata.T
            self._pending = -1

    def advance(self, n_blocks: int, blocks_done=None, timeout_s: float | None = None) -> None:
        """Run ``n_blocks`` blocks (unpaced), or wait for them (paced; at most ``timeout_s``)."""
        if self._callback is None:
            raise RuntimeError("start() first")
        if not self.paced:
            if self._jit is not None:
                self._run_blocks(int(n_blocks))
                return
            for _ in range(int(n_blocks)):
                self._one_block()
            return
        target = self._k + int(n_blocks)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        period = self.block / self.fs
        while self._k < target and self._running:
            if deadline is not None and time.monotonic() >= deadline:
                return
            time.sleep(min(period, 0.005))
        if self._error is not None:         # the card's thread died (a callback raised)
            err, self._error = self._error, None
            raise RuntimeError(f"the paced loopback card stopped: {err!r}") from err

    def stop(self) -> None:
        self._running = False
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._thread = None
        self._callback = None
        self._jit = None
        if self._worker is not None:
            self._worker.close()
            self.plant_takeovers += int(self._worker.ctrl[R_TAKEN])
            self._worker = None

    def describe(self) -> dict:
        return {"backend": "loopback", "latency_blocks": self.latency_blocks,
                "paced": self.paced, "plant_speed_of_sound_m_s": self.plant.speed_of_sound,
                "plant_taps": int(self.plant.h.shape[-1]), "plant_dtype": self.dtype.name,
                "plant_thread": self.plant_thread, "plant_split": self.plant_split,
                "block_loop": self.loop_blocks > 0,
                "plant_takeovers": self.plant_takeovers,
                "sensor_noise_rms": float(np.max(self.plant.noise_rms, initial=0.0))}
