import numpy as np
import pytest

from bpc_rt.config import loads_config
from bpc_rt.geometry import (_min_distance, build_geometry, fibonacci_sphere, observation_mesh,
                             paper_mic_layout, ring_counts, ring_sphere)


def test_paper_layout_on_sphere_and_spread():
    p = paper_mic_layout(0.3)
    assert p.shape == (30, 3)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.3, rtol=1e-12)
    # 8 rings of latitude
    assert len(np.unique(np.round(p[:, 2], 9))) == 8
    # farther apart than a Fibonacci lattice of the same count
    assert _min_distance(p) > _min_distance(fibonacci_sphere(30, 0.3)) * 1.05


def test_ring_counts_sum_and_poles():
    for n, r in ((30, 8), (50, 9), (12, 4)):
        c = ring_counts(n, r)
        assert c.sum() == n and c[0] == 1 and c[-1] == 1 and len(c) == r
    assert ring_counts(30, 8).tolist() == [1, 3, 5, 6, 6, 5, 3, 1]
    p = ring_sphere(50, 1.0, 9)
    assert p.shape == (50, 3) and _min_distance(p) > 0.3


def test_sources_homothetic_and_nearest():
    g = build_geometry(loads_config("geometry: {source_radius: 0.6}").geometry)
    np.testing.assert_allclose(np.linalg.norm(g.sources, axis=1), 0.6)
    np.testing.assert_allclose(g.sources / 0.6, g.mics / 0.3, atol=1e-12)
    d = np.linalg.norm(g.mics[:, None] - g.sources[None], axis=-1)
    assert (d.argmin(axis=1) == np.arange(30)).all()


def test_primary_and_interior_mics(paper_cfg):
    g = build_geometry(paper_cfg.geometry)
    np.testing.assert_allclose(g.primary, [[4.0, 0.0, 0.0]], atol=1e-12)
    assert g.interior_names == ("centre", "mid-radius")
    np.testing.assert_allclose(g.interior[0], 0.0)
    assert np.linalg.norm(g.interior[1]) == pytest.approx(0.15)
    assert g.groups[0] == (tuple(range(16)), tuple(range(16)))
    assert g.groups[1] == (tuple(range(16, 30)), tuple(range(16, 30)))


@pytest.mark.parametrize("radius,n", [(0.3, 160), (0.5, 400), (0.2, 60)])
def test_observation_mesh_regular_inside(radius, n):
    m = observation_mesh(radius, n)
    assert abs(len(m) - n) <= 0.12 * n
    assert (np.linalg.norm(m, axis=1) < radius).all()
    assert any(np.allclose(p, 0.0) for p in m)
    steps = np.unique(np.round(np.diff(np.unique(np.round(m[:, 0], 12))), 9))
    assert len(steps) == 1  # one spacing: a regular grid


def test_fibonacci_any_count_and_positions_yaml():
    g = build_geometry(loads_config("""
geometry: {n_mics: 17, mic_layout: fibonacci, sphere_radius: 0.25, source_radius: 0.7,
           primary: {position: [0, 3, 1]}}
""").geometry)
    assert g.mics.shape == (17, 3) and g.sources.shape == (17, 3)
    np.testing.assert_allclose(np.linalg.norm(g.mics, axis=1), 0.25)
    np.testing.assert_allclose(g.primary, [[0, 3, 1]])
    assert g.groups == ((tuple(range(17)), tuple(range(17))),)


def test_ring_layout_is_kept_in_the_user_cache(tmp_path, monkeypatch):
    from bpc_rt import geometry
    monkeypatch.setenv("BPC_RT_CACHE_DIR", str(tmp_path))
    fresh = ring_sphere(13, 0.5, 5)
    files = list(tmp_path.glob("rings-*.npy"))
    assert len(files) == 1
    calls = []
    real = geometry._optimise_rings
    monkeypatch.setattr(geometry, "_optimise_rings", lambda c: calls.append(c) or real(c))
    np.testing.assert_array_equal(ring_sphere(13, 0.5, 5), fresh)       # from the file
    np.testing.assert_array_equal(ring_sphere(13, 0.25, 5), fresh / 2)  # any radius
    assert calls == []
    files[0].write_bytes(b"not an array")                              # a damaged file
    np.testing.assert_array_equal(ring_sphere(13, 0.5, 5), fresh)
    assert len(calls) == 1
    np.load(files[0])                                                   # rewritten whole
    ring_sphere(14, 0.5, 5)                                             # another count
    assert len(calls) == 2 and len(list(tmp_path.glob("rings-*.npy"))) == 2


def test_dirichlet_warning_frequencies_kept_in_the_user_cache(tmp_path, monkeypatch):
    from bpc_rt.acoustics import sphere_eigenfrequencies
    from bpc_rt.modes.control_run import _eigenfrequencies
    monkeypatch.setenv("BPC_RT_CACHE_DIR", str(tmp_path))
    calls = []

    def compute(*a):
        calls.append(a)
        return sphere_eigenfrequencies(*a)

    f = _eigenfrequencies(0.3, 340.0, 1100.0, compute)
    np.testing.assert_array_equal(f, sphere_eigenfrequencies(0.3, 340.0, 1100.0))
    np.testing.assert_array_equal(_eigenfrequencies(0.3, 340.0, 1100.0, compute), f)
    assert len(calls) == 1                                  # the second came from the file
    _eigenfrequencies(0.3, 343.0, 1100.0, compute)         # other inputs: computed
    assert len(calls) == 2
