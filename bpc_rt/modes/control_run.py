"""One control run on the engine (:class:`ControlRun`) and what builds it: the path
model, the controller, the checks at start.

The service supervisor drives a ``ControlRun``: it drains the callback's ring of
recorded blocks into it, which prints a line per second, watches for divergence
and keeps the weights to checkpoint; :func:`bpc_rt.modes.control.run_control`
wraps it in a backend, a supervisor and the report.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..acoustics.margin import require_convergent
from ..errors import ConfigError
from ..geometry import build_geometry
from ..kernels.engine_io import C_CLIPPED, D_RATIO_L, P_OFF_RATIO
from ..metrics import db_ratio, rms
from ..progress import SlowNotice
from ..signals import make_primary
from ..service.state import BAD_OUTCOMES, array_sha256, config_digest, file_sha256
from ..engine import C_XRUN, Engine, RingReader
from ..plan import Plan, make_plan
from .report import History, Trend
from .safety import Safety, output_ratio_db

__all__ = ["ControlResult", "ControlRun", "build_controller", "load_model", "nominal_power"]


@dataclass
class _Window:
    """A fixed-length window of recorded channels (C, N), filled once or rolling.

    Rolling, it is a ring (``pos`` the next column written), so that a push
    costs its own block and not the window (a shift of the whole window per
    push grew with its length). ``get`` returns the window in time order (a copy once
    it has wrapped).
    """
    data: np.ndarray
    filled: int = 0
    rolling: bool = False
    pos: int = 0

    def push(self, blk: np.ndarray) -> None:
        n = blk.shape[1]
        size = self.data.shape[1]
        if not self.rolling:
            take = min(n, size - self.filled)
            self.data[:, self.filled:self.filled + take] = blk[:, :take]
            self.filled += take
            return
        if n >= size:
            blk, n = blk[:, -size:], size
        first = min(n, size - self.pos)
        self.data[:, self.pos:self.pos + first] = blk[:, :first]
        self.data[:, :n - first] = blk[:, first:]
        self.pos = (self.pos + n) % size
        self.filled = min(size, self.filled + n)

    def get(self) -> np.ndarray:
        if not self.rolling:
            return self.data[:, :self.filled]
        if self.filled == self.data.shape[1] and self.pos:
            return np.concatenate((self.data[:, self.pos:], self.data[:, :self.pos]), axis=1)
        return self.data[:, self.pos - self.filled:self.pos] if self.pos else \
            self.data[:, self.data.shape[1] - self.filled:]


@dataclass
class ControlResult:
    report: dict
    lines: list = field(default_factory=list)


def load_model(cfg, geo, plan: Plan, paths_arg, *, trust=False, accept_weak=False):
    """G_hat (M, J, I) and its label: from the plant, or from a paths file."""
    src = paths_arg or cfg.control.paths
    if src == "from-plant":
        if cfg.audio.backend != "loopback":
            from ..errors import PathModelError
            raise PathModelError("control.paths: from-plant exists only on the loopback "
                                 "card; on a device, run identification first (bpc-rt "
                                 "identify, or mode: identify) and give its file")
        from ..audio.plant import model_paths
        return model_paths(cfg, geo, plan), "from-plant (the simulated plant's own responses)"
    from ..store import load_paths
    g = load_paths(src, plan=plan, geo=geo, trust=trust, accept_weak=accept_weak)
    return g, f"identified: {src}"


def nominal_power(g_hat, plan: Plan, ref_power: float, n_taps: int) -> float:
    """The normalised step's divisor for a steady reference of power ``ref_power``.

    sum over a group's (m, j) and l < L of E[R^2] = L * ref_power * sum ||g_hat[m, j]||^2
    (exact for white noise, the mean for a tone); the smallest over the groups.
    """
    per_group = [float(np.sum(g_hat[np.ix_(list(m), list(s))] ** 2)) for m, s in plan.groups]
    return n_taps * ref_power * min(per_group)


def build_controller(cfg, g_hat, plan: Plan, ref_power: float):
    """The FxlmsController of a run.

    Normalised, the divisor is floored at ``control.eps_rel`` of its nominal
    value: when the filtered reference is tiny (the first samples after a
    start, a quiet reference) the step stays bounded instead of dividing a
    model's noise floor by almost nothing.
    """
    from ..controller import make_controller
    c = cfg.control
    groups = [(list(m), list(s)) for m, s in plan.groups]
    eps = max(c.eps_rel * nominal_power(g_hat, plan, ref_power, c.filter_taps), 1e-12)
    return make_controller(g_hat, n_taps=c.filter_taps, step=c.step, leakage=c.leakage,
                           groups=groups, n_refs=1, normalized=c.normalized, dtype=c.dtype,
                           variant=c.variant, parallel=c.parallel, max_block=plan.block,
                           eps=eps)


class ControlRun:
    """One control run on the engine: off, fade in, adapt; the supervisor's ``run``.

    Phases: ``off`` for ``control.off_s`` (the controller runs on a zero error,
    so its histories are full when it starts), then the fade-in and
    adaptation until ``total_blocks`` (None: until stopped). Memory is fixed:
    the control-off window, a rolling window of the last ``measure_s`` and
    one of the last second, and the engine's rings.
    """

    def __init__(self, cfg, *, paths=None, duration=None, log=print, warm=None, force=False,
                 target=None, trust_paths=False, accept_weak_paths=False):
        c = cfg.control
        self.cfg = cfg
        self.log = log
        duration = c.duration_s if duration is None else float(duration)
        forever = duration == 0.0
        if not forever and not duration > c.off_s + c.fade_s:
            raise ConfigError([f"--duration: {duration:g} s leaves no time to adapt after "
                               f"control.off_s + control.fade_s = {c.off_s + c.fade_s:g} s"])
        self.geo = geo = build_geometry(cfg.geometry)
        for note in geo.notes:
            log(note)
        self.plan = plan = make_plan(cfg, geo)
        self.target = target
        if target is None:
            self.primary = primary = make_primary(cfg.signal, plan.fs)
        else:   # reproduction: the reference is the virtual source's drive
            from ..signals import KIND_TABLE, PrimarySignal
            self.primary = primary = PrimarySignal(
                KIND_TABLE, np.ascontiguousarray(target.reference), 0.0, 1.0,
                f"target {target.meta.get('description', '')}".strip(), False, 0.0)
        self.g_hat, self.model_label = load_model(cfg, geo, plan, paths, trust=trust_paths,
                                                  accept_weak=accept_weak_paths)
        self.grouping = require_convergent(cfg, self.g_hat, plan, primary,
                                           duration=np.inf if forever else duration,
                                           force=force, out=log)
        self.paths_sha256 = _model_checksum(cfg, paths, self.g_hat)
        _warn_dirichlet(cfg, geo, primary, plan.fs, log)
        peak = primary.level if primary.is_tone else float(np.abs(primary.table).max())
        if target is None and plan.pri_out >= 0 and peak > 1.0:
            log(f"WARNING: the primary command peaks at {peak:.2f}, beyond full scale "
                f"(signal.level {cfg.signal.level:g}): a real card clips it")
        w = geo.mic_weights if geo.mic_weights is not None else np.ones(plan.n_mics)
        gain = np.sqrt(w[:plan.n_mics])
        # weighted error mics: rows of the model and of the error scaled by sqrt(weight)
        g_ctl = self.g_hat if np.all(gain == 1.0) else self.g_hat * gain[:, None, None]
        self.ctl = build_controller(cfg, g_ctl, plan, primary.power)
        fs, B = plan.fs, plan.block
        self.fs, self.B = fs, B
        self.per_s = max(1, int(round(fs / B)))
        self.total_blocks = None if forever else int(np.ceil(duration * fs / B))
        self.n_off = int(np.ceil(c.off_s * fs / B))
        measure_s = c.measure_s if forever else min(c.measure_s, duration - c.off_s - c.fade_s)
        measure_n = int(measure_s * fs)
        # a multirate card plays the primary at its own rate; the reference is that
        # command decimated like the mics (docs/multirate.md)
        self.card_primary = None
        if plan.ratio > 1 and target is None and plan.pri_out >= 0 and \
                plan.reference == "internal":
            self.card_primary = make_primary(cfg.signal, plan.card_fs, table_scale=4)
        self.engine = Engine(plan, self.ctl, primary, output_limit=c.output_limit,
                             ring_seconds=4.0,
                             target=None if target is None else target.pressure,
                             play_primary=target is None and self.card_primary is None,
                             error_gain=gain,
                             ref_column=plan.n_in if self.card_primary is not None else None)
        t_warm = time.perf_counter()
        self.ctl.warm_up()
        with SlowNotice("compiling the control callback (first run after an install or an "
                        "edit)", after_s=2.0):
            self.engine.warm_up()
        self.warm_s = time.perf_counter() - t_warm
        self.warm_from = None
        self._release = None
        if warm is not None:
            self.ctl.set_weights(warm["weights"])
            self.warm_from = warm
        # while control is off the kernel runs on a zero error: without leakage it holds
        # the weights (a warm start's) instead of shrinking them; restored at the start
        self.ctl.set_tunables(leakage=0.0)
        n_ch = self.engine.n_rec
        self.off_win = _Window(np.zeros((n_ch, self.n_off * B)))
        self.on_win = _Window(np.zeros((n_ch, max(measure_n, B))), rolling=True)
        self.sec_win = _Window(np.zeros((n_ch, self.per_s * B)), rolling=True)
        self.ring = RingReader(self.engine.rec, self.engine.blocks_done)
        self.lines = deque(maxlen=64)
        self.off_power = None
        self.mic_sl = slice(1, 1 + plan.n_mics)
        self.int_sl = slice(1 + plan.n_mics, n_ch)
        self.step = c.step
        self.leakage = c.leakage
        self.fade_s = min(0.2, max(c.fade_s, 0.05))
        self._apply_safety(cfg)
        self.safety = Safety(self, c.safety, log=log)
        self.silent_mics: set[int] = set()
        self.clipping_mics: dict[int, float] = {}
        self.history = History(plan.n_mics, plan.n_interior)
        self.trend = Trend()
        self.n_fade = int(np.ceil(c.fade_s * fs / B))
        self.step_events = [e for e in cfg.loopback.faults.events if e.kind == "step_spike"] \
            if cfg.audio.backend == "loopback" else []
        self._spiked = {}
        self.a_mics_each = np.zeros(plan.n_mics)
        self.a_mics = 0.0
        self.a_int = np.zeros(plan.n_interior)
        self.peak = 0.0
        self.k = 0

    # -- the supervisor's interface ---------------------------------------------
    def next_event(self, k):
        return self.n_off - k if k < self.n_off else None

    def tick(self, k):
        self.k = k
        first, blk = self.ring.read()
        if blk.shape[1]:
            take = max(0, min(self.n_off - first, blk.shape[1] // self.B))
            if take:
                self.off_win.push(blk[:, :take * self.B])
            if blk.shape[1] > take * self.B:
                self.on_win.push(blk[:, take * self.B:])
            self.sec_win.push(blk)
        if self.off_power is None and k >= self.n_off:
            off = self.off_win.get()
            self.off_power = np.maximum(rms(off[self.mic_sl]) ** 2, 1e-30)
            p_x = max(float(rms(off[0:1])[0] ** 2), 1e-30)
            self.engine.arm(float(np.mean(self.off_power)) / p_x, self.off_power / p_x)
            self.ctl.set_tunables(leakage=self.leakage)
            if self.warm_from is not None:
                # warm weights: hold them while the outputs fade in (adapting then would
                # teach them the fade, as a cold start's zero weights do not mind)
                self.engine.hold(True)
                self._release = k + int(np.ceil(self.cfg.control.fade_s * self.fs / self.B))
            self.engine.start_control(self.cfg.control.fade_s)
        if self._release is not None and k >= self._release:
            self.engine.hold(False)
            self._release = None
        self._step_events(k)
        self.safety.poll(k)
        if self.off_power is not None and self._settled(k, 0):
            self.safety.check_output(k, -self.error_vs_off_db(), "tick")

    def _settled(self, k: int, after: int) -> bool:
        """Control on and faded in (after its start or the last resume), ``after`` blocks
        since, and no trip in force."""
        s = self.safety
        began = max(self.n_off, s.resumed_k or 0) + self.n_fade + after
        return s.recovering is None and s.final is None and k >= began

    @property
    def tripped(self):
        """The trip that ended the run (None while it runs, or if none did)."""
        return self.safety.final

    def set_step(self, step: float) -> None:
        self.step = float(step)
        self.ctl.set_tunables(step=self.step)

    def _apply_safety(self, cfg) -> None:
        s, c = cfg.control.safety, cfg.control
        self.engine.limit = c.output_limit
        self.engine.set_safety(short_s=s.short_s, long_s=s.long_s, fast_db=c.divergence_db,
                               mic_db=s.mic_db, slow_db=s.slow_db, slow_s=s.slow_s,
                               clip_s=s.clip_s)

    def _step_events(self, k) -> None:
        """Loopback fault ``step_spike``: the step multiplied for a while (a test of safety)."""
        for i, ev in enumerate(self.step_events):
            start = int(round(ev.at_s * self.fs / self.B))
            stop = None if ev.duration_s is None else start + int(np.ceil(
                ev.duration_s * self.fs / self.B))
            if i not in self._spiked and k >= start:
                self._spiked[i] = self.step
                self.set_step(self.step * ev.factor)
                self.log(f"FAULT at t={k * self.B / self.fs:.2f} s: step x{ev.factor:g} -> "
                         f"{self.step:g}")
            elif stop is not None and k >= stop and self._spiked.get(i) is not None:
                self.set_step(self._spiked[i])
                self._spiked[i] = None

    def second(self, k):
        now = self.sec_win.get()
        t = k * self.B / self.fs
        names = self.plan.interior_names
        if self.off_power is not None and k > self.n_off and now.shape[1]:
            p_now = np.maximum(rms(now[self.mic_sl]) ** 2, 1e-30)
            self.a_mics_each = 10 * np.log10(self.off_power / p_now)
            silent = np.flatnonzero(p_now < 1e-7 * self.off_power)
            for m in silent:
                if int(m) not in self.silent_mics:
                    self.silent_mics.add(int(m))
                    self.log(f"WARNING at t={t:.1f} s: mic {m + 1} reads almost nothing "
                             f"({self.a_mics_each[m]:.0f} dB below control off, beyond what "
                             f"control can do): a dead input? Its attenuation is not "
                             f"believable, and the field there is not controlled; it is left "
                             f"out of the mean")
            if self.target is None:
                self._clipping_mics(now[self.mic_sl], t)
            keep = self.counted_mics()
            self.a_mics = float(10 * np.log10(self.off_power[keep].sum() / p_now[keep].sum()))
            self.a_int = db_ratio(rms(self.off_win.get()[self.int_sl]), rms(now[self.int_sl]))
            ratio_db = self.error_vs_off_db()
            self.safety.note_good(k, self.weights_snapshot, ratio_db)
            self.safety.check_weights(k, self.weights_snapshot(), ratio_db)
            if self._settled(k, self.per_s):
                self.trend.add(t, self.a_mics)
                self.safety.check_output(k, self.a_mics, "second")
            state = "adapt" if self.safety.recovering is None else "trip "
        else:
            state = "off  "
        n = min(self.per_s, self.engine.blockstat.shape[0])
        self.peak = float(self.engine.blockstat[:, 0].max()) if n else 0.0
        parts = "  ".join(f"{nm} {a:5.1f} dB" for nm, a in zip(names, self.a_int, strict=True))
        line = (f"t={t:6.1f} s  {state}  mics {self.a_mics:5.1f} dB  {parts}  "
                f"out peak {self.peak:.3f}  xruns {int(self.engine.counters[C_XRUN])}"
                + (f"  at {self.fs:g} of {self.plan.card_fs:g} Hz" if self.plan.ratio > 1
                   else ""))
        self.lines.append(line)
        if self.off_power is not None and k > self.n_off:
            self.history.add(t, self.a_mics, self.a_mics_each, self.a_int, self.peak,
                             self.step, output_ratio_db(self.engine))
        return line

    def excluded_mics(self) -> dict:
        """{0-based mic: why} left out of the headlines: dead or near-silent with control
        off (next to the others), gone silent since, or clipping."""
        out = {}
        if self.off_power is not None:
            floor = 1e-6 * float(np.median(self.off_power))
            for m in np.flatnonzero(self.off_power < floor):
                out[int(m)] = "dead with control off (reads almost nothing)"
        for m in self.silent_mics:
            out.setdefault(m, "went silent during the run (a dead input?)")
        for m, peak in self.clipping_mics.items():
            out.setdefault(m, f"clips at +/-{peak:.4g}")
        return out

    def counted_mics(self) -> np.ndarray:
        """The mics the headline counts (all of them if every one is excluded)."""
        keep = np.ones(self.plan.n_mics, dtype=bool)
        ex = list(self.excluded_mics())
        keep[ex] = False
        return keep if keep.any() else np.ones_like(keep)

    def _clipping_mics(self, seg: np.ndarray, t: float) -> None:
        """Name a mic whose input sits at its own peak, to the bit, on many samples.

        A converter or preamp that saturates returns the same extreme value for
        every sample beyond it; a signal with any noise repeats its exact peak
        practically never. (Reproduce records measured minus target, where this
        signature is gone: there the check is off.)
        """
        a = np.abs(seg)
        peak = a.max(axis=1)
        n_at = (a == peak[:, None]).sum(axis=1)
        for m in np.flatnonzero((peak > 0) & (n_at >= max(4, 0.002 * seg.shape[1]))):
            if int(m) not in self.clipping_mics:
                self.clipping_mics[int(m)] = float(peak[m])
                self.log(f"WARNING at t={t:.1f} s: mic {m + 1} clips at +/-{peak[m]:.4g} "
                         f"({int(n_at[m])} samples of the last second at exactly that "
                         f"value): its preamp or converter saturates, and the controller "
                         f"sees a distorted error there; lower that input's gain (it is "
                         f"left out of the mean)")

    def finished(self, k):
        return self.tripped is not None or (self.total_blocks is not None
                                            and k >= self.total_blocks)

    def error_vs_off_db(self) -> float:
        """The detector's long-window error power against control off, dB (> 0: louder)."""
        e = self.engine
        return float(10.0 * np.log10(max(e.det[D_RATIO_L], 1e-30)
                                     / max(e.detp[P_OFF_RATIO], 1e-30)))

    def mode_name(self) -> str:
        if self.tripped or self.safety.recovering is not None:
            return "tripped"
        if self.off_power is None:
            return "off"
        return "adapting" if self.step > 0 else "holding"

    def status(self) -> dict:
        e = self.engine
        return {
            "mode": self.mode_name(),
            "run": "control",
            "signal": self.primary.description,
            "paths": self.model_label,
            "attenuation_mics_db": self.a_mics_each,
            "mean_attenuation_mics_db": self.a_mics,
            "attenuation_interior_db": dict(zip(self.plan.interior_names,
                                                map(float, self.a_int), strict=True)),
            "output_peak": self.peak,
            "step": self.step,
            "leakage": self.leakage,
            "trips": self.safety.n_trips,
            "tripped": self.tripped,
            "last_trip": self.safety.events[-1] if self.safety.events else None,
            "error_vs_off_db": self.error_vs_off_db() if self.off_power is not None else None,
            "output_peak_per_source": np.sqrt(np.maximum(e.ysrc, 0.0)),
            "xruns": int(e.counters[C_XRUN]),
            "clipped_samples": int(e.counters[C_CLIPPED]),
            "callback_ms": e.timing_ms(),
            "block_period_ms": 1e3 * self.B / self.fs,
            "fs": self.fs,
            "card_fs": self.plan.card_fs or self.fs,
        }

    def notify_text(self) -> str:
        if self.off_power is None:
            return "control off: measuring the primary field"
        return (f"{self.mode_name()}: {self.a_mics:.1f} dB at the error mics, "
                f"out peak {self.peak:.3f}, xruns {int(self.engine.counters[C_XRUN])}")

    def checkpoint(self, outcome: str | None = None):
        """(weights, meta) worth a warm start, or None: nothing learnt yet, a trip (or its
        recovery), the mics no quieter than control off, or (at the end) a run whose
        outcome says its weights went wrong."""
        if self.off_power is None or self.tripped or self.safety.recovering is not None \
                or not self.a_mics > 0.0 or outcome in BAD_OUTCOMES:
            return None
        return self.weights_snapshot(), {"outcome": outcome,
            "step": self.step, "leakage": self.leakage,
            "config_digest": config_digest(self.cfg), "paths_sha256": self.paths_sha256,
            "paths": self.model_label, "stream_s": self.k * self.B / self.fs,
            "mean_attenuation_mics_db": self.a_mics, "bpc_rt_version": __version__}

    def weights_snapshot(self) -> np.ndarray:
        """The weights, read between two blocks (retried if a block ran meanwhile)."""
        for _ in range(4):
            k0 = self.engine.blocks_done()
            w = self.ctl.weights
            if self.engine.blocks_done() == k0:
                break
        return w

    def reload(self, new) -> list:
        """Apply the live tunables of ``new``; name what else differs (ignored)."""
        from ..config import to_plain
        old_c, new_c = self.cfg.control, new.control
        out = []
        scalars = ("step", "leakage", "output_limit", "divergence_db")
        live = scalars + ("safety",)
        for name in scalars:
            a, b = getattr(old_c, name), getattr(new_c, name)
            if a != b:
                out.append(f"control.{name}: {a:g} -> {b:g}")
        out += [f"control.safety.{n}: {getattr(old_c.safety, n)} -> "
                f"{getattr(new_c.safety, n)}"
                for n in _differences(to_plain(old_c.safety), to_plain(new_c.safety), skip=set())]
        # only what the file changed, and never a step above the one the safety layer set
        # at its last trip: a reload is a tunable's change, not a reset of the safety state
        if new_c.leakage != old_c.leakage:
            self.leakage = new_c.leakage
        if new_c.step != old_c.step:
            step, cap = new_c.step, self.safety.step_cap
            if cap is not None and step > cap:
                out.append(f"control.step held at {cap:g}: the safety layer set it at the trip "
                           f"at t={self.safety.last_trip_t:.1f} s, and a reload never raises "
                           f"it above that (a restart does)")
                step = cap
            self.step = step
        elif self.safety.step_cap is not None and self.step != new_c.step:
            out.append(f"control.step stays {self.step:g} (set by the safety layer at the "
                       f"trip at t={self.safety.last_trip_t:.1f} s; the file's "
                       f"{new_c.step:g} is unchanged)")
        self.ctl.set_tunables(step=self.step, leakage=self.leakage)
        self._apply_safety(new)
        self.safety.cfg = new_c.safety          # trips, step factor, resume: live too
        ignored = _differences(to_plain(self.cfg), to_plain(new),
                               skip={f"control.{n}" for n in live})
        if ignored:
            shown = ", ".join(ignored[:8]) + (" ..." if len(ignored) > 8 else "")
            out.append(f"changed but not applied until a restart: {shown}")
        if not out:
            out.append("no change")
        self.cfg = _replace_control(self.cfg, new_c, live)
        return out


def _differences(a, b, *, skip, prefix=""):
    """Dotted paths where two plain config trees differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            p = f"{prefix}{k}"
            if p in skip:
                continue
            out += _differences(a.get(k), b.get(k), skip=skip, prefix=p + ".")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def _replace_control(cfg, new_c, names):
    import dataclasses
    c = dataclasses.replace(cfg.control, **{n: getattr(new_c, n) for n in names})
    return dataclasses.replace(cfg, control=c)


def _warn_dirichlet(cfg, geo, primary, fs, log) -> None:
    """Say so when the signal's band holds a Dirichlet eigenfrequency of this geometry."""
    from ..acoustics import sphere_eigenfrequencies
    from ..acoustics.margin import band_of_signal
    if cfg.geometry.double_layer is not None:
        return                       # the second layer makes the interior problem unique
    freqs, label = band_of_signal(primary, fs)
    c = cfg.acoustics.speed_of_sound
    eig = _eigenfrequencies(geo.sphere_radius, c, float(np.max(freqs)) * 1.05,
                            sphere_eigenfrequencies)
    lo, hi = float(np.min(freqs)), float(np.max(freqs))
    tol = 0.03 if primary.is_tone else 0.0
    hit = [f for f in eig if lo * (1 - tol) <= f <= hi * (1 + tol)]
    if not hit:
        return
    shown = ", ".join(f"{f:.1f}" for f in hit[:4]) + (" ..." if len(hit) > 4 else "")
    have = [m.name for m in cfg.geometry.interior_mics if m.weight > 0]
    remedies = ["a second layer of error mics (geometry.double_layer: {radius: R})"]
    if not have:
        remedies.insert(0, "an interior error mic (geometry.interior_mics[*].weight > 0)")
    log(f"WARNING: {label} holds the interior Dirichlet eigenfrequencies {shown} Hz of this "
        f"geometry (r = {geo.sphere_radius:g} m, c = {c:g} m/s): there the field inside the "
        f"sphere is not controlled by the boundary and can grow. Remedies: "
        + "; ".join(remedies) + (f" (weighted interior mics here: {', '.join(have)})"
                                 if have else ""))


def _eigenfrequencies(radius: float, c: float, f_max: float, compute) -> np.ndarray:
    """``compute(radius, c, f_max)``, kept in the user cache (scipy.special and the
    Bessel zeros cost 0.3-0.8 s at every start); keyed by the inputs and the source."""
    from ..acoustics import dirichlet
    from ..store import cached_array
    key = repr((float(radius), float(c), float(f_max))).encode()
    return cached_array("dirichlet", key + Path(dirichlet.__file__).read_bytes(),
                        lambda: np.asarray(compute(radius, c, f_max), dtype=np.float64),
                        valid=lambda f: f.ndim == 1 and f.dtype == np.float64
                        and bool(np.all(np.isfinite(f))))


def _model_checksum(cfg, paths_arg, g_hat) -> str:
    src = paths_arg or cfg.control.paths
    if src == "from-plant":
        return "from-plant:" + array_sha256(g_hat)
    return file_sha256(src)
