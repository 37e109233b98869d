"""``bpc-rt control``: load G_hat, measure control off, fade in, adapt, report.

:class:`ControlRun` is the run; the service supervisor (``service.supervisor``)
drives it: it drains the callback's ring of recorded blocks, prints a line per
second, watches for divergence, checkpoints the weights, keeps the status file
and, at the end or on SIGTERM/SIGINT, fades out and writes the report JSON.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..audio.factory import make_backend
from ..errors import ConfigError, SafetyTrip
from ..geometry import build_geometry
from ..kernels.engine_io import C_CLIPPED, C_NAN, C_TRIP
from ..metrics import db_ratio, rms, tone_amplitude, welch_attenuation
from ..signals import make_primary
from ..service.state import array_sha256, config_digest, file_sha256
from ..service.supervisor import Service, Supervisor
from ..store import atomic_write_json
from .engine import (C_BADFRAMES, C_FIRST_XRUN, C_XRUN, Engine, RingReader,
                     audio_thread_first)
from .plan import Plan, make_plan

__all__ = ["ControlResult", "ControlRun", "run_control", "build_controller", "load_model",
           "service_for"]


@dataclass
class _Window:
    """A fixed-length window of recorded channels (C, N), filled or rolling."""
    data: np.ndarray
    filled: int = 0
    rolling: bool = False

    def push(self, blk: np.ndarray) -> None:
        n = blk.shape[1]
        size = self.data.shape[1]
        if self.rolling:
            if n >= size:
                self.data[:] = blk[:, -size:]
            else:
                self.data[:, :-n] = self.data[:, n:]
                self.data[:, -n:] = blk
            self.filled = min(size, self.filled + n)
        else:
            take = min(n, size - self.filled)
            self.data[:, self.filled:self.filled + take] = blk[:, :take]
            self.filled += take

    def get(self) -> np.ndarray:
        return self.data[:, -self.filled:] if self.rolling else self.data[:, :self.filled]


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
    from ..controller import FxlmsController
    c = cfg.control
    groups = [(list(m), list(s)) for m, s in plan.groups]
    eps = max(c.eps_rel * nominal_power(g_hat, plan, ref_power, c.filter_taps), 1e-12)
    return FxlmsController(g_hat, n_taps=c.filter_taps, step=c.step, leakage=c.leakage,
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

    def __init__(self, cfg, *, paths=None, duration=None, log=print, warm=None,
                 trust_paths=False, accept_weak_paths=False):
        c = cfg.control
        self.cfg = cfg
        self.log = log
        duration = c.duration_s if duration is None else float(duration)
        forever = duration == 0.0
        if not forever and not duration > c.off_s + c.fade_s:
            raise ConfigError([f"--duration: {duration:g} s leaves no time to adapt after "
                               f"control.off_s + control.fade_s = {c.off_s + c.fade_s:g} s"])
        self.geo = geo = build_geometry(cfg.geometry)
        self.plan = plan = make_plan(cfg, geo)
        self.primary = primary = make_primary(cfg.signal, plan.fs)
        self.g_hat, self.model_label = load_model(cfg, geo, plan, paths, trust=trust_paths,
                                                  accept_weak=accept_weak_paths)
        self.paths_sha256 = _model_checksum(cfg, paths, self.g_hat)
        self.ctl = build_controller(cfg, self.g_hat, plan, primary.power)
        fs, B = plan.fs, plan.block
        self.fs, self.B = fs, B
        self.per_s = max(1, int(round(fs / B)))
        self.total_blocks = None if forever else int(np.ceil(duration * fs / B))
        self.n_off = int(np.ceil(c.off_s * fs / B))
        measure_s = c.measure_s if forever else min(c.measure_s, duration - c.off_s - c.fade_s)
        measure_n = int(measure_s * fs)
        self.engine = Engine(plan, self.ctl, primary, output_limit=c.output_limit,
                             ring_seconds=4.0)
        t_warm = time.perf_counter()
        self.ctl.warm_up()
        self.engine.warm_up()
        self.warm_s = time.perf_counter() - t_warm
        self.warm_from = None
        if warm is not None:
            self.ctl.set_weights(warm["weights"])
            self.warm_from = warm
        n_ch = self.engine.n_rec
        self.off_win = _Window(np.zeros((n_ch, self.n_off * B)))
        self.on_win = _Window(np.zeros((n_ch, max(measure_n, B))), rolling=True)
        self.sec_win = _Window(np.zeros((n_ch, self.per_s * B)), rolling=True)
        self.ring = RingReader(self.engine.rec, self.engine.blocks_done)
        self.lines = deque(maxlen=64)
        self.off_power = None
        self.tripped = None
        self.mic_sl = slice(1, 1 + plan.n_mics)
        self.int_sl = slice(1 + plan.n_mics, n_ch)
        self.step = c.step
        self.leakage = c.leakage
        self.divergence_db = c.divergence_db
        self.fade_s = min(0.2, max(c.fade_s, 0.05))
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
            self.off_power = np.maximum(rms(self.off_win.get()[self.mic_sl]) ** 2, 1e-30)
            self.engine.start_control(self.cfg.control.fade_s)
        if self.engine.counters[C_TRIP]:
            self.tripped = "non-finite controller output (NaN guard)"

    def second(self, k):
        now = self.sec_win.get()
        t = k * self.B / self.fs
        names = self.plan.interior_names
        if self.off_power is not None and k > self.n_off and now.shape[1]:
            p_now = np.maximum(rms(now[self.mic_sl]) ** 2, 1e-30)
            self.a_mics_each = 10 * np.log10(self.off_power / p_now)
            self.a_mics = float(np.mean(self.a_mics_each))
            self.a_int = db_ratio(rms(self.off_win.get()[self.int_sl]), rms(now[self.int_sl]))
            if np.mean(10 * np.log10(p_now / self.off_power)) > self.divergence_db:
                self.tripped = (f"divergence: error power {-self.a_mics:.1f} dB above control "
                                f"off (limit {self.divergence_db:g} dB)")
            state = "adapt"
        else:
            state = "off  "
        n = min(self.per_s, self.engine.blockstat.shape[0])
        self.peak = float(self.engine.blockstat[:, 0].max()) if n else 0.0
        parts = "  ".join(f"{nm} {a:5.1f} dB" for nm, a in zip(names, self.a_int, strict=True))
        line = (f"t={t:6.1f} s  {state}  mics {self.a_mics:5.1f} dB  {parts}  "
                f"out peak {self.peak:.3f}  xruns {int(self.engine.counters[C_XRUN])}")
        self.lines.append(line)
        return line

    def finished(self, k):
        return self.tripped is not None or (self.total_blocks is not None
                                            and k >= self.total_blocks)

    def mode_name(self) -> str:
        if self.tripped:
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
            "trips": int(e.counters[C_NAN]) + (1 if self.tripped else 0),
            "tripped": self.tripped,
            "xruns": int(e.counters[C_XRUN]),
            "clipped_samples": int(e.counters[C_CLIPPED]),
            "callback_ms": e.timing_ms(),
            "block_period_ms": 1e3 * self.B / self.fs,
        }

    def notify_text(self) -> str:
        if self.off_power is None:
            return "control off: measuring the primary field"
        return (f"{self.mode_name()}: {self.a_mics:.1f} dB at the error mics, "
                f"out peak {self.peak:.3f}, xruns {int(self.engine.counters[C_XRUN])}")

    def checkpoint(self):
        if self.off_power is None or self.tripped:
            return None          # nothing learnt yet, or weights not to be trusted
        return self.weights_snapshot(), {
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
        live = ("step", "leakage", "output_limit", "divergence_db")
        for name in live:
            a, b = getattr(old_c, name), getattr(new_c, name)
            if a != b:
                out.append(f"control.{name}: {a:g} -> {b:g}")
        self.step, self.leakage = new_c.step, new_c.leakage
        self.ctl.set_tunables(step=new_c.step, leakage=new_c.leakage)
        self.engine.limit = float(new_c.output_limit)
        self.divergence_db = new_c.divergence_db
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


def _model_checksum(cfg, paths_arg, g_hat) -> str:
    src = paths_arg or cfg.control.paths
    if src == "from-plant":
        return "from-plant:" + array_sha256(g_hat)
    return file_sha256(src)


def service_for(cfg, *, state_dir=None, config_path=None, signals=True) -> Service:
    """The Service of a run: the state directory from ``state_dir`` or ``service.state_dir``."""
    sv = cfg.service
    return Service(state_dir=state_dir or sv.state_dir, keep=sv.keep_checkpoints,
                   checkpoint_s=sv.checkpoint_s, status_s=sv.status_s,
                   config_path=config_path, signals=signals)


def run_control(cfg, *, paths=None, duration=None, report=None, out=None, backend=None,
                state_dir=None, warm_start=None, config_path=None, service=None,
                trust_paths=False, accept_weak_paths=False) -> ControlResult:
    """Run the control loop on the configured backend; return (and write) the report.

    With a state directory (``state_dir`` or ``service.state_dir``) the weights
    are checkpointed there and a status file is kept; ``warm_start`` (or
    ``service.warm_start``) starts from the newest matching checkpoint. SIGTERM
    or SIGINT stop the run cleanly (fade out, checkpoint, report); SIGHUP
    re-reads ``config_path``.
    """
    from ..config import load_config
    out = out or (lambda s: print(s, flush=True))
    svc = service or service_for(cfg, state_dir=state_dir, config_path=config_path)
    warm_start = cfg.service.warm_start if warm_start is None else warm_start
    with svc:
        warm = None
        if warm_start:
            if svc.state is None:
                raise ConfigError(["--warm-start: needs a state directory (--state-dir or "
                                   "service.state_dir)"])
            probe_paths = paths or cfg.control.paths
            digest = config_digest(cfg)
            if probe_paths == "from-plant":
                from ..audio.plant import model_paths
                geo0 = build_geometry(cfg.geometry)
                g0 = model_paths(cfg, geo0, make_plan(cfg, geo0))
                sha = "from-plant:" + array_sha256(g0)
            else:
                sha = file_sha256(probe_paths) if Path(probe_paths).is_file() else "?"
            warm = svc.state.newest_matching(config_digest=digest, paths_sha256=sha)
        run = ControlRun(cfg, paths=paths, duration=duration, log=out, warm=warm,
                         trust_paths=trust_paths, accept_weak_paths=accept_weak_paths)
        plan, c = run.plan, cfg.control
        be = backend or make_backend(cfg, run.geo, plan, run.primary)
        out(f"control: {plan.n_mics} mics x {plan.n_sources} sources in {len(plan.groups)} "
            f"group(s), I={run.g_hat.shape[-1]}, L={c.filter_taps}, fs={plan.fs:g} Hz, "
            f"block {plan.block}, {cfg.signal.kind} ({run.primary.description}), backend "
            f"{be.name}; paths {run.model_label}"
            + ("; until stopped" if run.total_blocks is None else ""))
        if warm is not None:
            out(f"warm start from {warm['path']} (saved {warm.get('date', '?')}, "
                f"{warm.get('mean_attenuation_mics_db', float('nan')):.1f} dB, step "
                f"{warm.get('step', float('nan')):g})")
        sup = Supervisor(be, run, svc, log=out, reload=load_config)
        with audio_thread_first(realtime=cfg.audio.backend == "device"):
            info = sup.run_loop()
        run.engine.stop_control()
        rep = _report(cfg, plan, run.engine, run.primary, run.off_win.get(), run.on_win.get(),
                      run.model_label, duration_done=info.blocks * plan.block / plan.fs,
                      wall=info.wall_s, warm_s=run.warm_s, lost=run.ring.lost,
                      backend=be.describe(), tripped=run.tripped, g_hat=run.g_hat)
        rep["stopped_by"] = info.signal
        rep["warm_start"] = None if warm is None else warm["path"]
        rep["step_in_force"] = run.step
        targets = [Path(report)] if report else []
        if svc.state is not None:
            targets.append(svc.state.path / "report.json")
        for t in targets:
            atomic_write_json(t, rep)
        if report:
            wpath = Path(report).with_suffix(".weights.npz")
            _save_weights(wpath, run.ctl, rep)
            out(f"wrote {report} and {wpath}")
        sup.finish(final_checkpoint=not run.tripped)
        if info.checkpoint:
            out(f"checkpoint {info.checkpoint}")
        names = plan.interior_names
        out(f"attenuation: error mics {rep['mean_attenuation_mics_db']:.1f} dB (mean), "
            + ", ".join(f"{nm} {a:.1f} dB" for nm, a in zip(names, rep["attenuation_interior_db"],
                                                             strict=True))
            + f"; xruns {rep['xruns']}; callback median {rep['callback_ms']['median']:.3f} ms, "
            f"p99.9 {rep['callback_ms']['p999']:.3f} ms of {rep['block_period_ms']:.2f} ms"
            + (f"; stopped by {info.signal} in {info.stop_s:.2f} s" if info.signal else ""))
    if run.tripped:
        raise SafetyTrip(f"{run.tripped}; control stopped after "
                         f"{info.blocks * plan.block / plan.fs:.1f} s"
                         + (f", report in {report}" if report else ""))
    return ControlResult(report=rep, lines=list(run.lines))


def _save_weights(path: Path, ctl, rep) -> None:
    from ..store import atomic_savez
    atomic_savez(path, weights=ctl.weights, fs=rep["fs"], bpc_rt_version=__version__)


def _report(cfg, plan, engine, primary, off, on, model_label, *, duration_done, wall, warm_s,
            lost, backend, tripped, g_hat) -> dict:
    fs, B = plan.fs, plan.block
    M, Q = plan.n_mics, plan.n_interior
    mic_sl, int_sl = slice(1, 1 + M), slice(1 + M, 1 + M + Q)
    if primary.is_tone:
        f0 = primary.frequency_hz
        a_off, a_on = tone_amplitude(off, f0, fs), tone_amplitude(on, f0, fs)
        measure = f"amplitude at {f0:g} Hz (Hann lock-in)"
    else:
        a_off, a_on = rms(off), rms(on)
        measure = "broadband rms"
    att = db_ratio(a_off, a_on)
    rep = {
        "bpc_rt_version": __version__,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "paths": model_label,
        "signal": primary.description,
        "measure": measure,
        "fs": fs,
        "block": B,
        "groups": [[[int(v) + 1 for v in m], [int(v) + 1 for v in s]] for m, s in plan.groups],
        "path_taps": int(g_hat.shape[-1]),
        "filter_taps": cfg.control.filter_taps,
        "step": cfg.control.step,
        "leakage": cfg.control.leakage,
        "normalized": cfg.control.normalized,
        "variant": cfg.control.variant,
        "duration_s": duration_done,
        "off_s": off.shape[1] / fs,
        "on_window_s": on.shape[1] / fs,
        "wall_s": wall,
        "warm_up_s": warm_s,
        "attenuation_mics_db": att[mic_sl],
        "mean_attenuation_mics_db": float(np.mean(att[mic_sl])),
        "attenuation_interior_db": att[int_sl],
        "interior_mic_names": list(plan.interior_names),
        "xruns": int(engine.counters[C_XRUN]),
        "first_xrun": None if not engine.counters[C_XRUN] else {
            "block": int(engine.counters[C_FIRST_XRUN]),
            "t_s": float(engine.counters[C_FIRST_XRUN] * B / fs),
            "flags": str(engine.first_status)},
        "bad_frames": int(engine.counters[C_BADFRAMES]),
        "recorder_lost_blocks": int(lost),
        "nan_trips": int(engine.counters[C_NAN]),
        "clipped_samples": int(engine.counters[C_CLIPPED]),
        "tripped": tripped,
        "callback_ms": engine.timing_ms(),
        "block_period_ms": 1e3 * B / fs,
        "backend": backend,
        "channels": plan.describe(),
    }
    if not primary.is_tone and off.shape[1] >= 64 and on.shape[1] >= 64:
        f, a = welch_attenuation(off, on, fs, nperseg=256)
        rep["spectrum"] = {"frequency_hz": f, "attenuation_mics_db": a[mic_sl].mean(axis=0),
                           "attenuation_interior_db": a[int_sl]}
    return rep

