#!/usr/bin/env python
"""Benchmark the closed loop on the loopback card: controller + plant + bookkeeping.

Usage: ``python tools/bench_loop.py [--runs N] [--config FILE] [--seconds S] [--json FILE]
[--aspsim-examples DIR [--aspsim-seconds S]] [--against DIR [--pairs 7]]``

``--against DIR`` runs another checkout's bench (its own tools/bench_loop.py and
package) and this one's side by side, round by round in fresh processes, and
prints the median over the pairs of this ``full`` over each of its scenarios.

Scenarios from configs/loopback-broadband.yaml (or ``--config``; 30 x 30, I = L = 90, fs
2048, block 32, broadband primary), the card as configured by default (plant in
float32): ``full`` (one group, full coupling), ``grouped`` (the paper's two groups) and
``full-f64`` (``full`` with the plant in float64). The controller is float64 in all.
The scenarios run interleaved, round by round (the host's speed drifts), and aspsim's
run (with ``--aspsim-examples``) is one more scenario of every round, so that each
round gives a ratio of two runs side by side. For each run, in one process:
``loop_s_per_s`` the wall time of ``run_control`` on the unpaced loopback card per
simulated second (the loop only: warm-up and the report excluded; from the report's
``wall_s`` over its ``stream_s``, the fade-out included), ``kernel_s_per_s`` the same
controller's ``process`` alone on the same number of blocks of random data (the
loop's floor; ``(median)`` from its median block, less sensitive to a loaded machine),
``callback_s_per_s`` the engine callback's own time (the report's median callback
time per block period), and ``loop/kernel`` the ratio: the rest (plant, Python per
block) is ``loop/kernel - 1`` of the kernel; ``card_s_per_s`` the loopback card's own
share (loop minus the callback's total time, its mean times the blocks: the plant and
the per-block Python around the callback).

The peer: aspsim's FxLMS. No installable aspsim (0.0.1, 0.0.2) or aspcore
(0.0.1-0.0.5) contains an FxLMS processor: it is ``examples/anc_processors.py``
of aspsim's source repository, which the wheels do not ship. With
``--aspsim-examples DIR`` (that folder of a clone; aspsim installed, e.g.
``pip install aspsim``) the same ``full`` set-up runs there, in the same
process after ours: the true plant of the loopback card (paths of 256 taps,
set with ``set_path``), its modelled paths (I = 90) as FxLMS's secondary path,
L = 90, one reference (the primary command, electrically), per-sample output
and update (block_size = update_block_size = 1, normalization "sample"); the
figure is the wall time of ``run_simulation``'s loop per simulated second
(its ``_prepare_simulation``, with aspcore's numba compiles, run and timed
apart, as our warm-up is), and ``aspsim/loop`` the speed ratio: of the medians,
and each round's (its aspsim run over its ``full`` run). Also printed, the
ratio of aspsim to the ``full`` controller alone (``kernel s/s``): the most the
loop could show on this host in this run, were the card and the Python per
block free. Without
it, the ratio printed is to the issue 14 text's quoted 2.07 s/s for aspsim's
FxLMS on this set-up (a figure of an earlier session, labelled as such).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
QUOTED_ASPSIM_S_PER_S = 2.07     # issue 14's text, an earlier session's figure
CONFIG = ROOT / "configs" / "loopback-broadband.yaml"
FULL = "full"   # one group over every mic and source (see make_cfg)
SCENARIOS = {
    "full": {"geometry": {"groups": FULL}},
    "grouped": {},
    "full-f64": {"geometry": {"groups": FULL}, "loopback": {"plant_dtype": "float64"}},
}


def make_cfg(name: str, seconds: float):
    """Scenario ``name`` of the set-up in ``CONFIG`` (``--config``): ``groups: FULL`` is
    one group of all its mics and sources."""
    from bpc_rt.config import validate_data
    from bpc_rt.geometry import build_geometry
    data = yaml.safe_load(Path(CONFIG).read_text())
    for sec, upd in SCENARIOS[name].items():
        if upd == FULL or (isinstance(upd, dict) and upd.get("groups") == FULL):
            geo = build_geometry(validate_data(data).geometry)
            upd = {"groups": [{"mics": f"1-{len(geo.mics)}",
                               "sources": f"1-{len(geo.sources)}"}]}
        data.setdefault(sec, {}).update(upd)
    data["control"].update({"duration_s": seconds, "off_s": 1.0, "fade_s": 0.5,
                            "measure_s": 1.0})
    return validate_data(data)


def kernel_only(cfg, n_blocks: int) -> float:
    """Seconds for ``n_blocks`` of the configured controller alone."""
    from bpc_rt.geometry import build_geometry
    from bpc_rt.modes.control import build_controller, load_model
    from bpc_rt.plan import make_plan
    from bpc_rt.signals import make_primary
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    g, _ = load_model(cfg, geo, plan, None)
    ctl = build_controller(cfg, g, plan, make_primary(cfg.signal, plan.fs).power)
    ctl.warm_up()
    B = plan.block
    rng = np.random.default_rng(0)
    x = np.ascontiguousarray(0.1 * rng.standard_normal((ctl.n_refs, 64 * B)), ctl.dtype)
    e = np.ascontiguousarray(0.01 * rng.standard_normal((ctl.n_mics, 64 * B)), ctl.dtype)
    y = np.zeros((ctl.n_sources, B), ctl.dtype)
    xs = [np.ascontiguousarray(x[:, k * B:(k + 1) * B]) for k in range(64)]
    es = [np.ascontiguousarray(e[:, k * B:(k + 1) * B]) for k in range(64)]
    per = np.empty(n_blocks)
    clock = time.perf_counter
    t0 = clock()
    for k in range(n_blocks):
        t1 = clock()
        ctl.process(xs[k % 64], es[k % 64], out=y)
        per[k] = clock() - t1
    t = clock() - t0
    ctl.close()
    return t, float(np.median(per))


def run_one(name: str, seconds: float) -> dict:
    import tempfile

    from bpc_rt.errors import Degrading, SafetyTrip
    from bpc_rt.modes.control import run_control
    cfg = make_cfg(name, seconds)
    with tempfile.TemporaryDirectory() as tmp:   # the speed, whatever the run's outcome
        path = Path(tmp) / "report.json"
        try:
            run_control(cfg, report=str(path), out=lambda s: None)
        except (SafetyTrip, Degrading):
            pass
        rep = json.loads(path.read_text())
    stream = rep["stream_s"]          # what the card played in wall_s: the fade-out too
    n_blocks = int(round(stream * cfg.fs / cfg.audio.block))
    k, k_med = kernel_only(cfg, n_blocks)
    # the callbacks' mean, not their median: the slower blocks (the per-second work, a
    # cold cache after Python) are the callback's too. By the median the card's column
    # held 0.0036-0.0101 s/s of the callback's on an unseen set-up (fs 1800, blocks of 36;
    # three runs, loops of 0.032-0.048 s/s) and 0.0015-0.0030 on loopback-broadband.yaml
    cb_total = rep["callback_ms"]["mean"] * 1e-3 * n_blocks
    return {"loop_s_per_s": rep["wall_s"] / stream,
            "card_s_per_s": max(rep["wall_s"] - cb_total, 0.0) / stream,
            "kernel_s_per_s": k / stream,
            "kernel_median_s_per_s": k_med / (rep["block_period_ms"] * 1e-3),
            "callback_s_per_s": rep["callback_ms"]["median"] / rep["block_period_ms"],
            "loop/kernel": rep["wall_s"] / k}


def run_aspsim(examples: Path, seconds: float) -> float:
    """Wall seconds per simulated second of aspsim's FxLMS on the ``full`` set-up."""
    import contextlib
    import io
    import tempfile

    sys.path.insert(0, str(examples))
    import anc_processors  # aspsim's examples/anc_processors.py (not in its wheel)
    import aspsim.signal.sources as src
    from aspsim.simulator import SimulatorSetup

    from bpc_rt.audio.plant import build_plant, model_paths
    from bpc_rt.geometry import build_geometry
    from bpc_rt.plan import make_plan
    cfg = make_cfg("full", 8.0)                  # the set-up (its duration unused here)
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    h = build_plant(cfg, geo, plan, None).h                 # [card in, card out, t]
    g = model_paths(cfg, geo, plan)                         # (M, J, I)
    fs = int(plan.fs)
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        setup = SimulatorSetup(Path(tmp))
        si = setup.sim_info
        si.tot_samples = int(seconds * fs)
        si.samplerate = fs
        si.sim_buffer = fs
        si.sim_chunk_size = 10 * fs
        si.reverb = "none"
        si.max_room_ir_length = h.shape[2]
        si.export_frequency = si.tot_samples
        si.plot_output = "none"
        si.output_smoothing = 512
        rng = np.random.default_rng(1)
        setup.add_mics("error", geo.mics)
        setup.add_mics("ref", geo.primary[:1])
        setup.add_controllable_source("loudspeaker", geo.sources)
        setup.add_free_source("noise", geo.primary[:1], src.WhiteNoiseSource(1, 0.3, rng=rng))
        mic, out = plan.mic_in, plan.src_out
        setup.set_path("loudspeaker", "error", np.ascontiguousarray(
            h[np.ix_(mic, out)].transpose(1, 0, 2)))
        setup.set_path("noise", "error", np.ascontiguousarray(
            h[mic, plan.pri_out][None]))
        ref = h[plan.ref_in, plan.pri_out]
        setup.set_path("noise", "ref", np.ascontiguousarray(ref[None, None]))
        setup.set_path("loudspeaker", "ref", np.zeros((len(out), 1, 1)))
        sim = setup.create_simulator()
        proc = anc_processors.FxLMS(sim.sim_info, sim.arrays, 1, 1, cfg.control.filter_taps,
                                    cfg.control.step, 1e-6, np.ascontiguousarray(
                                        g.transpose(1, 0, 2)), normalization="sample")
        sim.add_processor(proc)
        sim._prepare_simulation()        # its set-up and numba compiles (about 50 s here)
        sim._prepare_simulation = lambda: None
        t0 = time.perf_counter()
        sim.run_simulation()             # now the loop only
        wall = time.perf_counter() - t0
    return wall / seconds


def run_pairs(other: Path, pairs: int, seconds: float) -> dict:
    """Pairs of whole runs side by side: this checkout's ``--runs 1`` then ``other``'s (its
    own tools/bench_loop.py, its own package), each in a fresh process, ``pairs`` times;
    prints every scenario's median loop s/s and the median over the pairs of the ratio of
    this checkout's ``full`` to each of the other's scenarios."""
    import os
    import subprocess
    import tempfile
    trees = {"this": ROOT, "other": Path(other).resolve()}
    got = {t: [] for t in trees}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(pairs):
            for t, tree in trees.items():
                out = Path(tmp) / f"{t}{k}.json"
                env = dict(os.environ, PYTHONPATH=str(tree))
                subprocess.run([sys.executable, str(tree / "tools" / "bench_loop.py"), "--runs",
                                "1", "--seconds", str(seconds), "--json", str(out),
                                "--config", str(Path(CONFIG).resolve())],
                               cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
                res = json.loads(out.read_text())
                got[t].append({n: v["median"]["loop_s_per_s"] for n, v in res.items()
                               if isinstance(v, dict) and "median" in v})
            print(f"pair {k + 1}: this full {got['this'][-1]['full']:.4f} s/s; other "
                  + ", ".join(f"{n} {v:.4f}" for n, v in got["other"][-1].items()), flush=True)
    summary = {}
    for t in trees:
        for n in got[t][0]:
            summary[f"{t} {n}"] = float(np.median([g[n] for g in got[t]]))
    for n in got["other"][0]:
        summary[f"this full / other {n}"] = float(np.median(
            [a["full"] / b[n] for a, b in zip(got["this"], got["other"], strict=True)]))
    print(f"median of {pairs} interleaved pairs ({trees['other']} as other):")
    for key, v in summary.items():
        print(f"  {key:34s} {v:.4f}")
    return {"pairs": got, "median": summary}


def main(argv=None) -> int:
    global CONFIG
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--config", type=Path, default=CONFIG,
                    help="the set-up (default configs/loopback-broadband.yaml)")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--json")
    ap.add_argument("--aspsim-examples", type=Path,
                    help="aspsim's examples/ folder (anc_processors.py), to run its FxLMS")
    ap.add_argument("--aspsim-seconds", type=float, default=2.0)
    ap.add_argument("--against", type=Path,
                    help="another checkout (e.g. a git worktree of main): run its bench and "
                         "this one side by side, --pairs times, each round in fresh processes")
    ap.add_argument("--pairs", type=int, default=7)
    a = ap.parse_args(argv)
    CONFIG = a.config
    if a.against is not None:
        res = run_pairs(a.against, a.pairs, a.seconds)
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=1))
        return 0
    from bpc_rt.hoststeal import StealMeter, steal_text
    steal = StealMeter()
    res = {}
    runs = {name: [] for name in SCENARIOS}
    asps = []
    for _ in range(a.runs):                 # interleaved: the host's speed drifts
        for name in SCENARIOS:
            runs[name].append(run_one(name, a.seconds))
            if name == "full" and a.aspsim_examples is not None:  # beside our full run
                asps.append(run_aspsim(a.aspsim_examples, a.aspsim_seconds))
    print(f"{'scenario':13s} {'loop s/s':>9s} {'card s/s':>9s} {'kernel s/s':>10s} "
          f"{'(median)':>9s} {'callback s/s':>12s} {'loop/kernel':>11s}   (median of {a.runs})")
    for name in SCENARIOS:
        med = {k: float(np.median([r[k] for r in runs[name]])) for k in runs[name][0]}
        res[name] = {"runs": runs[name], "median": med}
        print(f"{name:13s} {med['loop_s_per_s']:9.4f} {med['card_s_per_s']:9.4f} "
              f"{med['kernel_s_per_s']:10.4f} "
              f"{med['kernel_median_s_per_s']:9.4f} "
              f"{med['callback_s_per_s']:12.4f} {med['loop/kernel']:11.2f}", flush=True)
    loop = res["full"]["median"]["loop_s_per_s"]
    if asps:
        asp = float(np.median(asps))
        paired = [s / r["loop_s_per_s"] for s, r in zip(asps, runs["full"], strict=True)]
        ceiling = asp / res["full"]["median"]["kernel_s_per_s"]
        res["aspsim"] = {"s_per_s": asp, "runs": asps, "aspsim/loop": asp / loop,
                         "per_round": paired, "aspsim/kernel": ceiling}
        print(f"aspsim FxLMS (full, beside ours in every round): {asp:.3f} s/s "
              f"(rounds: {', '.join(f'{v:.3f}' for v in asps)}); the full loop is "
              f"{asp / loop:.1f}x faster (criterion: >= 80x); per round "
              f"{', '.join(f'{v:.1f}x' for v in paired)}")
        print(f"  the full controller alone would be {ceiling:.1f}x (the loop's ceiling: "
              f"the card and the per-block Python free)")
        for name in SCENARIOS:
            if name != "full" and name.startswith("full"):
                lp = res[name]["median"]["loop_s_per_s"]
                print(f"  {name}: {asp / lp:.1f}x")
    else:
        res["quoted_aspsim"] = {"s_per_s": QUOTED_ASPSIM_S_PER_S,
                                "quoted/loop": QUOTED_ASPSIM_S_PER_S / loop}
        print(f"aspsim FxLMS not run (no installable version ships it; see --aspsim-examples):"
              f" against the issue's QUOTED {QUOTED_ASPSIM_S_PER_S} s/s (an earlier session's"
              f" figure, not measured here) the full loop is "
              f"{QUOTED_ASPSIM_S_PER_S / loop:.1f}x faster (criterion: >= 80x)")
    res["steal_share"] = steal.share()
    print(f"{steal_text(res['steal_share'])} over the runs (a virtual machine's hypervisor)")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
