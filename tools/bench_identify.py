#!/usr/bin/env python
"""Benchmark ``bpc-rt identify`` on the loopback card: wall time, peak memory, accuracy.

Usage: ``python tools/bench_identify.py [--runs N] [--only NAME ...] [--json FILE]``

Scenarios (white noise on all sources at once, 40 dB SNR, 2 repetitions):
``2048-I200`` the default (configs/loopback.yaml, 30 s), ``2048-I600`` a room's
path length at 2048 Hz (plant responses of 512 taps), ``48k-I1024`` a lab at
48 kHz (configs/loopback-48k.yaml: 30 x 30, block 256, 10 s).  Each run is a
fresh process (``bpc-rt identify``'s own code path, ``run_identify``) that
reports its wall time from launch, its peak resident memory
(``resource.getrusage``) and the worst and median misalignment of the
identified paths against the plant's true ones.  The table gives medians
over the runs and the ratio of each to its limit (120 s, 4 GB, -30 dB).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LIMITS = {"wall_s": 120.0, "peak_rss_gb": 4.0, "worst_db": -30.0}

SCENARIOS = {
    "2048-I200": ("loopback.yaml", {}),
    "2048-I600": ("loopback.yaml", {"control": {"path_taps": 600},
                                    "acoustics": {"ir_taps": 512}}),
    "48k-I1024": ("loopback-48k.yaml", {}),
}

CHILD = r"""
import json, resource, sys, time, tempfile
t0 = time.perf_counter()
import yaml
from bpc_rt.config import validate_data
from bpc_rt.modes.identify import run_identify
data = yaml.safe_load(open(sys.argv[1]))
for sec, upd in json.loads(sys.argv[2]).items():
    data.setdefault(sec, {}).update(upd)
cfg = validate_data(data)
with tempfile.TemporaryDirectory() as d:
    rep = run_identify(cfg, out=d + "/p.npz", log=lambda s: None)
mis = rep["quality"]["misalignment_vs_plant_db"]
import numpy as np
print(json.dumps({"wall_s": time.perf_counter() - t0, "measure_s": rep["measure_s"],
                  "solve_s": rep["solve_s"],
                  "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
                  "worst_db": float(np.max(mis)), "median_db": float(np.median(mis)),
                  "iterations": [s["iterations"] for s in rep["solver"]]}))
"""


def run_one(name: str) -> dict:
    cfg, upd = SCENARIOS[name]
    p = subprocess.run([sys.executable, "-c", CHILD, str(ROOT / "configs" / cfg),
                        json.dumps(upd)], capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--only", nargs="*", default=list(SCENARIOS))
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    out = {}
    print(f"{'scenario':11s} {'wall s':>7s} {'/120':>5s} {'measure':>7s} {'solve':>6s} "
          f"{'RSS GB':>6s} {'/4':>5s} {'worst dB':>8s} {'median':>7s}  CG iterations")
    for name in a.only:
        runs = [run_one(name) for _ in range(a.runs)]
        med = {k: float(np.median([r[k] for r in runs])) for k in runs[0] if k != "iterations"}
        out[name] = {"runs": runs, "median": med}
        print(f"{name:11s} {med['wall_s']:7.1f} {med['wall_s'] / LIMITS['wall_s']:5.2f} "
              f"{med['measure_s']:7.1f} {med['solve_s']:6.1f} {med['peak_rss_gb']:6.2f} "
              f"{med['peak_rss_gb'] / LIMITS['peak_rss_gb']:5.2f} {med['worst_db']:8.1f} "
              f"{med['median_db']:7.1f}  {runs[-1]['iterations']}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
