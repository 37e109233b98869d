#!/usr/bin/env python3
"""Every fault a lab will meet, run on one config; a table of what the controller did.

Each row is a real ``bpc-rt control`` process on the loopback card of the given
config (its geometry, channels, grouping; a device config's card is replaced by the
loopback card and its paths by the card's own), with the fault injected by the card
(``loopback.faults``), by a signal, or on the state directory:

    fault | detected after | output growth before (vs best) | over full scale | outcome
    | exit | saved

- *detected after*: from the fault's onset to the first trip, or to the first
  warning that names it (a dead or clipping mic); ``end`` when only the outcome
  says so; ``-`` when nothing was to detect;
- *output growth before*: the sources' summed output power against the
  reference's (the report's ``history.output_ratio_db``), its highest from the
  onset to the detection against its level just before the onset (a fault
  mid-run) or in the first second of control (a fault present from the start);
  *vs best*: against its level at the best attenuation before the detection (a
  slowly converging run's outputs grow well above their first second unfaulted);
- *saved*: checkpoints in the state directory, the report and its picture.

    python tools/fault_matrix.py [--config F] [--duration S] [--only a,b] [--json OUT]

The full-disk and read-only rows need root (a 64 kB tmpfs is mounted for them);
the SIGKILL-on-JACK row needs jackd. Exit 0 when every row behaved (its
``ok`` column), 1 otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
BPC = [sys.executable, "-m", "bpc_rt"]
EMBEDDED = ROOT / "bpc_rt" / "configs" / "loopback.yaml"


# -- one run ------------------------------------------------------------------------------

class Run:
    """One ``bpc-rt control`` process: its config, state directory, report, output."""

    def __init__(self, work: Path, name: str, data: dict, *, duration: float,
                 state_dir: Path | None = None, extra=()):
        self.dir = work / name
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cfg = self.dir / "config.yaml"
        self.cfg.write_text(yaml.safe_dump(data))
        self.state = state_dir or self.dir / "state"
        self.report = self.state / "report.json"
        self.cmd = BPC + ["control", "--config", str(self.cfg), "--state-dir", str(self.state),
                          "--duration", f"{duration:g}", *extra]
        self.lines: list[str] = []
        self.code = None
        self.proc = None

    def start(self):
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        return self

    def wait_for(self, pattern: str, timeout: float = 120.0) -> str | None:
        """Read output lines until one matches ``pattern`` (None at the end or timeout)."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            line = self.proc.stdout.readline()
            if not line:
                return None
            self.lines.append(line.rstrip("\n"))
            if re.search(pattern, line):
                return line
        return None

    def finish(self, timeout: float = 300.0):
        out, _ = self.proc.communicate(timeout=timeout)
        self.lines += out.splitlines()
        self.code = self.proc.returncode
        return self

    def run(self):
        return self.start().finish()

    def rep(self) -> dict:
        try:
            return json.loads(self.report.read_text())
        except (OSError, ValueError):
            return {}

    def saved(self) -> str:
        ck = len(list((self.state / "checkpoints").glob("ckpt-*.npz")))
        parts = [f"{ck} ckpt"]
        parts.append("report" if self.report.exists() else "NO report")
        parts.append("png" if self.report.with_suffix(".png").exists() else "no png")
        return ", ".join(parts)

    def said(self, pattern: str) -> list[str]:
        return [s for s in self.lines if re.search(pattern, s)]


def _merge(data: dict, **sections) -> dict:
    out = json.loads(json.dumps(data))
    for sec, upd in sections.items():
        if isinstance(upd, dict):
            out.setdefault(sec, {}).update(upd)
        else:
            out[sec] = upd
    return out


def _detect(rep: dict, onset: float | None, lines: list[str], warn: str | None = None):
    """(seconds from the onset to the first trip or warning, or 'end'/'-'; output growth
    before it, dB)."""
    trips = rep.get("trips") or []
    t_det = None
    if trips:
        t_det = trips[0]["t_s"]
    if warn:
        for s in lines:
            m = re.match(r"WARNING at t=([0-9.]+) s: " + warn, s)
            if m:
                t_det = float(m.group(1)) if t_det is None else min(t_det, float(m.group(1)))
                break
    h = rep.get("history") or {}
    t, o = h.get("t_s") or [], h.get("output_ratio_db") or []
    growth = vs_best = None
    if onset is not None and t:
        att = h.get("mics_db") or []
        rows = [(a, b, c) for a, b, c in zip(t, o, att, strict=False) if b is not None]
        before = [b for a, b, _ in rows if a <= onset]
        ref = before[-1] if onset > rows[0][0] and before else rows[0][1]
        upto = t_det if t_det is not None else t[-1]
        during = [(a, b, c) for a, b, c in rows if onset <= a <= upto + 1e-9]
        # (None: detected within the second, before the per-second history saw it)
        growth = max(b for _, b, _ in during) - ref if during else None
        if during:     # against the outputs at the best attenuation before the detection
            best = max(during, key=lambda r: r[2])
            vs_best = max(b for a, b, _ in during if a >= best[0]) - best[1]
    if onset is None:
        det = "-"
    elif t_det is None:
        det = "end" if rep.get("outcome") not in (None, "converged", "stopped") else "never"
    else:
        det = f"{max(t_det - onset, 0.0):.1f} s"
    return det, growth, vs_best


# -- the faults -----------------------------------------------------------------------------

def scenarios(base: dict, duration: float):
    """(name, function(work) -> row dict); each function runs its fault."""
    c = base.get("control", {})
    off = float(c.get("off_s", 2.0))
    n_src = _n_sources(base)
    j1, j2 = max(1, n_src // 2), max(1, n_src // 4)
    onset = max(off + 6.0, 8.0)
    long = max(duration, onset + 40.0)

    def row(r: Run, onset_s, want, warn=None, **more):
        rep = r.rep()
        det, growth, vs_best = _detect(rep, onset_s, r.lines, warn)
        ok = want(r, rep)
        return {"detected_after": det, "output_growth_db": growth,
                "output_growth_vs_best_db": vs_best,
                "over_full_scale": rep.get("samples_over_full_scale"),
                "outcome": rep.get("outcome", "-"), "exit": r.code, "saved": r.saved(),
                "ok": bool(ok), **more}

    def healthy(work):
        r = Run(work, "healthy", base, duration=duration).run()
        return row(r, None, lambda r, rep: r.code == 0 and rep.get("outcome") == "converged")

    def flip_start(work, js=(j1,), name="flip-at-start"):
        data = _merge(base, loopback={**base.get("loopback", {}),
                                      "faults": {"flip_sources": list(js)}})
        r = Run(work, name, data, duration=long).run()
        return row(r, off, lambda r, rep: r.code == 3 and rep.get("outcome") == "tripped")

    def flip_mid(work, js=(j1,), name="flip-mid-run"):
        ev = [{"kind": "flip_source", "at_s": onset, "channel": j} for j in js]
        data = _merge(base, loopback={**base.get("loopback", {}), "faults": {"events": ev}})
        r = Run(work, name, data, duration=long).run()
        return row(r, onset, lambda r, rep: r.code in (3, 6)
                   and rep.get("outcome") in ("tripped", "degrading"))

    def event(kind, name, want, warn=None, **ev):
        def go(work):
            if kind == "clip_mic":      # half the mic's own rms with control on: it clips
                probe = Run(work, name + "-probe", base, duration=onset).run().rep()
                ev["level"] = 0.5 * float(probe["rms_on_mics"][ev["channel"] - 1])
            e = {"kind": kind, "at_s": onset, **ev}
            data = _merge(base, loopback={**base.get("loopback", {}),
                                          "faults": {"events": [e]}})
            r = Run(work, name, data, duration=max(duration, onset + 12.0)).run()
            return row(r, onset, want, warn)
        return go

    def sighup_after_trip(work):
        # a loudspeaker wired backwards: a trip, a halved step; then SIGHUP, the file as it was
        data = _merge(base, loopback={**base.get("loopback", {}),
                                      "faults": {"flip_sources": [j1]}})
        r = Run(work, "sighup-after-trip", data, duration=long).start()
        got = r.wait_for(r"^resumed at")
        if got:
            r.proc.send_signal(signal.SIGHUP)
        r.finish()
        rep = r.rep()
        step0 = float(c.get("step", 0.03))
        held = r.said(r"SIGHUP: control.step stays")
        return row(r, off, lambda r, rep: bool(held)
                   and rep.get("step_in_force", 1e9) < step0, step_in_force=rep.get(
                       "step_in_force"), said=held[0] if held else None)

    def diverged_then_warm(work):
        sd = work / "diverged-then-warm" / "state"
        data = _merge(base, loopback={**base.get("loopback", {}),
                                      "faults": {"flip_sources": [j1, j2]}})
        a = Run(work, "diverged-then-warm", data, duration=long, state_dir=sd).run()
        got = row(a, off, lambda r, rep: r.code == 3 and not r.saved().startswith("1"))
        b = Run(work, "diverged-then-warm/b", base, duration=duration, state_dir=sd,
                extra=["--warm-start"]).run()
        loaded = b.rep().get("warm_start")
        got["ok"] = got["ok"] and loaded is None and b.code == 0
        return dict(got, then=f"warm start exit {b.code}, from {loaded or 'zero weights'}")

    def damaged_newest(work):
        sd = work / "damaged-newest" / "state"
        for i in range(2):          # two final checkpoints, the second run warm-started
            Run(work, f"damaged-newest/{i}", base, duration=off + 4.0, state_dir=sd,
                extra=["--warm-start"] if i else []).run()
        files = sorted((sd / "checkpoints").glob("ckpt-*.npz"))
        if len(files) >= 2:
            b = files[-1].read_bytes()
            files[-1].write_bytes(b[: len(b) // 2])
        w = Run(work, "damaged-newest/b", base, duration=off + 3.0, state_dir=sd,
                extra=["--warm-start"]).run()
        named = w.said(r"warm start: skipped .*" + (files[-1].name if files else "x"))
        loaded = w.rep().get("warm_start") or ""
        return row(w, None, lambda r, rep: len(files) >= 2 and bool(named)
                   and loaded.endswith(files[-2].name), said=named[0] if named else None)

    def lock_deleted(work):
        sd = work / "lock-deleted" / "state"
        data = _merge(base, loopback={**base.get("loopback", {}), "paced": True})
        a = Run(work, "lock-deleted", data, duration=0, state_dir=sd).start()
        a.wait_for(r"^t=")
        with contextlib.suppress(OSError):
            (sd / "lock").unlink()
        b = Run(work, "lock-deleted/b", base, duration=off + 3.0, state_dir=sd).run()
        a.proc.send_signal(signal.SIGTERM)
        a.finish()
        refused = b.code == 1 and any("in use by another bpc-rt" in s for s in b.lines)
        return row(a, None, lambda r, rep: refused and r.code == 0,
                   second=f"exit {b.code}" + (" (in use)" if refused else ""))

    def disk(kind):
        def go(work):
            if os.geteuid() != 0:
                return {"ok": None, "outcome": "needs root (tmpfs)"}
            mnt = work / f"{kind}-tmpfs"
            mnt.mkdir(parents=True, exist_ok=True)
            size = "64k" if kind == "full-at-start" else "4m"   # the others: full later
            subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                           check=True)
            try:
                data = _merge(base, service={**base.get("service", {}), "checkpoint_s": 1.0},
                              loopback={**base.get("loopback", {}), "paced": True})
                sd = mnt / "state"
                r = Run(work, kind, data, duration=off + 8.0, state_dir=sd)
                if kind == "full-at-start":
                    sd.mkdir()
                    _fill(mnt)
                elif kind == "read-only-at-start":      # a state directory made before
                    (sd / "checkpoints").mkdir(parents=True)
                    subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
                r.start()
                r.wait_for(rf"^t=\s*{off + 2.0:.1f} s")     # a checkpoint or two written
                if kind == "full-mid-run":
                    _fill(mnt)
                elif kind == "read-only-mid-run":
                    subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
                r.finish()
                warns = r.said(r"WARNING: checkpoint")
                lines = r.said(r"NOT SAVED")
                return row(r, None, lambda r, rep: r.code == 4 and len(warns) <= 1
                           and lines, said=len(lines), warnings=len(warns))
            finally:
                subprocess.run(["umount", "-l", str(mnt)], check=False)
        return go

    return [
        ("sigkill-on-jack", sigkill_on_jack),
        ("healthy", healthy),
        ("flip-at-start", flip_start),
        ("two-flipped-at-start", lambda w: flip_start(w, (j1, j2), "two-flipped-at-start")),
        ("flip-mid-run", flip_mid),
        ("two-flipped-mid-run", lambda w: flip_mid(w, (j1, j2), "two-flipped-mid-run")),
        ("dead-mic", event("dead_mic", "dead-mic", lambda r, rep: "3" in (
            rep.get("excluded_mics") or {}), warn="mic 3 reads almost nothing",
            channel=3)),
        ("clipping-mic", event("clip_mic", "clipping-mic", lambda r, rep: "2" in (
            rep.get("excluded_mics") or {}), warn="mic 2 clips", channel=2)),
        ("nan-burst", event("nan_burst", "nan-burst", lambda r, rep: rep.get("trip_count") == 1
                            and r.code == 0, duration_s=0.1, channel=3)),
        ("stall", event("stall", "stall", lambda r, rep: rep.get("trip_count") == 0
                        and r.code == 0, duration_s=0.5)),
        ("step-x100", event("step_spike", "step-x100", lambda r, rep: r.code == 3
                            and rep.get("samples_over_full_scale") == 0, factor=100)),
        ("sighup-after-trip", sighup_after_trip),
        ("diverged-then-warm-start", diverged_then_warm),
        ("damaged-newest-checkpoint", damaged_newest),
        ("lock-file-deleted", lock_deleted),
        ("full-at-start", disk("full-at-start")),
        ("full-mid-run", disk("full-mid-run")),
        ("read-only-at-start", disk("read-only-at-start")),
        ("read-only-mid-run", disk("read-only-mid-run")),
    ]


def sigkill_on_jack(work) -> dict:
    """SIGKILL of a controller on JACK's dummy driver: how soon its outputs fall silent.

    A probe client records, every period, the loudest sample of the controller's
    output ports (the primary plays from the first block); the controller is killed
    while they play. Silent means every period from the first silent one on."""
    if shutil.which("jackd") is None:
        return {"ok": None, "outcome": "needs jackd"}
    import jack
    import numpy as np

    from bpc_rt.audio.jackd import JackServer, unique_server_name
    from bpc_rt.audio.plant import model_paths
    from bpc_rt.config import load_config
    from bpc_rt.geometry import build_geometry
    from bpc_rt.plan import make_plan
    from bpc_rt.store import save_paths
    cfg_path = ROOT / "configs" / "jack-loopback.yaml"
    cfg = load_config(cfg_path)
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    d = work / "sigkill-on-jack"
    d.mkdir(parents=True, exist_ok=True)
    paths = d / "paths.npz"
    save_paths(paths, model_paths(cfg, geo, plan), fs=plan.fs, block=plan.block, meta={})
    period = cfg.audio.block
    with JackServer(unique_server_name("bpck"), fs=int(cfg.fs), period=period,
                    n_capture=cfg.audio.channels_in, n_playback=cfg.audio.channels_out) as srv:
        probe = jack.Client("probe", servername=srv.name, no_start_server=True)
        ins = [probe.inports.register(f"in_{i}") for i in range(cfg.audio.channels_out)]
        ring = np.zeros((1 << 14, 2))
        n = [0]

        @probe.set_process_callback
        def _process(frames):
            m = max(float(np.abs(p.get_array()).max()) for p in ins)
            ring[n[0] % ring.shape[0]] = (probe.last_frame_time, m)
            n[0] += 1
        probe.activate()
        env = srv.env(os.environ)
        ctl = subprocess.Popen(BPC + ["control", "--config", str(cfg_path), "--paths",
                                      str(paths), "--trust-paths", "--duration", "0"],
                               env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, cwd=ROOT)
        try:
            t_end, wired = time.monotonic() + 120, False
            while time.monotonic() < t_end and not wired:
                outs = probe.get_ports(r"PortAudio.*:out_", is_audio=True, is_output=True)
                if len(outs) >= len(ins):
                    outs.sort(key=lambda p: int(p.name.rsplit("_", 1)[1]))
                    for a, b in zip(outs, ins, strict=False):
                        probe.connect(a, b)
                    wired = True
                time.sleep(0.05)
            time.sleep(1.5)                                 # playing
            playing = float(ring[max(0, n[0] - 20):n[0], 1].max()) if n[0] else 0.0
            t_kill = probe.frame_time
            ctl.kill()
            ctl.wait(10)
            time.sleep(1.0)
        finally:
            if ctl.poll() is None:
                ctl.kill()
                ctl.wait(10)
            probe.deactivate()
            probe.close()
    rows = ring[:min(n[0], ring.shape[0])]
    after = rows[rows[:, 0] >= t_kill]
    loud = np.flatnonzero(after[:, 1] > 0)
    last_loud = after[loud[-1], 0] if loud.size else t_kill - period
    late = (last_loud + period - t_kill) / period        # periods of sound after the kill
    ok = wired and playing > 0 and late <= 1.0 and len(after) > 10
    return {"detected_after": f"{late:.2f} periods", "outcome": "silent" if late <= 1.0
            else "still playing", "exit": ctl.returncode, "ok": bool(ok),
            "said": f"outputs at {playing:.3f} before the kill, silent from "
                    f"{max(late, 0.0):.2f} period(s) after it ({len(after)} periods seen "
                    f"after it)"}


def _fill(mnt: Path) -> None:
    """Fill a small file system to the last byte."""
    with contextlib.suppress(OSError), open(mnt / "filler", "wb") as f:
        while True:
            f.write(b"\0" * 4096)
            f.flush()


def _n_sources(data: dict) -> int:
    sys.path.insert(0, str(ROOT))
    from bpc_rt.config import validate_data
    from bpc_rt.geometry import build_geometry
    return build_geometry(validate_data(data).geometry).n_sources


def _fmt(v, unit=""):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:+.1f}{unit}"
    return str(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, default=EMBEDDED)
    ap.add_argument("--duration", type=float, default=20.0, help="a healthy run's length, s")
    ap.add_argument("--only", help="comma-separated fault names")
    ap.add_argument("--json", type=Path, help="write the rows here")
    ap.add_argument("--keep", type=Path, help="keep every run's files here")
    args = ap.parse_args(argv)
    base = yaml.safe_load(args.config.read_text())
    base.setdefault("control", {})
    base["service"] = {k: v for k, v in (base.get("service") or {}).items()
                       if k not in ("state_dir", "warm_start")}
    base["mode"] = "control"
    # the set-up as configured, on the loopback card, with its own paths
    base.setdefault("audio", {})["backend"] = "loopback"
    base["audio"].pop("device", None)
    base["control"]["paths"] = "from-plant"
    work = args.keep or Path(tempfile.mkdtemp(prefix="bpc-faults-"))
    only = set(args.only.split(",")) if args.only else None
    rows = []
    head = (f"{'fault':<27} {'detected':>9} {'growth':>8} {'vs best':>8} {'>FS':>5} "
            f"{'outcome':<10} {'exit':>4}  {'saved':<24} ok")
    print(f"fault matrix on {args.config} (runs in {work})")
    print(head)
    for name, fn in scenarios(base, args.duration):
        if only and name not in only:
            continue
        t0 = time.monotonic()
        r = fn(work)
        r["fault"], r["wall_s"] = name, time.monotonic() - t0
        rows.append(r)
        ok = {True: "ok", False: "FAIL", None: "n/a"}[r.get("ok")]
        print(f"{name:<27} {r.get('detected_after', '-'):>9} "
              f"{_fmt(r.get('output_growth_db'), ' dB'):>8} "
              f"{_fmt(r.get('output_growth_vs_best_db'), ' dB'):>8} "
              f"{_fmt(r.get('over_full_scale')):>5} {r.get('outcome', '-'):<10} "
              f"{_fmt(r.get('exit')):>4}  {r.get('saved', '-'):<24} {ok}"
              + "".join(f"  {k}={v}" for k, v in r.items() if k in (
                  "said", "then", "second", "step_in_force", "warnings")), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    bad = [r["fault"] for r in rows if r.get("ok") is False]
    print(f"{len(rows)} fault(s), {len(bad)} misbehaved" + (f": {', '.join(bad)}" if bad
                                                           else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
