"""What a control or reproduce run reports: the figures, the outcome, the weights file.

The headline is the broadband power at the error mics, control off against
the last ``measure_s`` of control on, summed over the mics; the tone's
lock-in is a field of its own; the outcome (converged | tripped | diverged |
stopped) comes first and is never flattering.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path

import numpy as np

from .. import __version__
from ..kernels.engine_io import C_CLIPPED, C_NAN, C_OVER
from ..metrics import db_ratio, rms, tone_amplitude, welch_attenuation
from ..engine import C_BADFRAMES, C_FIRST_XRUN, C_XRUN, XRUN_CAUSES

__all__ = ["History", "Trend", "build_report", "outcome", "reproduction_fields", "save_weights"]


class History:
    """Per-second attenuation, bounded: when full, every other entry is dropped and the
    interval doubles (a week's run keeps its whole shape in a fixed size)."""

    def __init__(self, n_mics, n_int, size=2048):
        self.size = size
        self.every = 1
        self.seen = 0
        self.t, self.mics, self.peak, self.step = [], [], [], []
        self.per_mic, self.interior, self.out_db = [], [], []

    def add(self, t, a, per_mic, interior, peak, step, out_db=None):
        self.seen += 1
        if (self.seen - 1) % self.every:
            return
        self.t.append(float(t))
        self.mics.append(float(a))
        self.per_mic.append(np.round(np.asarray(per_mic, float), 2))
        self.interior.append(np.round(np.asarray(interior, float), 2))
        self.peak.append(float(peak))
        self.step.append(float(step))
        self.out_db.append(None if out_db is None else round(float(out_db), 2))
        if len(self.t) >= self.size:
            for name in ("t", "mics", "peak", "step", "per_mic", "interior", "out_db"):
                setattr(self, name, getattr(self, name)[::2])
            self.every *= 2

    def to_dict(self):
        return {"t_s": self.t, "mics_db": self.mics, "per_mic_db": self.per_mic,
                "interior_db": self.interior, "output_peak": self.peak, "step": self.step,
                # the sources' summed output power against the reference's, dB
                "output_ratio_db": self.out_db,
                "every_s": self.every}


class Trend:
    """The per-second attenuation since the last trip (control on, faded in): the
    median of the last ``window_s``, the best such median, the slope of the last
    ``slope_s``. Bounded: it keeps the last ``slope_s`` values and one best."""

    def __init__(self, window_s: int = 5, slope_s: int = 10):
        self.window = int(window_s)
        self.values = deque(maxlen=max(int(slope_s), self.window))
        self.reset()

    def reset(self) -> None:
        self.values.clear()
        self.n = 0
        self.best = None            # (median, t at the window's end)
        self.t = None

    def add(self, t: float, a_db: float) -> None:
        self.values.append(float(a_db))
        self.n += 1
        self.t = float(t)
        med = self.last()
        if self.n >= self.window and (self.best is None or med > self.best[0]):
            self.best = (med, self.t)

    def last(self) -> float:
        """The median of the last ``window_s`` values (fewer if fewer came)."""
        return float(np.median(list(self.values)[-self.window:]))

    def slope(self) -> float:
        """dB per second (least squares) over the values kept; 0 with fewer than 3."""
        if len(self.values) < 3:
            return 0.0
        y = np.asarray(self.values)
        return float(np.polyfit(np.arange(y.size, dtype=float), y, 1)[0])


def reproduction_fields(rep, target) -> None:
    """Reproduction error E = 10 log10(|p - p_target|^2 / |p_target|^2) = -attenuation:
    with the sources silent (control off) the error is the target itself."""
    rep["mode"] = "reproduce"
    rep["target"] = target.meta.get("description")
    pw = target.meta.get("prewhiten")
    rep["prewhiten"] = None if pw is None else {k: v for k, v in pw.items() if k != "a"}
    rep["reproduction_error_mics_db"] = [-a for a in rep["attenuation_mics_db"]]
    rep["mean_reproduction_error_mics_db"] = -rep["mean_attenuation_mics_db"]
    if target.interior is not None:
        rep["reproduction_error_interior_db"] = dict(zip(
            rep["interior_mic_names"], (-float(a) for a in rep["attenuation_interior_db"]),
            strict=True))
    else:
        rep["reproduction_error_interior_db"] = None   # no interior target to compare with
    h = rep["history"]
    rep["history"]["reproduction_error_mics_db"] = [-a for a in h["mics_db"]]
    rep["reproduction_error_mics_band_db"] = None
    if "spectrum" in rep:
        sp = rep["spectrum"]
        sp["reproduction_error_mics_db"] = -np.asarray(sp["attenuation_mics_db"])
        band = target.meta.get("band_hz")
        if band is not None:
            # the target's own band: sum of |p - p_target|^2 over sum of |p_target|^2
            f = np.asarray(sp["frequency_hz"])
            sel = (f >= band[0]) & (f <= band[1])
            off = float(np.sum(np.asarray(sp["psd_off_mics"])[sel]))
            if sel.any() and off > 0:
                on = float(np.sum(np.asarray(sp["psd_on_mics"])[sel]))
                rep["reproduction_error_mics_band_db"] = {
                    "band_hz": [float(band[0]), float(band[1])],
                    "db": 10 * np.log10(max(on, 1e-300) / off)}
        if target.interior is not None:
            sp["reproduction_error_interior_db"] = -np.asarray(sp["attenuation_interior_db"])


#: converged: the last window within this of the best since the last trip ...
CONVERGED_WITHIN_DB = 1.0
#: ... and the attenuation falling no faster than this, dB/s
FALLING_DB_S = 0.1


def outcome(rep, run, info) -> None:
    """``outcome``: converged | stopped | degrading | tripped | diverged, never flattering.

    - tripped: the safety layer ended the run, a trip recurred, or a trip left too
      little time since (less than the trend's window) to say the run recovered;
      the headline is then no better than the error at the trip;
    - diverged: the error mics ended louder than control off, whatever ended the run;
    - degrading: the last window's median attenuation more than
      :data:`CONVERGED_WITHIN_DB` below the best since the last trip, or falling
      faster than :data:`FALLING_DB_S`;
    - converged (stopped, when a signal ended it): none of these.
    """
    head = rep["mean_attenuation_mics_db"]
    s, tr = run.safety, run.trend
    last_t = s.events[-1]["t_s"] if s.events else None
    if run.tripped:
        at = s.events[-1]["error_vs_off_db"] if s.events else 0.0
        rep["mean_attenuation_mics_db"] = min(head, -at)
        rep["outcome"], rep["outcome_reason"] = "tripped", run.tripped
    elif head <= 0.0:
        rep["outcome"] = "diverged"
        rep["outcome_reason"] = (f"the error mics ended {-head:.1f} dB louder than with "
                                 f"control off")
    elif s.n_trips >= 2:
        rep["outcome"] = "tripped"
        rep["outcome_reason"] = (f"the safety layer tripped {s.n_trips} times (the last at "
                                 f"t={last_t:.1f} s: {s.events[-1]['reason']})")
    elif s.n_trips and tr.n < tr.window:
        rep["outcome"] = "tripped"
        rep["outcome_reason"] = (f"tripped at t={last_t:.1f} s and resumed only {tr.n} s "
                                 f"before the end, too little to say it recovered")
    elif tr.best is not None and (tr.last() < tr.best[0] - CONVERGED_WITHIN_DB
                                  or tr.slope() < -FALLING_DB_S):
        rep["outcome"] = "degrading"
        rep["outcome_reason"] = (f"the error mics ended at {tr.last():.1f} dB (median of the "
                                 f"last {tr.window} s), {tr.best[0] - tr.last():.1f} dB below "
                                 f"their best ({tr.best[0]:.1f} dB at t={tr.best[1]:.0f} s)"
                                 + (f", falling {-tr.slope():.2f} dB/s" if tr.slope() < 0
                                    else "")
                                 + ": the paths may have changed (re-identify them: bpc-rt "
                                 "identify)")
    elif info.signal:
        rep["outcome"], rep["outcome_reason"] = "stopped", f"by {info.signal}"
    else:
        rep["outcome"], rep["outcome_reason"] = "converged", None
    rep["trend"] = {"last_median_db": tr.last() if tr.n else None,
                    "best_median_db": tr.best[0] if tr.best else None,
                    "best_t_s": tr.best[1] if tr.best else None,
                    "slope_db_s": tr.slope(), "seconds_since_trip": tr.n,
                    "window_s": tr.window}


def save_weights(path: Path, ctl, rep) -> None:
    from ..store import atomic_savez
    atomic_savez(path, weights=ctl.weights, fs=rep["fs"], bpc_rt_version=__version__)


def build_report(cfg, plan, engine, primary, off, on, model_label, *, duration_done, wall, warm_s,
            lost, backend, tripped, g_hat, stream_s=None, excluded=None) -> dict:
    """The run's figures. ``excluded``: {0-based mic: why} left out of every headline
    (a dead or clipping mic), still in the per-mic figures."""
    fs, B = plan.fs, plan.block
    M, Q = plan.n_mics, plan.n_interior
    mic_sl, int_sl = slice(1, 1 + M), slice(1 + M, 1 + M + Q)
    excluded = dict(excluded or {})
    keep = np.ones(M, dtype=bool)
    keep[[m for m in excluded if 0 <= m < M]] = False
    if not keep.any():
        keep[:] = True             # every mic suspect: nothing better to count
    # the headline: broadband power, control off against the last measure_s of control on,
    # summed over the error mics (one mic much louder is not averaged away)
    att = db_ratio(rms(off), rms(on))
    p_off, p_on = rms(off[mic_sl]) ** 2, rms(on[mic_sl]) ** 2
    headline = float(10 * np.log10(max(p_off[keep].sum(), 1e-30)
                                   / max(p_on[keep].sum(), 1e-30)))
    measure = ("broadband power at the error mics, control off / on over the last "
               "measure_s, summed over the mics"
               + (" (less the mics in excluded_mics)" if not keep.all() else ""))
    tone = None
    if primary.is_tone:
        f0 = primary.frequency_hz
        t_att = db_ratio(tone_amplitude(off, f0, fs), tone_amplitude(on, f0, fs))
        tone = {"frequency_hz": f0, "measure": f"amplitude at {f0:g} Hz (Hann lock-in)",
                "attenuation_mics_db": t_att[mic_sl],
                "mean_attenuation_mics_db": float(np.mean(t_att[mic_sl][keep])),
                "attenuation_interior_db": t_att[int_sl]}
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
        # the stream time the callback ran within wall_s: duration_s and the fade-out
        "stream_s": duration_done if stream_s is None else stream_s,
        "warm_up_s": warm_s,
        "attenuation_mics_db": att[mic_sl],
        "mean_attenuation_mics_db": headline,
        "paper_mean_attenuation_mics_db": float(np.mean(att[mic_sl][keep])),
        "excluded_mics": {str(m + 1): why for m, why in sorted(excluded.items())},
        # each error mic's rms, full scale 1: control off, and over the last measure_s
        "rms_off_mics": np.sqrt(p_off), "rms_on_mics": np.sqrt(p_on),
        "attenuation_interior_db": att[int_sl],
        "interior_mic_names": list(plan.interior_names),
        "xruns": int(engine.counters[C_XRUN]),
        "first_xrun": None if not engine.counters[C_XRUN] else {
            "block": int(engine.counters[C_FIRST_XRUN]),
            "t_s": float(engine.counters[C_FIRST_XRUN] * B / fs),
            "flags": str(engine.first_status)},
        "xrun_log": engine.xrun_log(),
        "xrun_causes": dict(zip(XRUN_CAUSES, map(int, engine.xrun_causes), strict=True)),
        "bad_frames": int(engine.counters[C_BADFRAMES]),
        "recorder_lost_blocks": int(lost),
        "nan_trips": int(engine.counters[C_NAN]),
        "clipped_samples": int(engine.counters[C_CLIPPED]),
        "samples_over_full_scale": int(engine.counters[C_OVER]),
        "clipped_per_source": engine.srcclip,
        "tripped": tripped,
        "tone": tone,
        "callback_ms": engine.timing_ms(),
        "block_period_ms": 1e3 * B / fs,
        # what `bpc-rt plot` needs beyond the figures (the Dirichlet lines, the limit)
        "sphere_radius_m": float(cfg.geometry.sphere_radius),
        "speed_of_sound_m_s": float(cfg.acoustics.speed_of_sound),
        "output_limit": float(cfg.control.output_limit),
        "backend": backend,
        "channels": plan.describe(),
    }
    if not primary.is_tone and off.shape[1] >= 64 and on.shape[1] >= 64:
        from scipy.signal import welch
        f, a = welch_attenuation(off, on, fs, nperseg=256)
        nper = int(min(256, off.shape[-1], on.shape[-1]))
        _, p_off = welch(off, fs=fs, nperseg=nper, axis=-1)
        _, p_on = welch(on, fs=fs, nperseg=nper, axis=-1)
        rep["spectrum"] = {"frequency_hz": f, "attenuation_mics_db": a[mic_sl].mean(axis=0),
                           "attenuation_interior_db": a[int_sl],
                           "psd_off_mics": p_off[mic_sl].mean(axis=0),
                           "psd_on_mics": p_on[mic_sl].mean(axis=0),
                           "psd_off_interior": p_off[int_sl], "psd_on_interior": p_on[int_sl],
                           "psd_unit": "1/Hz (full scale squared per Hz)"}
    return rep

