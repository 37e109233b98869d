"""Transducer layouts, interior meshes and block-diagonal groups.

Positions are (N, 3) float64 arrays in metres, centred on the microphone
sphere; the z axis is vertical, the horizontal plane of the centre is z = 0.

The paper's layout (Epain & Friot, section 3.1): 30 microphones "along 8 arcs
of a circle, as far from each other as possible". The paper gives no
coordinates, so bpc-rt builds it this way (``rings`` layout, 8 rings):

1. Split the sphere into ``n_rings`` rings of latitude: one microphone at each
   pole, and the rest shared among the inner rings in proportion to the
   circumference of each ring (largest remainders): 1, 3, 5, 6, 6, 5, 3, 1
   for 30 microphones.
   For the paper's 30 microphones bpc-rt uses 1, 6, 4, 4, 4, 4, 6, 1 instead:
   of every symmetric split into 8 rings it keeps the microphones farthest
   apart after step 2 (smallest distance 0.634 radius; a Fibonacci lattice of
   30 points gives 0.564).
2. Place each ring's microphones evenly in azimuth, and then choose the ring
   latitudes and the azimuth offset of every ring to maximise the smallest
   distance between any two microphones (scipy's SLSQP on the max-min
   problem, from equally spaced rings; deterministic). The answer takes
   seconds and is kept on disk (:func:`cache_dir`, keyed by the ring counts,
   this module's source and the numpy/scipy versions), so later starts read it.

For any other count, ``fibonacci`` spreads the points on a Fibonacci lattice.
Sources sit at the homothetic images of the mics on the source sphere, so
source j is nearest mic j, as in the paper.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Geometry", "fibonacci_sphere", "ring_sphere", "ring_counts", "paper_mic_layout",
           "homothetic", "observation_mesh", "spherical_to_cartesian",
           "build_geometry", "groups_from_config"]


def spherical_to_cartesian(r, azimuth_deg, elevation_deg) -> np.ndarray:
    """A point from its distance, azimuth (from +x towards +y) and elevation (from z = 0)."""
    az = np.deg2rad(azimuth_deg)
    el = np.deg2rad(elevation_deg)
    return np.array([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])


def fibonacci_sphere(n: int, radius: float) -> np.ndarray:
    """``n`` points spread on a sphere by the Fibonacci (golden-angle) lattice.

    Returns
    -------
    pos : (n, 3) ndarray, float64
    """
    if n < 1:
        raise ValueError(f"need at least one point, got {n}")
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    s = np.sqrt(1.0 - z * z)
    return radius * np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def ring_counts(n: int, n_rings: int) -> np.ndarray:
    """How many points on each ring: one per pole, the rest by ring circumference."""
    if n_rings < 3 or n < n_rings:
        raise ValueError(f"need n_rings >= 3 and n >= n_rings, got n={n}, n_rings={n_rings}")
    inner = n_rings - 2
    theta = np.pi * np.arange(1, inner + 1) / (inner + 1)
    share = (n - 2) * np.sin(theta) / np.sin(theta).sum()
    counts = np.maximum(np.floor(share).astype(int), 1)
    rest = (n - 2) - counts.sum()
    order = np.argsort(-(share - np.floor(share)), kind="stable")
    k = 0
    while rest != 0:
        j = order[k % inner]
        if rest > 0:
            counts[j] += 1
            rest -= 1
        elif counts[j] > 1:
            counts[j] -= 1
            rest += 1
        k += 1
    return np.concatenate([[1], counts, [1]])


def _ring_points(counts, theta, offsets, radius):
    pts = []
    for c, t, o in zip(counts, theta, offsets, strict=True):
        phi = o + 2.0 * np.pi * np.arange(c) / c
        st = np.sin(t)
        pts.append(np.stack([st * np.cos(phi), st * np.sin(phi), np.full(c, np.cos(t))], 1))
    return radius * np.concatenate(pts, axis=0)


def _min_distance(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    d[np.diag_indices_from(d)] = np.inf
    return float(d.min())


def ring_sphere(n: int, radius: float, n_rings: int = 8, *, counts=None,
                optimise: bool = True) -> np.ndarray:
    """``n`` points on ``n_rings`` rings of latitude, spread as far apart as possible.

    ``counts`` (points per ring, top to bottom) defaults to :func:`ring_counts`.
    The ring latitudes and azimuth offsets maximise the smallest pairwise
    distance (SLSQP on the epigraph form: maximise t subject to d_ij >= t),
    from equally spaced rings with staggered offsets; deterministic.
    Ordered from the top pole down, and within a ring by azimuth.

    Returns
    -------
    pos : (n, 3) ndarray, float64
    """
    counts = ring_counts(n, n_rings) if counts is None else np.asarray(counts, dtype=int)
    if counts.sum() != n or counts[0] != 1 or counts[-1] != 1 or (counts < 1).any():
        raise ValueError(f"ring counts {counts.tolist()} do not fit {n} points with poles")
    x, unpack = _ring_start(counts)
    if optimise and n <= 600:
        x = _optimised_rings(counts)
    return _ring_points(counts, *unpack(x), radius)


def _ring_start(counts: np.ndarray):
    """The unoptimised ring layout's parameters (equally spaced latitudes, every other
    ring turned by half its spacing), ``(2 inner,)``, and their unpacking into
    per-ring (latitudes, azimuth offsets) with the poles added."""
    inner = len(counts) - 2
    theta0 = np.pi * np.arange(1, inner + 1) / (inner + 1)
    off0 = np.where(np.arange(inner) % 2 == 0, 0.0, 0.5) * 2.0 * np.pi / counts[1:-1]

    def unpack(v):
        theta = np.concatenate([[0.0], v[:inner], [np.pi]])
        offs = np.concatenate([[0.0], v[inner:2 * inner], [0.0]])
        return theta, offs

    return np.concatenate([theta0, off0]), unpack


def _optimise_rings(counts: np.ndarray) -> np.ndarray:
    """SLSQP on the max-min distance: ring latitudes, then azimuth offsets, (2 inner,)."""
    from scipy.optimize import minimize

    n = int(counts.sum())
    inner = len(counts) - 2
    best, unpack = _ring_start(counts)
    theta0 = best[:inner]

    iu = np.triu_indices(n, 1)

    def dist(v):
        p = _ring_points(counts, *unpack(v), 1.0)
        return np.linalg.norm(p[iu[0]] - p[iu[1]], axis=1)

    grad = np.zeros(2 * inner + 1)
    grad[-1] = -1.0
    bounds = [(1e-3, np.pi - 1e-3)] * inner + [(-np.pi, np.pi)] * inner + [(0.0, 2.0)]
    for stagger in (0.5, 0.25):  # two starts: half- and quarter-spacing offsets
        off = np.where(np.arange(inner) % 2 == 0, 0.0, stagger) * 2.0 * np.pi / counts[1:-1]
        start = np.concatenate([theta0, off])
        x0 = np.concatenate([start, [dist(start).min()]])
        res = minimize(lambda v: -v[-1], x0, jac=lambda v: grad, method="SLSQP",
                       constraints=[{"type": "ineq",
                                     "fun": lambda v: dist(v[:-1]) - v[-1]}],
                       bounds=bounds, options={"maxiter": 500, "ftol": 1e-12})
        if dist(res.x[:-1]).min() > dist(best).min():
            best = res.x[:-1]
    return best


def _optimised_rings(counts: np.ndarray) -> np.ndarray:
    """:func:`_optimise_rings`, kept on disk between runs (it takes seconds).

    The file is keyed by everything the answer depends on: the ring counts,
    this module's source and the numpy and scipy versions; it is written
    atomically and a file that does not hold a finite vector of the right
    length is recomputed. Any failure to read or write the cache only costs
    the optimisation.
    """
    import scipy

    from .store import cached_array
    inner = len(counts) - 2
    key = repr((tuple(int(c) for c in counts), np.__version__, scipy.__version__)).encode()
    return cached_array("rings", key + _SOURCE, lambda: _optimise_rings(counts),
                        valid=lambda x: x.shape == (2 * inner,) and x.dtype == np.float64
                        and bool(np.all(np.isfinite(x))))


_SOURCE = Path(__file__).read_bytes()


# Ring counts of the paper layout: the best of every symmetric split of 30 points
# into 8 rings with one at each pole, by the smallest distance after optimisation
# (0.634 radius, against 0.564 for a 30-point Fibonacci lattice).
PAPER_RING_COUNTS = (1, 6, 4, 4, 4, 4, 6, 1)


@functools.cache
def _paper_unit() -> np.ndarray:
    return ring_sphere(30, 1.0, 8, counts=PAPER_RING_COUNTS)


def paper_mic_layout(radius: float) -> np.ndarray:
    """The paper's 30 microphones on 8 rings (see the module docstring)."""
    return radius * _paper_unit()


def homothetic(points: np.ndarray, radius: float) -> np.ndarray:
    """Project points from the centre onto a sphere of ``radius``."""
    r = np.linalg.norm(points, axis=1, keepdims=True)
    return points / r * radius


def observation_mesh(radius: float, n_target: int) -> np.ndarray:
    """Regularly spaced points of a cubic grid inside a sphere, about ``n_target`` of them.

    The grid contains the centre; its spacing is chosen so that the count of
    grid points strictly inside ``radius`` is as close as possible to
    ``n_target`` (the paper: about 160 points).

    Returns
    -------
    pos : (N, 3) ndarray, float64
    """
    if n_target == 1:
        return np.zeros((1, 3))

    def grid(h):
        m = int(np.floor(radius / h))
        ax = h * np.arange(-m, m + 1)
        g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
        return g[np.linalg.norm(g, axis=1) < radius * (1.0 - 1e-9)]

    h0 = radius * (4.0 / 3.0 * np.pi / n_target) ** (1.0 / 3.0)
    best = None
    for h in h0 * np.linspace(0.8, 1.25, 451):
        g = grid(h)
        key = (abs(len(g) - n_target), -h)
        if best is None or key < best[0]:
            best = (key, g)
    return best[1]


@dataclass(frozen=True)
class Geometry:
    """Every position of a set-up, in metres, and its groups (0-based indices).

    Attributes
    ----------
    mics : (M, 3) ndarray
    sources : (J, 3) ndarray
    primary : (P, 3) ndarray
    observation : (N, 3) ndarray
    interior : (Q, 3) ndarray
    interior_names : tuple of str
    groups : tuple of ((mics,), (sources,)) tuples of int
    sphere_radius : float
    mic_weights : (M,) ndarray
        Weight of each error point in the cost (1 for boundary mics).
    n_physical : int
        Error mics that are error mics only (the boundary, and a second layer);
        the rest of ``mics`` are interior mics with a weight, also in ``interior``.
    """
    mics: np.ndarray
    sources: np.ndarray
    primary: np.ndarray
    observation: np.ndarray
    interior: np.ndarray
    interior_names: tuple
    groups: tuple
    sphere_radius: float
    mic_weights: np.ndarray | None = None
    n_physical: int | None = None
    weighted_interior: tuple = ()
    notes: tuple = ()            # warnings about measured positions, one line each

    @property
    def n_mics(self) -> int:
        return len(self.mics)

    @property
    def n_sources(self) -> int:
        return len(self.sources)


def groups_from_config(groups_cfg, n_mics: int, n_sources: int) -> tuple:
    """Groups as tuples of 0-based indices; None means one group of everything."""
    if groups_cfg is None:
        return ((tuple(range(n_mics)), tuple(range(n_sources))),)
    return tuple((tuple(g.mics), tuple(g.sources)) for g in groups_cfg)


def build_geometry(gcfg) -> Geometry:
    """The Geometry of a validated ``GeometryConfig``.

    With ``positions_file``, what the file gives (mics, sources, interior
    mics) replaces the formula; sources it does not give are the homothetic
    images of its mics. The file is checked (:mod:`bpc_rt.positions`).
    """
    r = gcfg.sphere_radius
    measured, notes = {}, ()
    if getattr(gcfg, "positions_file", None):
        from .positions import read_positions
        measured = read_positions(gcfg)
    notes = tuple(measured.pop("warnings", ()))
    if "mics" in measured:
        mics = measured["mics"]
    elif gcfg.mic_layout == "paper":
        mics = paper_mic_layout(r)
    elif gcfg.mic_layout == "rings":
        mics = ring_sphere(gcfg.n_mics, r, gcfg.n_rings)
    else:
        mics = fibonacci_sphere(gcfg.n_mics, r)
    sources = measured.get("sources")
    if sources is None:
        sources = homothetic(mics, gcfg.source_radius)
    n_src = len(sources)
    if getattr(gcfg, "double_layer", None) is not None:
        mics = np.concatenate([mics, homothetic(mics, gcfg.double_layer.radius)])
    p = gcfg.primary
    if p.position is not None:
        primary = np.asarray(p.position, dtype=np.float64)[None, :]
    else:
        primary = spherical_to_cartesian(p.distance, p.azimuth_deg, p.elevation_deg)[None, :]
    interior = np.array([spherical_to_cartesian(m.radius_fraction * r, m.azimuth_deg,
                                                m.elevation_deg) for m in gcfg.interior_mics])
    interior = interior.reshape(-1, 3)
    if "interior" in measured:
        interior = measured["interior"]
    n_phys = len(mics)
    w_int = np.array([getattr(m, "weight", 0.0) for m in gcfg.interior_mics])
    weights = np.ones(n_phys)
    if (w_int > 0).any():        # weighted interior mics are error points too
        mics = np.concatenate([mics, interior[w_int > 0]])
        weights = np.concatenate([weights, w_int[w_int > 0]])
    return Geometry(mics=mics, sources=sources, primary=primary,
                    observation=observation_mesh(r, gcfg.observation_points),
                    interior=interior,
                    interior_names=tuple(m.name for m in gcfg.interior_mics),
                    groups=groups_from_config(gcfg.groups, len(mics), n_src),
                    sphere_radius=r, mic_weights=weights, n_physical=n_phys,
                    weighted_interior=tuple(int(i) for i in np.flatnonzero(w_int > 0)),
                    notes=notes)
