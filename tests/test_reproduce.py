"""Soundfield reproduction (targets, `bpc-rt reproduce`) and the remedies for the interior
Dirichlet resonances, on the loopback card and in the frequency-domain study."""

import json

import numpy as np
import pytest
import yaml
from conftest import CONFIGS

from bpc_rt.acoustics import sphere_eigenfrequencies
from bpc_rt.cli import main
from bpc_rt.config import load_config, validate_data
from bpc_rt.geometry import build_geometry
from bpc_rt.modes.control import run_control
from bpc_rt.modes.simulate_freq import run_freq_study
from bpc_rt.plots import control_figure
from bpc_rt.target import prewhiten, read_target, synthesise, write_target


def _data(name="loopback.yaml", **sections):
    data = yaml.safe_load((CONFIGS / name).read_text())
    for sec, upd in sections.items():
        data.setdefault(sec, {}).update(upd)
    return data


def test_plane_wave_at_300_hz_is_reproduced(tmp_path, capsys):
    t = tmp_path / "pw.wav"
    assert main(["target", "--kind", "plane-wave", "--frequency", "300", "--out", str(t)]) == 0
    assert (tmp_path / "pw.wav.json").is_file()
    rep_path = tmp_path / "r.json"
    assert main(["reproduce", "--target", str(t), "--duration", "20",
                 "--report", str(rep_path)]) == 0
    rep = json.loads(rep_path.read_text())
    assert rep["mode"] == "reproduce" and rep["outcome"] == "converged"
    assert rep["mean_reproduction_error_mics_db"] <= -30.0
    assert max(rep["reproduction_error_mics_db"]) <= -20.0
    inner = rep["reproduction_error_interior_db"]
    assert set(inner) == {"centre", "mid-radius"} and max(inner.values()) <= -25.0
    assert len(rep["history"]["reproduction_error_mics_db"]) >= 10
    assert "reproduction error: error mics -" in capsys.readouterr().out


def test_target_is_what_a_far_source_through_the_card_gives():
    # a plane wave's target equals the plant's own primary field for a distant primary,
    # delayed by the card: reproducing it is the same task as cancelling that noise
    cfg = load_config(CONFIGS / "loopback.yaml")
    geo = build_geometry(cfg.geometry)
    t = synthesise(cfg, geo, kind="plane-wave", frequency=200.0, level=0.1)
    d = t.mics
    assert d.shape == (30, t.reference.shape[0])
    peak = np.abs(d).max(axis=1)
    assert np.allclose(peak, 0.1, rtol=1e-3)            # a plane wave: the same amplitude
    # each mic hears the drive delayed by the card (48 samples) and by the wave's travel
    # from the primary's distance (the mic nearest the primary first)
    u = geo.primary[0] / np.linalg.norm(geo.primary[0])
    c = cfg.acoustics.speed_of_sound
    tone = np.exp(-2j * np.pi * 200.0 / cfg.fs * np.arange(d.shape[1]))
    ph = np.angle((d * tone).sum(axis=1) / (t.reference * tone).sum())
    expect = -2 * np.pi * 200.0 * (48 + (np.linalg.norm(geo.primary[0]) - geo.mics @ u)
                                   / c * cfg.fs) / cfg.fs
    assert np.allclose(np.angle(np.exp(1j * (ph - expect))), 0.0, atol=1e-3)


def test_band_limited_n_wave(tmp_path, capsys):
    # the check on the reproduction config: E <= -15 dB over 50-500 Hz
    cfg_path = str(CONFIGS / "reproduce-broadband.yaml")
    t = tmp_path / "nw.wav"
    assert main(["target", "--config", cfg_path, "--kind", "n-wave", "--duration-ms", "100",
                 "--band", "20", "500", "--out", str(t)]) == 0
    rep_path = tmp_path / "r.json"
    assert main(["reproduce", "--config", cfg_path, "--target", str(t), "--duration", "60",
                 "--report", str(rep_path)]) == 0
    rep = json.loads(rep_path.read_text())
    sp = rep["spectrum"]
    f = np.asarray(sp["frequency_hz"])
    band = (f >= 50) & (f <= 500)
    e_band = 10 * np.log10(np.sum(np.asarray(sp["psd_on_mics"])[band])
                           / np.sum(np.asarray(sp["psd_off_mics"])[band]))
    assert e_band <= -15.0                              # measured -16.6 dB
    assert rep["reproduction_error_mics_band_db"]["band_hz"] == [20.0, 500.0]
    assert rep["reproduction_error_mics_band_db"]["db"] <= -15.0
    assert rep["prewhiten"]["order"] == 8
    assert rep["prewhiten"]["spread_db_after"] < rep["prewhiten"]["spread_db_before"]
    assert rep["outcome"] == "converged" and rep["trip_count"] == 0
    assert "pre-whitened (order 8" in capsys.readouterr().out
    # its picture speaks of the reproduction error (lower is better), not attenuation
    assert rep_path.with_suffix(".png").stat().st_size > 10_000
    fig = control_figure(rep)
    assert fig.axes[0].get_ylabel() == "reproduction error E (dB)"
    worst = max(rep["reproduction_error_mics_db"])
    assert any(f"{worst:.1f} dB" in t.get_text() and "worst: mic" in t.get_text()
               for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts())


@pytest.mark.parametrize("order", [4, 8, 24])
def test_prewhitening_is_minimum_phase_and_flattens(order):
    cfg = load_config(CONFIGS / "reproduce-broadband.yaml")
    geo = build_geometry(cfg.geometry)
    x = synthesise(cfg, geo, kind="n-wave", duration_ms=80, band=(20, 400), level=0.2,
                   seconds=1.0).reference
    xw, info = prewhiten(x, order=order, floor_db=-40)
    assert info["order"] == order and len(info["a"]) == order + 1
    assert np.isclose(np.sqrt(np.mean(xw ** 2)), np.sqrt(np.mean(x ** 2)))
    # minimum phase: A's zeros inside the unit circle, so the controller's W / A is causal
    assert np.max(np.abs(np.roots(info["a"]))) < 1.0
    assert info["spread_db_after"] < info["spread_db_before"] - 2.0
    # the whitened reference is x filtered by A (periodic): undoing A gives x back
    a = np.fft.rfft(info["a"], n=len(x))
    back = np.fft.irfft(np.fft.rfft(xw) / a, n=len(x))
    assert np.allclose(back / np.std(back), x / np.std(x), atol=1e-9)
    same, off = prewhiten(x, order=0, floor_db=-40)
    assert off == {"order": 0} and np.array_equal(same, x)
    tone = np.sin(2 * np.pi * 37 * np.arange(len(x)) / len(x))   # one bin: already white
    same, info = prewhiten(tone, order=order, floor_db=-40)
    assert info["order"] == 0 and np.array_equal(same, tone)


@pytest.mark.parametrize("damage, want", [
    ("rate", "sampled at 4096 Hz, the config at 2048 Hz"),
    ("channels", "12 mic channels, the config has 30 error mics"),
    ("layout", "made for another microphone layout"),
    ("sidecar", "no sidecar"),
])
def test_a_target_that_does_not_fit_is_refused_in_one_line(tmp_path, capsys, damage, want):
    base = _data()
    if damage == "rate":
        base["fs"] = 4096
        base["signal"]["frequency_hz"] = 300
    elif damage == "channels":
        base["geometry"].update(n_mics=12, mic_layout="fibonacci", groups=None)
        base["audio"] = {"backend": "loopback", "block": 32}
    elif damage == "layout":
        base["geometry"].update(sphere_radius=0.31)
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(base))
    t = tmp_path / "t.wav"
    assert main(["target", "--config", str(other), "--kind", "plane-wave", "--frequency",
                 "300", "--out", str(t)]) == 0
    if damage == "sidecar":
        (tmp_path / "t.wav.json").unlink()
    capsys.readouterr()
    assert main(["reproduce", "--target", str(t), "--duration", "5"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("TargetError: ") and want in err


def test_flac_round_trip(tmp_path):
    from bpc_rt.target import TargetError
    cfg = load_config(CONFIGS / "loopback.yaml")
    t = synthesise(cfg, build_geometry(cfg.geometry), kind="point-source", frequency=250.0)
    with pytest.raises(TargetError, match="FLAC holds at most 8 channels; this target has 33"):
        write_target(tmp_path / "t.flac", t)
    cfg = validate_data(_data(geometry={"n_mics": 5, "mic_layout": "fibonacci",
                                        "groups": None},
                              audio={"backend": "loopback", "block": 32, "inputs": {},
                                     "outputs": {}}))
    t = synthesise(cfg, build_geometry(cfg.geometry), kind="point-source", frequency=250.0)
    write_target(tmp_path / "t.flac", t)
    back = read_target(tmp_path / "t.flac")
    assert back.mics.shape == t.mics.shape and back.interior.shape == t.interior.shape
    assert np.abs(back.mics - t.mics).max() < 1e-5          # 24-bit PCM


def _freq(cfg_data, eig, **geometry):
    d = yaml.safe_load(yaml.safe_dump(cfg_data))
    d["geometry"].update(geometry)
    # fine steps: the dips at the eigenfrequencies are a few tenths of a hertz wide
    return run_freq_study(validate_data(d), beta=0.0, fmin=0.96 * eig[0],
                          fmax=1.04 * eig[-1], fstep=0.05)


def _near(res, fe, tol=0.03):
    f = res.frequency_hz
    return res.attenuation_interior_db[(f > fe * (1 - tol)) & (f < fe * (1 + tol))].min()


SETUPS = [
    yaml.safe_load((CONFIGS / "paper-sim.yaml").read_text()),
    {"geometry": {"sphere_radius": 0.22, "n_mics": 26, "mic_layout": "fibonacci",
                  "source_radius": 0.5}, "acoustics": {"speed_of_sound": 343.0}},
]


@pytest.mark.parametrize("setup", SETUPS, ids=["paper", "26-fibonacci-r0.22"])
def test_remedies_in_the_frequency_study(setup):
    r = setup["geometry"]["sphere_radius"]
    c = setup.get("acoustics", {}).get("speed_of_sound", 340.0)
    eig = sphere_eigenfrequencies(r, c, 1000.0)[:2]
    base = _freq(setup, eig)
    centre = _freq(setup, eig, interior_mics=[{"name": "centre", "radius_fraction": 0.0,
                                               "weight": 1.0}])
    layer = _freq(setup, eig, double_layer={"radius": 0.85 * r})
    # boundary only: the interior gets louder at the first eigenfrequency
    assert _near(base, eig[0]) < 0.0
    # one interior error mic at the centre: at least 10 dB better there
    assert _near(centre, eig[0]) >= _near(base, eig[0]) + 10.0
    # the double layer: no negative interior attenuation at the first two
    for fe in eig:
        assert _near(layer, fe) > 0.0, fe


def test_centre_mic_remedy_in_real_time_at_the_first_eigenfrequency():
    data = _data(geometry={"groups": None}, audio={"backend": "loopback", "block": 32})
    geo0 = build_geometry(validate_data(data).geometry)
    f1 = float(sphere_eigenfrequencies(geo0.sphere_radius, 340.0, 1000.0)[0])
    data["signal"]["frequency_hz"] = round(f1, 1)
    lines = []
    base = run_control(validate_data(data), duration=15, out=lines.append).report
    assert any(s.startswith("WARNING: ") and "Dirichlet eigenfrequencies" in s
               and "geometry.double_layer" in s for s in lines), lines[:3]
    data["geometry"]["interior_mics"] = [
        {"name": "centre", "radius_fraction": 0.0, "weight": 1.0},
        {"name": "mid-radius", "radius_fraction": 0.5, "azimuth_deg": 90.0}]
    fixed = run_control(validate_data(data), duration=15, out=lambda s: None).report
    a0 = base["tone"]["attenuation_interior_db"][0]
    a1 = fixed["tone"]["attenuation_interior_db"][0]
    assert a0 < 10.0 and a1 >= a0 + 10.0, (a0, a1)
