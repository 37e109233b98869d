"""bpc-rt identify on the loopback card: accuracy, gates, wiring faults, files."""

import json

import numpy as np
import pytest
import yaml
from conftest import CONFIGS

from bpc_rt.audio.loopback import LoopbackBackend
from bpc_rt.audio.plant import build_plant
from bpc_rt.cli import main
from bpc_rt.config import validate_data
from bpc_rt.errors import PathModelError
from bpc_rt.geometry import build_geometry
from bpc_rt.identification import misalignment_db
from bpc_rt.modes.control import run_control
from bpc_rt.modes.identify import run_identify
from bpc_rt.plan import make_plan


def _cfg(name="loopback.yaml", **sections):
    data = yaml.safe_load((CONFIGS / name).read_text())
    for sec, upd in sections.items():
        data.setdefault(sec, {}).update(upd)
    return validate_data(data)


def _true_paths(cfg):
    """Every path measured independently: an impulse on each source through the card."""
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    plant = build_plant(cfg, geo, plan)           # no primary: no sensor noise
    I, B = plan.path_taps, plan.block
    n_blocks = int(np.ceil(I / B)) + 1
    g = np.zeros((plan.n_mics, plan.n_sources, I))
    for j in range(plan.n_sources):
        card = LoopbackBackend(plant, fs=plan.fs, block=B,
                               latency_blocks=cfg.loopback.latency_blocks)
        rec = np.zeros((n_blocks * B, plan.n_in))
        k = [0]

        def cb(indata, outdata, frames, t, s, j=j, rec=rec, k=k):
            rec[k[0] * B:(k[0] + 1) * B] = indata
            outdata[:] = 0.0
            if k[0] == 0:
                outdata[0, plan.src_out[j]] = 1.0
            k[0] += 1

        card.start(cb)
        card.advance(n_blocks)
        g[:, j, :] = rec[:I, plan.mic_in].T
    return g


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    d = tmp_path_factory.mktemp("ident")
    cfg = _cfg()
    rep = run_identify(cfg, out=d / "paths.npz", report=d / "identify.json", sofa=True,
                       log=lambda s: None)
    return cfg, d, rep


def test_every_path_within_minus_30_db(identified):
    cfg, d, rep = identified
    assert cfg.identify.duration_s <= 60 and cfg.loopback.snr_db == 40
    g = np.load(d / "paths.npz")["g_hat"]
    assert g.shape == (30, 30, 200)
    mis = misalignment_db(g, _true_paths(cfg))
    assert mis.max() <= -30.0
    reported = np.asarray(rep["quality"]["misalignment_vs_plant_db"])
    assert reported.max() <= -30.0
    np.testing.assert_allclose(reported, mis, atol=0.5)
    assert rep["findings"] == [] and rep["gates"]["failures"] == []
    on_disk = json.loads((d / "identify.json").read_text())
    assert len(on_disk["quality"]["snr_db"]) == 30
    # the host's stolen share over the stream (Supervisor.run_loop), as control's report has
    assert on_disk["host_steal_share"] is None or 0.0 <= on_disk["host_steal_share"] < 1.0
    assert (d / "paths.png").stat().st_size > 10_000


def test_control_with_identified_paths_as_good_as_true(identified):
    cfg, d, _ = identified
    true = run_control(cfg, out=lambda s: None).report
    ident = run_control(cfg, paths=str(d / "paths.npz"), out=lambda s: None).report
    assert ident["paths"].startswith("identified")
    assert ident["mean_attenuation_mics_db"] >= true["mean_attenuation_mics_db"] - 3.0
    for a, b in zip(ident["attenuation_interior_db"], true["attenuation_interior_db"],
                    strict=True):
        assert a >= b - 3.0


def test_broadband_with_identified_paths(tmp_path):
    cfg = _cfg("loopback-broadband.yaml")
    run_identify(cfg, out=tmp_path / "p90.npz", log=lambda s: None)
    band = []
    for paths in (None, str(tmp_path / "p90.npz")):
        s = run_control(cfg, paths=paths, out=lambda s: None).report["spectrum"]
        f = np.asarray(s["frequency_hz"])
        band.append(np.asarray(s["attenuation_mics_db"])[(f >= 100) & (f <= 500)].mean())
    assert band[1] >= 15.0 and band[1] >= band[0] - 3.0


def test_wiring_faults_are_named(tmp_path, capsys):
    cfg = _cfg(loopback={"latency_blocks": 1, "converter_delay": 16, "snr_db": 40,
                         "faults": {"swap_mics": [3, 7], "dead_sources": [12],
                                    "flip_sources": [5]}},
               identify={"duration_s": 12, "repetitions": 1})
    rep = run_identify(cfg, out=tmp_path / "p.npz", log=print)
    kinds = {(f["kind"], tuple(f["channels"])) for f in rep["findings"]}
    assert ("swapped error mics", (3, 7)) in kinds
    assert ("dead source", (12,)) in kinds
    assert ("flipped source", (5,)) in kinds
    assert len(kinds) == 3
    out = capsys.readouterr().out
    assert "error mics 3 and 7 look swapped" in out and "Likely fix" in out
    assert "source 12 reaches no mic" in out and "source 5 has reversed polarity" in out


def test_flipped_and_dead_mic_and_swapped_sources(tmp_path):
    cfg = _cfg(loopback={"latency_blocks": 1, "snr_db": 40,
                         "faults": {"flip_mics": [9], "dead_mics": [20],
                                    "swap_sources": [2, 25]}},
               identify={"duration_s": 12, "repetitions": 1})
    rep = run_identify(cfg, out=tmp_path / "p.npz", log=lambda s: None)
    kinds = {(f["kind"], tuple(f["channels"])) for f in rep["findings"]}
    assert kinds == {("flipped mic", (9,)), ("dead mic", (20,)),
                     ("swapped sources", (2, 25))}


def test_strict_refuses_a_faulty_measurement(tmp_path, capsys, write_yaml):
    data = yaml.safe_load((CONFIGS / "loopback.yaml").read_text())
    data["loopback"]["faults"] = {"dead_sources": [12]}
    data["identify"] = {"duration_s": 8, "repetitions": 1}
    path = write_yaml(yaml.safe_dump(data))
    out = tmp_path / "p.npz"
    assert main(["identify", "--config", str(path), "--out", str(out), "--strict",
                 "--report", str(tmp_path / "r.json")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("PathModelError: identification failed its checks")
    assert not out.exists() and (tmp_path / "r.json").exists()


def test_low_snr_paths_fail_their_gate(tmp_path):
    cfg = _cfg(identify={"duration_s": 8, "repetitions": 2, "level": 0.0005,
                         "min_snr_db": 20})
    rep = run_identify(cfg, out=tmp_path / "p.npz", log=lambda s: None)
    fails = rep["gates"]["failures"]
    assert fails and all("SNR" in f["why"] for f in fails if f["source"])
    with pytest.raises(PathModelError, match="path gate"):
        run_identify(cfg, out=tmp_path / "q.npz", strict=True, log=lambda s: None)


@pytest.mark.parametrize("kind", ["sequential", "sweep"])
def test_one_source_at_a_time(tmp_path, kind):
    cfg = validate_data({
        "geometry": {"n_mics": 8, "mic_layout": "fibonacci"},
        "audio": {"block": 32}, "control": {"path_taps": 96},
        "identify": {"excitation": kind, "duration_s": 16, "repetitions": 2, "level": 0.3,
                     "sweep_band_hz": [5.0, 1020.0]}})
    rep = run_identify(cfg, out=tmp_path / "p.npz", log=lambda s: None)
    mis = np.asarray(rep["quality"]["misalignment_vs_plant_db"])
    assert mis.shape == (8, 8)
    assert mis.max() <= (-30.0 if kind == "sequential" else -20.0)


def test_paths_from_another_setup_refused(identified, tmp_path, capsys, write_yaml):
    _, d, _ = identified
    data = yaml.safe_load((CONFIGS / "loopback.yaml").read_text())
    data["geometry"]["sphere_radius"] = 0.29
    p = write_yaml(yaml.safe_dump(data))
    assert main(["control", "--config", str(p), "--paths", str(d / "paths.npz"),
                 "--duration", "5"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "another microphone geometry" in err
    data["geometry"]["sphere_radius"] = 0.30
    data["fs"] = 4096
    data["acoustics"]["ir_taps"] = 256
    p = write_yaml(yaml.safe_dump(data), "fs.yaml")
    assert main(["control", "--config", str(p), "--paths", str(d / "paths.npz"),
                 "--duration", "5"]) == 1
    assert "fs 2048 Hz, the config 4096 Hz" in capsys.readouterr().err


def test_sofa_file_opens_with_other_readers(identified):
    _, d, _ = identified
    sofa_path = d / "paths.sofa"
    import h5py
    with h5py.File(sofa_path, "r") as f:
        assert f.attrs["SOFAConventions"] in (b"GeneralFIR-E", "GeneralFIR-E")
        assert f["Data.IR"].shape == (1, 30, 200, 30)
        assert f["ReceiverPosition"].shape == (30, 3, 1)
        assert f["EmitterPosition"].shape == (30, 3, 1)
        assert float(f["Data.SamplingRate"][0]) == 2048.0
        g = np.load(d / "paths.npz")["g_hat"]
        np.testing.assert_allclose(f["Data.IR"][0, 4, :, 7], g[4, 7])
    import sofar
    s = sofar.read_sofa(str(sofa_path), verify=True)
    assert s.GLOBAL_SOFAConventions == "GeneralFIR-E"
    assert s.Data_IR.shape == (1, 30, 200, 30)
