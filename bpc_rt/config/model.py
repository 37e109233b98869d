"""The configuration model: frozen dataclasses, one per YAML section.

Channel numbers in YAML (groups, wiring) count from 1, as the paper and as
the labels on a sound card; arrays inside bpc-rt count from 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .schema import spec


def parse_indices(value, path: str, errors: list[str]):
    """Channel numbers from 1: a list of ints, or a string like ``"1-16"`` or ``"1-4, 9"``.

    Returns a tuple of 0-based indices.
    """
    items: list[int] = []
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value]
    if isinstance(value, str):
        for part in value.split(","):
            part = part.strip()
            if not part:
                continue
            try:
                if "-" in part:
                    a, b = (int(s) for s in part.split("-", 1))
                    if b < a:
                        raise ValueError
                    items.extend(range(a, b + 1))
                else:
                    items.append(int(part))
            except ValueError:
                errors.append(f"{path}: cannot read channel range {part!r} "
                              f"(write e.g. \"1-16\" or [1, 2, 3])")
                return _bad()
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int):
                errors.append(f"{path}[{i}]: channel numbers are integers, got {v!r}")
                return _bad()
            items.append(v)
    else:
        errors.append(f"{path}: must be a list of channel numbers or a range like \"1-16\", "
                      f"got {value!r}")
        return _bad()
    if not items:
        errors.append(f"{path}: empty")
        return _bad()
    low = [v for v in items if v < 1]
    if low:
        errors.append(f"{path}: channel numbers count from 1, got {low[0]}")
        return _bad()
    if len(set(items)) != len(items):
        errors.append(f"{path}: channel listed twice")
        return _bad()
    return tuple(v - 1 for v in items)


def _bad():
    from .schema import _MISSING
    return _MISSING


@dataclass(frozen=True)
class PrimaryConfig:
    """The primary (noise) source: spherical coordinates from the centre, or a position."""
    distance: float = spec(4.0, gt=0.0, doc="distance from the sphere's centre, m")
    azimuth_deg: float = spec(0.0, range=(-360.0, 360.0))
    elevation_deg: float = spec(0.0, range=(-90.0, 90.0))
    position: tuple[float, float, float] | None = spec(
        None, doc="[x, y, z] in m; overrides distance/azimuth/elevation")


@dataclass(frozen=True)
class InteriorMicConfig:
    """A measurement microphone inside the sphere (not used for control)."""
    name: str = spec()
    radius_fraction: float = spec(0.0, range=(0.0, 1.0), doc="distance from centre / radius")
    azimuth_deg: float = spec(0.0, range=(-360.0, 360.0))
    elevation_deg: float = spec(0.0, range=(-90.0, 90.0))


@dataclass(frozen=True)
class GroupConfig:
    """One block-diagonal sub-controller: its error mics and its sources (numbered from 1)."""
    mics: tuple[int, ...] = spec(parse=parse_indices)
    sources: tuple[int, ...] = spec(parse=parse_indices)


_DEFAULT_INTERIOR = (
    InteriorMicConfig(name="centre", radius_fraction=0.0),
    InteriorMicConfig(name="mid-radius", radius_fraction=0.5, azimuth_deg=90.0),
)


@dataclass(frozen=True)
class GeometryConfig:
    """Transducer layout: mics on a sphere, sources homothetic on a larger one."""
    sphere_radius: float = spec(0.30, gt=0.0, doc="radius of the microphone sphere, m")
    n_mics: int = spec(30, range=(1, 4096))
    mic_layout: Literal["paper", "rings", "fibonacci"] = spec(
        "paper", doc="paper: 30 mics on 8 rings; rings: n_rings rings; fibonacci: any count")
    n_rings: int = spec(8, range=(3, 512), doc="number of rings for the rings layout")
    source_radius: float = spec(0.60, gt=0.0, doc="radius of the source sphere, m")
    primary: PrimaryConfig = spec(PrimaryConfig())
    observation_points: int = spec(160, range=(1, 200000),
                                   doc="target size of the interior observation mesh")
    interior_mics: tuple[InteriorMicConfig, ...] = spec(_DEFAULT_INTERIOR)
    groups: tuple[GroupConfig, ...] | None = spec(
        None, doc="block-diagonal groups; null = one group of everything")


@dataclass(frozen=True)
class AcousticsConfig:
    """Free-field propagation and the paper's impulse-response method."""
    speed_of_sound: float = spec(340.0, range=(100.0, 2000.0), doc="m/s")
    ir_fft_size: int = spec(8192, range=(64, 1 << 22), doc="frequency bins of the IFFT")
    ir_taps: int = spec(256, range=(1, 1 << 20), doc="taps kept of each impulse response")


@dataclass(frozen=True)
class FreqStudyConfig:
    """The paper's frequency-domain optimal-control study (section 3.2)."""
    fmin: float = spec(20.0, gt=0.0, doc="Hz")
    fmax: float = spec(1000.0, gt=0.0, doc="Hz")
    fstep: float = spec(1.0, gt=0.0, doc="Hz")
    beta: float = spec(0.9, range=(0.0, None), doc="Tikhonov regularisation")


@dataclass(frozen=True)
class SimulateConfig:
    freq: FreqStudyConfig = spec(FreqStudyConfig())


@dataclass(frozen=True)
class Config:
    """A whole bpc-rt configuration file."""
    fs: float = spec(2048.0, range=(1.0, 384000.0), doc="sampling rate, Hz")
    geometry: GeometryConfig = spec(GeometryConfig())
    acoustics: AcousticsConfig = spec(AcousticsConfig())
    simulate: SimulateConfig = spec(SimulateConfig())
