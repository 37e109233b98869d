"""What a control run does with the engine's trips: evidence, recovery, the final stop.

The engine's callback decides a trip every block (``kernels.engine_io``); this
is the main thread's side, called from the run's tick: name the likely cause
from the callback's counters (which sources clipped or grew, which mics rose),
fade out (the callback already did), roll the weights back to the last good
copy, multiply the step by ``safety.step_factor``, resume after
``safety.resume_s``; after ``max_trips`` within ``trip_window_s``, or when a
trip recurs with the same diagnosis (one source, or one mic), stop with the
likely cause (the run then exits 3).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ..kernels.engine_io import (C_ADAPT, C_BADIN, C_FIRST_CLIP, C_TRIP_BLOCK, C_TRIP_CH,
                                 D_RATIO_L, D_X_LONG, D_Y_LONG, P_OFF_RATIO, TRIP_BAD_INPUT,
                                 TRIP_CLIP, TRIP_FAST, TRIP_MAIN, TRIP_MIC, TRIP_NAN_OUT,
                                 TRIP_OUT, TRIP_SLOW)

__all__ = ["TRIP_TEXT", "Safety", "output_ratio_db"]

TRIP_TEXT = {
    TRIP_NAN_OUT: "non-finite controller output",
    TRIP_CLIP: "sustained clipping",
    TRIP_FAST: "error power far above control off",
    TRIP_MIC: "one mic far above its control-off level",
    TRIP_SLOW: "error power lastingly above control off",
    TRIP_BAD_INPUT: "non-finite input samples",
    TRIP_MAIN: "the weights grow without bound while the mics are not quieter",
    TRIP_OUT: "the outputs grew while the attenuation fell from its best",
}


def output_ratio_db(eng) -> float:
    """The sources' summed long-window output power against the reference's, dB."""
    return float(10.0 * np.log10(max(eng.det[D_Y_LONG], 1e-30)
                                 / max(eng.det[D_X_LONG], 1e-30)))


def _names(idx, what):
    idx = [int(i) + 1 for i in idx]
    if not idx:
        return ""
    shown = ", ".join(str(i) for i in idx[:6]) + (" ..." if len(idx) > 6 else "")
    return f"{what} {shown}"


class Safety:
    """The trip handling of one control run (main thread only)."""

    def __init__(self, run, scfg, *, log):
        self.run = run
        self.eng = run.engine
        self.cfg = scfg
        self.log = log
        self.fs, self.B = run.fs, run.B
        self.window = deque()
        self.events = []           # every trip, for the report (bounded below)
        self.recovering = None     # {"k", "code", "stage", "badin"}
        self.final = None          # the message of the trip that ended the run
        self.best = None           # (weights, long-window error ratio, weight norm, t)
        self.best_ysrc = None      # the sources' output powers then
        self.peak = {}             # measure: (best attenuation since the last trip, outputs
                                   # then), dB (see check_output)
        self.step_cap = None       # the step the last trip's recovery set (a reload's ceiling)
        self.last_trip_t = None
        self.resumed_k = None      # the block the last recovery resumed at
        self.clip_mark = np.zeros_like(self.eng.srcclip)
        self.n_trips = 0
        self.last_cause = None

    # -- evidence -----------------------------------------------------------------
    def evidence(self, code: int, channel: int) -> dict:
        e = self.eng
        clip = e.srcclip - self.clip_mark
        out = {"sources_clipped": [], "sources_grew": [], "mics_rose": [], "one_source": None,
               "one_mic": None}
        if clip.sum() > 0:
            share = clip / clip.sum()
            out["sources_clipped"] = [int(j) for j in np.argsort(-clip)[:6] if clip[j] > 0]
            if share.max() > 0.6:
                out["one_source"] = int(np.argmax(share))
        # each source's output power against its own at the best attenuation so far
        y = e.ysrc
        ref = self.best_ysrc if self.best_ysrc is not None else np.full_like(y, np.median(y))
        if y.size > 1 and ref.max() > 0:
            rel = y / np.maximum(ref, 1e-12 * ref.max())
            order = np.argsort(-rel)
            grew = [int(j) for j in order if rel[j] > 10.0 and rel[j] > 0.3 * rel[order[0]]]
            out["sources_grew"] = grew
            out["output_growth_db"] = [round(float(10 * np.log10(rel[j])), 1)
                                       for j in order[:4]]
            # one source whose output dominates all others' (a wrong sign drives it to
            # the limiter while the rest compensate)
            top = np.argsort(-y)
            out["output_power_top_db"] = round(float(10 * np.log10(
                max(y[top[0]], 1e-30) / max(y[top[1]], 1e-30))), 1)
            # (the outputs' own trip comes early, before one has grown tenfold: there a
            # dominant source is named when its share of the output has grown since the best)
            share_grew = (ref[top[0]] / max(ref.sum(), 1e-30)) * 1.5 < y[top[0]] / max(
                y.sum(), 1e-30)
            out["top_share_grew"] = bool(share_grew)
            dominant = y[top[0]] > 3.0 * y[top[1]] or (order[0] == top[0]
                                                       and y[top[0]] > 2.0 * y[top[1]])
            if (grew or (code == TRIP_OUT and share_grew)) and dominant and \
                    out["one_source"] is None:
                out["one_source"] = int(top[0])
        xs = max(e.det[3], 1e-30)
        rose = np.flatnonzero(e.emic / xs > 4.0 * e.offmic)
        out["mics_rose"] = [int(m) for m in rose]
        if code in (TRIP_MIC, TRIP_BAD_INPUT) and channel >= 0:
            out["one_mic"] = int(channel)
        elif len(rose) == 1 and code != TRIP_OUT:    # (the outputs' trip: a source's doing)
            out["one_mic"] = int(rose[0])
        return out

    def describe(self, code, ev) -> str:
        parts = [TRIP_TEXT.get(code, f"trip {code}")]
        if ev["sources_clipped"]:
            parts.append(_names(ev["sources_clipped"], "clipped: sources"))
        if ev["one_source"] is not None and ev.get("output_power_top_db"):
            parts.append(f"source {ev['one_source'] + 1}'s output dominates "
                         f"(+{ev['output_power_top_db']:.1f} dB over the next)")
        elif ev["sources_grew"]:
            parts.append(_names(ev["sources_grew"], "outputs grew: sources"))
        if ev["mics_rose"]:
            parts.append(_names(ev["mics_rose"], "mics rose:"))
        if code == TRIP_BAD_INPUT and ev["one_mic"] is not None:
            parts.append(f"on mic {ev['one_mic'] + 1}")
        return "; ".join(parts)

    def likely_cause(self, code, ev) -> str:
        v = getattr(self.run, "grouping", None)
        if code != TRIP_BAD_INPUT and v is not None and v.kind != "stable":
            return (f"the grouping: its margin is negative ({v.result.worst:+.3g} at "
                    f"{v.result.worst_hz:.1f} Hz), a mode no step fixes"
                    + (", and the run was forced past the pre-flight's refusal"
                       if v.refused else "")
                    + "; split the mics and sources differently (bpc-rt groups suggest)")
        if code == TRIP_BAD_INPUT:
            who = f"mic {ev['one_mic'] + 1}" if ev["one_mic"] is not None else "an input"
            return f"{who} delivers non-finite samples: check its cable, preamp and converter"
        if ev["one_source"] is not None:
            j = ev["one_source"] + 1
            return (f"source {j} alone: its path's sign or gain no longer matches the model "
                    f"(a loudspeaker rewired or its amplifier changed?); check it and "
                    f"re-identify the paths (bpc-rt identify)")
        if ev["one_mic"] is not None:
            return (f"mic {ev['one_mic'] + 1} alone: check it, then re-identify the paths "
                    f"(bpc-rt identify)")
        return ("the whole loop: the step is too large for these paths, or the paths changed "
                "(re-identify them: bpc-rt identify); lower control.step")

    # -- the main thread's duties ---------------------------------------------------
    def note_good(self, k: int, weights_fn, ratio_db: float) -> None:
        """Keep the weights of the best attenuation so far (the rollback target)."""
        if self.recovering is not None or self.final is not None:
            return
        if self.best is None or ratio_db < self.best[1]:
            w = weights_fn()
            if np.all(np.isfinite(w)):
                self.best = (w, ratio_db, float(np.linalg.norm(w)), k * self.B / self.fs)
                self.best_ysrc = self.eng.ysrc.copy()

    def check_output(self, k: int, a_db: float, measure: str) -> None:
        """The main thread's trip on a divergence the callback's limits let through, with
        control on (faded in): the outputs' power against the reference's (long window)
        grew ``output_growth_db`` above its level at the best attenuation since the last
        trip, while the attenuation ``a_db`` fell ``output_error_db`` below that best.
        ``measure`` names the attenuation (each has its own best): ``tick``, the
        detector's long window at every tick (a fast divergence), or ``second``, the
        headline's over the last second (smoother: a slow one, sooner). A healthy run's
        outputs grow while its error falls; a loudspeaker wired backwards (the others
        compensating) drives the outputs up while the error creeps back."""
        if self.recovering is not None or self.final is not None:
            return
        out_db = output_ratio_db(self.eng)
        peak = self.peak.get(measure)
        if peak is None or a_db > peak[0]:
            self.peak[measure] = (float(a_db), out_db)
            return
        grow, fell = out_db - peak[1], peak[0] - a_db
        if grow > self.cfg.output_growth_db and fell > self.cfg.output_error_db:
            self.eng.fade_out(0.01)
            self.eng.counters[C_ADAPT] = 0
            self.trip(k, TRIP_OUT, -1, main=True, extra={
                "outputs_grew_db": round(float(grow), 1),
                "attenuation_fell_db": round(float(fell), 1)})

    def check_weights(self, k: int, weights: np.ndarray, ratio_db: float) -> None:
        """The main thread's own trip: the weights grow without bound, the mics not quieter."""
        if self.best is None or self.recovering is not None or self.final is not None:
            return
        n = float(np.linalg.norm(weights))
        grow = 20.0 * np.log10(max(n, 1e-30) / max(self.best[2], 1e-30))
        if grow > self.cfg.weight_growth_db and ratio_db > -1.0:
            self.eng.fade_out(0.01)
            self.eng.counters[C_ADAPT] = 0
            self.trip(k, TRIP_MAIN, -1, main=True)

    def trip(self, k: int, code: int, channel: int, *, main: bool = False,
             extra: dict | None = None) -> None:
        e = self.eng
        t = k * self.B / self.fs
        kb = int(e.counters[C_TRIP_BLOCK]) if not main else k
        ev = self.evidence(code, channel)
        text = self.describe(code, ev)
        first_clip = int(e.counters[C_FIRST_CLIP])
        clipped_before = bool(e.srcclip.sum() > self.clip_mark.sum()) and first_clip <= kb
        off = e.detp[P_OFF_RATIO]
        at_db = 10.0 * np.log10(max(e.det[D_RATIO_L], 1e-30) / max(off, 1e-30))
        rec = {"t_s": kb * self.B / self.fs, "code": int(code), "reason": text,
               "error_vs_off_db": float(at_db), "step": self.run.step,
               "first_clip_t_s": (first_clip * self.B / self.fs if clipped_before else None),
               **{k2: v for k2, v in ev.items()}, **(extra or {})}
        if extra:
            text += "".join(f"; {n.replace('_db', '').replace('_', ' ')} {v:g} dB"
                            for n, v in extra.items())
            rec["reason"] = text
        self.n_trips += 1
        self.last_trip_t = rec["t_s"]
        self.peak = {}
        trend = getattr(self.run, "trend", None)
        if trend is not None:
            trend.reset()
        if len(self.events) < 200:
            self.events.append(rec)
        self.window.append(t)
        while self.window and self.window[0] < t - self.cfg.trip_window_s:
            self.window.popleft()
        self.log(f"TRIP at t={rec['t_s']:.2f} s: {text} (error {at_db:+.1f} dB vs control "
                 f"off, step {self.run.step:g})")
        cause = (code, ev["one_source"], ev["one_mic"])
        same = (self.last_cause is not None and cause == self.last_cause
                and (ev["one_source"] is not None or ev["one_mic"] is not None))
        self.last_cause = cause
        if self.cfg.on_trip == "stop" or len(self.window) >= self.cfg.max_trips or same:
            many = (f"{len(self.window)} trips in {self.cfg.trip_window_s:g} s"
                    if len(self.window) > 1 else "a trip")
            if same:
                many = "the same trip twice"
            self.final = (f"stopped after {many}: {text}; likely cause: "
                          f"{self.likely_cause(code, ev)}")
            rec["final"] = True
            return
        self.recovering = {"k": k, "code": code, "stage": "muted",
                           "badin": int(e.counters[C_BADIN]), "main": main}

    def poll(self, k: int) -> None:
        """Every tick: new trips from the callback, and the recovery's next stage."""
        e = self.eng
        code = e.tripped()
        if code and self.recovering is None and self.final is None:
            self.trip(k, code, int(e.counters[C_TRIP_CH]))
        r = self.recovering
        if r is None or self.final is not None:
            return
        if r["stage"] == "muted":
            if r["code"] == TRIP_BAD_INPUT and int(e.counters[C_BADIN]) != r["badin"]:
                r["badin"] = int(e.counters[C_BADIN])     # still bad: wait for clean input
                r["k"] = k
                return
            if (k - r["k"]) * self.B / self.fs < self.cfg.resume_s:
                return
            w = self.best[0] if self.best is not None else np.zeros_like(self.run.ctl.weights)
            if r["code"] != TRIP_BAD_INPUT:
                self.run.set_step(self.run.step * self.cfg.step_factor)
                self.step_cap = self.run.step
            e.stage_weights(w)
            r["stage"] = "loading"
            return
        if r["stage"] == "loading" and e.weights_loaded():
            self.clip_mark[:] = e.srcclip
            e.ack_trip()
            e.start_control(self.run.cfg.control.fade_s)
            self.resumed_k = k
            self.log(f"resumed at t={k * self.B / self.fs:.2f} s from the weights of "
                     + (f"t={self.best[3]:.1f} s" if self.best else "zero")
                     + f", step {self.run.step:g}")
            self.recovering = None
