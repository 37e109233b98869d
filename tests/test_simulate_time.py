"""simulate time: tone sweeps and broadband runs on control's engine and loopback card.

Small set-ups that no config holds (other radii, mic counts, rates), so that
nothing here passes by being tuned to the paper's 30 mics, 0.30 m, 2048 Hz.
"""

import json

import numpy as np
import pytest

from bpc_rt.cli import main
from bpc_rt.config import loads_config
from bpc_rt.modes.simulate_time import (first_eigenfrequency, interior_minimum, run_time_study,
                                        tone_point)

SMALL = """
fs: {fs}
geometry: {{sphere_radius: {a}, n_mics: {m}, mic_layout: fibonacci, source_radius: {b},
           observation_points: 40, primary: {{distance: 3.0, azimuth_deg: 20}}}}
acoustics: {{ir_taps: 128, ir_fft_size: 4096}}
audio: {{block: 32}}
loopback: {{snr_db: null}}
control: {{path_taps: 96, filter_taps: 6, step: 0.06, leakage: 0.0001}}
simulate:
  time: {{converge_samples: {conv}, measure_samples: 600, noise_converge_samples: 24576,
         noise_measure_samples: 4096, noise_filter_taps: 48, noise_path_taps: 96,
         noise_step: 0.1, noise_band_hz: [0, {band}]}}
"""


def _cfg(fs=2600.0, a=0.21, m=16, b=0.45, conv=12288, band=900):
    return loads_config(SMALL.format(fs=fs, a=a, m=m, b=b, conv=conv, band=band))


def test_mesh_rendering_equals_the_cards_interior_inputs():
    # the mesh is rendered off line from the recorded outputs; at the interior mic
    # positions it must give what the card's interior inputs recorded
    r = tone_point(_cfg(conv=2048), 400.0)
    np.testing.assert_allclose(r["attenuation_interior_mics_rendered_db"],
                               r["attenuation_interior_mics_db"], atol=0.01)
    assert r["attenuation_mics_db"] > 15  # it converged at all
    assert not r["nan_trip"]


def test_tone_minimum_at_this_geometrys_first_eigenfrequency():
    # a = 0.21 m, 16 mics, fs 2600 Hz: f1 = c / 2a = 809.5 Hz; a coarse sweep around it
    cfg = _cfg()
    f1 = first_eigenfrequency(cfg)
    assert f1 == pytest.approx(340.0 / 0.42, rel=1e-6)
    res = run_time_study(cfg, "tone", fmin=0.88 * f1, fmax=1.12 * f1, fstep=0.03 * f1,
                         workers=2)
    fm, am = interior_minimum(res)
    assert abs(fm / f1 - 1) <= 0.03, (fm, f1, res["attenuation_interior_db"])
    # away from it the interior is well controlled, and the mics everywhere
    assert max(res["attenuation_interior_db"]) > am + 6
    assert min(res["attenuation_mics_db"]) > 20


def test_noise_filters_and_signals_agree_and_the_cli_writes_both(tmp_path, write_yaml,
                                                                  capsys):
    cfg_path = write_yaml(SMALL.format(fs=2000.0, a=0.26, m=20, b=0.5, conv=4096, band=800))
    rc = main(["simulate", "time", "--config", str(cfg_path), "--signal", "noise",
               "--out", str(tmp_path)])
    assert rc == 0
    d = json.loads((tmp_path / "time.json").read_text())
    assert (tmp_path / "time.png").stat().st_size > 10_000
    ff = np.asarray(d["filters_frequency_hz"])
    fw = np.asarray(d["frequency_hz"])
    sel = (fw >= 50) & (fw <= 750)
    pred = np.interp(fw[sel], ff, d["from_filters"]["attenuation_mics_db"])
    meas = np.asarray(d["from_signals"]["attenuation_mics_db"])[sel]
    assert np.median(meas) > 10
    assert np.median(np.abs(pred - meas)) < 3.0
    assert "from the filters" in capsys.readouterr().out


def test_dask_local_cluster_gives_the_same_sweep():
    pytest.importorskip("dask.distributed")
    cfg = _cfg(conv=1024)
    local = run_time_study(cfg, "tone", fmin=300, fmax=400, fstep=100, workers=2)
    dask = run_time_study(cfg, "tone", fmin=300, fmax=400, fstep=100, workers=1, dask="local")
    np.testing.assert_array_equal(local["attenuation_interior_db"],
                                  dask["attenuation_interior_db"])
    np.testing.assert_array_equal(local["attenuation_mics_db"], dask["attenuation_mics_db"])


def test_bad_sweep_is_one_line(write_yaml, capsys):
    cfg_path = write_yaml(SMALL.format(fs=2000.0, a=0.26, m=20, b=0.5, conv=4096, band=800))
    rc = main(["simulate", "time", "--config", str(cfg_path), "--signal", "tone",
               "--fmax", "1200", "--out", "/tmp/never"])
    assert rc == 1
    err = capsys.readouterr().err.strip()
    assert err == "ConfigError: --fmax: must be below fs / 2 (1000 Hz), got 1200.0"
