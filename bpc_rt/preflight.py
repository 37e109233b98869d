"""Checks before a run allocates or streams anything: will it fit, and can it write?

``estimate(cfg, command)`` adds up, from the config alone, the largest
arrays a command holds at once (the plant's impulse responses, the
controller's working set, identification's Gram matrix, the recorder's
rings, the frequency study's chunk ...), each named by the fields that
drive it. ``check_resources`` refuses, in one line, a run whose estimate
does not fit the memory this process may still use: the smaller of
``MemAvailable`` and what an address-space limit (``ulimit -v``) leaves.

``check_output_file`` / ``check_output_dir`` refuse an output place that is
a directory (or a file), unwritable or short of space, before the run, so
that no result is lost after it.
"""

from __future__ import annotations

import math
import os
import resource
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .errors import BpcError, ConfigError

__all__ = ["Estimate", "ResourceError", "OutputError", "available_bytes", "check_duration",
           "check_output_dir", "check_output_file", "check_resources", "check_finite_args",
           "estimate"]

#: memory the interpreter, numba's compiled kernels and the BLAS threads take on top
#: of the arrays (measured: VmSize of ``bpc-rt control`` after warm-up minus its arrays)
RUNTIME_RESERVE = 768 << 20
#: a many-core workstation (multiply-adds per second): time estimates are lower bounds
OPTIMISTIC_MAC_RATE = 1e11
#: a run whose lower-bound time exceeds this is refused (a typo, not an experiment)
MAX_SECONDS = 24 * 3600.0


class ResourceError(BpcError):
    """The run would not fit the machine's memory (or a day of computation)."""


class OutputError(BpcError):
    """An output place cannot take the results (a directory, unwritable, full)."""


@dataclass(frozen=True)
class Item:
    """One large array (or the peak of one step) of a run."""
    what: str
    nbytes: float
    fields: tuple
    transient: bool = False   # freed before the next step: peaks do not add up


@dataclass(frozen=True)
class Estimate:
    """The memory peak of a run (bytes) and its largest items; a lower bound on its time."""
    command: str
    items: tuple
    seconds: float
    time_fields: tuple

    @property
    def nbytes(self) -> float:
        """What stays allocated, plus the largest one-step peak."""
        kept = sum(i.nbytes for i in self.items if not i.transient)
        return kept + max([i.nbytes for i in self.items if i.transient], default=0.0)

    def largest(self) -> Item:
        return max(self.items, key=lambda i: i.nbytes)


def _gib(n: float) -> str:
    if n >= 1 << 40:
        return f"{n / (1 << 40):.1f} TiB"
    if n >= 1 << 30:
        return f"{n / (1 << 30):.1f} GiB"
    return f"{n / (1 << 20):.0f} MiB"


def _counts(cfg):
    """M, J, Q, physical channels in and out (as make_plan resolves them)."""
    g, a = cfg.geometry, cfg.audio
    M = 30 if g.mic_layout == "paper" else g.n_mics
    J = M
    Q = len(g.interior_mics)
    ins, outs = a.inputs, a.outputs
    ref = ins.reference if ins.reference is not None else (0 if not ins.error_mics else -1)
    mic = ins.error_mics or (M,)
    inner = ins.interior_mics or ((M + Q,) if not ins.error_mics and Q else ())
    src = outs.sources or (J - 1,)
    pri = outs.primary if outs.primary is not None else (J if not outs.sources else -1)
    n_in = a.channels_in or max(ref, *mic, *inner) + 1
    n_out = a.channels_out or max(*src, pri) + 1
    return M, J, Q, n_in, n_out


#: Peak bytes per (point, source, tap) of ``impulse_responses``' closed form: five
#: float64 (P, S, n_taps) temporaries and a boolean mask (41.0-41.1 measured with
#: tracemalloc for 33 x 31 x 256, 32 x 31 x 1024 and 60 x 61 x 512).
IR_BYTES_PER_TAP = 42


def _ir_bytes(points, sources, n_taps) -> float:
    """Peak of ``impulse_responses`` for ``n_taps`` taps (independent of its FFT size)."""
    return float(points * sources * n_taps * IR_BYTES_PER_TAP)


def _pow2(n) -> int:
    return 1 << max(0, math.ceil(math.log2(max(n, 1))))


def _groups(cfg, M):
    if cfg.geometry.groups is None:
        return [(list(range(M)), list(range(M)))]
    return [(list(gr.mics), list(gr.sources)) for gr in cfg.geometry.groups]


def _plant_items(cfg, M, J, Q, n_in, n_out) -> list:
    ac, B, r = cfg.acoustics, cfg.audio.block, cfg.ratio
    items = [Item("the plant's impulse responses", _ir_bytes(M + Q, J + 1, ac.ir_taps * r),
                  ("geometry.n_mics", "acoustics.ir_taps"), True),
             Item("the plant's channel matrix", 8.0 * n_in * n_out * ac.ir_taps * r,
                  ("audio.inputs", "audio.outputs", "acoustics.ir_taps"))]
    nfft = ac.ir_taps * r + B
    pairs = (M + Q) * (J + 1) + 1
    items.append(Item("the loopback card's FIR", 8.0 * 4 * pairs * (nfft // 2 + 1)
                      + 8.0 * 3 * (n_in + n_out) * nfft + 4.0 * 997 * B * n_in,
                      ("geometry.n_mics", "acoustics.ir_taps", "audio.block")))
    return items


def estimate(cfg, command: str, *, duration=None, fmin=None, fmax=None, fstep=None) -> Estimate:
    """The memory and a lower bound on the time of ``command`` for ``cfg``.

    Parameters
    ----------
    cfg : Config
        Validated.
    command : {"control", "identify", "simulate freq"}
    duration, fmin, fmax, fstep : float, optional
        The command line's overrides.
    """
    M, J, Q, n_in, n_out = _counts(cfg)
    fs, B = cfg.fs, cfg.block
    c, ac = cfg.control, cfg.acoustics
    I, L = c.path_taps, c.filter_taps
    items: list[Item] = []
    seconds, time_fields = 0.0, ()
    n_rec = 1 + M + Q
    if command == "simulate freq":
        fc = cfg.simulate.freq
        fmin = fc.fmin if fmin is None else fmin
        fmax = fc.fmax if fmax is None else fmax
        fstep = fc.fstep if fstep is None else fstep
        if not (fstep > 0 and math.isfinite(fmax - fmin)):
            fstep, fmax = 1.0, fmin   # run_freq_study names the argument
        n_f = max(1.0, math.floor((fmax - fmin) / fstep + 0.1) + 1)
        P = cfg.geometry.observation_points
        chunk = min(256, n_f)   # simulate_freq._CHUNK frequencies at a time
        items.append(Item("one chunk of transfer matrices", 3 * 16.0 * chunk * (P + M + Q)
                          * (J + 1), ("geometry.observation_points", "geometry.n_mics"), True))
        items.append(Item("the results over frequency", 8.0 * n_f * (4 + Q),
                          ("simulate.freq.fmin", "fmax", "fstep")))
        items.append(Item("the observation mesh search", 8.0 * 3 * 2 * P * 4,
                          ("geometry.observation_points",), True))
        seconds = n_f * (P + M + Q) * (J + 1) * 40 / OPTIMISTIC_MAC_RATE
        time_fields = ("simulate.freq.fstep", "geometry.observation_points", "geometry.n_mics")
        return Estimate(command, tuple(items), seconds, time_fields)
    loopback = cfg.audio.backend == "loopback"
    if loopback:
        items += _plant_items(cfg, M, J, Q, n_in, n_out)
    if command == "control":
        duration = c.duration_s if duration is None else duration
        if c.paths == "from-plant":
            items.append(Item("the from-plant model's impulse responses",
                              _ir_bytes(M, J, max(ac.ir_taps, I)),
                              ("geometry.n_mics", "control.path_taps"), True))
        from .controller.sizing import working_set_bytes
        ws = working_set_bytes(M, J, I, L, groups=_groups(cfg, M), dtype=c.dtype,
                               max_block=B)
        items.append(Item("the controller's working set", float(ws) + 8.0 * M * J * I,
                          ("geometry.n_mics", "control.path_taps", "control.filter_taps",
                           "audio.block")))
        n_timing = _pow2(max(16.0, 64.0 * fs / B))   # the engine's 64 s timing ring
        items.append(Item("the recorder's ring and the callback timings",
                          4.0 * n_rec * max(8 * B, 4 * fs) + 8.0 * n_timing,
                          ("fs", "audio.block", "geometry.n_mics")))
        items.append(Item("the measurement windows", 8.0 * n_rec * fs
                          * (c.off_s + c.measure_s + 1.0) + 8.0 * n_rec * B,
                          ("control.off_s", "control.measure_s", "geometry.n_mics")))
        per_sample = sum(len(m) * len(s) * (I + 2 * L) for m, s in _groups(cfg, M))
        if c.variant == "fd-block":
            from .controller.sizing import fd_macs_per_block
            per_sample = fd_macs_per_block(_groups(cfg, M), J, I, L, B,
                                           normalized=c.normalized) / B
        realtime = fs * per_sample / OPTIMISTIC_MAC_RATE
        if realtime > 1.0:
            raise ResourceError(
                f"control cannot run in real time: {fs * per_sample:.3g} multiply-adds per "
                f"second of sound ({realtime:.1f} x what a fast machine does), driven by fs, "
                f"geometry.n_mics (and groups), control.path_taps = {I}, "
                f"control.filter_taps = {L}")
        # a real card (or a paced loopback) runs in real time: only a simulation computes
        simulated = loopback and not cfg.loopback.paced
        seconds = duration * realtime if simulated else 0.0
        time_fields = ("control.duration_s (--duration)", "geometry.n_mics",
                       "control.path_taps", "control.filter_taps")
    elif command == "identify":
        idf = cfg.identify
        n_total = (idf.silence_s + idf.duration_s) * fs + idf.repetitions * J * I + I + 4 * B
        items.append(Item("the excitation and the recordings", 8.0 * (J + 2 * M) * n_total,
                          ("identify.duration_s", "fs", "geometry.n_mics")))
        Jp = J if idf.excitation == "noise" else 1   # sources excited at once
        # kernels.lsq: FFT chunks of about 8 I; the dense normal equations up to J'I = 3072,
        # conjugate gradients on the cross-spectra above
        nfft = _pow2(max(8 * I, 256))
        F = nfft // 2 + 1
        dense = Jp * I <= 3072
        stats = 16.0 * F * Jp * (Jp + M) + 8.0 * Jp * Jp * nfft
        work = (4 * 8.0 * (Jp * I) ** 2 if dense else 0.0) + 8.0 * 8 * (2 * Jp + M) * nfft
        items.append(Item("identification's correlations and normal equations",
                          (idf.repetitions + 1) * stats + work,
                          ("geometry.n_mics", "control.path_taps", "identify.repetitions"),
                          True))
        items.append(Item("the per-repetition models", 8.0 * (idf.repetitions + 3) * M * J * I,
                          ("identify.repetitions", "geometry.n_mics", "control.path_taps")))
        if loopback:
            items.append(Item("the plant's true paths", _ir_bytes(M, J, max(ac.ir_taps, I)),
                              ("geometry.n_mics", "control.path_taps"), True))
        n_seg = idf.repetitions * (1 if Jp > 1 else J)
        n_solve = n_seg + (1 if Jp > 1 else J)
        per_solve = (Jp * I) ** 3 / 3 if dense else 500 * F * Jp * (Jp + M)
        seconds = n_solve * per_solve / OPTIMISTIC_MAC_RATE
        time_fields = ("geometry.n_mics", "control.path_taps", "identify.duration_s")
    else:
        raise ValueError(f"unknown command {command!r}")
    return Estimate(command, tuple(items), seconds, time_fields)


def _proc_kb(path: str, key: str):
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key + ":"):
                    return 1024 * int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def available_bytes() -> tuple[float, str]:
    """The memory this process may still allocate, and where the bound comes from."""
    best, why = math.inf, "no limit found"
    avail = _proc_kb("/proc/meminfo", "MemAvailable")
    if avail is not None:
        best, why = float(avail), "MemAvailable"
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        used = _proc_kb("/proc/self/status", "VmSize") or 0
        left = float(soft - used)
        if left < best:
            best, why = left, f"the address-space limit (ulimit -v) {_gib(soft)}"
    return best, why


def check_resources(cfg, command: str, **overrides) -> Estimate:
    """Refuse (ResourceError, one line) a run that does not fit; return its estimate."""
    est = estimate(cfg, command, **overrides)
    avail, why = available_bytes()
    room = avail - RUNTIME_RESERVE
    if est.nbytes > room:
        big = est.largest()
        raise ResourceError(
            f"{command} would need about {_gib(est.nbytes)} of memory, {_gib(max(room, 0))} "
            f"is free ({why}, less {_gib(RUNTIME_RESERVE)} for the runtime); the largest part "
            f"is {big.what}, {_gib(big.nbytes)}, driven by {', '.join(big.fields)}")
    if est.seconds > MAX_SECONDS:
        raise ResourceError(
            f"{command} would compute for more than {est.seconds / 3600:.0f} h even on a fast "
            f"machine; driven by {', '.join(est.time_fields)}")
    return est


def check_finite_args(**named) -> None:
    """Every given numeric command-line value must be finite (``--fmin inf`` is a typo)."""
    bad = [f"--{k.replace('_', '-')}: must be a finite number, got {v}"
           for k, v in named.items() if v is not None and not math.isfinite(v)]
    if bad:
        raise ConfigError(bad)


def check_duration(duration, cfg) -> None:
    """``--duration``: finite, >= 0 (0: until stopped), and longer than control off + fade."""
    if duration is None:
        return
    c = cfg.control
    if not math.isfinite(duration) or duration < 0:
        raise ConfigError([f"--duration: must be a finite number of seconds >= 0 (0: until "
                           f"stopped), got {duration}"])
    if duration and not duration > c.off_s + c.fade_s:
        raise ConfigError([f"--duration: {duration:g} s leaves no time to adapt after "
                           f"control.off_s + control.fade_s = {c.off_s + c.fade_s:g} s"])


def _writable_dir(d: Path, what: str) -> None:
    """``d`` (or its first existing ancestor) must be a writable directory."""
    probe = d
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{what}: {probe} is not a directory")
    try:  # a real write (os.access says yes to root, and knows nothing of read-only mounts)
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as exc:
        raise OutputError(f"{what}: cannot write in {probe} ({exc.strerror})") from None


def _free_space(d: Path, need: float, what: str) -> None:
    probe = d
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return
    if free < need:
        raise OutputError(f"{what}: {probe} has {_gib(free)} free, the outputs need about "
                          f"{_gib(need)}")


def check_output_file(path, what: str, *, need_bytes: float = 1 << 20) -> Path:
    """An output file's place: not a directory, in a writable folder, with room for it."""
    p = Path(path)
    if str(path).endswith(os.sep) or p.is_dir():
        raise OutputError(f"{what}: {p} is a directory; give a file name")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputError(f"{what}: {p} exists and is not writable")
    _writable_dir(p.parent, what)
    _free_space(p.parent, 2 * need_bytes + (1 << 20), what)
    return p


def check_output_dir(path, what: str, *, need_bytes: float = 1 << 20) -> Path:
    """An output folder: a directory (or creatable), writable, with room."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what}: {p} exists and is not a directory")
    _writable_dir(p, what)
    _free_space(p, 2 * need_bytes + (1 << 20), what)
    return p
