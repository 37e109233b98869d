"""Reproduce Epain & Friot's statements on bpc-rt's own engine, one row per statement.

    python docs/gen/reproduce_paper.py --out out/repro [--quick] [--write-docs]

Runs ``simulate freq`` (beta 0 and 0.9) on configs/paper-sim.yaml, the
time-domain tone sweep and broadband run (paper section 3.3) on the same set-up
at the paper's 8192 Hz, a tone sweep without leakage below 300 Hz, and the
experiment (section 4, configs/paper-experiment.yaml), then a set-up that no
config holds (another radius, mic count and rate). Writes DIR/reproduction.json
(section, statement, figure, criterion, pass) and DIR/reproduction.md with the
same table and the figures (DIR/reproduction/*.png); ``--write-docs`` writes those
two into the repository's docs/ instead. ``--quick`` takes coarser
sweeps and shorter runs. Exit status 1 if any row fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from bpc_rt.config import load_config  # noqa: E402
from bpc_rt.geometry import build_geometry  # noqa: E402
from bpc_rt.modes.simulate_freq import run_freq_study, write_freq_outputs  # noqa: E402
from bpc_rt.modes.simulate_time import (first_eigenfrequency, run_time_study,  # noqa: E402
                                        write_time_outputs)
from bpc_rt.store import atomic_write_bytes, atomic_write_json  # noqa: E402

CONFIGS = ROOT / "configs"


def _set(cfg, **sections):
    """cfg with fields of its sections replaced: _set(cfg, control={'leakage': 0})."""
    kw = {}
    for name, fields in sections.items():
        if isinstance(fields, dict):
            sub = getattr(cfg, name)
            if name == "simulate":
                fields = {k: dataclasses.replace(getattr(sub, k), **v) for k, v in fields.items()}
            kw[name] = dataclasses.replace(sub, **fields)
        else:
            kw[name] = fields
    return dataclasses.replace(cfg, **kw)


def _band(f, a, lo, hi):
    f, a = np.asarray(f, float), np.asarray(a, float)
    return a[(f >= lo) & (f <= hi)]


def _near(f, a, f0, frac):
    return _band(f, a, f0 * (1 - frac), f0 * (1 + frac))


def _separable(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether a plane separates point sets a and b (a linear programme)."""
    from scipy.optimize import linprog
    # find w, c with w.x - c >= 1 on a and <= -1 on b
    A = np.vstack([-np.hstack([a, -np.ones((len(a), 1))]), np.hstack([b, -np.ones((len(b), 1))])])
    res = linprog(np.zeros(4), A_ub=A, b_ub=-np.ones(len(A)), bounds=[(None, None)] * 4)
    return bool(res.status == 0)


def _merge(a: dict, b: dict) -> dict:
    """Two tone sweeps of one set-up as one, sorted by frequency."""
    f = np.concatenate([a["frequency_hz"], b["frequency_hz"]])
    order = np.argsort(f, kind="stable")
    out = dict(a)
    out["frequency_hz"] = f[order]
    for k in ("attenuation_mics_db", "attenuation_interior_db"):
        out[k] = list(np.concatenate([a[k], b[k]])[order])
    out["attenuation_interior_mics_db"] = {
        nm: list(np.concatenate([v, b["attenuation_interior_mics_db"][nm]])[order])
        for nm, v in a["attenuation_interior_mics_db"].items()}
    out["seconds"] = a["seconds"] + b["seconds"]
    return out


def _tone_sweep(cfg, quick, workers, coarse):
    """The configured sweep; quick: a coarse one plus 2 % steps within 4 % of f1."""
    if not quick:
        return run_time_study(cfg, "tone", workers=workers, progress=True)
    res = run_time_study(cfg, "tone", fstep=coarse, workers=workers, progress=True)
    f1 = first_eigenfrequency(cfg)
    near = run_time_study(cfg, "tone", fmin=0.96 * f1, fmax=1.04 * f1, fstep=0.02 * f1,
                          workers=workers, progress=True)
    return _merge(res, near)


class Rows:
    def __init__(self):
        self.rows = []

    def add(self, section, statement, figure, criterion, ok, study):
        self.rows.append({"section": section, "statement": statement, "figure": figure,
                          "criterion": criterion, "pass": bool(ok), "study": study})
        print(f"[{'pass' if ok else 'FAIL'}] {section}: {statement} -- {figure}", flush=True)


def study_freq(rows, out, quick):
    cfg = load_config(CONFIGS / "paper-sim.yaml")
    step = 2.0 if quick else 1.0
    r0 = run_freq_study(cfg, beta=0.0, fmin=20, fmax=1000, fstep=step)
    r9 = run_freq_study(cfg, beta=0.9, fmin=20, fmax=1000, fstep=step)
    write_freq_outputs(r0, out / "freq-beta0")
    write_freq_outputs(r9, out / "freq-beta0.9")
    f = r0.frequency_hz
    eig = r0.eigenfrequencies_hz
    away = np.ones_like(f, bool)
    for fe in eig:
        away &= np.abs(f - fe) > 0.05 * fe
    slope = np.polyfit(f[away], r0.attenuation_interior_db[away], 1)[0]
    rows.add("3.2", "beta 0: the interior attenuation falls with frequency (spatial undersampling)",
             f"linear fit away from the eigenfrequencies: {100 * slope:.1f} dB per 100 Hz",
             "slope < 0", slope < 0, "freq-beta0")
    deep = [float(_near(f, r0.attenuation_interior_db, fe, 0.02).min()) for fe in eig]
    ref = [float(np.median(_near(f, r0.attenuation_interior_db, fe, 0.10))) for fe in eig]
    dips = [d < m - 10 for d, m in zip(deep, ref, strict=True)]
    rows.add("3.2", "beta 0: the control collapses near the Dirichlet eigenfrequencies",
             "minimum within 2 % of each eigenfrequency: " + ", ".join(
                 f"{fe:.0f} Hz {d:.1f} dB" for fe, d in zip(eig, deep, strict=True)),
             "a dip >= 10 dB below the median within 10 % at every eigenfrequency",
             all(dips), "freq-beta0")
    # the depth of a resonance needs a fine grid: 0.02 Hz within 1 % of each eigenfrequency
    fine = [run_freq_study(cfg, beta=0.0, fmin=0.99 * fe, fmax=1.01 * fe, fstep=0.02)
            for fe in eig]
    depth = [float(r.attenuation_interior_db.min()) for r in fine]
    worst = min(depth)
    cen = min(float(r.attenuation_named_db["centre"].min()) for r in fine)
    rows.add("3.2", "beta 0: the attenuation falls below -30 dB near the eigenfrequencies "
             "(depth depends on the grid and the layout)",
             f"deepest mean over {len(r0.geometry.observation)} points, 0.02 Hz grid within 1 % "
             "of each eigenfrequency: " + ", ".join(
                 f"{fe:.1f} Hz {d:.1f} dB" for fe, d in zip(eig, depth, strict=True))
             + f"; centre mic {cen:.1f} dB", "< -30 dB at one eigenfrequency at least",
             worst < -30, "freq-beta0")
    m9 = float(np.min(r9.attenuation_interior_db))
    rows.add("3.2", "beta 0.9: no negative attenuation remains at the eigenfrequencies",
             f"lowest interior attenuation 20-1000 Hz: {m9:.1f} dB", ">= 0 dB", m9 >= 0,
             "freq-beta0.9")
    lo0 = float(np.median(_band(f, r0.attenuation_interior_db, 20, 400)))
    lo9 = float(np.median(_band(f, r9.attenuation_interior_db, 20, 400)))
    rows.add("3.2", "beta 0.9: at the price of lower attenuation elsewhere",
             f"median interior attenuation 20-400 Hz: beta 0 {lo0:.1f} dB, beta 0.9 {lo9:.1f} dB",
             "beta 0.9 lower than beta 0", lo9 < lo0, "freq-beta0.9")


def study_td(rows, out, quick, workers):
    cfg = load_config(CONFIGS / "paper-sim.yaml")
    t = cfg.simulate.time
    res = _tone_sweep(cfg, quick, workers, 100.0)
    write_time_outputs(res, out / "td-tone")
    f = np.asarray(res["frequency_hz"])
    mic = _band(f, res["attenuation_mics_db"], 200, 500)
    ins = _band(f, res["attenuation_interior_db"], 200, 500)
    rows.add("3.3", "tones: > 30 dB at the mics over 200-500 Hz",
             f"lowest {mic.min():.1f} dB (median {np.median(mic):.1f} dB)", "> 30 dB",
             mic.min() > 30, "td-tone")
    rows.add("3.3", "tones: > 30 dB inside the sphere over 200-500 Hz",
             f"lowest {ins.min():.1f} dB (median {np.median(ins):.1f} dB)", "> 30 dB",
             ins.min() > 30, "td-tone")
    f1 = first_eigenfrequency(cfg)
    a_int = np.asarray(res["attenuation_interior_db"])
    sel = (f >= 0.75 * f1) & (f <= 1.25 * f1)
    fm = float(f[sel][np.argmin(a_int[sel])])
    rows.add("3.3", "tones: the interior minimum at the first eigenfrequency",
             f"minimum {a_int[sel].min():.1f} dB at {fm:g} Hz, f1 = {f1:.1f} Hz "
             f"({100 * (fm / f1 - 1):+.1f} %)", "within 3 % (searched over f1 +- 25 %)",
             abs(fm / f1 - 1) <= 0.03, "td-tone")
    # below 200 Hz without leakage, at the paper's own rate (8192 Hz, L = 10)
    lk = _set(cfg, fs=8192.0, control={"leakage": 0.0})
    lres = run_time_study(lk, "tone", fmin=100, fmax=300, fstep=100 if quick else 25,
                          workers=workers, progress=True)
    write_time_outputs(lres, out / "td-tone-noleak-8192")
    lf = np.asarray(lres["frequency_hz"])
    low = float(np.mean(_band(lf, lres["attenuation_mics_db"], 0, 199)))
    high = float(np.mean(_band(lf, lres["attenuation_mics_db"], 200, 300)))
    rows.add("3.3", "tones: poorer convergence below 200 Hz without leakage",
             f"fs 8192 Hz, no leakage, {lk.simulate.time.converge_samples} samples: mean at "
             f"the mics {low:.1f} dB below 200 Hz, {high:.1f} dB at 200-300 Hz",
             "below 200 Hz lower", low < high, "td-tone-noleak-8192")
    # broadband
    ncfg = cfg if not quick else _set(cfg, simulate={"time": {
        "noise_converge_samples": t.noise_converge_samples // 2}})
    nres = run_time_study(ncfg, "noise", progress=True)
    write_time_outputs(nres, out / "td-noise")
    ff = np.asarray(nres["filters_frequency_hz"])
    fil = nres["from_filters"]
    band = nres["band_hz"]
    m = _band(ff, fil["attenuation_mics_db"], max(band[0], 20), band[1])
    rows.add("3.3", "broadband: good at the mics over the band",
             f"from the filters, {band[0]:g}-{band[1]:g} Hz: median {np.median(m):.1f} dB, "
             f"{100 * np.mean(m > 10):.0f} % of the band above 10 dB",
             ">= 90 % of the band above 10 dB", np.mean(m > 10) >= 0.9, "td-noise")
    ai = np.asarray(fil["attenuation_interior_db"])
    mid = float(np.median(_band(ff, ai, 100, 450)))
    near = float(_near(ff, ai, f1, 0.05).min())
    up = (ff >= 0.75 * f1) & (ff <= band[1])
    fmin_in = float(ff[up][np.argmin(ai[up])])
    rows.add("3.3", "broadband: poor inside near the eigenfrequencies",
             f"inside, from the filters: {near:.1f} dB within 5 % of f1 = {f1:.0f} Hz, median "
             f"{mid:.1f} dB over 100-450 Hz (lowest above 0.75 f1: {ai[up].min():.1f} dB at "
             f"{fmin_in:.0f} Hz, the band's top edge)", "near f1 at least 10 dB below that "
             "median", near < mid - 10, "td-noise")
    below = _band(ff, ai, 50, 500) - _band(ff, fil["attenuation_mics_db"], 50, 500)
    rows.add("3.3", "broadband: inside better than at the mics below 500 Hz",
             f"inside minus mics, 50-500 Hz: mean {below.mean():+.1f} dB, "
             f"{100 * np.mean(below > 0):.0f} % of the bins positive",
             "mean > 0", below.mean() > 0, "td-noise")
    sig = nres["from_signals"]
    fw = np.asarray(nres["frequency_hz"])
    meas = _band(fw, sig["attenuation_mics_db"], max(band[0], 20), band[1])
    pred = np.interp(fw[(fw >= max(band[0], 20)) & (fw <= band[1])], ff, fil["attenuation_mics_db"])
    diff = float(np.median(np.abs(meas - pred)))
    rows.add("3.3", "broadband: the filters' prediction and the signals agree (bpc-rt's own "
             "check)", f"median |difference| at the mics: {diff:.1f} dB", "<= 3 dB",
             diff <= 3, "td-noise")


def study_experiment(rows, out, quick, workers):
    cfg = load_config(CONFIGS / "paper-experiment.yaml")
    t = cfg.simulate.time
    geo = build_geometry(cfg.geometry)
    z = [float(np.mean(geo.mics[list(m), 2])) for m, _ in geo.groups]
    own = 0
    cents = [geo.mics[list(m)].mean(axis=0) for m, _ in geo.groups]
    for gi, (m, _) in enumerate(geo.groups):
        for i in m:
            d = [np.linalg.norm(geo.mics[i] - c) for c in cents]
            own += int(np.argmin(d) == gi)
    sep = _separable(geo.mics[list(geo.groups[0][0])], geo.mics[list(geo.groups[1][0])])
    rows.add("4.1", "groups 1-16 and 17-30 are two spatial blocks",
             f"mean height of the groups' mics {z[0]:+.2f} m and {z[1]:+.2f} m; a plane "
             f"{'separates' if sep else 'does not separate'} them; {own}/{geo.n_mics} mics "
             "nearer their own group's centroid", "a plane separates the two groups' mics",
             sep, "experiment")
    res = _tone_sweep(cfg, quick, workers, 100.0)
    write_time_outputs(res, out / "exp-tone")
    f = np.asarray(res["frequency_hz"])
    mic = _band(f, res["attenuation_mics_db"], 200, 500)
    rows.add("4.2", "tones: > 30 dB at the mics over 200-500 Hz",
             f"lowest {mic.min():.1f} dB (median {np.median(mic):.1f} dB)", "> 30 dB",
             mic.min() > 30, "exp-tone")
    f1 = first_eigenfrequency(cfg)
    named = res["attenuation_interior_mics_db"]
    c = _near(f, named["centre"], f1, 0.03)
    m = _near(f, named["mid-radius"], f1, 0.03)
    rows.add("4.2", "tones: the centre mic worse than the mid-radius mic near f1 (radial mode)",
             f"within 3 % of f1 = {f1:.0f} Hz: centre min {c.min():.1f} dB, mid-radius "
             f"min {m.min():.1f} dB", "centre lower", c.min() < m.min(), "exp-tone")
    ncfg = cfg if not quick else _set(cfg, simulate={"time": {
        "noise_converge_samples": t.noise_converge_samples // 2}})
    nres = run_time_study(ncfg, "noise", progress=True)
    write_time_outputs(nres, out / "exp-noise")
    ff = np.asarray(nres["filters_frequency_hz"])
    fil = nres["from_filters"]
    sig = nres["from_signals"]
    fw = np.asarray(nres["frequency_hz"])
    mm = _band(fw, sig["attenuation_mics_db"], 20, 1000)
    rows.add("4.3", "broadband: > 15 dB at the mics over most of the band",
             f"measured (Welch), 20-1000 Hz: {100 * np.mean(mm > 15):.0f} % of the bins "
             f"above 15 dB, median {np.median(mm):.1f} dB", ">= 75 % of the band",
             np.mean(mm > 15) >= 0.75, "exp-noise")
    names = list(nres["interior_mic_names"])
    cen = np.asarray(fil["attenuation_interior_mics_db"][names.index("centre")])
    cmin = float(_near(ff, cen, f1, 0.05).min())
    rows.add("4.3", "broadband: the centre mic negative near its eigenfrequency",
             f"centre mic, from the filters, within 5 % of f1 = {f1:.0f} Hz: {cmin:.1f} dB",
             "< 0 dB", cmin < 0, "exp-noise")


def study_unseen(rows, out, quick, workers):
    """A set-up in no config: a = 0.25 m, 24 mics on a Fibonacci lattice, fs 3000 Hz."""
    cfg = load_config(CONFIGS / "paper-sim.yaml")
    cfg = _set(cfg, fs=3000.0, geometry={"sphere_radius": 0.25, "n_mics": 24,
                                         "mic_layout": "fibonacci", "source_radius": 0.5,
                                         "groups": None},
               simulate={"time": {"tone_groups": "config"}})
    f1 = first_eigenfrequency(cfg)
    step, span = (0.015 * f1, 0.06) if quick else (0.01 * f1, 0.15)
    res = run_time_study(cfg, "tone", fmin=(1 - span) * f1, fmax=(1 + span) * f1, fstep=step,
                         workers=workers, progress=True)
    write_time_outputs(res, out / "unseen-tone")
    f = np.asarray(res["frequency_hz"])
    a = np.asarray(res["attenuation_interior_db"])
    fm = float(f[np.argmin(a)])
    rows.add("3.3", "tones, a set-up in no config (a = 0.25 m, 24 mics, fs 3000 Hz): the "
             "interior minimum at its first eigenfrequency",
             f"minimum {a.min():.1f} dB at {fm:.1f} Hz, f1 = {f1:.1f} Hz "
             f"({100 * (fm / f1 - 1):+.1f} %)", "within 3 %", abs(fm / f1 - 1) <= 0.03,
             "unseen-tone")


def write_markdown(rows, out: Path, docs: Path, seconds: float, quick: bool):
    figs = docs.parent / "reproduction"
    figs.mkdir(parents=True, exist_ok=True)
    for png in sorted(out.glob("*/*.png")):
        shutil.copyfile(png, figs / f"{png.parent.name}.png")
    n_pass = sum(r["pass"] for r in rows)
    lines = ["# Reproducing Epain & Friot on bpc-rt's engine", "",
             "Regenerated by `python docs/gen/reproduce_paper.py --out DIR"
             + (" --quick" if quick else "") + " --write-docs"
             + f"` ({seconds:.0f} s on the machine that wrote it). Every figure below is "
             "in DIR/reproduction.json; the time-domain rows "
             "run on `control`'s controller, engine and loopback card.", "",
             f"**{n_pass} of {len(rows)} statements hold.**", "",
             "| section | the paper says | bpc-rt got | criterion | pass |",
             "| --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['section']} | {r['statement']} | {r['figure']} | {r['criterion']} "
                     f"| {'yes' if r['pass'] else '**no**'} |")
    lines += ["", "## Figures", ""]
    for png in sorted(figs.glob("*.png")):
        lines += [f"### {png.stem}", "", f"![{png.stem}](reproduction/{png.name})", ""]
    atomic_write_bytes(docs, ("\n".join(lines) + "\n").encode("utf-8"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true", help="coarser sweeps, shorter runs")
    ap.add_argument("--workers", type=int, help="local processes (default: every core)")
    ap.add_argument("--write-docs", action="store_true",
                    help="also regenerate the repository's docs/reproduction.md and its "
                         "pictures (by default everything goes under --out)")
    args = ap.parse_args(argv)
    args.docs = ROOT / "docs" / "reproduction.md" if args.write_docs else None
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    t0 = time.perf_counter()
    rows = Rows()
    study_freq(rows, out, args.quick)
    study_td(rows, out, args.quick, args.workers)
    study_experiment(rows, out, args.quick, args.workers)
    study_unseen(rows, out, args.quick, args.workers)
    seconds = time.perf_counter() - t0
    atomic_write_json(out / "reproduction.json", {"rows": rows.rows, "seconds": seconds,
                                                  "quick": args.quick})
    docs = args.docs or out / "reproduction.md"
    write_markdown(rows.rows, out, docs, seconds, args.quick)
    n_fail = sum(not r["pass"] for r in rows.rows)
    print(f"{len(rows.rows) - n_fail}/{len(rows.rows)} statements hold; {seconds:.0f} s; "
          f"wrote {out / 'reproduction.json'} and {docs}")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
