"""Does the sign of the grouping margin predict convergence? Run control on set-ups
that appear in no config or test (counts, radii, group sizes, tones) and print, for
each, the margin at the tone, the predicted e-fold time and what control did.

    .venv/bin/python docs/gen/margin_sweep.py [--json out/margin_sweep.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from bpc_rt.acoustics.margin import grouping_margin
from bpc_rt.audio.plant import model_paths
from bpc_rt.config import validate_data
from bpc_rt.errors import SafetyTrip
from bpc_rt.geometry import build_geometry
from bpc_rt.modes.control import run_control
from bpc_rt.plan import make_plan
from bpc_rt.store import to_jsonable


def setup(n, radius, src_ratio, sizes, f0, *, order=None, duration=16.0):
    """A loopback config: ``n`` Fibonacci mics, groups of ``sizes`` (index order or ``order``)."""
    idx = list(range(1, n + 1)) if order is None else [int(v) + 1 for v in order]
    groups, a = [], 0
    for s in sizes:
        part = idx[a:a + s]
        groups.append({"mics": part, "sources": part})
        a += s
    return validate_data({
        "fs": 2048,
        "geometry": {"sphere_radius": radius, "n_mics": n, "mic_layout": "fibonacci",
                     "source_radius": radius * src_ratio, "groups": groups},
        "audio": {"backend": "loopback", "block": 32},
        "signal": {"kind": "tone", "frequency_hz": f0, "level": 0.5},
        "control": {"paths": "from-plant", "path_taps": 200, "filter_taps": 10,
                    "step": 0.03, "duration_s": duration},
    })


SETUPS = [  # (mics, radius m, source/mic radius, group sizes, tone Hz)
    (8, 0.22, 2.0, (4, 4), 250.0), (8, 0.22, 2.0, (4, 4), 420.0),
    (10, 0.25, 1.8, (5, 5), 200.0), (10, 0.25, 1.8, (5, 5), 350.0),
    (9, 0.40, 1.5, (3, 3, 3), 180.0), (9, 0.40, 1.5, (3, 3, 3), 260.0),
    (14, 0.35, 2.0, (7, 7), 240.0), (14, 0.35, 2.0, (4, 5, 5), 240.0),
    (16, 0.20, 2.5, (8, 8), 500.0), (6, 0.15, 2.0, (3, 3), 600.0),
]


def run_one(n, r, k, sizes, f0, duration):
    cfg = setup(n, r, k, sizes, f0, duration=duration)
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    g = model_paths(cfg, geo, plan)
    m = grouping_margin(g, plan.groups, plan.fs, [f0]).worst
    t0 = time.perf_counter()
    try:
        rep = run_control(cfg, out=lambda s: None, force=True).report
        tripped, att = False, rep["mean_attenuation_mics_db"]
    except SafetyTrip:
        tripped, att = True, None
    return {"mics": n, "radius_m": r, "source_radius_m": r * k, "groups": list(sizes),
            "tone_hz": f0, "margin": m, "tripped": tripped, "attenuation_db": att,
            "predicted": "converge" if m > 0 else "diverge",
            "agrees": (m > 0) != tripped, "wall_s": time.perf_counter() - t0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--json")
    a = p.parse_args(argv)
    rows = []
    for s in SETUPS:
        row = run_one(*s, a.duration)
        rows.append(row)
        done = "TRIP" if row["tripped"] else f"ran {row['attenuation_db']:.1f} dB"
        print(f"{row['mics']:3d} mics r={row['radius_m']:.2f} m groups {row['groups']} "
              f"{row['tone_hz']:5.0f} Hz: margin {row['margin']:+.4f} -> "
              f"{done}  "
              f"{'ok' if row['agrees'] else 'WRONG'}", flush=True)
    n_ok = sum(r["agrees"] for r in rows)
    print(f"sign of the margin predicted {n_ok} of {len(rows)} runs")
    if a.json:
        from pathlib import Path
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(to_jsonable(rows), indent=1))
    return 0 if n_ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
