"""bpc-rt control end to end on the loopback card (a real backend, not a mock)."""

import json

import numpy as np
import pytest
from conftest import CONFIGS

from bpc_rt.cli import main
from bpc_rt.config import load_config, validate_data
from bpc_rt.errors import SafetyTrip
from bpc_rt.modes.control import run_control
from bpc_rt.store import save_paths

F0 = 566.7


def _cfg(name="loopback.yaml", **sections):
    import yaml
    data = yaml.safe_load((CONFIGS / name).read_text())
    for sec, upd in sections.items():
        data.setdefault(sec, {}).update(upd)
    return validate_data(data)


def test_tonal_300hz_converges(tmp_path, capsys):
    report = tmp_path / "r.json"
    assert main(["control", "--report", str(report)]) == 0   # the embedded default
    rep = json.loads(report.read_text())
    assert rep["paths"].startswith("from-plant")
    assert rep["duration_s"] == pytest.approx(20.0, abs=0.05)
    # the stream played in wall_s: the run and its fade-out (at most 0.2 s, and two blocks)
    fade = (int(0.2 * rep["fs"] / rep["block"]) + 2) * rep["block"] / rep["fs"]
    assert rep["stream_s"] == pytest.approx(rep["duration_s"] + fade)
    assert rep["mean_attenuation_mics_db"] >= 30.0
    assert len(rep["attenuation_mics_db"]) == 30
    assert rep["interior_mic_names"] == ["centre", "mid-radius"]
    assert min(rep["attenuation_interior_db"]) >= 25.0
    assert rep["xruns"] == 0 and rep["nan_trips"] == 0 and rep["tripped"] is None
    assert rep["trip_count"] == 0 and rep["outcome"] == "converged"
    assert rep["samples_over_full_scale"] == 0
    assert rep["tone"]["mean_attenuation_mics_db"] >= 40.0      # the 300 Hz lock-in
    assert rep["groups"][0] == [list(range(1, 17)), list(range(1, 17))]
    # the unpaced loopback card has no real-time guarantee: a single callback can be
    # preempted on a loaded machine, so the bound is on the median and p99 (the JACK
    # tests and tools/jack_48k.py are where the tail is measured against a deadline)
    for k in ("median", "p99"):
        assert 0 < rep["callback_ms"][k] < rep["block_period_ms"]
    assert 0 < rep["callback_ms"]["median"] <= rep["callback_ms"]["max"]
    cpu = rep["callback_ms"]["cpu"]         # the audio thread's CPU time in the callback
    assert 0 < cpu["median"] <= rep["callback_ms"]["median"] and cpu["max"] > 0
    # the host's stolen share over the run, which the wall times hold and the CPU times do not
    assert rep["host_steal_share"] is None or 0.0 <= rep["host_steal_share"] < 1.0
    w = np.load(tmp_path / "r.weights.npz")["weights"]
    assert w.shape == (30, 1, 10) and np.abs(w).max() > 0
    out = capsys.readouterr().out
    assert out.count("adapt") >= 15 and "t=  20.0 s" in out


def test_broadband_and_dirichlet_dip():
    rep = run_control(load_config(CONFIGS / "loopback-broadband.yaml"),
                      out=lambda s: None).report
    s = rep["spectrum"]
    f = np.asarray(s["frequency_hz"])
    a = np.asarray(s["attenuation_mics_db"])
    band = (f >= 100) & (f <= 500)
    assert a[band].mean() >= 15.0
    centre = np.asarray(s["attenuation_interior_db"])[0]
    near = (f > 0.9 * F0) & (f < 1.1 * F0)
    dip = centre[near].min()
    assert dip < 0.0                        # the interior gets louder at the eigenfrequency
    assert dip < centre[band].mean() - 20.0
    assert abs(f[near][np.argmin(centre[near])] - F0) < 0.06 * F0


def test_reference_read_back_from_its_input_channel():
    # the command looped back electrically to input 1, latency and all
    cfg = _cfg(signal={"kind": "tone", "frequency_hz": 300, "level": 0.5,
                       "reference": "input"})
    rep = run_control(cfg, out=lambda s: None).report
    assert rep["mean_attenuation_mics_db"] >= 30.0
    assert min(rep["attenuation_interior_db"]) >= 25.0


def test_model_mismatch_still_controls():
    # the plant at 350 m/s, the model at 340 m/s (a temperature change)
    cfg = _cfg(loopback={"latency_blocks": 1, "converter_delay": 16, "snr_db": 40,
                         "plant_speed_of_sound": 350.0})
    rep = run_control(cfg, duration=10, out=lambda s: None).report
    assert rep["mean_attenuation_mics_db"] > 20.0


def test_paths_file_mismatch_is_one_line(tmp_path, capsys):
    p = tmp_path / "paths.npz"
    save_paths(p, np.zeros((30, 30, 200)), fs=4096.0, block=32, meta={})
    assert main(["control", "--paths", str(p), "--duration", "5"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert err.startswith("PathModelError: ") and "fs 4096 Hz, the config 2048 Hz" in err
    save_paths(p, np.zeros((30, 30, 100)), fs=2048.0, block=32, meta={})
    assert main(["control", "--paths", str(p), "--duration", "5"]) == 1
    assert "100 taps, control.path_taps 200" in capsys.readouterr().err


def test_divergence_trips_fades_out_and_keeps_the_report(tmp_path):
    cfg = _cfg(control={"duration_s": 20.0},
               loopback={"faults": {"events": [{"kind": "step_spike", "at_s": 5.0,
                                                "factor": 100}]}})
    report = tmp_path / "r.json"
    with pytest.raises(SafetyTrip, match="tripped: stopped after .*error power far above "
                                         "control off"):
        run_control(cfg, report=report, out=lambda s: None)
    rep = json.loads(report.read_text())
    assert rep["outcome"] == "tripped" and rep["tripped"].startswith("stopped after")
    assert rep["duration_s"] < 20.0 and rep["mean_attenuation_mics_db"] <= 0.0


def test_bad_duration(capsys):
    assert main(["control", "--duration", "1"]) == 1
    assert "--duration: 1 s leaves no time to adapt" in capsys.readouterr().err


def test_rolling_window_keeps_the_last_samples_in_order():
    """The measuring windows are rings: after any pushes, the last N samples, oldest first."""
    from bpc_rt.modes.control_run import _Window

    rng = np.random.default_rng(1)
    for size in (1, 7, 16):
        for _ in range(100):
            w = _Window(np.zeros((2, size)), rolling=True)
            ref = np.zeros((2, 0))
            for _ in range(int(rng.integers(1, 12))):
                blk = rng.standard_normal((2, int(rng.integers(0, 2 * size + 3))))
                w.push(blk)
                ref = np.concatenate((ref, blk), axis=1)[:, -size:]
                assert np.array_equal(w.get(), ref)
                assert w.filled == ref.shape[1]

