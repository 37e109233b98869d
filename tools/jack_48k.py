#!/usr/bin/env python3
"""Issue 14's JACK check: `bpc-rt control` on a real JACK dummy server at 48 kHz.

    python tools/jack_48k.py [--seconds 60] [--config FILE] [--fs 48000] [--block 256]
        [--path-taps 256] [--filter-taps 256] [--variant fd-block]
        [--signal tone|noise] [--no-normalized] [--dtype float32|float64]
        [--controller-only] [--ratio R]
        [--out DIR] [--json FILE]

What it does, all for real: starts ``jackd -d dummy`` (a unique server name,
period = the block, 34 capture / 31 playback ports), starts
``bpc-rt jack-plant`` playing the config's simulated plant between the
controller's ports, identifies the secondary paths through that stream
(``bpc-rt identify``), then runs ``bpc-rt control`` for ``--seconds`` and
prints, from the control report: the xruns the controller's stream saw, the
callback's p50 / p99 / p99.9 / max against the block period, the outcome and
the attenuation; and the plant client's own xruns. The xruns of the
identification (whose callback only plays and records) are printed too: the
floor that the server, the plant and the machine's load set without any
controller.

The set-up is ``configs/jack-loopback.yaml`` (30 x 30, the paper's two
groups), or ``--config FILE`` (any device config for JACK's ``system`` ports:
its geometry, groups and channel map; the server gets as many ports as the
map uses), with fs, block, I, L and the variant from the options; the plant's
responses get ``acoustics.ir_taps`` for the flight plus the converters (the
longest source-to-mic distance of the built geometry).

The loop through PortAudio and JACK with an explicit block size is 2 blocks
(bpc-rt jack-plant), plus the converters and the flight: at 48 kHz and
blocks of 256, 570-655 samples (measured). A model of ``I`` taps shorter than
that cannot hold the paths (``bpc-rt control`` refuses it). For such an ``I``
the tool identifies with the shortest power of two that holds the loop, cuts
the 2 blocks of loop delay off the model to get ``I`` taps, and runs the
controller alone in the graph (``--controller-only``: the plant is stopped,
the error inputs are the server's silent capture ports). The controller's
work per block does not depend on what its signals hold, so its xruns and
callback times are the check's; there is no attenuation to report.

The default dtype is float32: the fd-block kernel controls as well in it at
48 kHz (``bpc-rt control`` on configs/loopback-48k.yaml with a 300 Hz tone,
fd-block, I = 1024, L = 256, step 0.01, 30 s: 39.8 dB broadband and 57.9 dB
at the tone at the error mics in float32 and in float64 alike), the card's
samples are float32 anyway, and it reads half the bytes per block.

Measured (``python tools/jack_48k.py --seconds 60``, float32, this 2-core
machine, one session, 60 s runs, with the lane FFTs in LLVM IR, plain numba loops
since 2026-12-22: see docs/perf.md). Before the lane FFTs were vector code: five
of eight met the criterion (0 xruns, p99.9 / half period 0.49-0.92, callback
p50 0.55-0.86 ms); three did not, in a slow spell of the host (p50 0.80-0.88
ms): p99.9 / half period 1.01, 1.02 and 1.06, one xrun in two of them. After
(two runs with the butterflies in vectors, three with the real split too; the
fd-block kernel paced 0.71-0.73x): four of five met (0.76-0.95, p50 0.64-0.75
ms, the host still slow); one had one xrun, at 0.93. Each xrun came after
callbacks of their usual length (the report's ``xrun_log``: 0.82-1.09 ms,
before and at the block told of it), and jackd logged the client "not
finished, state = Triggered": its thread was woken too late to run, not late
in its work. The kernel alone, paced at the period (``tools/bench_kernel.py
--only 48k-fd-nlms-f32``, its ``rtf_pace``), takes the callback's median: the
kernel's work with a cold cache; the tail is the machine's.

The callback also times its thread's CPU time (``callback_ms.cpu``; the KVM
guest's CPU clock leaves out stolen time), and each xrun gets a cause from the
wall and CPU times of the two callbacks around it (``Engine.xrun_log``). On
2026-12-20, at 5.4 % of the host's CPU time stolen over the run: 89 xruns, of
the first 64 none from the controller's work, 23 with its thread descheduled
inside a callback, 41 after two short callbacks (woken late); wall p99.9 6.13 ms
(2.30 of half the period), CPU p99.9 1.92 ms (0.72). Later that day, at 3.1 %
stolen over the control run: 27 xruns (not running 12, late wake 13, work 2),
wall p99.9 4.65 ms (1.74), CPU p99.9 1.94 ms (0.73); the two "work" xruns
came after callbacks of 4.3 and 5.1 ms of CPU time, against a median of 0.71,
so on a stealing host the CPU clock too can hold time that is not the
controller's (whether the host's own faults on the guest's memory are counted
there was not established). The tool prints both verdicts: the criterion as
written, and the same on the controller's own work.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bpc_rt.audio.jackd import JackServer, unique_server_name  # noqa: E402
from bpc_rt.config.load import validate_data  # noqa: E402
from bpc_rt.errors import ConfigError  # noqa: E402
from bpc_rt.geometry import build_geometry  # noqa: E402
from bpc_rt.hoststeal import steal_text  # noqa: E402
from bpc_rt.engine import xrun_causes_text  # noqa: E402
from bpc_rt.plan import make_plan  # noqa: E402
from bpc_rt.audio.jack_plant import stats_from_log  # noqa: E402

PLANT = [sys.executable, "-m", "bpc_rt", "jack-plant"]   # the plant as a JACK client
BASE = ROOT / "configs" / "jack-loopback.yaml"


def _pow2(n):
    return 1 << max(0, int(math.ceil(math.log2(max(1, n)))))


def make_config(args):
    """The run's config (as data), the latest main-peak delay of its loop (samples), and
    its geometry (which the options do not change)."""
    data = yaml.safe_load(Path(args.config).read_text())
    fs, B = args.fs, args.block
    cfg = validate_data(data)
    if cfg.audio.backend != "device" or str(cfg.audio.host_api).upper() != "JACK":
        raise ValueError(f"the set-up must stream through JACK (audio.backend: device, "
                         f"audio.host_api: JACK; it has {cfg.audio.backend!r}, "
                         f"{cfg.audio.host_api!r})")
    geo = build_geometry(cfg.geometry)
    far = np.linalg.norm(geo.sources[:, None, :] - geo.mics[None, :, :], axis=-1).max()
    flight = far / cfg.acoustics.speed_of_sound * fs
    conv = cfg.loopback.converter_delay
    r = args.ratio
    # at the control rate: 2 card blocks (PortAudio + JACK), converters, flight, chain
    peak = math.ceil((2 * B + conv + flight) / r) + (4 if r > 1 else 0)
    ir = _pow2((conv + flight) / r + 32)
    data["fs"] = fs / r
    data["audio"]["block"] = B
    if r > 1:
        data["audio"]["fs"] = fs            # the card's rate; the controller at fs / r
    data["acoustics"]["ir_taps"] = max(ir, 64)
    data["acoustics"]["ir_fft_size"] = max(_pow2(fs / r / 4), 8 * ir)  # 16384 at 48 kHz
    data["loopback"]["latency_blocks"] = 2
    if args.signal == "tone":
        data["signal"] = {"kind": "tone", "frequency_hz": 300.0, "level": 0.5,
                          "reference": "internal"}
    else:
        data["signal"] = {"kind": "noise", "band_hz": [50.0, 1000.0], "level": 0.3,
                          "reference": "internal"}
    ctl = data["control"]
    ctl.update({"path_taps": args.path_taps, "filter_taps": args.filter_taps,
                "variant": args.variant, "normalized": not args.no_normalized,
                "dtype": args.dtype,
                "duration_s": float(args.seconds), "off_s": 3.0, "measure_s": 10.0,
                "parallel": False})
    if args.step is not None:
        ctl["step"] = args.step
    data["identify"] = {"excitation": "noise", "duration_s": args.identify_s,
                        "repetitions": 2, "silence_s": 1.0}
    return data, peak, geo


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="control run, s")
    ap.add_argument("--config", default=str(BASE),
                    help="the set-up: a device config on JACK's system ports (default "
                         "configs/jack-loopback.yaml); fs, block, I, L, the signal and "
                         "the variant come from the options")
    ap.add_argument("--fs", type=int, default=48000)
    ap.add_argument("--block", type=int, default=256, help="frames per callback = JACK period")
    ap.add_argument("--path-taps", type=int, default=256, help="I")
    ap.add_argument("--filter-taps", type=int, default=256, help="L")
    ap.add_argument("--variant", default="fd-block", choices=["sample", "block", "fd-block"])
    ap.add_argument("--signal", default="tone", choices=["tone", "noise"])
    ap.add_argument("--step", type=float, default=None, help="control.step (default: config)")
    ap.add_argument("--no-normalized", action="store_true")
    ap.add_argument("--dtype", default="float32", choices=["float64", "float32"],
                    help="control.dtype (the fd-block kernel computes in it; float32, "
                         "the default, controls as well at 48 kHz: see the docstring)")
    ap.add_argument("--controller-only", action="store_true",
                    help="stop the plant before control (forced when I cannot hold the loop)")
    ap.add_argument("--identify-s", type=float, default=6.0, help="identification noise, s")
    ap.add_argument("--ratio", type=int, default=1,
                    help="multirate: the controller at fs / R")
    ap.add_argument("--out", default=None, help="keep the config, paths, reports and logs here")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)
    if shutil.which("jackd") is None:
        print("jackd is missing: run tools/install-system-deps.sh", file=sys.stderr)
        return 1
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="jack48k-"))
    out.mkdir(parents=True, exist_ok=True)
    try:
        data, peak, geo = make_config(args)
        cfg_run = validate_data(data)
    except (OSError, ValueError, ConfigError) as exc:
        print(f"--config {args.config}: {exc}", file=sys.stderr)
        return 2
    plan = make_plan(cfg_run, geo)
    cut = peak + 8 > args.path_taps
    alone = args.controller_only or cut
    i_id = _pow2(peak + 8) if cut else args.path_taps
    ident_data = yaml.safe_load(yaml.safe_dump(data))
    ident_data["control"]["path_taps"] = i_id
    cfg_id, cfg = out / "identify.yaml", out / "control.yaml"
    cfg_id.write_text(yaml.safe_dump(ident_data, sort_keys=False))
    print(f"set-up: fs {args.fs} Hz, block {args.block} ({1e3 * args.block / args.fs:.3f} ms), "
          f"{plan.n_mics} x {plan.n_sources} in {len(plan.groups)} group(s), "
          f"I = {args.path_taps}, L = {args.filter_taps}, "
          f"{args.variant}{'' if not args.no_normalized else ' (not normalised)'} "
          f"{args.dtype}, {args.signal}"
          + (f", control at {args.fs / args.ratio:g} Hz (R = {args.ratio})"
             if args.ratio > 1 else "") + f"; files in {out}", flush=True)
    if cut:
        print(f"note: the loop's main peaks come up to {peak} samples late (2 blocks through "
              f"PortAudio and JACK, converters, flight): I = {args.path_taps} cannot hold "
              f"them. Identifying with I = {i_id}, cutting the {2 * args.block} samples of "
              f"loop delay off, and timing the controller alone (no plant, no attenuation)",
              flush=True)
    ready = out / "plant.ready"
    ready.unlink(missing_ok=True)
    report, ident_rep = out / "control.json", out / "identify.json"
    paths_id, paths = out / "paths-identified.npz", out / "paths.npz"
    t0 = time.monotonic()
    plant = None
    with JackServer(unique_server_name("bpc48k"), fs=args.fs, period=args.block,
                    n_capture=plan.n_in, n_playback=plan.n_out) as srv:
        env = dict(srv.env(), PYTHONUNBUFFERED="1")
        plant_log = open(out / "plant.log", "w")
        plant = subprocess.Popen([*PLANT, "--server", srv.name,
                                  "--config", str(cfg_id), "--ready-file", str(ready)],
                                 env=env, stdout=plant_log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 120
            while not ready.exists():
                if plant.poll() is not None or time.monotonic() > deadline:
                    print((out / "plant.log").read_text()[-3000:], file=sys.stderr)
                    print("the plant did not start", file=sys.stderr)
                    return 1
                time.sleep(0.1)
            print(f"plant ready after {time.monotonic() - t0:.1f} s; identifying", flush=True)
            ident = subprocess.run([sys.executable, "-m", "bpc_rt", "identify", "--config",
                                    str(cfg_id), "--out", str(paths_id), "--report",
                                    str(ident_rep)],
                                   env=env, capture_output=True, text=True, timeout=900)
            (out / "identify.log").write_text(ident.stdout + ident.stderr)
            if ident.returncode != 0:
                print(ident.stdout[-2000:] + ident.stderr[-2000:], file=sys.stderr)
                return 1
            for line in ident.stdout.splitlines():
                if line.startswith(("paths:", "WEAK:")):
                    print(f"identify {line}", flush=True)
            extra = []
            if cut:
                import numpy as np
                lag = 2 * args.block // args.ratio
                g = np.load(paths_id)["g_hat"][:, :, lag:lag + args.path_taps]
                np.savez(paths, g_hat=g)
                extra.append("--trust-paths")      # a model of our making, no metadata
            else:
                shutil.copyfile(paths_id, paths)
            if "WEAK:" in ident.stdout:
                extra.append("--accept-weak-paths")   # said above; the timing is the point
            if args.no_normalized and args.step is None:
                data["control"]["step"] = _unnormalised_step(data, paths, args.filter_taps)
                print(f"not normalised: step {data['control']['step']:.3g} (the normalised "
                      f"step's scale for this model)", flush=True)
            cfg.write_text(yaml.safe_dump(data, sort_keys=False))
            if alone:
                plant.terminate()
                plant.wait(15)
                print("plant stopped: the controller runs alone", flush=True)
            print(f"control for {args.seconds:g} s", flush=True)
            cmd = [sys.executable, "-m", "bpc_rt", "control", "--config", str(cfg), "--paths",
                   str(paths), "--duration", str(args.seconds), "--report", str(report)]
            run = subprocess.run(cmd + extra, env=env, capture_output=True, text=True,
                                 timeout=args.seconds + 600)
            (out / "control.log").write_text(run.stdout + run.stderr)
        finally:
            if plant.poll() is None:
                plant.terminate()
                try:
                    plant.wait(15)
                except subprocess.TimeoutExpired:
                    plant.kill()
            plant_log.close()
            tail = srv.log_tail(200)
            (out / "jackd.log").write_text(tail if isinstance(tail, str) else "\n".join(tail))
    return _summary(args, out, report, ident_rep, run, peak, cut, alone, t0)


def _unnormalised_step(data, paths, n_taps):
    """alpha over the normalised step's nominal divisor for the identified model."""
    import numpy as np

    from bpc_rt.config import validate_data
    from bpc_rt.geometry import build_geometry
    from bpc_rt.modes.control_run import nominal_power
    from bpc_rt.plan import make_plan
    from bpc_rt.signals import make_primary
    c = validate_data(data)
    plan = make_plan(c, build_geometry(c.geometry))
    # the command's power as the controller takes it (a wav's too: it has no level)
    ref_power = make_primary(c.signal, plan.fs).power
    return data["control"]["step"] / nominal_power(np.load(paths)["g_hat"], plan, ref_power,
                                                   n_taps)


def _summary(args, out, report, ident_rep, run, peak, cut, alone, t0) -> int:
    plant_stats = stats_from_log((out / "plant.log").read_text()) or {}
    if not report.exists():
        print(run.stdout[-3000:] + run.stderr[-3000:], file=sys.stderr)
        print(f"control wrote no report (exit {run.returncode})", file=sys.stderr)
        return 1
    rep = json.loads(report.read_text())
    idr = json.loads(ident_rep.read_text())
    cb = rep["callback_ms"]
    period = rep["block_period_ms"]
    fig = {
        "fs": args.fs, "block": args.block, "path_taps": args.path_taps,
        "filter_taps": args.filter_taps, "variant": args.variant, "signal": args.signal,
        "normalized": not args.no_normalized, "dtype": args.dtype, "controller_only": alone,
        "model_cut_by_samples": 2 * args.block if cut else 0, "loop_peak_samples": peak,
        "seconds": rep["duration_s"], "exit": run.returncode,
        "outcome": None if alone else rep["outcome"],
        "trips": rep["trip_count"], "xruns": rep["xruns"],
        "identify_xruns": (idr.get("backend") or {}).get("xruns", idr.get("xruns")),
        "block_period_ms": period,
        "callback_ms": {k: cb[k] for k in ("median", "p99", "p999", "max")},
        "p999_over_half_period": cb["p999"] / (0.5 * period),
        "cpu_ms": {k: cb["cpu"][k] for k in ("median", "p99", "p999", "max")},
        "cpu_p999_over_half_period": cb["cpu"]["p999"] / (0.5 * period),
        "xrun_log": rep.get("xrun_log", []),
        "xrun_causes": rep.get("xrun_causes", {}),
        "attenuation_mics_db": None if alone else rep["mean_attenuation_mics_db"],
        "tone_attenuation_mics_db": None if alone else
        (rep.get("tone") or {}).get("mean_attenuation_mics_db"),
        "plant": {k: plant_stats.get(k) for k in ("callbacks", "xruns", "xruns_since_wired")
                  if k in plant_stats},
        "wall_s": time.monotonic() - t0, "load_avg": os.getloadavg(),
        "steal_share": rep.get("host_steal_share"),     # over the control run
        "ratio": args.ratio,
        # every card callback (resampling and the engine), thread CPU, ms
        "card_callback_cpu_ms": (rep.get("backend") or {}).get("multirate", {})
        .get("callback_cpu"),
    }
    outcome = "n/a (no plant: silent error inputs)" if alone else fig["outcome"]
    print(f"controller: {fig['seconds']:.1f} s, outcome {outcome}, trips "
          f"{fig['trips']}, xruns {fig['xruns']} (identification, no controller: "
          f"{fig['identify_xruns']})")
    print(f"callback: p50 {cb['median']:.3f} ms, p99 {cb['p99']:.3f}, p99.9 {cb['p999']:.3f}, "
          f"max {cb['max']:.3f} ms; block period {period:.3f} ms (half: {period / 2:.3f}); "
          f"p99.9 / half period = {fig['p999_over_half_period']:.2f}")
    cpu = fig["cpu_ms"]
    print(f"its thread's CPU time: p50 {cpu['median']:.3f} ms, p99 {cpu['p99']:.3f}, p99.9 "
          f"{cpu['p999']:.3f}, max {cpu['max']:.3f} ms; p99.9 / half period = "
          f"{fig['cpu_p999_over_half_period']:.2f} (wall minus CPU: the thread not running)")
    mc = fig["card_callback_cpu_ms"]
    if mc and mc.get("callbacks"):
        print(f"every card callback (resampling and the engine), thread CPU: p50 "
              f"{mc['p50_ms']:.3f} ms, p99 {mc['p99_ms']:.3f}, p99.9 {mc['p999_ms']:.3f}, max "
              f"{mc['max_ms']:.3f} ms over {mc['callbacks']} callbacks; p99 / card period = "
              f"{mc['p99_ms'] / mc['period_ms']:.3f}")
    if not alone:
        tone = fig["tone_attenuation_mics_db"]
        print(f"attenuation at the error mics: {fig['attenuation_mics_db']:.1f} dB broadband"
              + (f", {tone:.1f} dB at the tone" if tone is not None else ""))
    if fig["plant"]:
        print(f"plant client: {fig['plant']}")
    # each xrun's cause: see Engine.xrun_log ("late wake" is jackd's "client not
    # finished, state = Triggered")
    def fmt(v):
        return "?" if v is None else f"{v:.3f}"

    for x in fig["xrun_log"]:
        print(f"xrun told at block {x['block']} (t = {x['t_s']:.2f} s): callback before it "
              f"{fmt(x['callback_ms_before'])} ms (CPU {fmt(x.get('cpu_ms_before'))}), its "
              f"own {fmt(x['callback_ms'])} ms (CPU {fmt(x.get('cpu_ms'))}): {x.get('cause')}")
    if fig["xruns"]:
        print(f"xrun causes (all {fig['xruns']}; the first {len(fig['xrun_log'])} listed "
              f"above): " + xrun_causes_text(fig["xrun_causes"]))
    ok = fig["xruns"] == 0 and cb["p999"] < 0.5 * period
    print(f"criterion (no xrun, p99.9 < half the period): {'met' if ok else 'NOT met'}; "
          f"load average {fig['load_avg'][0]:.2f}; {steal_text(fig['steal_share'])} over "
          f"the control run")
    # the same on the controller's own account: no xrun from its work, and its thread's
    # CPU time in the callback under half the period (what is left is the host's)
    own = fig["xrun_causes"].get("work", 0) == 0 and cpu["p999"] < 0.5 * period
    fig["criterion_met"], fig["own_work_met"] = ok, own
    print(f"on the controller's own work (no xrun caused by work, CPU p99.9 < half the "
          f"period): {'met' if own else 'NOT met'}")
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
