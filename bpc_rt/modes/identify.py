"""``bpc-rt identify``: measure every secondary path into an FIR filter, and say
loudly when a measurement is bad, and where.

Silence first (each mic's background), then the excitation; least squares
separates simultaneous sources; per-path quality against gates; wiring
checks against the geometry; the model saved atomically with its metadata.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..audio.factory import make_backend
from ..errors import BpcError, ConfigError, PathModelError, Stopped
from ..geometry import build_geometry
from ..hoststeal import steal_note
from ..identification import (condition_over_frequency, make_excitation, path_quality,
                              solve_paths, wiring_checks)
from ..kernels.engine_io import C_BADFRAMES, C_BLOCKS, C_XRUN, N_COUNTERS, io_play_record
from ..progress import Progress
from ..service.state import identify_digest, write_identify_record
from ..signals import make_primary
from ..store import atomic_write_json, save_figure, save_paths
from ..engine import RingReader, audio_thread_first
from ..plan import make_plan

__all__ = ["IdentifyEngine", "IdentifyRun", "previous_identification", "run_identify"]


class IdentifyEngine:
    """Plays the excitation table on the sources and records the error mics.

    The callback's contract is the control engine's (see ``bpc_rt.engine``):
    preallocated arrays, one jitted call, every output sample written.
    """

    def __init__(self, plan, table: np.ndarray, ring_seconds: float = 4.0):
        B = plan.block
        self.plan = plan
        self.table = np.ascontiguousarray(table, dtype=np.float64)
        self.counters = np.zeros(N_COUNTERS, np.int64)
        self.n_slots = max(8, int(np.ceil(ring_seconds * plan.fs / B)))
        self.rec_in = np.ascontiguousarray(plan.mic_in, dtype=np.int64)
        self.rec = np.zeros((self.n_slots, len(self.rec_in), B), np.float32)
        self.muted = False

    def callback(self, indata, outdata, frames, time_info, status) -> None:
        c = self.counters
        if status:
            c[C_XRUN] += 1
        if frames != self.plan.block:
            outdata.fill(0.0)
            c[C_BADFRAMES] += 1
            return
        io_play_record(indata, outdata, self.table, c, self.plan.src_out, self.rec_in, self.rec)
        if self.muted:
            outdata.fill(0.0)

    def blocks_done(self) -> int:
        return int(self.counters[C_BLOCKS])

    def mute(self) -> None:
        """Silence the sources from the next block on (recording goes on)."""
        self.muted = True

    def fade_out(self, seconds: float = 0.0) -> None:
        self.mute()

    def warm_up(self) -> None:
        ind = np.zeros((self.plan.block, self.plan.n_in), np.float32)
        outd = np.zeros((self.plan.block, self.plan.n_out), np.float32)
        self.callback(ind, outd, self.plan.block, None, 0)
        self.counters[:] = 0


class IdentifyRun:
    """The measurement as a supervised run (see ``service.supervisor``)."""

    fade_s = 0.0

    def __init__(self, plan, exc):
        B = plan.block
        self.plan = plan
        self.total_blocks = int(np.ceil(exc.table.shape[1] / B))
        self.engine = IdentifyEngine(plan, exc.table)
        self.engine.warm_up()
        self.y = np.zeros((plan.n_mics, self.total_blocks * B))
        self.ring = RingReader(self.engine.rec, self.engine.blocks_done)
        self.bar = Progress("identify: measuring", self.total_blocks * B / plan.fs, " s",
                            eta=True)
        self.k = 0

    def next_event(self, k):
        return None

    def tick(self, k):
        B = self.plan.block
        first, blk = self.ring.read()
        n = max(0, min(blk.shape[1], self.y.shape[1] - first * B))
        self.y[:, first * B:first * B + n] = blk[:, :n]
        self.k = k
        self.bar.update(min(k, self.total_blocks) * B / self.plan.fs)

    def second(self, k):
        return None

    def finished(self, k):
        return k >= self.total_blocks

    def status(self) -> dict:
        return {"mode": "identifying", "run": "identify",
                "progress": min(1.0, self.k / max(1, self.total_blocks)),
                "xruns": int(self.engine.counters[C_XRUN])}

    def notify_text(self) -> str:
        return f"identifying: {100 * min(1.0, self.k / max(1, self.total_blocks)):.0f} %"

    def checkpoint(self):
        return None

    def reload(self, cfg):
        return ["identification has no live tunables; nothing changed"]


def _record(cfg, geo, plan, exc, svc, backend=None):
    """Run the excitation through the backend under ``svc`` (entered); return the
    recordings (M, N), the backend's description, the xruns, the recorder's lost blocks
    and the host's stolen share. Raises Stopped when a signal stopped it."""
    from ..service.supervisor import Supervisor
    run = IdentifyRun(plan, exc)
    be = backend or make_backend(cfg, geo, plan, make_primary(cfg.signal, plan.fs))
    with audio_thread_first(realtime=cfg.audio.backend == "device"):
        try:
            info = Supervisor(be, run, svc, log=lambda s: None, tick_s=0.25).run_loop()
        finally:
            run.bar.close()
            svc.notify.keepalive()
    if info.signal is not None:
        raise Stopped(f"identification stopped by {info.signal} after "
                      f"{info.blocks * plan.block / plan.fs:.1f} s of "
                      f"{run.total_blocks * plan.block / plan.fs:.1f} s; no paths written")
    return (run.y[:, :exc.table.shape[1]], be.describe(), int(run.engine.counters[C_XRUN]),
            run.ring.lost, info.host_steal_share)


def run_identify(cfg, *, out=None, report=None, strict: bool = False, sofa=None, log=None,
                 backend=None, service=None) -> dict:
    """Identify G_hat (M, J, I) on the configured backend; save it; return the report.

    Under ``service`` (default: one with signal handlers and no state directory)
    the watchdog is fed by every stage's progress, a signal stops the run cleanly
    (:class:`Stopped`, no paths written) and, with a state directory, its
    ``identify.json`` records the identification: ``measuring`` from the start,
    then how it ended.
    """
    from ..service.supervisor import Service
    svc = service or Service(signals=True)
    with svc:
        state_dir = None if svc.state is None else svc.state.path
        record = {"outcome": "measuring", "started": _now(),
                  "pid": os.getpid(), "setup_digest": identify_digest(cfg),
                  "bpc_rt_version": __version__, "paths_file": str(out or cfg.identify.out)}
        if state_dir is not None:
            write_identify_record(state_dir, record)
        try:
            rep = _identify(cfg, svc, out=out, report=report, strict=strict, sofa=sofa,
                            log=log or (lambda s: print(s, flush=True)), backend=backend)
        except BpcError as err:
            outcome = "stopped" if isinstance(err, Stopped) else "failed"
            if state_dir is not None:
                write_identify_record(state_dir, dict(record, outcome=outcome,
                                                      reason=str(err), ended=_now()))
            _status(svc, "stopped", outcome=outcome, reason=str(err))
            raise
        outcome = "weak" if rep["weak"] else "written"
        if state_dir is not None:
            write_identify_record(state_dir, dict(
                rep, outcome=outcome, reason=rep["weak"], started=record["started"],
                ended=_now(), pid=record["pid"], setup_digest=record["setup_digest"]))
        _status(svc, "stopped", outcome=outcome, reason=rep["weak"], paths=rep["paths_file"])
        return rep


def _status(svc, mode: str, **extra) -> None:
    """The state directory's status file and systemd's STATUS= outside the stream:
    ``mode`` solving (the process at work) or stopped."""
    svc.notify.status(f"identify: {mode}" + (f" ({extra['outcome']})" if "outcome" in extra
                                             else ""))
    if svc.state is not None:
        svc.state.write_status({"pid": os.getpid(), "updated_unix": time.time(),
                                "updated": _now(),
                                "life": "stopped" if mode == "stopped" else "running",
                                "mode": mode, "run": "identify", "status_s": svc.status_s,
                                **extra})


def previous_identification(state_dir, cfg) -> str | None:
    """What the state directory says of an earlier identification of this set-up, as
    one line, or None when there is none (then the service may measure).

    The service measures at most once per set-up: whatever ended the last attempt
    (paths written, weak, failed, stopped, or a process killed while it measured),
    neither a restart nor a reboot plays its noise again until a person removes
    the record.
    """
    from ..service.state import IDENTIFY_RECORD, read_identify_record
    rec = read_identify_record(state_dir)
    if rec is None or rec.get("setup_digest") != identify_digest(cfg):
        return None
    where = Path(state_dir) / IDENTIFY_RECORD
    paths = rec.get("paths_file") or cfg.identify.out
    outcome = rec.get("outcome")
    if outcome == "written":
        what = (f"done for this set-up on {rec.get('ended', '?')}: every path passed its "
                f"gates (paths in {paths}"
                + ("" if Path(paths).is_file() else ", now missing") + ")")
    elif outcome == "measuring":
        what = (f"started for this set-up on {rec.get('started', '?')} by process "
                f"{rec.get('pid', '?')}, which never finished (killed, or the machine "
                f"stopped)")
    else:
        what = (f"for this set-up ended {outcome} on {rec.get('ended', '?')}: "
                f"{rec.get('reason') or '?'}")
    return (f"identification {what}; nothing played, so that no restart or reboot plays "
            f"its noise again. Next: mode: control to use the paths, or remove {where} "
            f"and restart to measure again")


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


class _Alive:
    """Called whenever the stages after the stream make progress: feeds the watchdog
    (``Notifier.keepalive``) and refreshes the status every ``status_s``."""

    def __init__(self, svc):
        self.svc = svc
        self.next = 0.0

    def __call__(self) -> None:
        self.svc.notify.keepalive()
        now = time.monotonic()
        if now >= self.next:
            _status(self.svc, "solving")
            self.next = now + self.svc.status_s


def _identify(cfg, svc, *, out, report, strict, sofa, log, backend) -> dict:
    icfg = cfg.identify
    geo = build_geometry(cfg.geometry)
    for note in geo.notes:
        log(note)
    plan = make_plan(cfg, geo)
    I = plan.path_taps
    out = Path(out or icfg.out)
    alive = _Alive(svc)

    def _progress(bar):
        def step(done, total):
            if svc.signals.stop is not None:
                raise Stopped(f"identification stopped by {svc.signals.stop} while solving; "
                              f"no paths written")
            bar.update(done / total)
            alive()
        return step

    try:
        exc = make_excitation(icfg, plan.n_sources, plan.fs, I, plan.block)
    except ValueError as exc_err:
        raise ConfigError([str(exc_err)]) from None
    log(f"identify: {plan.n_sources} sources x {plan.n_mics} mics, I={I}, fs={plan.fs:g} Hz, "
        + (f"card {plan.card_fs:g} Hz (R = {plan.ratio}), " if plan.ratio > 1 else "")
        + f"backend {cfg.audio.backend}; {exc.description}")
    from ..multirate import chain_for
    if plan.ratio > 1:
        log(chain_for(cfg).line())
    t0 = time.perf_counter()
    y, be_info, xruns, lost, steal = _record(cfg, geo, plan, exc, svc, backend)
    t_rec = time.perf_counter() - t0
    alive()
    if lost:
        # blocks the main thread did not read in time: their samples are missing, and the
        # least squares would fit zeros there
        if report:
            atomic_write_json(report, {"paths_file": None, "recorder_lost_blocks": lost,
                                       "xruns": xruns, "backend": be_info,
                                       "host_steal_share": steal})
        raise PathModelError(f"identification lost {lost} recorded block(s) (the main thread "
                             f"fell behind the card's {plan.block}-frame blocks: another "
                             f"load on this machine?); {out} not written: run it again")
    s0, s1 = exc.silence
    skip = min(s1 - s0 - 1, 4 * plan.block + I)  # let the card settle
    bg = np.mean(y[:, s0 + skip:s1] ** 2, axis=1)
    bar = Progress("identify: solving", 1.0, eta=True)
    solver: list = []
    try:
        g, per_rep, residual, power = solve_paths(exc.table, y, exc.segments, I,
                                                  plan.n_sources, reg=icfg.regularisation,
                                                  info=solver, progress=_progress(bar))
    finally:
        bar.close()
    t_solve = time.perf_counter() - t0 - t_rec
    x_rms = np.array([np.sqrt(np.mean(np.concatenate(
        [exc.table[j, sg.start:sg.stop] for sg in exc.segments if j in sg.sources]) ** 2))
        for j in range(plan.n_sources)])
    q = path_quality(g, per_rep, x_rms, bg, residual, power)
    alive()
    fl = cfg.loopback.faults
    if cfg.audio.backend == "loopback" and not any(
            getattr(fl, f) for f in ("swap_mics", "swap_sources", "dead_mics", "dead_sources",
                                     "flip_mics", "flip_sources")):
        # the simulated card knows its true paths: say how close the estimate came
        from ..audio.plant import model_paths
        from ..identification import misalignment_db
        truth = model_paths(cfg, geo, plan)
        if cfg.loopback.plant_speed_of_sound in (None, cfg.acoustics.speed_of_sound):
            q["misalignment_vs_plant_db"] = misalignment_db(g, truth)
        alive()
    freq, cond = condition_over_frequency(g, plan.fs)
    from ..acoustics.margin import identify_summary
    margin_rep, margin_fine, margin_line = identify_summary(cfg, g, plan)
    alive()
    findings = wiring_checks(g, geo, dead_db=icfg.dead_db)
    dead = {(f["kind"], c) for f in findings if f["kind"].startswith("dead")
            for c in f["channels"]}
    gates = _gates(q, icfg, dead)
    meta = {
        "bpc_rt_version": __version__,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "fs": plan.fs, "block": plan.block, "path_taps": I,
        "channels": plan.describe(),
        "groups": [[[int(v) + 1 for v in m], [int(v) + 1 for v in s]] for m, s in plan.groups],
        "mic_positions_m": geo.mics, "source_positions_m": geo.sources,
        "primary_positions_m": geo.primary,
        "excitation": {"kind": icfg.excitation, "level": icfg.level,
                       "duration_s": icfg.duration_s, "repetitions": icfg.repetitions,
                       "silence_s": icfg.silence_s, "description": exc.description},
        "backend": be_info,
        "quality": {k: v for k, v in q.items()},
        "background_power": bg,
        "xruns": xruns,
        "host_steal_share": steal,
        "weak": _weakness(gates, findings, q, I),
    }
    rep = {**meta, "paths_file": str(out), "findings": findings, "gates": gates,
           "condition": {"frequency_hz": freq, "cond": cond},
           "grouping_margin": margin_rep,
           "recorder_lost_blocks": lost, "measure_s": t_rec, "solve_s": t_solve,
           "solver": solver,
           "strict": strict}
    _print_summary(log, q, gates, findings, cond, freq, xruns, steal)
    log(margin_line)
    bad = bool(gates["failures"] or findings)
    if strict and bad:
        if report:
            atomic_write_json(report, {**rep, "paths_file": None})
        raise PathModelError(f"identification failed its checks ({len(gates['failures'])} "
                             f"path gate(s), {len(findings)} wiring finding(s)); "
                             f"{out} not written" + (f"; see {report}" if report else ""))
    save_paths(out, g, fs=plan.fs, block=plan.block, meta=meta)
    alive()
    written = [str(out)]
    png = out.with_suffix(".png")
    if _plot(g, q, freq, cond, png, plan, margin=margin_fine):
        written.append(str(png))
    alive()
    if icfg.sofa if sofa is None else sofa:
        from ..sofa import write_sofa
        sofa = out.with_suffix(".sofa")
        write_sofa(sofa, g, fs=plan.fs, mics=geo.mics, sources=geo.sources,
                   title="bpc-rt secondary paths",
                   comment=exc.description)
        written.append(str(sofa))
        alive()
    if report:  # after the paths file it names: a kill between the two leaves no lie
        written.append(str(report))
        rep["written"] = written
        atomic_write_json(report, rep)
    if meta["weak"]:
        log(f"WEAK: {out} holds paths below their gates ({meta['weak']}); control refuses "
            f"it unless --accept-weak-paths")
    log("wrote " + ", ".join(written))
    rep["written"] = written
    return rep


def _weakness(gates, findings, q, n_taps) -> str | None:
    """Why these paths are weak, in a few words (None: they pass every check)."""
    why = []
    if gates["failures"]:
        why.append(f"{len(gates['failures'])} path(s) below their gates")
    if findings:
        why.append(f"{len(findings)} wiring finding(s)")
    late = int(np.max(q["delay"])) if np.size(q["delay"]) else 0
    if late + 2 > n_taps:
        why.append(f"a main peak at tap {late} of {n_taps}")
    return "; ".join(why) or None


def _gates(q, icfg, dead) -> dict:
    fails = []
    M, J = q["snr_db"].shape
    dead_m = {c - 1 for k, c in dead if k == "dead mic"}
    dead_s = {c - 1 for k, c in dead if k == "dead source"}
    for m in range(M):
        for j in range(J):
            if m in dead_m or j in dead_s:
                continue
            why = []
            if q["snr_db"][m, j] < icfg.min_snr_db:
                why.append(f"SNR {q['snr_db'][m, j]:.1f} dB < {icfg.min_snr_db:g}")
            rp = q["repeat_db"][m, j]
            if np.isfinite(rp) and rp > icfg.max_repeat_db:
                why.append(f"repeatability {rp:.1f} dB > {icfg.max_repeat_db:g}")
            if why:
                fails.append({"mic": m + 1, "source": j + 1, "why": "; ".join(why)})
    for m in range(M):
        if q["residual_db"][m] > icfg.max_residual_db and m not in dead_m:
            fails.append({"mic": m + 1, "source": None,
                          "why": f"model leaves {q['residual_db'][m]:.1f} dB of the recording "
                                 f"unexplained > {icfg.max_residual_db:g} (nonlinear, "
                                 f"time-varying, or longer than I taps)"})
    return {"min_snr_db": icfg.min_snr_db, "max_repeat_db": icfg.max_repeat_db,
            "max_residual_db": icfg.max_residual_db, "failures": fails}


def _print_summary(log, q, gates, findings, cond, freq, xruns, steal):
    snr = q["snr_db"]
    rp = q["repeat_db"]
    if "misalignment_vs_plant_db" in q:
        mis = q["misalignment_vs_plant_db"]
        log(f"loopback: misalignment against the plant's true paths: worst {mis.max():.1f} dB, "
            f"median {np.median(mis):.1f} dB")
    rep_txt = (f"repeatability worst {np.nanmax(rp):.1f} dB" if np.isfinite(rp).any()
               else "repeatability n/a (one repetition)")
    log(f"paths: SNR min {np.nanmin(snr):.1f} dB, median {np.nanmedian(snr):.1f} dB; "
        f"{rep_txt}; main-peak delay "
        f"{int(q['delay'].min())}-{int(q['delay'].max())} samples; "
        f"unexplained residual max {np.max(q['residual_db']):.1f} dB; "
        f"condition of G_hat max {np.max(cond):.3g} ({freq[np.argmax(cond)]:.0f} Hz); "
        f"xruns {xruns}" + steal_note(steal))
    for f in findings:
        log(f"WIRING: {f['message']}. Likely fix: {f['fix']}.")
    fails = gates["failures"]
    if fails:
        shown = "; ".join(f"mic {f['mic']}" + (f" <- source {f['source']}" if f["source"]
                                               else "") + f": {f['why']}" for f in fails[:10])
        log(f"GATES: {len(fails)} path(s) below their gates: {shown}"
            + (" ..." if len(fails) > 10 else ""))
    if not fails and not findings:
        log("all paths pass their gates; wiring matches the geometry")


def _plot(g, q, freq, cond, path: Path, plan, margin=None) -> bool:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(1, 3 if margin is None else 4,
                           figsize=(15 if margin is None else 20, 4.6), dpi=100)
    M, J = q["energy_db"].shape
    ext = (0.5, J + 0.5, M + 0.5, 0.5)
    im = ax[0].imshow(q["energy_db"], cmap="viridis", extent=ext, aspect="auto")
    ax[0].set_title("path energy (dB)")
    fig.colorbar(im, ax=ax[0])
    im = ax[1].imshow(q["delay"], cmap="magma", extent=ext, aspect="auto")
    ax[1].set_title("main-peak delay (samples)")
    fig.colorbar(im, ax=ax[1])
    for a in ax[:2]:
        a.set_xlabel("source")
        a.set_ylabel("error mic")
    ax[2].semilogy(freq, cond)
    ax[2].set_xlabel("frequency (Hz)")
    ax[2].set_title("condition number of G_hat(f)")
    ax[2].grid(True, alpha=0.3)
    if margin is not None:
        ax[3].plot(margin.frequency_hz, margin.margin)
        ax[3].axhline(0.0, color="k", lw=0.8)
        ax[3].set_yscale("symlog", linthresh=1e-3)
        ax[3].set_xlabel("frequency (Hz)")
        ax[3].set_ylabel("min Re(eig) / max Re(eig)")
        ax[3].set_title(f"grouping margin, {len(plan.groups)} group(s) (< 0: diverges)")
        ax[3].grid(True, alpha=0.3)
    fig.suptitle(f"secondary paths: {M} mics x {J} sources, I = {g.shape[-1]}, "
                 f"fs = {plan.fs:g} Hz")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return True
