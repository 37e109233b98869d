"""`bpc-rt control` for real through sounddevice, PortAudio and a JACK server.

jackd's dummy driver gives a real 34-in / 31-out audio device with no sound
card; bpc-rt jack-plant plays the simulated plant of the same config
between the controller's PortAudio ports. Both get a server name of their
own, so the test never meets a user's server.
"""

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIGS

PLANT = [sys.executable, "-m", "bpc_rt", "jack-plant"]   # the plant as a JACK client
from bpc_rt.audio.jack_plant import stats_from_log  # noqa: E402

pytestmark = pytest.mark.realtime   # streams against the wall clock


def test_control_on_jack_dummy_server(tmp_path):
    if shutil.which("jackd") is None:
        pytest.fail("jackd is missing: install jackd2 (tools/install-system-deps.sh)")
    from bpc_rt.audio.jackd import JackServer, unique_server_name

    cfg = CONFIGS / "jack-loopback.yaml"
    ready = tmp_path / "plant.ready"
    report = tmp_path / "report.json"
    paths = tmp_path / "paths.npz"
    with JackServer(unique_server_name("bpcc"), fs=2048, period=32, n_capture=34,
                    n_playback=31) as srv:
        plant_log = open(tmp_path / "plant.log", "w")
        plant = subprocess.Popen([*PLANT, "--server", srv.name,
                                  "--config", str(cfg), "--ready-file", str(ready)],
                                 env=srv.env(), stdout=plant_log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 30
            while not ready.exists():
                assert plant.poll() is None, Path(tmp_path / "plant.log").read_text()
                assert time.monotonic() < deadline, "the plant was not ready in 30 s"
                time.sleep(0.05)
            # identify through the real stream first (the JACK loop's own latency
            # goes into the paths), then control with what it identified
            ident = subprocess.run([sys.executable, "-m", "bpc_rt", "identify", "--config",
                                    str(cfg), "--out", str(paths), "--report",
                                    str(tmp_path / "identify.json"), "--strict"],
                                   env=srv.env(), capture_output=True, text=True, timeout=180)
            run = None
            if ident.returncode == 0:
                run = subprocess.run([sys.executable, "-m", "bpc_rt", "control", "--config",
                                      str(cfg), "--paths", str(paths), "--duration", "20",
                                      "--report", str(report)],
                                     env=srv.env(), capture_output=True, text=True,
                                     timeout=120)
        finally:
            plant.terminate()
            plant.wait(10)
            plant_log.close()
            jack_log = srv.log_tail(40)
    plant_tail = (tmp_path / "plant.log").read_text()[-2000:]
    assert ident.returncode == 0, ident.stderr[-3000:] + ident.stdout
    idr = json.loads((tmp_path / "identify.json").read_text())
    assert idr["backend"]["backend"] == "device" and idr["findings"] == []
    # the loop through PortAudio and JACK is 64 samples, plus 16 of converter
    # delay and the flight time: the main peaks sit at 80 + 2..5 samples
    delay = idr["quality"]["delay"]
    assert 80 <= min(map(min, delay)) and max(map(max, delay)) <= 90
    assert run.returncode == 0, run.stderr + run.stdout
    rep = json.loads(report.read_text())
    assert rep["backend"]["backend"] == "device"
    assert "JACK" in rep["backend"]["host_api"]
    assert rep["duration_s"] == pytest.approx(20.0, abs=0.05)
    # the callback gives every xrun it is told of a cause (whole blocks, always timed)
    assert sum(rep["xrun_causes"].values()) == rep["xruns"]
    assert [x["cause"] for x in rep["xrun_log"]].count("work") == rep["xrun_causes"]["work"]
    assert rep["recorder_lost_blocks"] == 0
    # The controller's own share, whatever the host does: its thread's CPU time (which
    # leaves out what the hypervisor stole) and its wall time in the bulk of the blocks.
    period, cb = rep["block_period_ms"], rep["callback_ms"]
    steal = rep["host_steal_share"]
    why = (f"host stole {steal}", cb, rep["xrun_causes"], rep["first_xrun"], jack_log,
           plant_tail)
    assert cb["cpu"]["p99"] < 0.25 * period, why
    assert cb["median"] < 0.25 * period, why
    # The tails, on the controller's own account: no xrun caused by its work (judged on
    # its thread's CPU time, see Engine.xrun_log) and the CPU time's p99.9 under a quarter
    # of the period. The wall-time tails and the xruns' count are the host's (a virtual
    # machine's stolen time, a late wake-up), not the controller's: not asserted.
    assert rep["xrun_causes"]["work"] == 0, why
    assert cb["cpu"]["p999"] < 0.25 * period, why
    # The attenuation. The plant is a Python JACK client too, and one period it misses
    # (descheduled) puts a block of uncancelled field into the mics: with 37-38 dB as a
    # rule, that block alone weighs more than the rest of the report's measure_s window
    # (4 s here). Measured: the plant stopped (SIGSTOP) for 40 ms in the window gave
    # 19.9 dB over it and 13.7 dB for that second, with 2 xruns on the controller's
    # side and 3 on the plant's, while the seconds before read 37.3-37.7 dB (one CI run
    # failed at 19.7 dB so, 2026-12-20). The level the controller holds is the median
    # second of the last eight; the window's mean must pass too when neither side of
    # the loop lost a period in the run.
    seconds = [float(a) for a in re.findall(r"adapt\s+mics\s+(-?[\d.]+) dB", run.stdout)]
    assert len(seconds) >= 16, run.stdout
    stats = stats_from_log(plant_tail)
    assert stats is not None, plant_tail
    plant_xruns = stats["xruns_since_wired"]
    held = float(np.median(seconds[-8:]))
    why = why + (f"plant xruns in the run {plant_xruns}", seconds[-8:], rep["xrun_log"][:10],
                 rep["attenuation_mics_db"])
    assert held >= 20.0, why
    if rep["xruns"] == 0 and plant_xruns == 0:
        assert rep["mean_attenuation_mics_db"] >= 20.0, why


def test_xruns_the_server_reports_are_counted(tmp_path):
    """The plant client stopped (SIGSTOP) for 50 ms while identification streams: JACK
    logs the plant's missed cycles and tells every client, and bpc-rt's report counts
    each (PortAudio flags the next callback). jackd also logs xruns of the PortAudio
    client at the stream's stop, when no callback runs to be told: those are in its log
    and not in the report (README, "Run it on JACK")."""
    import signal

    import yaml

    from bpc_rt.audio.jackd import JackServer, unique_server_name
    if shutil.which("jackd") is None:
        pytest.fail("jackd is missing: install jackd2 (tools/install-system-deps.sh)")
    d = yaml.safe_load((CONFIGS / "jack-loopback.yaml").read_text())
    d["identify"] = {"duration_s": 3, "repetitions": 2, "silence_s": 1,
                     "out": str(tmp_path / "p.npz")}
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    ready, rep = tmp_path / "ready", tmp_path / "r.json"
    with JackServer(unique_server_name("bpcx"), fs=2048, period=32, n_capture=34,
                    n_playback=31) as srv:
        log = Path(srv._log.name)
        plant = subprocess.Popen([*PLANT, "--server", srv.name, "--config",
                                  str(cfg), "--ready-file", str(ready)], env=srv.env(),
                                 stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        ident = None
        try:
            deadline = time.monotonic() + 30
            while not ready.exists():
                assert plant.poll() is None and time.monotonic() < deadline
                time.sleep(0.05)
            ident = subprocess.Popen([sys.executable, "-m", "bpc_rt", "identify", "--config",
                                      str(cfg), "--report", str(rep)], env=srv.env(),
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True)
            for line in ident.stdout:          # well inside the stream
                if re.search(r"measuring: +[3-6]\d%", line):
                    break
            before = log.read_text(errors="replace").count("was not finished")
            plant.send_signal(signal.SIGSTOP)
            time.sleep(0.05)
            plant.send_signal(signal.SIGCONT)
            time.sleep(0.5)
            around = log.read_text(errors="replace").count("was not finished") - before
            out = ident.communicate(timeout=120)[0]
        finally:
            # the plant leaves the server cleanly (SIGTERM): with the plant killed outright,
            # each run left jackd's semaphores in /dev/shm, and after eight runs no JACK
            # server would start on this machine ("Too many servers already active")
            plant.terminate()
            try:
                plant.wait(10)
            except subprocess.TimeoutExpired:
                plant.kill()
                plant.wait()
            if ident is not None and ident.poll() is None:
                ident.kill()
                ident.wait()
    assert ident.returncode == 0, out[-2000:]
    xruns = json.loads(rep.read_text())["xruns"]
    assert around >= 1, log.read_text()[-2000:]
    assert xruns >= around, (xruns, around, log.read_text()[-2000:])


def test_multirate_on_jack_at_the_cards_rate(tmp_path):
    """A 44.1 kHz JACK card, the controller at 2100 Hz (R = 21, which JACK's period of
    256 frames is no multiple of): identify through the chain, then control."""
    import yaml

    from bpc_rt.audio.jackd import JackServer, unique_server_name
    d = yaml.safe_load((CONFIGS / "jack-loopback.yaml").read_text())
    d["fs"] = 2100
    d["geometry"].update({"n_mics": 8, "mic_layout": "fibonacci", "sphere_radius": 0.2,
                          "source_radius": 0.4, "groups": None, "interior_mics": []})
    d["audio"].update({"fs": 44100, "block": 256, "channels_in": 9, "channels_out": 9,
                       "inputs": {"reference": 1, "error_mics": "2-9"},
                       "outputs": {"sources": "1-8", "primary": 9}})
    d["acoustics"].update({"ir_taps": 128, "ir_fft_size": 4096})
    d["control"].update({"path_taps": 96, "off_s": 1.0, "measure_s": 3.0})
    d["identify"] = {"duration_s": 3.0, "repetitions": 2, "silence_s": 0.5}
    cfg = tmp_path / "mr.yaml"
    cfg.write_text(yaml.safe_dump(d))
    ready, paths, report = tmp_path / "ready", tmp_path / "p.npz", tmp_path / "r.json"
    with JackServer(unique_server_name("bpcm"), fs=44100, period=256, n_capture=9,
                    n_playback=9) as srv:
        plant_log = open(tmp_path / "plant.log", "w")
        plant = subprocess.Popen([*PLANT, "--server", srv.name, "--config", str(cfg),
                                  "--ready-file", str(ready)], env=srv.env(),
                                 stdout=plant_log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 60
            while not ready.exists():
                assert plant.poll() is None, (tmp_path / "plant.log").read_text()
                assert time.monotonic() < deadline, "the plant was not ready in 60 s"
                time.sleep(0.05)
            ident = subprocess.run([sys.executable, "-m", "bpc_rt", "identify", "--config",
                                    str(cfg), "--out", str(paths), "--report",
                                    str(tmp_path / "id.json")],
                                   env=srv.env(), capture_output=True, text=True, timeout=180)
            assert ident.returncode == 0, ident.stderr[-3000:] + ident.stdout
            run = subprocess.run([sys.executable, "-m", "bpc_rt", "control", "--config",
                                  str(cfg), "--paths", str(paths), "--duration", "8",
                                  "--report", str(report), "--accept-weak-paths"],
                                 env=srv.env(), capture_output=True, text=True, timeout=180)
        finally:
            plant.terminate()
            plant.wait(10)
            plant_log.close()
    assert "multirate: card 44100 Hz, control 2100 Hz (R = 21)" in ident.stdout
    assert run.returncode == 0, run.stderr[-3000:] + run.stdout
    rep = json.loads(report.read_text())
    mr = rep["backend"]["multirate"]
    assert rep["rates"] == {"fs": 2100.0, "card_fs": 44100.0, "ratio": 21,
                            "chain": rep["rates"]["chain"]}
    assert mr["hold_samples"] == 4 and mr["underruns"] == 0
    # the whole card callback's thread CPU time, every callback: p99 within a quarter
    cpu = mr["callback_cpu"]
    assert cpu["callbacks"] > 1000 and cpu["p99_ms"] <= 0.25 * cpu["period_ms"], cpu
    # the xruns told to the callback are the host's (late wakes), never its work
    assert rep["xrun_causes"]["work"] == 0, rep["xrun_causes"]
    assert rep["tone"]["mean_attenuation_mics_db"] >= 20.0, rep["tone"]


def test_a_card_rate_the_server_does_not_run_is_refused_in_one_line(tmp_path):
    import yaml

    from bpc_rt.audio.jackd import JackServer, unique_server_name
    d = yaml.safe_load((CONFIGS / "jack-loopback.yaml").read_text())
    d["fs"] = 3000
    d["audio"].update({"fs": 48000, "block": 256})
    d["control"]["paths"] = "from-plant"
    cfg = tmp_path / "mr.yaml"
    cfg.write_text(yaml.safe_dump(d))
    with JackServer(unique_server_name("bpcw"), fs=44100, period=256, n_capture=34,
                    n_playback=31) as srv:
        run = subprocess.run([sys.executable, "-m", "bpc_rt", "identify", "--config", str(cfg),
                              "--out", str(tmp_path / "p.npz")], env=srv.env(),
                             capture_output=True, text=True, timeout=120)
    assert run.returncode != 0
    line = [ln for ln in run.stderr.splitlines() if "does not offer" in ln]
    assert line and "48000 Hz (it runs at 44100 Hz)" in line[0], run.stderr[-2000:]
