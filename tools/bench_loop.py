#!/usr/bin/env python
"""Benchmark the closed loop on the loopback card: controller + plant + bookkeeping.

Usage: ``python tools/bench_loop.py [--runs N] [--seconds S] [--json FILE]``

Scenarios from configs/loopback-broadband.yaml (30 x 30, I = L = 90, fs 2048,
block 32, broadband primary): ``full`` (one group, full coupling) and
``grouped`` (the paper's two groups).  For each run, in one process:
``loop_s_per_s`` the wall time of ``run_control`` on the unpaced loopback
card per simulated second (the loop only: warm-up and the report excluded,
from the report's ``wall_s``), ``kernel_s_per_s`` the same controller's
``process`` alone on the same number of blocks of random data (the loop's
floor; ``(median)`` from its median block, less sensitive to a loaded
machine), ``callback_s_per_s`` the engine callback's own time (the report's
median callback time per block period), and ``loop/kernel`` the ratio: the
rest (plant, Python per block) is ``loop/kernel - 1`` of the kernel.
Medians over the runs; the machine is shared, so compare ratios of the same run.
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
SCENARIOS = {
    "full": {"geometry": {"groups": [{"mics": "1-30", "sources": "1-30"}]}},
    "grouped": {},
}


def make_cfg(name: str, seconds: float):
    from bpc_rt.config import validate_data
    data = yaml.safe_load((ROOT / "configs" / "loopback-broadband.yaml").read_text())
    for sec, upd in SCENARIOS[name].items():
        data.setdefault(sec, {}).update(upd)
    data["control"].update({"duration_s": seconds, "off_s": 1.0, "fade_s": 0.5,
                            "measure_s": 1.0})
    return validate_data(data)


def kernel_only(cfg, n_blocks: int) -> float:
    """Seconds for ``n_blocks`` of the configured controller alone."""
    from bpc_rt.geometry import build_geometry
    from bpc_rt.modes.control import build_controller, load_model
    from bpc_rt.modes.plan import make_plan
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
    from bpc_rt.modes.control import run_control
    cfg = make_cfg(name, seconds)
    rep = run_control(cfg, out=lambda s: None).report
    n_blocks = int(round(rep["duration_s"] * cfg.fs / cfg.audio.block))
    k, k_med = kernel_only(cfg, n_blocks)
    return {"loop_s_per_s": rep["wall_s"] / rep["duration_s"],
            "kernel_s_per_s": k / rep["duration_s"],
            "kernel_median_s_per_s": k_med / (rep["block_period_ms"] * 1e-3),
            "callback_s_per_s": rep["callback_ms"]["median"] / rep["block_period_ms"],
            "loop/kernel": rep["wall_s"] / k}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    res = {}
    print(f"{'scenario':9s} {'loop s/s':>9s} {'kernel s/s':>10s} {'(median)':>9s} "
          f"{'callback s/s':>12s} {'loop/kernel':>11s}")
    for name in SCENARIOS:
        runs = [run_one(name, a.seconds) for _ in range(a.runs)]
        med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
        res[name] = {"runs": runs, "median": med}
        print(f"{name:9s} {med['loop_s_per_s']:9.4f} {med['kernel_s_per_s']:10.4f} "
              f"{med['kernel_median_s_per_s']:9.4f} "
              f"{med['callback_s_per_s']:12.4f} {med['loop/kernel']:11.2f}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
