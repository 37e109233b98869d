"""The paper's remark as a measurement: the margin and the attenuation of the configured
grouping (default: the embedded loopback's 2 x 16) against wall absorption, from
anechoic to a live room, with the filter lengths the room needs. Writes the figures
as JSON and the plot of docs/grouping.md.

    .venv/bin/python docs/gen/room_grouping.py [--config F] --out FILE.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from bpc_rt.acoustics.margin import full_band, grouping_margin
from bpc_rt.acoustics.room import room_impulse_responses
from bpc_rt.audio.plant import model_paths
from bpc_rt.cli import _default_config
from bpc_rt.config import load_config
from bpc_rt.config.model import RoomConfig
from bpc_rt.errors import SafetyTrip
from bpc_rt.geometry import build_geometry
from bpc_rt.modes.control import run_control
from bpc_rt.plan import make_plan
from bpc_rt.store import to_jsonable


def taps_needed(h: np.ndarray, floor_db: float) -> int:
    """Taps holding all but ``floor_db`` of the energy of the worst path."""
    e = np.cumsum(h[..., ::-1] ** 2, axis=-1)[..., ::-1]       # energy from tap n on
    tail = e / np.maximum(e[..., :1], 1e-300)
    over = (tail > 10.0 ** (floor_db / 10.0)).sum(axis=-1)
    return int(over.max())


def eyring_rt60(dims, absorption: float, c: float) -> float:
    """Eyring's reverberation time of a shoebox with one energy absorption, s."""
    x, y, z = dims
    volume, surface = x * y * z, 2.0 * (x * y + y * z + x * z)
    if absorption >= 1.0:
        return 0.0
    return 24.0 * np.log(10.0) * volume / (c * surface * -np.log(1.0 - absorption))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config")
    p.add_argument("--absorption", type=float, nargs="+",
                   default=[1.0, 0.7, 0.5, 0.35, 0.2, 0.1])
    p.add_argument("--max-order", type=int, default=3)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--out", required=True,
                   help="the picture (docs/grouping.png: regenerate the repository's)")
    a = p.parse_args(argv)
    base = load_config(a.config or _default_config())
    f0 = base.signal.frequency_hz
    rows = []
    for alpha in a.absorption:
        room = RoomConfig(absorption=alpha, max_order=a.max_order)
        cfg = dataclasses.replace(base, loopback=dataclasses.replace(base.loopback, room=room))
        geo = build_geometry(cfg.geometry)
        plan = make_plan(cfg, geo)
        g = model_paths(cfg, geo, plan)
        tone = grouping_margin(g, plan.groups, plan.fs, [f0]).worst
        fine = grouping_margin(g, plan.groups, plan.fs, full_band(plan.fs, plan.path_taps))
        long = room_impulse_responses(geo.mics, geo.sources, room, fs=plan.fs,
                                      c=cfg.acoustics.speed_of_sound, n_taps=4096)
        need = {f"{d:g} dB": taps_needed(long, d) for d in (-20.0, -30.0)}
        rt60 = eyring_rt60(room.dimensions, alpha, cfg.acoustics.speed_of_sound)
        try:
            rep = run_control(cfg, duration=a.duration, out=lambda s: None, force=True).report
            att, trip = rep["mean_attenuation_mics_db"], None
        except SafetyTrip as exc:
            att, trip = None, str(exc)
        row = {"absorption": alpha, "max_order": a.max_order, "margin_at_tone": tone,
               "tone_hz": f0, "margin_worst_0_fs2": fine.worst, "worst_hz": fine.worst_hz,
               "negative_fraction_0_fs2": float(np.mean(fine.margin <= 0)),
               "attenuation_mics_db": att, "tripped": trip, "taps_needed": need,
               "rt60_eyring_s": rt60, "taps_for_full_tail_30db": int(np.ceil(rt60 / 2 * plan.fs)),
               "path_taps": plan.path_taps}
        rows.append(row)
        print(f"absorption {alpha:4.2f}: margin at {f0:g} Hz {tone:+.5f}, worst 0-"
              f"{plan.fs / 2:g} Hz {fine.worst:+.4f} at {fine.worst_hz:.0f} Hz, negative on "
              f"{100 * row['negative_fraction_0_fs2']:.0f}% of the band; attenuation "
              + (f"{att:.1f} dB" if att is not None else f"TRIP ({trip})")
              + "; taps for the image model's tail to -20/-30 dB: "
              + "/".join(str(v) for v in need.values())
              + f"; Eyring RT60 {rt60:.2f} s, a full tail to -30 dB needs "
              + f"{row['taps_for_full_tail_30db']} taps", flush=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(to_jsonable(rows), indent=1) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bpc_rt.store import save_figure
    x = [r["absorption"] for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.4), dpi=100)
    ax[0].plot(x, [r["margin_at_tone"] for r in rows], "o-")
    ax[0].set_title(f"margin at {f0:g} Hz")
    ax[0].set_ylabel("min Re(eig) / max Re(eig)")
    ax[1].plot(x, [r["attenuation_mics_db"] or np.nan for r in rows], "o-")
    ax[1].set_title(f"attenuation at the error mics after {a.duration:g} s (dB)")
    ax[2].plot(x, [r["negative_fraction_0_fs2"] * 100 for r in rows], "o-", label="negative %")
    ax2 = ax[2].twinx()
    ax2.plot(x, [r["taps_needed"]["-30 dB"] for r in rows], "s--", color="tab:red",
             label="taps for -30 dB tail")
    ax2.axhline(rows[0]["path_taps"], color="tab:red", lw=0.8, ls=":")
    ax2.set_ylabel("taps (red; dotted: control.path_taps)")
    ax[2].set_title(f"0-{base.fs / 2:g} Hz: % of band with margin < 0")
    for axx in ax:
        axx.set_xlabel("wall energy absorption (1 = anechoic)")
        axx.invert_xaxis()
        axx.grid(True, alpha=0.3)
    fig.suptitle(f"{len(base.geometry.groups or [1])} groups, {base.geometry.n_mics} mics, "
                 f"room {RoomConfig().dimensions} m, image order {a.max_order}")
    fig.tight_layout()
    save_figure(fig, out)
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
