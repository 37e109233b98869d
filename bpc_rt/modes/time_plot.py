"""The plots of ``simulate time`` (time.png) and the geometry panel shared with them."""

from __future__ import annotations

import numpy as np

from ..store import save_figure

__all__ = ["plot_geometry", "plot_time"]


def plot_geometry(ax, res: dict) -> None:
    """Mics, sources, interior mics and primary direction, seen from above (x, y)."""
    mics = np.asarray(res["mic_positions_m"], float).reshape(-1, 3)
    src = np.asarray(res["source_positions_m"], float).reshape(-1, 3)
    inner = np.asarray(res.get("interior_mic_positions_m", []), float).reshape(-1, 3)
    a = float(res["sphere_radius_m"])
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(a * np.cos(t), a * np.sin(t), color="0.6", lw=0.8)
    ax.scatter(src[:, 0], src[:, 1], s=14, marker="s", color="C1", label=f"sources ({len(src)})")
    ax.scatter(mics[:, 0], mics[:, 1], s=12, color="C0", label=f"mics ({len(mics)})")
    for j, p in enumerate(mics):
        ax.annotate(str(j + 1), p[:2], fontsize=5, color="C0")
    if len(inner):
        ax.scatter(inner[:, 0], inner[:, 1], s=30, marker="*", color="C3",
                   label="interior mics")
        for nm, p in zip(res.get("interior_mic_names", []), inner, strict=False):
            ax.annotate(nm, p[:2], fontsize=6, color="C3")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"geometry: {res.get('geometry_source', '')}", fontsize=9)
    ax.legend(fontsize=6, loc="upper right")


def plot_time(res: dict, path) -> bool:
    """Attenuation against frequency (tones or spectra), eigenfrequencies dotted."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, (ax, axg) = plt.subplots(1, 2, figsize=(12, 4.8), dpi=100,
                                  gridspec_kw={"width_ratios": [2.6, 1]})
    f = np.asarray(res["frequency_hz"], float)
    if res["signal"] == "tone":
        ax.plot(f, res["attenuation_interior_db"], "-o", ms=2, color="C0",
                label=f"inside ({res['observation_points']} points)")
        ax.plot(f, res["attenuation_mics_db"], "--", color="C3", label="error mics (mean)")
        for i, (nm, v) in enumerate(res["attenuation_interior_mics_db"].items()):
            ax.plot(f, v, ":", color=f"C{2 + i}", label=f"interior mic {nm}")
        title = (f"time domain, tones: L = {res['filter_taps']}, I = {res['path_taps']}, "
                 f"{res['converge_samples']} samples to converge")
    else:
        sig, fil = res["from_signals"], res["from_filters"]
        ff = np.asarray(res["filters_frequency_hz"], float)
        ax.plot(ff, fil["attenuation_interior_db"], "-", color="C0",
                label="inside, from the filters")
        ax.plot(ff, fil["attenuation_mics_db"], "--", color="C3", label="mics, from the filters")
        ax.plot(f, sig["attenuation_interior_db"], "-", color="C0", alpha=0.35,
                label="inside, measured")
        ax.plot(f, sig["attenuation_mics_db"], "--", color="C3", alpha=0.35,
                label="mics, measured")
        for i, (nm, v) in enumerate(zip(res["interior_mic_names"],
                                        fil["attenuation_interior_mics_db"], strict=False)):
            ax.plot(ff, v, ":", color=f"C{2 + i}", label=f"interior mic {nm}, filters")
        title = (f"time domain, noise {res['band_hz'][0]:g}-{res['band_hz'][1]:g} Hz: "
                 f"L = {res['filter_taps']}, I = {res['path_taps']}")
        f = ff
    for i, fe in enumerate(res["dirichlet_eigenfrequencies_hz"]):
        if f.size and f[0] <= fe <= f[-1]:
            ax.axvline(fe, color="0.4", ls=":", lw=1.0,
                       label="Dirichlet eigenfrequencies" if i == 0 else None)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("attenuation (dB)")
    ax.set_title(title + f", fs = {res['fs']:g} Hz, a = {res['sphere_radius_m']:g} m",
                 fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    plot_geometry(axg, res)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return True
