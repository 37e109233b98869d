"""Safety that cannot be fooled or switched off: every trip injected and checked, on the
loopback card (a real backend) with the defaults, and a healthy run that does not trip."""

import json

import pytest
import yaml
from conftest import CONFIGS

from bpc_rt.audio.plant import model_paths
from bpc_rt.cli import main
from bpc_rt.config import load_config, validate_data
from bpc_rt.errors import ConfigError, SafetyTrip
from bpc_rt.geometry import build_geometry
from bpc_rt.kernels.engine_io import TRIP_BAD_INPUT, TRIP_OUT
from bpc_rt.modes.control import run_control
from bpc_rt.plan import make_plan
from bpc_rt.store import save_paths


def _data(name="loopback.yaml", **sections):
    data = yaml.safe_load((CONFIGS / name).read_text())
    for sec, upd in sections.items():
        data.setdefault(sec, {}).update(upd)
    return data


def _cfg(name="loopback.yaml", **sections):
    return validate_data(_data(name, **sections))


def _faults(*events, **more):
    return {"faults": {"events": list(events)}, **more}


def _lines_db(lines):
    """(t, mics dB) of the per-second lines."""
    out = []
    for s in lines:
        if s.startswith("t="):
            out.append((float(s[2:].split("s")[0]), float(s.split("mics")[1].split("dB")[0])))
    return out


def test_nan_burst_mutes_restores_and_recovers():
    cfg = _cfg(loopback=_faults({"kind": "nan_burst", "at_s": 8.0, "duration_s": 0.1,
                                 "channel": 3}))
    lines = []
    rep = run_control(cfg, duration=20, out=lines.append).report
    assert rep["outcome"] == "converged" and rep["trip_count"] == 1
    trip = rep["trips"][0]
    assert trip["code"] == TRIP_BAD_INPUT and trip["one_mic"] == 2     # mic 3, 0-based
    # muted within 2 blocks of the first bad sample: the trip is in the same block and
    # its fade is shorter than a block
    assert 0.0 <= trip["t_s"] - 8.0 <= 2 * 32 / 2048
    assert any(s.startswith("resumed at") for s in lines)
    assert rep["samples_over_full_scale"] == 0
    assert rep["tone"]["mean_attenuation_mics_db"] >= 30.0          # back after the fault
    assert rep["mean_attenuation_mics_db"] >= 30.0


def test_a_stall_goes_away_without_a_trip():
    cfg = _cfg(loopback=_faults({"kind": "stall", "at_s": 6.0, "duration_s": 0.5}))
    rep = run_control(cfg, duration=20, out=lambda s: None).report
    assert rep["trip_count"] == 0 and rep["outcome"] == "converged"
    assert rep["tone"]["mean_attenuation_mics_db"] >= 30.0


@pytest.mark.parametrize("case", ["spike", "unnormalised"])
def test_a_fast_divergence_is_stopped_within_100_ms(case, tmp_path):
    if case == "spike":
        cfg = _cfg(loopback=_faults({"kind": "step_spike", "at_s": 6.0, "factor": 100}))
    else:
        cfg = _cfg(control={"normalized": False, "step": 100.0})
    report = tmp_path / "r.json"
    with pytest.raises(SafetyTrip, match="tripped: stopped after 3 trips"):
        run_control(cfg, duration=20, report=report, out=lambda s: None)
    rep = json.loads(report.read_text())
    assert rep["outcome"] == "tripped" and rep["samples_over_full_scale"] == 0
    for trip in rep["trips"]:
        if trip["first_clip_t_s"] is not None:
            # muted (10 ms fade) within 100 ms of the first clipped block
            assert trip["t_s"] + 0.01 - trip["first_clip_t_s"] <= 0.1, trip
    # (the spike's first trip can come from the outputs' growth, before the error passes
    # control off: 90 ms after the spike, at -10 dB)
    assert rep["mean_attenuation_mics_db"] <= 0.0 < max(t["error_vs_off_db"]
                                                      for t in rep["trips"])
    if case == "spike":
        assert rep["trips"][0]["t_s"] - 6.0 <= 0.2
    # the steps of the recoveries: halved after each trip
    steps = [t["step"] for t in rep["trips"]]
    assert steps[1] == pytest.approx(steps[0] / 2) and steps[2] == pytest.approx(steps[0] / 4)


def test_a_flipped_source_in_the_paths_file_is_named_and_exits_3(tmp_path, capsys):
    cfg = load_config(CONFIGS / "loopback.yaml")
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    g = model_paths(cfg, geo, plan)
    g[:, 0] *= -1                                   # loudspeaker 1 wired backwards
    paths = tmp_path / "flipped.npz"
    save_paths(paths, g, fs=plan.fs, block=plan.block, meta={})
    report = tmp_path / "r.json"
    assert main(["control", "--paths", str(paths), "--trust-paths", "--duration", "150",
                 "--report", str(report)]) == 3
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert err.count("\n") == 0 and err.startswith("SafetyTrip: tripped: ")
    assert "source 1 alone" in err and "re-identify" in err
    assert "OUTCOME: tripped" in cap.out
    rep = json.loads(report.read_text())
    assert rep["outcome"] == "tripped" and rep["samples_over_full_scale"] == 0
    first = rep["trips"][0]
    assert first["code"] == TRIP_OUT and rep["trips"][-1]["one_source"] == 0
    # caught by the outputs' growth, before the error came back to control off, and
    # before the outputs grew 10 dB above their first second of control
    h = rep["history"]
    before = [o for t, o in zip(h["t_s"], h["output_ratio_db"], strict=True)
              if t <= first["t_s"]]
    assert max(before) - before[0] <= 10.0, before
    assert all(a > 0 for t, a in _lines_db(cap.out.splitlines()) if 5 < t <= first["t_s"])


def test_a_source_flipped_mid_run_is_named():
    data = _data(geometry={"n_mics": 8, "mic_layout": "fibonacci", "groups": None},
                 audio={"block": 32, "inputs": {"reference": 1, "error_mics": "2-9",
                                                "interior_mics": "10-11"},
                        "outputs": {"sources": "1-8", "primary": 9}},
                 loopback=_faults({"kind": "flip_source", "at_s": 8.0, "channel": 5}))
    lines = []
    with pytest.raises(SafetyTrip, match="source 5 alone"):
        run_control(validate_data(data), duration=200, out=lines.append)
    trips = [s for s in lines if s.startswith("TRIP")]
    assert len(trips) == 2 and "source 5's output dominates" in trips[0]


def test_a_healthy_broadband_run_does_not_trip():
    rep = run_control(_cfg("loopback-broadband.yaml"), duration=25, out=lambda s: None).report
    assert rep["trip_count"] == 0 and rep["outcome"] == "converged"
    assert rep["samples_over_full_scale"] == 0


@pytest.mark.parametrize("field, value, want", [
    ("output_limit", float("inf"), "control.output_limit: must be a finite number"),
    ("output_limit", 1e39, "control.output_limit: must be <= 1.0"),
    ("output_limit", 1.5, "control.output_limit: must be <= 1.0"),
    ("divergence_db", float("inf"), "control.divergence_db: must be a finite number"),
    ("divergence_db", float("nan"), "control.divergence_db: must be a finite number"),
    ("divergence_db", 400.0, "control.divergence_db: must be <= 40.0"),
])
def test_limits_cannot_be_switched_off(field, value, want):
    with pytest.raises(ConfigError, match=want):
        validate_data(_data(control={field: value}))


def test_safety_limits_are_bounded_and_finite():
    with pytest.raises(ConfigError) as e:
        validate_data(_data(control={"safety": {"slow_s": float("nan"), "clip_s": 5.0,
                                                "mic_db": float("inf")}}))
    msg = str(e.value)
    assert "control.safety.slow_s: must be a finite number" in msg
    assert "control.safety.clip_s: must be <= 0.5" in msg
    assert "control.safety.mic_db: must be a finite number" in msg


def test_a_dead_mic_is_named_not_believed():
    cfg = _cfg(loopback=_faults({"kind": "dead_mic", "at_s": 6.0, "channel": 3}))
    lines = []
    rep = run_control(cfg, duration=12, out=lines.append).report
    assert rep["suspect_mics"] == [3]
    assert any(s.startswith("WARNING") and "mic 3 reads almost nothing" in s for s in lines)


def test_a_clipping_mic_is_named():
    # mic 7's input saturates at +/-0.004 (the card's float32) from 6 s on
    cfg = _cfg()
    probe = run_control(cfg, duration=4, out=lambda s: None).report
    assert probe["clipping_mics"] == {}                 # a healthy run names none
    cfg = _cfg(loopback=_faults({"kind": "clip_mic", "at_s": 6.0, "channel": 7,
                                 "level": 0.004}))
    lines = []
    rep = run_control(cfg, duration=10, out=lines.append).report
    assert list(rep["clipping_mics"]) == ["7"]
    assert rep["clipping_mics"]["7"] == pytest.approx(0.004, rel=1e-6)
    warn = [s for s in lines if s.startswith("WARNING") and "mic 7 clips at" in s]
    assert len(warn) == 1 and 6.0 <= float(warn[0].split("t=")[1].split(" s")[0]) <= 8.0
