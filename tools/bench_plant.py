#!/usr/bin/env python
"""Time the loopback card's plant (``PartitionedFir``) per block, on the true plants of
three set-ups: the broadband config at 2048 Hz (blocks of 32, paths of 256 taps), the
48 kHz config with paths of 4096 taps (blocks of 256), and the broadband config in a
shoebox room (paths of 1024 taps).

Usage: ``python tools/bench_plant.py [--rounds 7] [--seconds 2] [--json FILE]``

Prints, per set-up, the median over rounds of the time per block (ms), the plant's
time per stream second (s/s: below 1 it runs faster than real time), its share of
the block period, and the largest error against ``scipy.signal.lfilter`` on the
benchmark's own input, relative to the output's largest sample.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
SETUPS = {
    "2048 Hz, B 32, 256 taps": ("loopback-broadband.yaml", {}),
    "48 kHz, B 256, 4096 taps": ("loopback-48k.yaml", {"acoustics": {"ir_taps": 4096}}),
    "room, 2048 Hz, B 32, 1024 taps": ("loopback-broadband.yaml", {
        "acoustics": {"ir_taps": 1024}, "loopback": {"room": {"max_order": 3}}}),
}


def plant_of(config: str, updates: dict):
    from bpc_rt.audio.plant import build_plant
    from bpc_rt.config import validate_data
    from bpc_rt.geometry import build_geometry
    from bpc_rt.plan import make_plan
    data = yaml.safe_load((ROOT / "configs" / config).read_text())
    for section, upd in updates.items():
        data.setdefault(section, {}).update(upd)
    cfg = validate_data(data)
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    return build_plant(cfg, geo, plan, None).h, plan.fs, plan.block


def error_vs_lfilter(fir, h, block: int) -> float:
    from scipy.signal import lfilter
    rng = np.random.default_rng(1)
    n = block * max(4, 2 * fir.n_parts)
    x = rng.standard_normal((h.shape[1], n)).astype(np.float32)
    out = np.zeros((h.shape[0], block), np.float32)
    got = np.zeros((h.shape[0], n))
    fir.reset()
    for k in range(n // block):
        fir.process(x[:, k * block:(k + 1) * block], out)
        got[:, k * block:(k + 1) * block] = out
    want = np.array([sum(lfilter(h[o, i], 1.0, x[i]) for i in range(h.shape[1]))
                     for o in range(h.shape[0])])
    return float(np.abs(got - want).max() / np.abs(want).max())


def main(argv=None) -> int:
    from bpc_rt.audio.fir import PartitionedFir
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--seconds", type=float, default=2.0, help="stream seconds a round")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    res = {}
    print(f"{'set-up':32s} {'paths':>13s} {'ms/block':>9s} {'s/s':>7s} {'of period':>9s} "
          f"{'vs lfilter':>10s}")
    for name, (config, upd) in SETUPS.items():
        h, fs, block = plant_of(config, upd)           # [card in, card out, t]
        fir = PartitionedFir(h, block)
        x = np.random.default_rng(0).standard_normal((fir.n_in, block)).astype(np.float32)
        out = np.zeros((fir.n_out, block), np.float32)
        n = max(20, int(a.seconds * fs / block))
        per = []
        for _ in range(a.rounds):
            t0 = time.perf_counter()
            for _ in range(n):
                fir.process(x, out)
            per.append((time.perf_counter() - t0) / n)
        med = float(np.median(per))
        err = error_vs_lfilter(fir, h, block)
        res[name] = {"shape": list(h.shape), "block": block, "fs": fs, "ms_per_block": 1e3 * med,
                     "s_per_s": med * fs / block, "rounds_ms": [1e3 * t for t in per],
                     "error_vs_lfilter": err}
        print(f"{name:32s} {'x'.join(map(str, h.shape)):>13s} {1e3 * med:9.3f} "
              f"{med * fs / block:7.3f} {100 * med * fs / block:8.1f}% {err:10.1e}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
