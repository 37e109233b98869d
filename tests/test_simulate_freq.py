import json

import numpy as np
import pytest
from reference_acoustics import attenuation_from_positions

from bpc_rt.cli import main
from bpc_rt.config import loads_config
from bpc_rt.modes.simulate_freq import frequency_grid, run_freq_study

F0 = 566.7  # first Dirichlet eigenfrequency of a 0.30 m sphere at 340 m/s


def test_frequency_grid():
    f = frequency_grid(20, 1000, 1)
    assert len(f) == 981 and f[0] == 20 and f[-1] == 1000
    assert len(frequency_grid(555.4, 578.0, 0.05)) == 453


@pytest.fixture(scope="module")
def fine_sweeps():
    from bpc_rt.config import load_config
    from conftest import CONFIGS
    cfg = load_config(CONFIGS / "paper-sim.yaml")
    kw = dict(fmin=F0 * 0.98, fmax=F0 * 1.02, fstep=0.05)
    return {b: run_freq_study(cfg, beta=b, **kw) for b in (0.0, 0.9)}, cfg


def test_dirichlet_dip_without_regularisation(fine_sweeps):
    sweeps, cfg = fine_sweeps
    r = sweeps[0.0]
    at510 = run_freq_study(cfg, beta=0.0, fmin=510, fmax=510, fstep=1)
    a510 = at510.attenuation_interior_db[0]
    dip = r.attenuation_interior_db.min()
    assert dip < 0.0
    assert dip <= a510 - 25.0
    assert abs(r.frequency_hz[np.argmin(r.attenuation_interior_db)] - F0) < 0.02 * F0


def test_regularised_stays_positive(fine_sweeps, paper_cfg):
    sweeps, _ = fine_sweeps
    assert sweeps[0.9].attenuation_interior_db.min() >= 0.0
    full = run_freq_study(paper_cfg, beta=0.9, fmin=20, fmax=1000, fstep=1)
    assert full.attenuation_interior_db.min() >= 0.0
    low = full.frequency_hz < 300
    assert full.attenuation_interior_db[low].min() > 40.0
    unreg = run_freq_study(paper_cfg, beta=0.0, fmin=20, fmax=300, fstep=1)
    assert unreg.attenuation_interior_db[unreg.frequency_hz < 300].min() > 40.0


def _check_json_against_reference(out_dir, stride=7):
    d = json.loads((out_dir / "freq.json").read_text())
    n = len(d["frequency_hz"])
    assert len(d["attenuation_interior_db"]) == n == len(d["attenuation_mics_db"])
    idx = np.arange(0, n, stride)
    f = np.asarray(d["frequency_hz"])[idx]
    a_pts, a_mic = attenuation_from_positions(
        f, d["mic_positions_m"], d["source_positions_m"], d["primary_positions_m"],
        d["observation_positions_m"], d["beta"], d["speed_of_sound_m_s"])
    for ours, ref in ((np.asarray(d["attenuation_interior_db"])[idx], a_pts),
                      (np.asarray(d["attenuation_mics_db"])[idx], a_mic)):
        ok = np.abs(ref) < 60
        assert ok.sum() > 0 or ref is a_mic
        np.testing.assert_allclose(ours[ok], ref[ok], atol=0.5)
    return d


def test_cli_outputs_agree_with_independent_recomputation(tmp_path, capsys):
    from conftest import CONFIGS
    rc = main(["simulate", "freq", "--config", str(CONFIGS / "paper-sim.yaml"),
               "--out", str(tmp_path)])
    assert rc == 0
    assert (tmp_path / "freq.png").stat().st_size > 10_000
    d = _check_json_against_reference(tmp_path)
    assert d["beta"] == 0.9 and d["speed_of_sound_m_s"] == 340.0
    assert d["dirichlet_eigenfrequencies_hz"][0] == pytest.approx(F0, rel=0.005)
    assert np.asarray(d["mic_positions_m"]).shape == (30, 3)
    assert np.asarray(d["observation_positions_m"]).shape[0] == pytest.approx(160, rel=0.12)
    out = capsys.readouterr().out
    assert "566.7" in out and "freq.json" in out


def test_other_geometry_from_yaml_only(tmp_path, write_yaml):
    # another radius and another count: the dip follows the radius, nothing is tuned to 30/0.30
    cfg_path = write_yaml("""
geometry: {sphere_radius: 0.25, n_mics: 40, mic_layout: fibonacci, source_radius: 0.55,
           observation_points: 120, primary: {distance: 3.0, azimuth_deg: 30}}
acoustics: {speed_of_sound: 343.0}
""")
    rc = main(["simulate", "freq", "--config", str(cfg_path), "--beta", "0",
               "--fmin", "600", "--fmax", "760", "--fstep", "0.25", "--out", str(tmp_path)])
    assert rc == 0
    d = _check_json_against_reference(tmp_path, stride=5)
    f0 = 343.0 / (2 * 0.25)
    assert d["dirichlet_eigenfrequencies_hz"][0] == pytest.approx(f0, rel=1e-6)
    a = np.asarray(d["attenuation_interior_db"])
    assert abs(d["frequency_hz"][int(np.argmin(a))] - f0) < 0.02 * f0
    assert np.asarray(d["mic_positions_m"]).shape == (40, 3)


def test_bad_cli_override_is_one_clear_error(capsys):
    from conftest import CONFIGS
    rc = main(["simulate", "freq", "--config", str(CONFIGS / "paper-sim.yaml"),
               "--fstep", "-1", "--out", "/tmp/never"])
    assert rc == 1
    assert "--fstep: must be > 0, got -1.0" in capsys.readouterr().err


def test_geometry_cfg_roundtrip():
    cfg = loads_config("geometry: {n_mics: 20, mic_layout: rings, n_rings: 6}")
    r = run_freq_study(cfg, beta=0.9, fmin=100, fmax=110, fstep=5)
    assert r.geometry.mics.shape == (20, 3)
    assert np.all(np.isfinite(r.attenuation_interior_db))


def test_summary_follows_this_geometrys_eigenfrequencies():
    from bpc_rt.modes.simulate_freq import summary_table
    # a = 0.25 m: f1 = 680 Hz (not the paper's 566.7); beta 0 on a square set-up is exact
    cfg = loads_config("geometry: {sphere_radius: 0.25, n_mics: 24, mic_layout: fibonacci, "
                       "source_radius: 0.5, observation_points: 40}")
    table = summary_table(run_freq_study(cfg, beta=0.0, fmin=400, fmax=800, fstep=1))
    assert "680.0*" in table and "566" not in table
    assert ">100" in table  # no 300-640 dB figures at the mics
    # a fine sweep between the old fixed rows still has rows
    fine = summary_table(run_freq_study(cfg, beta=0.9, fmin=681, fmax=689, fstep=0.5))
    assert len(fine.splitlines()) >= 8
