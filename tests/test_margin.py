"""The grouping margin: its algebra, the CLI's check and suggestion, control's refusal."""

import json

import numpy as np
import pytest
import yaml
from conftest import CONFIGS

from bpc_rt.acoustics.margin import (frequency_response, full_band, grouping_margin,
                                     margin_spectrum)
from bpc_rt.audio.plant import model_paths
from bpc_rt.cli import main
from bpc_rt.config import load_config, validate_data
from bpc_rt.errors import GroupingError, SafetyTrip
from bpc_rt.geometry import build_geometry
from bpc_rt.modes.control import run_control
from bpc_rt.modes.groups import suggest_groups
from bpc_rt.plan import make_plan
from bpc_rt.store import save_paths


def _cfg(n, radius, src_ratio, groups, f0, duration=16.0):
    """Fibonacci mics; ``groups`` a list of 1-based index lists (mics = sources)."""
    return validate_data({
        "fs": 2048,
        "geometry": {"sphere_radius": radius, "n_mics": n, "mic_layout": "fibonacci",
                     "source_radius": radius * src_ratio,
                     "groups": [{"mics": g, "sources": g} for g in groups]},
        "audio": {"backend": "loopback", "block": 32},
        "signal": {"kind": "tone", "frequency_hz": f0, "level": 0.5},
        "control": {"paths": "from-plant", "path_taps": 200, "filter_taps": 10,
                    "step": 0.03, "duration_s": duration},
    })


def _paths(cfg):
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    return model_paths(cfg, geo, plan), geo, plan


THREE_BY_FOUR = [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]]


def test_margin_is_the_eigenvalues_of_the_masked_product():
    rng = np.random.default_rng(3)
    G = rng.standard_normal((1, 5, 5)) + 1j * rng.standard_normal((1, 5, 5))
    groups = (((0, 1), (0, 1)), ((2, 3, 4), (2, 3, 4)))
    mask = np.zeros((5, 5), bool)
    mask[:2, :2] = mask[2:, 2:] = True
    lam = np.linalg.eigvals(np.conj(G[0] * mask).T @ G[0])
    m, _ = margin_spectrum(G, groups)
    assert m[0] == pytest.approx(lam.real.min() / lam.real.max())
    # one group: G^H G is Hermitian positive semi-definite, the margin >= 0
    one = ((tuple(range(5)), tuple(range(5))),)
    assert margin_spectrum(G, one)[0][0] >= 0.0
    # a DFT of FIR paths at one frequency
    g = rng.standard_normal((2, 3, 7))
    f = 123.0
    ref = (g * np.exp(-2j * np.pi * f * np.arange(7) / 1000.0)).sum(-1)
    assert np.allclose(frequency_response(g, [f], 1000.0)[0], ref)


def test_three_by_four_refused_in_one_line_and_force_trips(tmp_path, capsys):
    cfg_path = tmp_path / "c.yaml"
    data = {"fs": 2048, "geometry": {"sphere_radius": 0.30, "n_mics": 12,
                                     "mic_layout": "fibonacci", "source_radius": 0.60,
                                     "groups": [{"mics": g, "sources": g}
                                                for g in THREE_BY_FOUR]},
            "signal": {"kind": "tone", "frequency_hz": 300, "level": 0.5}}
    cfg_path.write_text(yaml.safe_dump(data))
    assert main(["control", "--config", str(cfg_path), "--duration", "20"]) == 1
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert err.count("\n") == 0 and err.startswith("GroupingError: ")
    assert "at 300.0 Hz" in err and "margin -0.0" in err
    assert "t=" not in cap.out                     # refused before the stream started
    with pytest.raises(SafetyTrip, match="^(tripped|diverged): ") as e:
        run_control(load_config(cfg_path), duration=20, force=True, out=lambda s: None)
    # the trip names the grouping, not the step
    assert "likely cause: the grouping" in str(e.value) or "diverged" in str(e.value)


def test_suggest_finds_a_stable_split_that_converges(tmp_path, capsys):
    cfg = _cfg(12, 0.30, 2.0, THREE_BY_FOUR, 300.0, duration=20.0)
    g, geo, plan = _paths(cfg)
    assert grouping_margin(g, plan.groups, plan.fs, [300.0]).worst < 0
    p = tmp_path / "paths.npz"
    save_paths(p, g, fs=plan.fs, block=plan.block,
               meta={"mic_positions_m": geo.mics, "source_positions_m": geo.sources,
                     "groups": [[[v + 1 for v in m], [v + 1 for v in s]]
                                for m, s in plan.groups]})
    assert main(["groups", "suggest", "--paths", str(p), "--groups", "3", "--max-size", "4",
                 "--band", "299", "301"]) == 0
    out = capsys.readouterr().out
    block = yaml.safe_load(out[out.index("geometry:"):])
    assert "current grouping" in out and "one full group" in out and "index-order" in out
    data = {"fs": 2048, "geometry": {"sphere_radius": 0.30, "n_mics": 12,
                                     "mic_layout": "fibonacci", "source_radius": 0.60,
                                     "groups": block["geometry"]["groups"]},
            "signal": {"kind": "tone", "frequency_hz": 300, "level": 0.5}}
    new = validate_data(data)
    assert all(len(gr.mics) <= 4 and len(gr.sources) <= 4 for gr in new.geometry.groups)
    g2, _, plan2 = _paths(new)
    assert grouping_margin(g2, plan2.groups, plan2.fs, [300.0]).worst > 0
    rep = run_control(new, duration=20, out=lambda s: None).report
    assert rep["tripped"] is None and rep["mean_attenuation_mics_db"] >= 20.0


def test_suggest_says_when_nothing_is_stable(tmp_path, capsys):
    # 12 mics in 3 groups of 4 over 500-800 Hz: every split it tries has a negative margin
    cfg = _cfg(12, 0.30, 2.0, THREE_BY_FOUR, 300.0)
    g, geo, plan = _paths(cfg)
    band = np.arange(500.0, 801.0, 50.0)
    res = suggest_groups(g, plan.fs, band, 3, max_size=4, mic_positions=geo.mics,
                         source_positions=geo.sources)
    assert not res.stable and res.best.result.worst <= 0
    assert len(res.candidates) >= 3
    assert res.references[-1].result.worst >= 0          # one full group never diverges
    p = tmp_path / "paths.npz"
    save_paths(p, g, fs=plan.fs, block=plan.block, meta={})
    assert main(["groups", "suggest", "--paths", str(p), "--groups", "3", "--max-size", "4",
                 "--band", "500", "800"]) == 1
    assert "no stable 3-group split" in capsys.readouterr().out


def test_paper_grouping_margin_on_the_default():
    cfg = load_config(CONFIGS / "loopback.yaml")
    g, _, plan = _paths(cfg)
    assert grouping_margin(g, plan.groups, plan.fs, [300.0]).worst > 0
    r = grouping_margin(g, plan.groups, plan.fs, full_band(plan.fs, plan.path_taps))
    low = r.frequency_hz < 500
    assert (r.margin[low] > 0).all()


@pytest.mark.parametrize("n, radius, ratio, sizes, f0", [
    (8, 0.22, 2.0, (4, 4), 420.0),
    (10, 0.25, 1.8, (5, 5), 350.0),
    (14, 0.35, 2.0, (4, 5, 5), 240.0),
])
def test_sign_predicts_convergence_on_unseen_setups(n, radius, ratio, sizes, f0):
    groups, a = [], 1
    for s in sizes:
        groups.append(list(range(a, a + s)))
        a += s
    cfg = _cfg(n, radius, ratio, groups, f0)
    g, _, plan = _paths(cfg)
    m = grouping_margin(g, plan.groups, plan.fs, [f0]).worst
    try:
        rep = run_control(cfg, out=lambda s: None, force=True).report
        converged = rep["tripped"] is None and rep["mean_attenuation_mics_db"] > 20.0
    except SafetyTrip:
        converged = False
    assert (m > 0) == converged, f"margin {m:+.4f}"


def test_groups_check_cli_json_and_plot(tmp_path, capsys):
    cfg = _cfg(12, 0.30, 2.0, THREE_BY_FOUR, 300.0)
    g, geo, plan = _paths(cfg)
    p = tmp_path / "paths.npz"
    save_paths(p, g, fs=plan.fs, block=plan.block, meta={})
    c = tmp_path / "c.yaml"
    c.write_text(yaml.safe_dump({"fs": 2048, "geometry": {
        "n_mics": 12, "mic_layout": "fibonacci",
        "groups": [{"mics": x, "sources": x} for x in THREE_BY_FOUR]}}))
    png = tmp_path / "m.png"
    assert main(["groups", "check", "--paths", str(p), "--config", str(c), "--json",
                 "--plot", str(png)]) == 1
    d = json.loads(capsys.readouterr().out)
    assert d["worst_margin"] < 0 and d["worst_hz"] == 300.0 and not d["stable"]
    assert len(d["dominance_worst"]) == 3
    assert png.stat().st_size > 10000
    assert main(["groups", "check", "--paths", str(p)]) == 0    # one group: stable
    assert "stable" in capsys.readouterr().out


def test_band_of_each_signal_kind(tmp_path):
    from scipy.io import wavfile

    from bpc_rt.acoustics.margin import band_of_signal
    from bpc_rt.signals import make_primary
    base = load_config(CONFIGS / "loopback.yaml").signal
    import dataclasses
    f, _ = band_of_signal(make_primary(base, 2048.0), 2048.0)
    assert f.tolist() == [300.0]
    noise = dataclasses.replace(base, kind="noise", band_hz=(100.0, 400.0))
    f, _ = band_of_signal(make_primary(noise, 2048.0), 2048.0)
    assert f.min() >= 90.0 and f.max() <= 410.0 and len(f) > 50
    t = np.arange(4 * 2048) / 2048.0
    x = np.sin(2 * np.pi * 180.0 * t) + 0.5 * np.sin(2 * np.pi * 450.0 * t)
    wav = tmp_path / "x.wav"
    wavfile.write(wav, 2048, (0.5 * x * 32767).astype(np.int16))
    f, _ = band_of_signal(make_primary(dataclasses.replace(base, kind="wav", wav=str(wav)),
                                       2048.0), 2048.0)
    assert any(abs(v - 180.0) < 6 for v in f) and any(abs(v - 450.0) < 6 for v in f)
    assert not any(600.0 < v for v in f)


def test_identify_reports_the_negative_margin(tmp_path):
    from bpc_rt.modes.identify import run_identify
    cfg = validate_data({
        "fs": 2048,
        "geometry": {"sphere_radius": 0.30, "n_mics": 12, "mic_layout": "fibonacci",
                     "source_radius": 0.60,
                     "groups": [{"mics": g, "sources": g} for g in THREE_BY_FOUR]},
        "signal": {"kind": "tone", "frequency_hz": 300, "level": 0.5},
        "identify": {"duration_s": 4.0, "repetitions": 1, "silence_s": 1.0},
    })
    lines = []
    rep = run_identify(cfg, out=tmp_path / "p.npz", report=tmp_path / "r.json",
                       log=lines.append)
    m = json.loads((tmp_path / "r.json").read_text())["grouping_margin"]
    assert m["band"] == "300 Hz" and m["worst_margin"] < 0 and not m["stable"]
    assert m["full_band"]["worst_margin"] < 0 and len(m["full_band"]["margin"]) > 100
    said = [s for s in lines if s.startswith("grouping: 3 group(s)")]
    assert len(said) == 1 and "control refuses it" in said[0]
    # one rule in the same words: control's refusal of the same set-up
    with pytest.raises(GroupingError) as e:
        run_control(cfg, paths=tmp_path / "p.npz", trust_paths=True, accept_weak_paths=True,
                    out=lambda s: None)
    assert said[0].startswith(f"grouping: {e.value}")
    assert (tmp_path / "p.png").stat().st_size > 10000 and rep["grouping_margin"]


def test_welch_psd_is_scipys_welch():
    from scipy.signal import welch

    from bpc_rt.metrics import welch_psd
    rng = np.random.default_rng(3)
    for n_samples, nper in ((10000, 1024), (1000, 1000), (777, 255), (5000, 64)):
        x = rng.normal(size=(3, n_samples)) + 1.5
        f, p = welch(x, fs=2048.0, nperseg=nper)
        f2, p2 = welch_psd(x, 2048.0, nper)
        np.testing.assert_array_equal(f, f2)
        np.testing.assert_allclose(p2, p, rtol=1e-12, atol=1e-14 * p.max())
