"""``bpc-rt reproduce``: drive the boundary pressure to a target instead of to zero.

The same run as ``control`` (one engine, one controller, one supervisor, the
same safety and service life); only the error differs: measured pressure
minus the target (``kernels.engine_io.shape_errors``), with the target file's
reference as the FXLMS reference and the primary output silent.
"""

from __future__ import annotations

import dataclasses

from ..geometry import build_geometry
from ..target import load_target_for, prewhiten
from .control import run_control

__all__ = ["run_reproduce"]


def run_reproduce(cfg, *, target, **kw):
    """Reproduce ``target`` (a target file's path) on the configured backend.

    Keyword arguments are :func:`~bpc_rt.modes.control.run_control`'s. The
    report adds ``mean_reproduction_error_mics_db``, ``reproduction_error_mics_db``
    (per mic), ``reproduction_error_interior_db`` (per interior mic, when the
    target file holds their target) and the same over time and frequency.
    """
    geo = build_geometry(cfg.geometry)
    t = load_target_for(target, cfg, geo)
    out = kw.get("out") or (lambda s: print(s, flush=True))
    kw["out"] = out
    out(f"reproduce: {t.meta.get('description', target)} from {target}")
    rc = cfg.reproduce
    ref, info = prewhiten(t.reference, order=rc.prewhiten_order, floor_db=rc.prewhiten_floor_db)
    if info["order"]:
        out(f"reference pre-whitened (order {info['order']}, floor {info['floor_db']:g} dB): "
            f"spectral spread {info['spread_db_before']:.1f} -> {info['spread_db_after']:.1f} dB")
        t = dataclasses.replace(t, reference=ref, meta={**t.meta, "prewhiten": info})
    res = run_control(cfg, target=t, **kw)
    r = res.report
    inner = r["reproduction_error_interior_db"]
    bd = r.get("reproduction_error_mics_band_db")
    out(f"reproduction error: error mics {r['mean_reproduction_error_mics_db']:.1f} dB"
        + ("" if bd is None else " ({:.1f} dB over the target's {:g}-{:g} Hz)".format(
            bd["db"], *bd["band_hz"]))
        + ("" if inner is None else "; interior: " + ", ".join(
            f"{k} {v:.1f} dB" for k, v in inner.items())))
    return res
