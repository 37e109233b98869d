"""The paper's frequency-domain study (section 3.2, Figs. 4-6).

At every frequency: the optimal regularised command of the secondary sources
for the primary field at the error mics, and the mean attenuation it gives
at the mics and over the interior observation mesh.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..acoustics import (mean_attenuation_db, optimal_command, sphere_eigenfrequencies,
                         total_pressure, transfer_matrix)
from ..errors import ConfigError
from ..geometry import Geometry, build_geometry
from ..store import atomic_write_json, save_figure

__all__ = ["FreqResult", "frequency_grid", "plot_freq", "run_freq_study", "summary_table",
           "write_freq_outputs"]

_CHUNK = 256  # frequencies per batch: bounds memory on fine sweeps


@dataclass(frozen=True)
class FreqResult:
    """Attenuation (dB) against frequency, and what produced it."""
    frequency_hz: np.ndarray
    attenuation_interior_db: np.ndarray
    attenuation_mics_db: np.ndarray
    attenuation_named_db: dict
    beta: float
    speed_of_sound: float
    eigenfrequencies_hz: np.ndarray
    geometry: Geometry
    seconds: float

    def to_dict(self) -> dict:
        g = self.geometry
        return {
            "bpc_rt_version": __version__,
            "frequency_hz": self.frequency_hz,
            "attenuation_interior_db": self.attenuation_interior_db,
            "attenuation_mics_db": self.attenuation_mics_db,
            "attenuation_interior_mics_db": self.attenuation_named_db,
            "beta": self.beta,
            "speed_of_sound_m_s": self.speed_of_sound,
            "dirichlet_eigenfrequencies_hz": self.eigenfrequencies_hz,
            "sphere_radius_m": g.sphere_radius,
            "mic_positions_m": g.mics,
            "source_positions_m": g.sources,
            "primary_positions_m": g.primary,
            "observation_positions_m": g.observation,
            "interior_mic_names": list(g.interior_names),
            "interior_mic_positions_m": g.interior,
            "primary_amplitude": 1.0,
            "transfer_function": "exp(-j k r) / r",
            "seconds": self.seconds,
        }


def frequency_grid(fmin: float, fmax: float, fstep: float) -> np.ndarray:
    """fmin, fmin + fstep, ... up to fmax included (within a tenth of a step)."""
    n = int(np.floor((fmax - fmin) / fstep + 0.1)) + 1
    return fmin + fstep * np.arange(n)


def run_freq_study(cfg, *, beta=None, fmin=None, fmax=None, fstep=None,
                   progress: bool = False) -> FreqResult:
    """Sweep the optimal control over frequency for the set-up of ``cfg``.

    Overrides (``beta``, ``fmin`` ...) replace the config's ``simulate.freq``.
    """
    fc = cfg.simulate.freq
    beta = fc.beta if beta is None else float(beta)
    fmin = fc.fmin if fmin is None else float(fmin)
    fmax = fc.fmax if fmax is None else float(fmax)
    fstep = fc.fstep if fstep is None else float(fstep)
    errs = []
    if beta < 0 or not np.isfinite(beta):
        errs.append(f"--beta: must be >= 0, got {beta}")
    if not (fmin > 0):
        errs.append(f"--fmin: must be > 0, got {fmin}")
    if not (fstep > 0):
        errs.append(f"--fstep: must be > 0, got {fstep}")
    if fmax < fmin:
        errs.append(f"--fmax: must be >= fmin ({fmin}), got {fmax}")
    if errs:
        raise ConfigError(errs)
    freqs = frequency_grid(fmin, fmax, fstep)
    if len(freqs) > 5_000_000:
        raise ConfigError([f"--fstep: {len(freqs)} frequencies is too many; take a "
                           f"larger step"])
    c = cfg.acoustics.speed_of_sound
    geo = build_geometry(cfg.geometry)
    t0 = time.perf_counter()
    n = len(freqs)
    a_int = np.empty(n)
    a_mic = np.empty(n)
    a_named = np.empty((len(geo.interior), n))
    show = progress and sys.stderr.isatty()
    w = geo.mic_weights if geo.mic_weights is not None else np.ones(geo.n_mics)
    sw = np.sqrt(w)
    n_phys = geo.n_physical or geo.n_mics
    for start in range(0, n, _CHUNK):
        f = freqs[start:start + _CHUNK]
        G = transfer_matrix(geo.mics, geo.sources, f, c)
        p0 = transfer_matrix(geo.mics, geo.primary, f, c).sum(-1)
        # each error point weighs in the cost by its weight (remedies: weighted
        # interior mics; a second layer of mics is weight 1)
        u = optimal_command(G * sw[None, :, None], p0 * sw[None, :], beta)
        sl = slice(start, start + len(f))
        a_mic[sl] = mean_attenuation_db(p0[:, :n_phys], total_pressure(p0, G, u)[:, :n_phys])
        for pts, out in ((geo.observation, None), (geo.interior, a_named)):
            if len(pts) == 0:
                continue
            H = transfer_matrix(pts, geo.sources, f, c)
            pp = transfer_matrix(pts, geo.primary, f, c).sum(-1)
            pt = total_pressure(pp, H, u)
            if out is None:
                a_int[sl] = mean_attenuation_db(pp, pt)
            else:
                out[:, sl] = (20.0 * np.log10(np.abs(pp) / np.maximum(np.abs(pt), 1e-300))).T
        if show:
            done = min(start + _CHUNK, n)
            print(f"\rsimulate freq: {done}/{n} frequencies", end="", file=sys.stderr)
    if show:
        print(file=sys.stderr)
    eig = sphere_eigenfrequencies(geo.sphere_radius, c, max(fmax, 1.0))
    return FreqResult(frequency_hz=freqs, attenuation_interior_db=a_int,
                      attenuation_mics_db=a_mic,
                      attenuation_named_db={nm: a_named[i]
                                            for i, nm in enumerate(geo.interior_names)},
                      beta=beta, speed_of_sound=c, eigenfrequencies_hz=eig, geometry=geo,
                      seconds=time.perf_counter() - t0)


def plot_freq(res: FreqResult, path: Path) -> bool:
    """The paper's Figs. 4-6: attenuation against frequency, eigenfrequencies dotted."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(9, 4.8), dpi=110)
    f = res.frequency_hz
    ax.plot(f, res.attenuation_interior_db, "-", color="C0", lw=1.6,
            label=f"inside the sphere ({len(res.geometry.observation)} points)")
    ax.plot(f, res.attenuation_mics_db, "--", color="C3", lw=1.3,
            label=f"at the error mics ({res.geometry.n_mics})")
    for i, fe in enumerate(res.eigenfrequencies_hz):
        ax.axvline(fe, color="0.4", ls=":", lw=1.0,
                   label="Dirichlet eigenfrequencies" if i == 0 else None)
        ax.annotate(f"{fe:.0f} Hz", (fe, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(2, -12), textcoords="offset points", fontsize=8, color="0.3")
    ax.axhline(0.0, color="k", lw=0.6)
    finite = np.concatenate([res.attenuation_interior_db, res.attenuation_mics_db])
    finite = finite[np.isfinite(finite)]
    if finite.size:
        ax.set_ylim(max(finite.min() - 5, -80), min(finite.max() + 5, 100))
    ax.set_xlim(f[0], f[-1])
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("mean attenuation (dB)")
    ax.set_title(f"Boundary pressure control, optimal: beta = {res.beta:g}, "
                 f"c = {res.speed_of_sound:g} m/s, a = {res.geometry.sphere_radius:g} m")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return True


def write_freq_outputs(res: FreqResult, out_dir) -> dict:
    """Write DIR/freq.json and DIR/freq.png; return the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "freq.json"}
    atomic_write_json(paths["json"], res.to_dict())
    if plot_freq(res, out / "freq.png"):
        paths["png"] = out / "freq.png"
    return paths


def summary_table(res: FreqResult, at=(100, 200, 300, 400, 500, 566.7, 600, 800, 1000)) -> str:
    """A short text table of the attenuation at a few frequencies."""
    lines = [f"{'f (Hz)':>8} {'interior (dB)':>14} {'mics (dB)':>10}"]
    f = res.frequency_hz
    for fq in at:
        if fq < f[0] or fq > f[-1]:
            continue
        i = int(np.argmin(np.abs(f - fq)))
        lines.append(f"{f[i]:8.1f} {res.attenuation_interior_db[i]:14.1f} "
                     f"{res.attenuation_mics_db[i]:10.1f}")
    return "\n".join(lines)
