#!/usr/bin/env python
"""How long ``bpc-rt control`` takes from launch to a running stream, and where it goes.

Usage: ``python tools/bench_startup.py [--runs N] [--config FILE ...] [--json FILE] [--phases]``

``launch_to_stream``: the real command (``bpc-rt control --config FILE``) is
launched as a fresh process, told to report to a notify socket of our own
(``NOTIFY_SOCKET``, as systemd's ``Type=notify`` does), and timed from just
before ``exec`` to its ``READY=1``, which the supervisor sends once the
stream runs and the callback has processed a block; then it is stopped
(SIGTERM). Interpreter start-up, imports, the geometry, the paths, the
kernels' cache loads, the plant and the first block are all in it. Medians
over ``--runs``, against the 2 s limit; the first run after an edit or an
install compiles (cold), so run it twice.

``--phases`` also repeats ``run_control``'s steps in a child process with a
clock at each: ``import``, ``config``, ``plan`` (geometry and channel
plan), ``model`` (the from-plant paths), ``controller`` (build),
``ctl_warm`` (the FXLMS kernels from numba's cache, or compiled),
``engine_warm`` (the callback's kernels), ``backend`` (the loopback plant, its
kernel compiled or loaded as the card is built), ``first_block``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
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
from bpc_rt.plan import make_plan
from bpc_rt.modes.control import build_controller, load_model
from bpc_rt.engine import Engine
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


def launch_to_stream(config: str, timeout_s: float = 120.0) -> dict:
    """One launch of ``bpc-rt control``: seconds to READY=1 (stream running)."""
    with tempfile.TemporaryDirectory() as tmp:
        addr = os.path.join(tmp, "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(addr)
        sock.settimeout(timeout_s)
        env = dict(os.environ, NOTIFY_SOCKET=addr)
        cmd = [sys.executable, "-m", "bpc_rt", "control", "--config", config,
               "--duration", "0", "--force"]
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
        try:
            while True:
                msg = sock.recv(4096).decode()
                if "READY=1" in msg.split("\n"):
                    t = time.perf_counter() - t0
                    break
        except TimeoutError:
            p.kill()
            out, err = p.communicate()
            raise SystemExit(f"no READY=1 within {timeout_s:g} s:\n{err[-2000:]}") from None
        finally:
            sock.close()
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=30)
        notes = [ln for ln in err.splitlines() if "compiling" in ln]
        return {"launch_to_stream": t, "compile_notices": notes}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--config", nargs="*", default=[str(ROOT / "configs" / "loopback.yaml")])
    ap.add_argument("--phases", action="store_true", help="also time run_control's steps")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    result = {}
    for config in a.config:
        runs = [launch_to_stream(config) for _ in range(a.runs)]
        ts = [r["launch_to_stream"] for r in runs]
        med = float(np.median(ts))
        print(f"{Path(config).name}: launch to stream {med:.3f} s median of {len(ts)} "
              f"(min {min(ts):.3f}, max {max(ts):.3f}; {med / 2.0:.2f} of the 2 s limit)"
              + ("; compiled: " + "; ".join(runs[0]["compile_notices"])
                 if runs[0]["compile_notices"] else ""), flush=True)
        entry = {"runs": ts, "median": med, "compile_notices": runs[0]["compile_notices"]}
        if a.phases:
            phases = []
            for _ in range(a.runs):
                p = subprocess.run([sys.executable, "-c", CHILD, config], capture_output=True,
                                   text=True, check=True)
                phases.append(json.loads(p.stdout.strip().splitlines()[-1]))
            pm = {k: float(np.median([r[k] for r in phases])) for k in phases[0]}
            for k, v in pm.items():
                print(f"  {k:15s} {v:7.3f} s")
            entry["phases"] = pm
        result[config] = entry
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
