"""Measured transducer positions: a CSV or YAML file named in the config.

A real array is never where the formula puts it. ``geometry.positions_file``
gives the measured positions, in ``geometry.positions_units`` (m, cm, mm):

CSV, one transducer a row, a header first::

    role,x,y,z
    mic,0.0,0.0,0.3
    source,0.0,0.0,0.6
    interior,0.0,0.0,0.0

(``role`` is ``mic``, ``source`` or ``interior``; mics and sources in their
channel order, interior mics in the order of ``geometry.interior_mics``.)

YAML::

    mics: [[x, y, z], ...]
    sources: [[x, y, z], ...]      # optional: else homothetic images of the mics
    interior: [[x, y, z], ...]     # optional: else from geometry.interior_mics

Checked for plausibility, and refused in one line naming the file and the
row: mics within ``MIC_TOLERANCE`` of the sphere (and named in a warning beyond
``geometry.positions_tolerance_m``, as are sources off theirs), sources outside it,
interior mics inside it, no two transducers closer than ``MIN_SPACING_M``,
and the counts matching the channel maps, the groups and the interior names.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from .errors import ConfigError

__all__ = ["read_positions", "check_counts", "MIC_TOLERANCE", "MIN_SPACING_M"]

MIC_TOLERANCE = 0.15   # a mic may sit this fraction of the radius off the sphere
MIN_SPACING_M = 1e-3   # two transducers closer than this are one position typed twice
_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_ROLES = {"mic": "mics", "source": "sources", "interior": "interior"}


def _fail(path, where, msg):
    raise ConfigError([f"geometry.positions_file: {path} {where}: {msg}"])


def _read_csv(path: Path):
    rows: dict[str, list] = {"mics": [], "sources": [], "interior": []}
    where: dict[str, list] = {"mics": [], "sources": [], "interior": []}
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = [h.strip().lower() for h in next(reader, [])]
        if header[:4] != ["role", "x", "y", "z"]:
            _fail(path, "row 1", f"the header must be role,x,y,z, got {','.join(header)!r}")
        for line, row in enumerate(reader, start=2):
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            role = row[0].strip().lower()
            if role not in _ROLES:
                _fail(path, f"row {line}", f"role must be mic, source or interior, got {role!r}")
            try:
                xyz = [float(v) for v in row[1:4]]
            except ValueError:
                xyz = []
            if len(xyz) != 3 or not np.all(np.isfinite(xyz)):
                _fail(path, f"row {line}", f"x, y, z must be three numbers, got {row[1:4]}")
            rows[_ROLES[role]].append(xyz)
            where[_ROLES[role]].append(f"row {line}")
    return rows, where


def _read_yaml(path: Path):
    import yaml
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        _fail(path, "", f"not YAML: {str(exc).splitlines()[0]}")
    if not isinstance(data, dict):
        _fail(path, "", "must be a mapping with mics, sources and/or interior")
    unknown = sorted(set(data) - set(_ROLES.values()))
    if unknown:
        _fail(path, f"key {unknown[0]!r}", "unknown (mics, sources, interior)")
    rows, where = {}, {}
    for key, items in data.items():
        if not isinstance(items, list):
            _fail(path, key, "must be a list of [x, y, z]")
        rows[key], where[key] = [], []
        for i, v in enumerate(items):
            ok = isinstance(v, (list, tuple)) and len(v) == 3 and all(
                isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)
            if not ok or not np.all(np.isfinite(v)):
                _fail(path, f"{key}[{i}]", f"must be [x, y, z] numbers, got {v!r}")
            rows[key].append([float(c) for c in v])
            where[key].append(f"{key}[{i}]")
    return rows, where


def read_positions(gcfg) -> dict:
    """The measured positions of ``gcfg.positions_file``, in metres, checked.

    Returns
    -------
    dict with any of ``mics`` (M, 3), ``sources`` (J, 3), ``interior`` (Q, 3)
    """
    path = Path(gcfg.positions_file)
    if not path.is_file():
        raise ConfigError([f"geometry.positions_file: no such file: {path}"])
    if path.suffix.lower() == ".csv":
        rows, where = _read_csv(path)
    elif path.suffix.lower() in (".yaml", ".yml"):
        rows, where = _read_yaml(path)
    else:
        raise ConfigError([f"geometry.positions_file: {path}: a .csv or .yaml file, please"])
    scale = _SCALE[gcfg.positions_units]
    out = {k: np.asarray(v, np.float64).reshape(-1, 3) * scale for k, v in rows.items() if v}
    _check(path, gcfg, out, where)
    out["warnings"] = _off_sphere(path, gcfg, out, where)
    return out


def _off_sphere(path, gcfg, pos: dict, where: dict) -> list[str]:
    """One line for each mic or source farther than ``positions_tolerance_m`` off its
    sphere (within the refusal's 15 %: the model's positions are then that far wrong)."""
    tol = gcfg.positions_tolerance_m
    out = []
    for key, radius, what in (("mics", gcfg.sphere_radius, "mic"),
                              ("sources", gcfg.source_radius, "source")):
        if key not in pos:
            continue
        off = np.linalg.norm(pos[key], axis=1) - radius
        for i in np.flatnonzero(np.abs(off) > tol):
            out.append(f"WARNING: {path} {where[key][i]}: {what} {i + 1} is "
                       f"{1e3 * abs(off[i]):.0f} mm {'outside' if off[i] > 0 else 'inside'} "
                       f"its sphere (r = {radius:g} m; tolerance "
                       f"geometry.positions_tolerance_m = {1e3 * tol:.0f} mm)")
    return out


def _check(path, gcfg, pos: dict, where: dict) -> None:
    a = gcfg.sphere_radius
    u = gcfg.positions_units
    s = _SCALE[u]
    if "mics" in pos:
        r = np.linalg.norm(pos["mics"], axis=1)
        bad = np.flatnonzero(np.abs(r - a) > MIC_TOLERANCE * a)
        if bad.size:
            i = bad[0]
            side = "outside" if r[i] > a else "inside"
            _fail(path, where["mics"][i], f"mic {i + 1} is {r[i] / s:.4g} {u} from the centre, "
                  f"{side} the sphere of radius {a / s:.4g} {u} by more than "
                  f"{100 * MIC_TOLERANCE:.0f} %")
    if "sources" in pos:
        r = np.linalg.norm(pos["sources"], axis=1)
        bad = np.flatnonzero(r <= a * (1 + MIC_TOLERANCE))
        if bad.size:
            i = bad[0]
            _fail(path, where["sources"][i], f"source {i + 1} is {r[i] / s:.4g} {u} from the "
                  f"centre: sources belong outside the mic sphere (radius {a / s:.4g} {u})")
    if "interior" in pos:
        r = np.linalg.norm(pos["interior"], axis=1)
        bad = np.flatnonzero(r >= a)
        if bad.size:
            i = bad[0]
            _fail(path, where["interior"][i], f"interior mic {i + 1} is {r[i] / s:.4g} {u} "
                  f"from the centre, not inside the sphere of radius {a / s:.4g} {u}")
        n_names = len(gcfg.interior_mics)
        if len(pos["interior"]) != n_names:
            _fail(path, "interior", f"{len(pos['interior'])} interior mics, but "
                  f"geometry.interior_mics names {n_names}")
    keys = [k for k in ("mics", "sources", "interior") if k in pos]
    allp = np.concatenate([pos[k] for k in keys]) if keys else np.zeros((0, 3))
    labels = [w for k in keys for w in where[k]]
    if len(allp) > 1:
        d = np.linalg.norm(allp[:, None] - allp[None], axis=-1)
        d[np.tril_indices(len(allp))] = np.inf
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] < MIN_SPACING_M:
            _fail(path, labels[j], f"the same position as {labels[i]} "
                  f"({d[i, j] * 1e3:.2g} mm apart)")
    if "mics" in pos and "sources" in pos and len(pos["mics"]) != len(pos["sources"]):
        _fail(path, "sources", f"{len(pos['sources'])} sources for {len(pos['mics'])} mics: "
              f"BPC here pairs source j with mic j")


def check_counts(cfg, geo) -> None:
    """The geometry's counts against the channel maps and the groups (one-line error)."""
    src = cfg.geometry.positions_file or "geometry"
    a = cfg.audio
    n_err = geo.n_physical if geo.n_physical is not None else geo.n_mics   # not the weighted
    for what, n, chans in (("error mics", n_err, a.inputs.error_mics),      # interior ones
                           ("sources", geo.n_sources, a.outputs.sources),
                           ("interior mics", len(geo.interior), a.inputs.interior_mics)):
        if chans and len(chans) != n:
            raise ConfigError([f"{src}: {n} {what}, but the channel map lists {len(chans)} "
                               f"channels for them"])
    for gi, (m, s) in enumerate(geo.groups):
        if (m and max(m) >= geo.n_mics) or (s and max(s) >= geo.n_sources):
            raise ConfigError([f"{src}: geometry.groups[{gi}] names channel "
                               f"{max(max(m), max(s)) + 1}, beyond the {geo.n_mics} mics and "
                               f"{geo.n_sources} sources"])
