"""Read a YAML file into a validated :class:`Config`, or raise ConfigError with every problem."""

from __future__ import annotations

import math
from pathlib import Path

import yaml

from ..errors import ConfigError
from .model import Config
from .schema import _MISSING, build


def _cross_checks(cfg: Config, errors: list[str]) -> None:
    """Checks between fields, once every field is well-typed and in range."""
    g = cfg.geometry
    if g.source_radius <= g.sphere_radius:
        errors.append(f"geometry.source_radius: must be larger than geometry.sphere_radius "
                      f"({g.sphere_radius} m), got {g.source_radius}")
    if g.mic_layout == "paper" and g.n_mics != 30:
        errors.append(f"geometry.mic_layout: 'paper' is the paper's 30-microphone layout, "
                      f"but geometry.n_mics is {g.n_mics}; use 'rings' or 'fibonacci'")
    if g.mic_layout == "rings" and g.n_mics < g.n_rings:
        errors.append(f"geometry.n_rings: {g.n_rings} rings need at least as many mics, "
                      f"got geometry.n_mics = {g.n_mics}")
    if g.primary.position is not None:
        r = math.sqrt(sum(v * v for v in g.primary.position))
        if r <= g.sphere_radius:
            errors.append(f"geometry.primary.position: the primary source must be outside the "
                          f"microphone sphere (radius {g.sphere_radius} m), got r = {r:.3g} m")
    elif g.primary.distance <= g.sphere_radius:
        errors.append(f"geometry.primary.distance: must be larger than geometry.sphere_radius "
                      f"({g.sphere_radius} m), got {g.primary.distance}")
    names = [m.name for m in g.interior_mics]
    for i, m in enumerate(g.interior_mics):
        if m.radius_fraction >= 1.0:
            errors.append(f"geometry.interior_mics[{i}].radius_fraction: must be < 1 "
                          f"(inside the sphere), got {m.radius_fraction}")
        if names.count(m.name) > 1 and names.index(m.name) == i:
            errors.append(f"geometry.interior_mics[{i}].name: {m.name!r} used twice")
    if g.groups is not None:
        n = g.n_mics
        seen_m: dict[int, int] = {}
        seen_s: dict[int, int] = {}
        for gi, grp in enumerate(g.groups):
            for kind, idx, seen in (("mics", grp.mics, seen_m), ("sources", grp.sources, seen_s)):
                for v in idx:
                    if v >= n:
                        errors.append(f"geometry.groups[{gi}].{kind}: channel {v + 1} does not "
                                      f"exist (there are {n})")
                    elif v in seen:
                        errors.append(f"geometry.groups[{gi}].{kind}: channel {v + 1} is "
                                      f"already in group {seen[v]}")
                    else:
                        seen[v] = gi
        missing = [s + 1 for s in range(n) if s not in seen_s]
        if missing and len(errors) == 0:
            shown = ", ".join(str(s) for s in missing[:8]) + (" ..." if len(missing) > 8 else "")
            errors.append(f"geometry.groups: sources {shown} are in no group")
    f = cfg.simulate.freq
    if f.fmax < f.fmin:
        errors.append(f"simulate.freq.fmax: must be >= simulate.freq.fmin ({f.fmin}), "
                      f"got {f.fmax}")
    if cfg.acoustics.ir_taps > cfg.acoustics.ir_fft_size:
        errors.append(f"acoustics.ir_taps: must be <= acoustics.ir_fft_size "
                      f"({cfg.acoustics.ir_fft_size}), got {cfg.acoustics.ir_taps}")


def validate_data(data, source: str | None = None) -> Config:
    """Plain data (as from YAML) to a Config; raise ConfigError listing every problem."""
    errors: list[str] = []
    cfg = build(Config, data, "", errors)
    if cfg is not _MISSING:
        _cross_checks(cfg, errors)
    if errors:
        raise ConfigError(errors, source)
    return cfg


def loads_config(text: str, source: str | None = None) -> Config:
    """Parse YAML text into a validated Config."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError([f"{where}not valid YAML: {problem}"], source) from None
    return validate_data(data, source)


def load_config(path) -> Config:
    """Read and validate a YAML configuration file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"no such file: {path}"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"cannot read {path}: {exc}"]) from None
    return loads_config(text, str(path))
