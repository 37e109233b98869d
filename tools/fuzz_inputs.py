#!/usr/bin/env python
"""Run malformed (and a few valid) configs, path files and arguments through the CLI.

Usage: ``python tools/fuzz_inputs.py [--only SUBSTRING ...] [--json FILE] [--jobs N]``

Every case runs ``python -m bpc_rt ...`` in a subprocess under a 4 GB
address-space limit (RLIMIT_AS) and a 20 s timeout, in a folder of its own,
and prints: exit code, stderr line count, whether a traceback appeared,
whether an output file was left behind, and whether the case passed. A bad
input passes when it exits 1 (2 for argparse usage) with one line on stderr
(the argparse usage line aside) that names what is wrong, with no traceback
and no new file; a valid one passes when it exits 0. A summary follows.

The cases themselves live in :func:`cases` so that the test suite can run a
short selection of them (tests/test_fuzz_inputs.py).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
AS_LIMIT = 4 << 30
TIMEOUT_S = 20.0

#: a small loopback set-up: every valid run of this tool finishes in seconds
SMALL = """\
fs: 2048
geometry: {n_mics: 6, mic_layout: fibonacci, sphere_radius: 0.3, source_radius: 0.6}
audio: {backend: loopback, block: 32}
control: {duration_s: 4, off_s: 1, fade_s: 0.2, measure_s: 1}
identify: {duration_s: 2, silence_s: 0.5, repetitions: 2}
"""


@dataclass
class Case:
    """One run: ``argv`` after ``bpc-rt``; ``{dir}`` is the case's folder.

    expect : "refuse" or "ok"
    names : a substring the error line must contain (the field, file or argument)
    files : name -> str (YAML text) or callable(path) writing the file
    """
    name: str
    argv: list
    expect: str = "refuse"
    names: str = ""
    files: dict = field(default_factory=dict)
    quick: bool = False   # fails before any heavy work: kept in the test suite


def _small(extra: str = "") -> str:
    return SMALL + extra


def _with(section_yaml: str) -> str:
    """SMALL with some top-level sections replaced (YAML keys must stay unique)."""
    base = {line.split(":", 1)[0]: line for line in SMALL.splitlines()}
    for line in section_yaml.strip().splitlines():
        base[line.split(":", 1)[0]] = line
    return "\n".join(base.values()) + "\n"


def _paths_writer(mutate=None, *, meta_mutate=None, raw=None):
    """A writer of a paths file for SMALL, from the simulated plant, then damaged."""
    def write(path: Path):
        if raw is not None:
            raw(path)
            return
        from bpc_rt.audio.plant import model_paths
        from bpc_rt.config import loads_config
        from bpc_rt.geometry import build_geometry
        from bpc_rt.plan import make_plan
        cfg = loads_config(SMALL)
        geo = build_geometry(cfg.geometry)
        plan = make_plan(cfg, geo)
        g = model_paths(cfg, geo, plan)
        meta = {"fs": plan.fs, "block": plan.block, "path_taps": plan.path_taps,
                "channels": plan.describe(), "mic_positions_m": geo.mics.tolist(),
                "source_positions_m": geo.sources.tolist(), "weak": None}
        arrays = {"g_hat": g, "fs": plan.fs, "block": plan.block,
                  "format": "bpc-rt-paths/1"}
        if mutate:
            arrays = mutate(arrays) or arrays
        if meta_mutate:
            meta = meta_mutate(meta)
        if meta is not None and "meta" not in arrays:
            arrays["meta"] = json.dumps(meta)
        np.savez(path, **arrays)
    return write


def _set(d, **kv):
    d = dict(d)
    d.update(kv)
    return d


def _drop(d, *keys):
    return {k: v for k, v in d.items() if k not in keys}


def _alias_bomb() -> str:
    lines = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for prev, name in zip("abcdefgh", "bcdefghi", strict=True):
        lines.append(f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def cases() -> list[Case]:
    C = Case
    v = ["config", "validate", "{dir}/c.yaml"]
    ctl = ["control", "--config", "{dir}/c.yaml"]
    idf = ["identify", "--config", "{dir}/c.yaml", "--out", "{dir}/out/p.npz"]
    frq = ["simulate", "freq", "--config", "{dir}/c.yaml", "--out", "{dir}/out"]
    withp = ["control", "--config", "{dir}/c.yaml", "--paths", "{dir}/p.npz", "--duration", "3"]
    out = [
        # --- numbers ---
        C("fs nan", v, names="fs", files={"c.yaml": _with("fs: .nan")}, quick=True),
        C("speed_of_sound nan", ctl, names="acoustics.speed_of_sound",
          files={"c.yaml": _small("acoustics: {speed_of_sound: .nan}")}, quick=True),
        C("snr_db nan", ctl, names="loopback.snr_db",
          files={"c.yaml": _small("loopback: {snr_db: .nan}")}),
        C("azimuth nan", frq, names="geometry.primary.azimuth_deg",
          files={"c.yaml": "geometry: {primary: {azimuth_deg: .nan}}\n"}, quick=True),
        C("fade_s nan", ctl, names="control.fade_s",
          files={"c.yaml": _with("control: {fade_s: .nan}")}),
        C("step inf", v, names="control.step", files={"c.yaml": _with("control: {step: .inf}")}),
        C("leakage nan", v, names="control.leakage",
          files={"c.yaml": _with("control: {leakage: .nan}")}),
        C("position inf", v, names="geometry.primary.position",
          files={"c.yaml": "geometry: {primary: {position: [5, -.inf, 0]}}\n"}),
        C("huge integer", v, names="fs", files={"c.yaml": "fs: 1" + "0" * 500 + "\n"}),
        C("fs 1.0e6", v, names="fs", files={"c.yaml": "fs: 1.0e6\n"}, quick=True),
        C("duplicate fs", ctl, names="'fs' given twice",
          files={"c.yaml": "fs: 2048\n" + SMALL.replace("fs: 2048\n", "fs: 1000\n")},
          quick=True),
        C("duplicate nested key", v, names="'n_mics' given twice",
          files={"c.yaml": "geometry:\n  n_mics: 6\n  mic_layout: fibonacci\n  n_mics: 12\n"}),
        C("alias bomb", ctl, names="aliases", files={"c.yaml": _alias_bomb()}, quick=True),
        C("recursive alias", v, names="itself", files={"c.yaml": "geometry: &g {groups: [*g]}\n"}),
        C("5 MB list", v, names="too large",
          files={"c.yaml": "geometry:\n  interior_mics: ["
                 + ", ".join(["{name: x}"] * 500_000) + "]\n"}),
        C("python tag", v, names="not valid YAML",
          files={"c.yaml": "fs: !!python/object/apply:os.system ['true']\n"}),
        C("binary garbage", v, names="c.yaml",
          files={"c.yaml": lambda p: p.write_bytes(bytes(range(256)) * 4)}),
        C("top-level list", v, names="must be a mapping", files={"c.yaml": "- 1\n- 2\n"}),
        C("tab indentation", v, names="line", files={"c.yaml": "geometry:\n\tn_mics: 6\n"}),
        C("config is a directory", ["config", "validate", "{dir}"], names="directory"),
        C("no such config", ["config", "validate", "{dir}/none.yaml"], names="no such file",
          quick=True),
        C("typo in a key", v, names="did you mean 'sphere_radius'",
          files={"c.yaml": "geometry: {sphere_radus: 0.3}\n"}, quick=True),
        C("n_mics a string", v, names="geometry.n_mics",
          files={"c.yaml": "geometry: {n_mics: thirty, mic_layout: fibonacci}\n"}),
        C("fmax below fmin", frq, names="simulate.freq.fmax",
          files={"c.yaml": "simulate: {freq: {fmin: 500, fmax: 100}}\n"}),
        C("tone above nyquist", v, names="signal.frequency_hz",
          files={"c.yaml": _small("signal: {frequency_hz: 1500}")}),
        C("wav missing", v, names="signal.wav",
          files={"c.yaml": _small("signal: {kind: wav, wav: /nonexistent.wav}")}),
        # --- sizes ---
        C("block 8192", ctl, names="audio.block", files={"c.yaml": "audio: {block: 8192}\n"}),
        C("path_taps 65536, block 8192", ctl, names="control.path_taps",
          files={"c.yaml": "audio: {block: 8192}\ncontrol: {path_taps: 65536}\n"}),
        C("n_mics 4096", ctl, names="geometry.n_mics",
          files={"c.yaml": "geometry: {n_mics: 4096, mic_layout: fibonacci}\n"}, quick=True),
        C("ir_taps 1M", ctl, names="acoustics.ir_taps",
          files={"c.yaml": "acoustics: {ir_taps: 1048576, ir_fft_size: 1048576}\n"},
          quick=True),
        C("channel 1000001", ctl, names="audio.inputs.error_mics",
          files={"c.yaml": 'audio: {inputs: {error_mics: "1000001-1000030"}}\n'}),
        C("channel 8000 on loopback", ctl, names="audio",
          files={"c.yaml": _with('audio: {backend: loopback, block: 32, inputs: '
                                 '{error_mics: "7995-8000"}, outputs: {sources: "7995-8000"}}\n'
                                 'acoustics: {ir_taps: 4096, ir_fft_size: 8192}')}),
        C("filter_taps 65536", ctl, names="control.filter_taps",
          files={"c.yaml": "control: {filter_taps: 65536}\n"}),
        C("observation_points 200000", frq, names="geometry.observation_points",
          files={"c.yaml": "geometry: {observation_points: 200000}\n"}),
        C("identify 4096 mics", idf, names="geometry.n_mics",
          files={"c.yaml": "geometry: {n_mics: 1024, mic_layout: fibonacci}\n"}),
        # --- between fields ---
        C("12 mics, 30-channel groups", v, names="geometry.groups",
          files={"c.yaml": "geometry:\n  n_mics: 12\n  mic_layout: fibonacci\n  groups:\n"
                 "    - {mics: '1-15', sources: '1-15'}\n"
                 "    - {mics: '16-30', sources: '16-30'}\n"}, quick=True),
        C("mics in no group", v, names="geometry.groups",
          files={"c.yaml": "geometry: {groups: [{mics: '1-16', sources: '1-30'}]}\n"}),
        C("path_taps 40", ctl, names="control.path_taps",
          files={"c.yaml": "control: {path_taps: 40}\n"}, quick=True),
        C("latency longer than path_taps", v, names="control.path_taps",
          files={"c.yaml": "loopback: {latency_blocks: 8}\n"}),
        C("channel beyond channels_in", v, names="audio.channels_in",
          files={"c.yaml": _with("audio: {backend: loopback, block: 32, channels_in: 4}")}),
        # --- path files ---
        C("paths all zero", withp, names="all zero",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              lambda a: _set(a, g_hat=np.zeros_like(a["g_hat"])))}),
        C("paths scaled 1e30", withp, names="p.npz",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              lambda a: _set(a, g_hat=a["g_hat"] * 1e30))}),
        C("paths with nan", withp, names="NaN",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              lambda a: _set(a, g_hat=np.where(np.arange(a["g_hat"].size).reshape(
                  a["g_hat"].shape) == 7, np.nan, a["g_hat"])))}),
        C("paths int dtype", withp, names="dtype int64",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              lambda a: _set(a, g_hat=(a["g_hat"] * 1000).astype(np.int64)))}, quick=True),
        C("paths string dtype", withp, names="dtype",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              lambda a: _set(a, g_hat=a["g_hat"].astype(str)))}),
        C("paths plain text", withp, names="not a bpc-rt secondary-path file",
          files={"c.yaml": SMALL, "p.npz": lambda p: p.write_text("1 2 3\n4 5 6\n")},
          quick=True),
        C("paths .npy", withp, names="not a bpc-rt secondary-path file",
          files={"c.yaml": SMALL, "p.npz": lambda p: np.save(open(p, "wb"), np.ones(3))}),
        C("paths pickled meta", withp, names="Python objects",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              lambda a: _set(a, meta=np.array([{"x": 1}], dtype=object)),
              meta_mutate=lambda m: None)}),
        C("paths without metadata", withp, names="--trust-paths",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              lambda a: _drop(a, "fs", "block", "format"), meta_mutate=lambda m: None)}),
        C("paths with only fs and block", withp, names="--trust-paths",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(meta_mutate=lambda m: None)}),
        C("paths, other source radius", withp, names="source geometry",
          files={"c.yaml": SMALL.replace("source_radius: 0.6", "source_radius: 0.9"),
                 "p.npz": _paths_writer()}),
        C("paths, other fs", withp, names="fs 1000",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(lambda a: _set(a, fs=1000.0))}),
        C("paths, other channel map", withp, names="audio.outputs.sources",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(meta_mutate=lambda m: _set(
              m, channels=_set(m["channels"], outputs={"sources": [2, 1, 3, 4, 5, 6],
                                                       "primary": 7})))}),
        C("paths marked weak", withp, names="--accept-weak-paths",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              meta_mutate=lambda m: _set(m, weak="12 path(s) below their gates"))}),
        C("paths truncated zip", withp, names="p.npz",
          files={"c.yaml": SMALL, "p.npz": lambda p: (_paths_writer()(p), p.write_bytes(
              p.read_bytes()[:300]))}),
        C("paths 2-D", withp, names="shape",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              lambda a: _set(a, g_hat=a["g_hat"][0]))}),
        C("paths a directory", ["control", "--config", "{dir}/c.yaml", "--paths", "{dir}"],
          names="directory", files={"c.yaml": SMALL}),
        # --- arguments and output places ---
        C("duration inf", ctl + ["--duration", "inf"], names="--duration",
          files={"c.yaml": SMALL}, quick=True),
        C("duration nan", ctl + ["--duration", "nan"], names="--duration",
          files={"c.yaml": SMALL}),
        C("duration negative", ctl + ["--duration", "-3"], names="--duration",
          files={"c.yaml": SMALL}),
        C("duration 1e12", ctl + ["--duration", "1e12"], names="control.duration_s",
          files={"c.yaml": SMALL}),
        C("duration not a number", ctl + ["--duration", "abc"], names="--duration",
          files={"c.yaml": SMALL}),
        C("report is a directory", ctl + ["--report", "{dir}"], names="--report",
          files={"c.yaml": SMALL}, quick=True),
        C("report under a file", ctl + ["--report", "{dir}/c.yaml/r.json"], names="--report",
          files={"c.yaml": SMALL}),
        C("report in /proc", ctl + ["--report", "/proc/bpc-rt-report.json"],
          names="--report", files={"c.yaml": SMALL}),
        C("fmax inf", frq + ["--fmax", "inf"], names="--fmax", files={"c.yaml": SMALL}),
        C("fstep 0", frq + ["--fstep", "0"], names="--fstep", files={"c.yaml": SMALL}),
        C("fstep 1e-9", frq + ["--fstep", "1e-9"], names="simulate.freq",
          files={"c.yaml": SMALL}),
        C("freq out is a file", ["simulate", "freq", "--config", "{dir}/c.yaml", "--out",
                                 "{dir}/c.yaml"], names="--out", files={"c.yaml": SMALL}),
        C("identify out is a directory", ["identify", "--config", "{dir}/c.yaml", "--out",
                                          "{dir}"], names="--out", files={"c.yaml": SMALL}),
        # --- valid ones: never refused ---
        C("valid: default validate", ["config", "validate",
                                      str(ROOT / "bpc_rt/configs/loopback.yaml")], "ok"),
        C("valid: paper-sim validate", ["config", "validate",
                                        str(ROOT / "bpc_rt/configs/paper-sim.yaml")], "ok"),
        C("valid: empty config", v, "ok", files={"c.yaml": ""}),
        C("valid: YAML 1.2 numbers", v, "ok",
          files={"c.yaml": _with("fs: 2.048e3\ncontrol: {leakage: 1e-4}")}),
        C("valid: small control with report", ctl + ["--report", "{dir}/out/r.json"], "ok",
          files={"c.yaml": SMALL}),
        C("valid: paths file", withp, "ok", files={"c.yaml": SMALL, "p.npz": _paths_writer()}),
        C("valid: weak paths accepted", withp + ["--accept-weak-paths"], "ok",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              meta_mutate=lambda m: _set(m, weak="1 path(s) below their gates"))}),
        C("valid: bare paths file, --trust-paths", withp + ["--trust-paths"], "ok",
          files={"c.yaml": SMALL, "p.npz": _paths_writer(
              lambda a: _drop(a, "fs", "block", "format"), meta_mutate=lambda m: None)}),
        C("valid: narrow freq study", frq + ["--fmin", "100", "--fmax", "200"], "ok",
          files={"c.yaml": SMALL}),
    ]
    return out


def _limit():
    resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))


def run_case(case: Case, workdir: Path) -> dict:
    """Run one case in ``workdir`` (created); return its figures."""
    workdir.mkdir(parents=True, exist_ok=True)
    for name, content in case.files.items():
        p = workdir / name
        if callable(content):
            content(p)
        else:
            p.write_text(content)
    before = {q for q in workdir.rglob("*")}
    argv = [a.replace("{dir}", str(workdir)) for a in case.argv]
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "bpc_rt", *argv], capture_output=True,
                              text=True, timeout=TIMEOUT_S, preexec_fn=_limit, env=env,
                              cwd=workdir)
        rc, err = proc.returncode, proc.stderr
    except subprocess.TimeoutExpired as exc:
        rc = None
        err = exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")
    seconds = time.perf_counter() - t0
    lines = [ln for ln in err.splitlines() if ln.strip()]
    # progress bars (\r updates) and argparse's usage line are not error lines
    msg_lines = [ln for ln in lines if "\r" not in ln and not ln.startswith("identify:")
                 and not ln.startswith("simulate freq:")]
    if rc == 2:  # argparse: a usage paragraph, then one "error:" line
        msg_lines = [ln for ln in lines if ": error:" in ln]
    left = sorted(str(q.relative_to(workdir)) for q in set(workdir.rglob("*")) - before
                  if q.is_file())
    traceback = "Traceback" in err
    if case.expect == "ok":
        passed = rc == 0 and not traceback
    else:
        one = len(msg_lines) == 1 and (case.names.lower() in msg_lines[0].lower())
        passed = rc in (1, 2) and one and not traceback and not left
    return {"name": case.name, "expect": case.expect, "rc": rc, "stderr_lines": len(lines),
            "traceback": traceback, "left_behind": left, "seconds": round(seconds, 2),
            "passed": passed, "error": msg_lines[-1][:160] if msg_lines else ""}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="cases whose name contains one of these")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--jobs", type=int, default=2, help="cases at once (default 2)")
    args = ap.parse_args(argv)
    todo = [c for c in cases() if not args.only or any(s in c.name for s in args.only)]
    with tempfile.TemporaryDirectory(prefix="bpc-fuzz-") as tmp:
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            rows = list(pool.map(lambda ic: run_case(ic[1], Path(tmp) / f"case{ic[0]:03d}"),
                                 enumerate(todo)))
    print(f"{'case':<34} {'rc':>4} {'lines':>5} {'tb':>3} {'left':>4} {'s':>6}  ok  error")
    for r in rows:
        print(f"{r['name']:<34.34} {str(r['rc']):>4} {r['stderr_lines']:>5} "
              f"{'yes' if r['traceback'] else 'no':>3} {len(r['left_behind']):>4} "
              f"{r['seconds']:6.1f}  {'ok' if r['passed'] else 'FAIL'}  {r['error'][:100]}")
    bad = [r for r in rows if not r["passed"]]
    n_ref = sum(r["expect"] == "refuse" for r in rows)
    print(f"\n{len(rows)} cases ({n_ref} malformed, {len(rows) - n_ref} valid): "
          f"{len(rows) - len(bad)} passed, {len(bad)} failed; "
          f"tracebacks {sum(r['traceback'] for r in rows)}, "
          f"timeouts {sum(r['rc'] is None for r in rows)}, "
          f"files left {sum(bool(r['left_behind']) for r in rows if r['expect'] == 'refuse')}; "
          f"median {np.median([r['seconds'] for r in rows]):.1f} s, "
          f"max {max(r['seconds'] for r in rows):.1f} s per case")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
