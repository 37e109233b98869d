"""``bpc-rt control``: load G_hat, measure control off, fade in, adapt, report.

The main thread drives the backend about once a second of stream time,
drains the callback's ring of recorded blocks, prints a live line, watches
for divergence, and at the end writes the report JSON.
"""

from __future__ import annotations

import time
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
from ..store import atomic_write_json
from .engine import (C_BADFRAMES, C_FIRST_XRUN, C_XRUN, Engine, RingReader,
                     audio_thread_first)
from .plan import Plan, make_plan

__all__ = ["ControlResult", "run_control", "build_controller", "load_model"]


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


def _pct(v: np.ndarray) -> dict:
    if v.size == 0:
        return {"median": None, "p99": None, "p999": None, "max": None}
    ms = 1e3 * v
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
            "p999": float(np.percentile(ms, 99.9)), "max": float(ms.max())}


def run_control(cfg, *, paths=None, duration=None, report=None, out=None,
                backend=None, trust_paths=False, accept_weak_paths=False) -> ControlResult:
    """Run the control loop on the configured backend; return (and write) the report."""
    out = out or (lambda s: print(s, flush=True))
    c = cfg.control
    duration = c.duration_s if duration is None else float(duration)
    if not duration > c.off_s + c.fade_s:
        raise ConfigError([f"--duration: {duration:g} s leaves no time to adapt after "
                           f"control.off_s + control.fade_s = {c.off_s + c.fade_s:g} s"])
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    primary = make_primary(cfg.signal, plan.fs)
    g_hat, model_label = load_model(cfg, geo, plan, paths, trust=trust_paths,
                                    accept_weak=accept_weak_paths)
    ctl = build_controller(cfg, g_hat, plan, primary.power)
    fs, B = plan.fs, plan.block
    per_s = max(1, int(round(fs / B)))
    n_total = int(np.ceil(duration * fs / B))
    n_off = int(np.ceil(c.off_s * fs / B))
    measure_n = int(min(c.measure_s, duration - c.off_s - c.fade_s) * fs)
    engine = Engine(plan, ctl, primary, output_limit=c.output_limit,
                    ring_seconds=4.0, max_blocks=n_total + 16)
    t_warm = time.perf_counter()
    ctl.warm_up()
    engine.warm_up()
    warm_s = time.perf_counter() - t_warm
    be = backend or make_backend(cfg, geo, plan, primary)
    names = list(plan.interior_names)
    out(f"control: {plan.n_mics} mics x {plan.n_sources} sources in {len(plan.groups)} "
        f"group(s), I={g_hat.shape[-1]}, L={c.filter_taps}, fs={fs:g} Hz, block {B}, "
        f"{cfg.signal.kind} ({primary.description}), backend {be.name}; paths {model_label}")
    n_ch = engine.n_rec
    off_win = _Window(np.zeros((n_ch, n_off * B)))
    on_win = _Window(np.zeros((n_ch, max(measure_n, B))), rolling=True)
    sec_win = _Window(np.zeros((n_ch, per_s * B)), rolling=True)
    ring = RingReader(engine.rec, engine.blocks_done)
    lines = []
    off_power = None
    tripped = None
    mic_sl = slice(1, 1 + plan.n_mics)
    int_sl = slice(1 + plan.n_mics, n_ch)

    def drain():
        first, blk = ring.read()
        if blk.shape[1] == 0:
            return
        take = max(0, min(n_off - first, blk.shape[1] // B))
        if take:
            off_win.push(blk[:, :take * B])
        if blk.shape[1] > take * B:
            on_win.push(blk[:, take * B:])
        sec_win.push(blk)

    with audio_thread_first(realtime=cfg.audio.backend == "device"):
        be.start(engine.callback)
        t_run = time.perf_counter()
        try:
            k = 0
            while k < n_total:
                step = min(per_s, n_total - k)
                if k < n_off < k + step:
                    step = n_off - k
                be.advance(step, engine.blocks_done)
                k += step
                drain()
                if k == n_off:
                    off_power = np.maximum(rms(off_win.get()[mic_sl]) ** 2, 1e-30)
                    engine.start_control(c.fade_s)
                if engine.counters[C_TRIP]:
                    tripped = "non-finite controller output (NaN guard)"
                now = sec_win.get()
                t = k * B / fs
                if off_power is not None and k > n_off and now.shape[1]:
                    p_now = rms(now[mic_sl]) ** 2
                    a_mics = float(np.mean(10 * np.log10(off_power / np.maximum(p_now, 1e-30))))
                    off_int = rms(off_win.get()[int_sl])
                    a_int = db_ratio(off_int, rms(now[int_sl]))
                    if np.mean(10 * np.log10(p_now / off_power)) > c.divergence_db:
                        tripped = (f"divergence: error power {-a_mics:.1f} dB above control off "
                                   f"(limit {c.divergence_db:g} dB)")
                    state = "adapt"
                else:
                    a_mics, a_int, state = 0.0, np.zeros(plan.n_interior), "off  "
                if k % per_s == 0 or k == n_total:
                    peak = float(engine.blockstat[:, 0].max())
                    parts = "  ".join(f"{nm} {a:5.1f} dB" for nm, a in zip(names, a_int,
                                                                            strict=True))
                    line = (f"t={t:6.1f} s  {state}  mics {a_mics:5.1f} dB  {parts}  "
                            f"out peak {peak:.3f}  xruns {int(engine.counters[C_XRUN])}")
                    lines.append(line)
                    out(line)
                if tripped:
                    engine.fade_out(0.05)
                    be.advance(max(2, int(0.1 * fs / B)), engine.blocks_done)
                    engine.stop_control()
                    break
        finally:
            be.stop()
    wall = time.perf_counter() - t_run
    drain()
    rep = _report(cfg, plan, engine, primary, off_win.get(), on_win.get(), model_label,
                  duration_done=k * B / fs, wall=wall, warm_s=warm_s, lost=ring.lost,
                  backend=be.describe(), tripped=tripped, g_hat=g_hat)
    if report:
        atomic_write_json(Path(report), rep)
        wpath = Path(report).with_suffix(".weights.npz")
        _save_weights(wpath, ctl, rep)
        out(f"wrote {report} and {wpath}")
    out(f"attenuation: error mics {rep['mean_attenuation_mics_db']:.1f} dB (mean), "
        + ", ".join(f"{nm} {a:.1f} dB" for nm, a in zip(names, rep["attenuation_interior_db"],
                                                         strict=True))
        + f"; xruns {rep['xruns']}; callback median {rep['callback_ms']['median']:.3f} ms, "
        f"p99.9 {rep['callback_ms']['p999']:.3f} ms of {rep['block_period_ms']:.2f} ms")
    if tripped:
        raise SafetyTrip(f"{tripped}; control stopped after {k * B / fs:.1f} s"
                         + (f", report in {report}" if report else ""))
    return ControlResult(report=rep, lines=lines)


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
    n_done = min(engine.blocks_done(), engine.timing.shape[0])
    timing = engine.timing[:n_done]
    timing = timing[timing > 0]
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
        "callback_ms": _pct(timing),
        "block_period_ms": 1e3 * B / fs,
        "backend": backend,
        "channels": plan.describe(),
    }
    if not primary.is_tone and off.shape[1] >= 64 and on.shape[1] >= 64:
        f, a = welch_attenuation(off, on, fs, nperseg=256)
        rep["spectrum"] = {"frequency_hz": f, "attenuation_mics_db": a[mic_sl].mean(axis=0),
                           "attenuation_interior_db": a[int_sl]}
    return rep

