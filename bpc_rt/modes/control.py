"""``bpc-rt control``: the run (:mod:`~bpc_rt.modes.control_run`) on a backend under
the service supervisor, then the end's writes and the report.

:func:`run_control` builds the run, the backend and the supervisor, which drains
the callback's ring, keeps the status file and checkpoints and, at the end or on
SIGTERM/SIGINT, fades out; then the final checkpoint, the report JSON, the weights
and the plot, each failure one ``NOT SAVED:`` line (exit 4).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..audio.factory import make_backend
from ..errors import BpcError, ConfigError, Degrading, NotSaved, SafetyTrip
from ..geometry import build_geometry
from ..hoststeal import steal_note
from ..plots import write_control_plot
from ..service.state import BAD_OUTCOMES, array_sha256, config_digest, file_sha256
from ..service.supervisor import Service, Supervisor
from ..store import atomic_write_json
from ..engine import audio_thread_first, xrun_causes_text
from ..multirate import margin_for, margin_line
from ..plan import make_plan
from .control_run import ControlResult, ControlRun, build_controller, load_model
from .report import build_report, outcome, reproduction_fields, save_weights

__all__ = ["ControlResult", "ControlRun", "run_control", "build_controller", "load_model",
           "service_for"]


def _xrun_causes(rep: dict) -> str:
    """`` (work 0, not running 3, late wake 1)``: the xruns by cause, or nothing."""
    causes = rep.get("xrun_causes") or {}
    if not rep["xruns"] or not any(causes.values()):
        return ""
    return f" ({xrun_causes_text(causes)})"


def service_for(cfg, *, state_dir=None, config_path=None, signals=True) -> Service:
    """The Service of a run: the state directory from ``state_dir`` or ``service.state_dir``."""
    sv = cfg.service
    return Service(state_dir=state_dir or sv.state_dir, keep=sv.keep_checkpoints,
                   checkpoint_s=sv.checkpoint_s, status_s=sv.status_s,
                   config_path=config_path, signals=signals)


def run_control(cfg, *, paths=None, duration=None, report=None, out=None, backend=None,
                state_dir=None, warm_start=None, config_path=None, service=None,
                force=False, target=None, trust_paths=False, accept_weak_paths=False,
                plot_at_stop: str = "background") -> ControlResult:
    """Run the control loop on the configured backend; return (and write) the report.

    With a state directory (``state_dir`` or ``service.state_dir``) the weights
    are checkpointed there and a status file is kept; ``warm_start`` (or
    ``service.warm_start``) starts from the newest matching checkpoint. SIGTERM
    or SIGINT stop the run cleanly (fade out, checkpoint, report); SIGHUP
    re-reads ``config_path``. ``plot_at_stop``: how a run stopped by a signal draws its
    picture (``plots.write_control_plot``'s ``when_stopped``).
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
            if svc.state.checkpoints():
                warm = svc.state.newest_matching(config_digest=digest, paths_sha256=sha,
                                                 log=out)
                if warm is None:
                    out(f"warm start: no usable checkpoint in {svc.state.ckpt_dir}; starting "
                        f"from zero weights")
            else:           # the first start of a service: nothing learnt yet
                out(f"warm start: no checkpoint yet in {svc.state.ckpt_dir}; starting from "
                    f"zero weights")
        run = ControlRun(cfg, paths=paths, duration=duration, log=out, warm=warm, force=force,
                         target=target, trust_paths=trust_paths,
                         accept_weak_paths=accept_weak_paths)
        plan, c = run.plan, cfg.control
        be = backend or make_backend(cfg, run.geo, plan, run.primary,
                                     card_primary=run.card_primary)
        out(f"control: {plan.n_mics} mics x {plan.n_sources} sources in {len(plan.groups)} "
            f"group(s), I={run.g_hat.shape[-1]}, L={c.filter_taps}, fs={plan.fs:g} Hz, "
            + (f"card {plan.card_fs:g} Hz (R = {plan.ratio}), " if plan.ratio > 1 else "")
            + f"block {plan.block}, {cfg.signal.kind} ({run.primary.description}), backend "
            f"{be.name}; paths {run.model_label}"
            + ("; until stopped" if run.total_blocks is None else ""))
        chain = getattr(be, "chain", None)
        if chain is not None:
            out(chain.line())
        margin = margin_for(cfg, run.geo, be)
        out(margin_line(margin))
        if not getattr(be, "realtime", True):
            out("the loopback card is unpaced: the stream runs as fast as the CPU allows, "
                "ahead of the clock (loopback.paced: true plays it in real time)")
        if warm is not None:
            out(f"warm start from {warm['path']} (saved {warm.get('date', '?')}, "
                f"{warm.get('mean_attenuation_mics_db', float('nan')):.1f} dB, step "
                f"{warm.get('step', float('nan')):g})")
        sup = Supervisor(be, run, svc, log=out, reload=load_config)
        with audio_thread_first(realtime=cfg.audio.backend == "device"):
            info = sup.run_loop()
        run.engine.stop_control()
        # a stop before control began measured nothing with control on: its figures are NaN
        began = run.on_win.filled > 0
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            rep = build_report(cfg, plan, run.engine, run.primary, run.off_win.get(),
                               run.on_win.get(), run.model_label,
                               duration_done=info.blocks * plan.block / plan.fs,
                               wall=info.wall_s,
                               stream_s=info.stream_blocks * plan.block / plan.fs,
                               warm_s=run.warm_s, lost=run.ring.lost, backend=be.describe(),
                               tripped=run.tripped, g_hat=run.g_hat,
                               excluded=run.excluded_mics())
        # the watchdog, through the report and the plot of a run that ended by itself (after
        # STOPPING=1 systemd's stop timeout applies, and no ping is due)
        alive = (lambda: None) if info.signal else svc.notify.keepalive
        alive()
        rep["host_steal_share"] = info.host_steal_share
        rep["rates"] = {"fs": plan.fs, "card_fs": plan.card_fs or plan.fs, "ratio": plan.ratio,
                        "chain": chain.describe() if chain is not None else None}
        rep["causality"] = margin_for(cfg, run.geo, be)
        rep["stopped_by"] = info.signal
        rep["warm_start"] = None if warm is None else warm["path"]
        rep["step_in_force"] = run.step
        rep["trips"] = run.safety.events
        rep["suspect_mics"] = sorted(m + 1 for m in run.silent_mics)
        rep["clipping_mics"] = {str(m + 1): v for m, v in sorted(run.clipping_mics.items())}
        rep["history"] = run.history.to_dict()
        rep["trip_count"] = run.safety.n_trips
        outcome(rep, run, info)
        if not began:
            rep["outcome_reason"] = ((rep["outcome_reason"] or "") + " before control began: "
                                     "nothing measured with control on").strip()
        if target is not None:
            reproduction_fields(rep, target)
        saves = _EndWrites(out)
        # in order of value: the weights (a warm start's), the report, then the picture
        if svc.state is not None:
            got = run.checkpoint(outcome=rep["outcome"])
            if got is None and run.off_power is not None:
                out(f"no final checkpoint: the run ended {rep['outcome']}"
                    + ("" if rep["outcome"] in BAD_OUTCOMES else
                       f" with the mics at {run.a_mics:.1f} dB")
                    + "; its weights are no warm start (the older checkpoints stay)")
            elif got is not None:
                saved = saves.attempt("checkpoint", lambda: svc.state.save_checkpoint(
                    got[0], meta=got[1]))
                if saved is not None:
                    info.checkpoint = str(saved)
        stopped_plot = plot_at_stop if info.signal else "draw"
        targets = [Path(report)] if report else []
        if svc.state is not None:
            targets.append(svc.state.path / "report.json")
        wrote = [t for t in targets
                 if saves.attempt(f"report {t}", lambda t=t: atomic_write_json(t, rep))]
        if report:
            wpath = Path(report).with_suffix(".weights.npz")
            if saves.attempt(f"weights {wpath}", lambda: save_weights(wpath, run.ctl, rep)):
                out(f"wrote {report} and {wpath}" if Path(report) in wrote
                    else f"wrote {wpath}")
        for t in wrote[:1]:       # the picture beside the first report written
            saves.attempt(f"plot {t.with_suffix('.png')}", lambda t=t: write_control_plot(
                rep, t, log=out, when_stopped=stopped_plot, strict=True))
        alive()
        extra = {"outcome": rep["outcome"], "outcome_reason": rep.get("outcome_reason"),
                 "not_saved": saves.failed}
        if not sup.finish(final_checkpoint=False, extra=extra) and saves.failed:
            out("the status file could not say so either")
        if info.checkpoint:
            out(f"checkpoint {info.checkpoint}")
        names = plan.interior_names
        out(f"OUTCOME: {rep['outcome']}" + (f": {rep['outcome_reason']}"
                                             if rep.get("outcome_reason") else ""))
        if not began:
            out(f"attenuation: none measured (stopped {rep['duration_s']:.1f} s into the run, "
                f"before control began at {cfg.control.off_s:g} s"
                + (f"; stopped by {info.signal} in {info.stop_s:.2f} s)" if info.signal
                   else ")"))
        else:
            out(f"attenuation: error mics {rep['mean_attenuation_mics_db']:.1f} dB (mean, "
                f"broadband)" + (f", {rep['tone']['mean_attenuation_mics_db']:.1f} dB at "
                                 f"{rep['tone']['frequency_hz']:g} Hz" if rep["tone"] else "")
                + (" (left out: " + ", ".join(f"mic {m} {why}" for m, why in
                                               rep["excluded_mics"].items()) + ")"
                   if rep["excluded_mics"] else "")
                + "; interior: "
                + ", ".join(f"{nm} {a:.1f} dB" for nm, a in
                            zip(names, rep["attenuation_interior_db"], strict=True))
                + f"; xruns {rep['xruns']}" + _xrun_causes(rep)
                + f"; callback median {rep['callback_ms']['median']:.3f} ms, "
                f"p99.9 {rep['callback_ms']['p999']:.3f} ms (CPU "
                f"{rep['callback_ms']['cpu']['p999']:.3f}) of {rep['block_period_ms']:.2f} ms"
                + steal_note(rep["host_steal_share"])
                + (f"; stopped by {info.signal} in {info.stop_s:.2f} s" if info.signal else ""))

    # a signal's stop is clean whatever the outcome (the report and the status carry it)
    where = (f"; control stopped after {info.blocks * plan.block / plan.fs:.1f} s"
             + (f", report in {report}" if report and not saves.failed else ""))
    if rep["outcome"] in ("tripped", "diverged") and not info.signal:
        raise SafetyTrip(f"{rep['outcome']}: {rep['outcome_reason']}{where}")
    if saves.failed:
        raise NotSaved(f"the run ended ({rep['outcome']}) but could not save: "
                       + "; ".join(saves.failed))
    if rep["outcome"] == "degrading" and not info.signal:
        raise Degrading(f"degrading: {rep['outcome_reason']}{where}")
    return ControlResult(report=rep, lines=list(run.lines))


class _EndWrites:
    """The end of a run's writes: each failure is one line naming the file and the cause,
    and the next write is still attempted."""

    def __init__(self, log):
        self.log = log
        self.failed: list[str] = []

    def attempt(self, what: str, write):
        """``write()``'s result (True when it returns None), or None when it failed."""
        try:
            got = write()
        except OSError as exc:
            why = exc.strerror or str(exc)
        except BpcError as exc:
            why = str(exc)
        else:
            return True if got is None else got
        self.failed.append(f"{what}: {why}")
        self.log(f"NOT SAVED: {what}: {why}")
        return None
