#!/usr/bin/env python
"""Where the start of ``bpc-rt control`` goes, phase by phase, up to the stream opening.

Usage: ``python tools/bench_startup.py [--runs N] [--config FILE] [--json FILE]``

Each run is a fresh process that repeats ``run_control``'s steps up to
``backend.start`` with a clock at each: ``import`` (python start to
``bpc_rt.cli`` imported, interpreter start-up included), ``config``,
``plan`` (geometry and channel plan), ``model`` (the from-plant paths),
``controller`` (build), ``ctl_warm`` (the FXLMS kernels from numba's cache,
or compiled), ``engine_warm`` (the callback's kernels), ``backend`` (the
loopback plant: impulse responses, sensor noise level, its FIR engine),
``first_block`` (the first call into the plant and the callback), and
``open`` the sum, against the 2 s limit.  Medians over the runs.  Run it twice
after an edit: the first compiles (cold), the next ones load the cache (warm).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
t = {"t0": time.perf_counter()}
stamp = lambda k: t.__setitem__(k, time.perf_counter())
import bpc_rt.cli  # noqa
from bpc_rt.config import load_config
from bpc_rt.geometry import build_geometry
from bpc_rt.modes.plan import make_plan
from bpc_rt.modes.control import build_controller, load_model
from bpc_rt.modes.engine import Engine
from bpc_rt.audio.factory import make_backend
from bpc_rt.signals import make_primary
stamp("import")
cfg = load_config(sys.argv[1])
stamp("config")
geo = build_geometry(cfg.geometry); plan = make_plan(cfg, geo)
primary = make_primary(cfg.signal, plan.fs)
stamp("plan")
g, _ = load_model(cfg, geo, plan, None)
stamp("model")
ctl = build_controller(cfg, g, plan, primary.power)
eng = Engine(plan, ctl, primary, output_limit=cfg.control.output_limit, ring_seconds=4.0)
stamp("controller")
ctl.warm_up()
stamp("ctl_warm")
eng.warm_up()
stamp("engine_warm")
be = make_backend(cfg, geo, plan, primary)
stamp("backend")
be.start(eng.callback)
be.advance(1)
stamp("first_block")
be.stop()
keys = list(t)
out = {k: t[k] - t[p] for p, k in zip(keys, keys[1:])}
out["open"] = t["first_block"] - t["t0"]
print(json.dumps(out))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--config", default=str(ROOT / "configs" / "loopback.yaml"))
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    runs = []
    for _ in range(a.runs):
        t0 = __import__("time").perf_counter()
        p = subprocess.run([sys.executable, "-c", CHILD, a.config], capture_output=True,
                           text=True, check=True)
        r = json.loads(p.stdout.strip().splitlines()[-1])
        r["launch_to_open"] = __import__("time").perf_counter() - t0
        runs.append(r)
    med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    for k, v in med.items():
        extra = f"  ({v / 2.0:.2f} of the 2 s limit)" if k in ("open", "launch_to_open") else ""
        print(f"{k:15s} {v:7.3f} s{extra}")
    if a.json:
        Path(a.json).write_text(json.dumps({"runs": runs, "median": med}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
