"""bpc-rt as a service: notify protocol, signals, state directory, status, warm start.

Real processes, a real Unix datagram socket standing in for systemd's, the
paced loopback card (its own audio thread, in real time).
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIGS

from bpc_rt.cli import main
from bpc_rt.service.state import StateDir, load_checkpoint

PY = sys.executable


def _write_cfg(tmp_path, extra: str, name="svc.yaml") -> Path:
    base = (CONFIGS / "loopback.yaml").read_text()
    p = tmp_path / name
    p.write_text(base + "\n" + extra)
    return p


def _merge_yaml(tmp_path, name="svc.yaml", **sections):
    import yaml
    data = yaml.safe_load((CONFIGS / "loopback.yaml").read_text())
    for sec, upd in sections.items():
        if isinstance(upd, dict):
            data.setdefault(sec, {}).update(upd)
        else:
            data[sec] = upd
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


class FakeSystemd:
    """A bound datagram socket: what systemd listens on for sd_notify."""

    def __init__(self, path: Path):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.05)
        self.msgs = []     # (monotonic time, message)

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.msgs.append((time.monotonic(), data.decode()))

    def times(self, key: str):
        return [t for t, m in self.msgs if key in m.split("\n")]

    def close(self):
        self.sock.close()


def _start(args, env_extra=None, log=None):
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.Popen([PY, "-m", "bpc_rt", *args], env=env, stdout=log,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def _status(sd):
    r = subprocess.run([PY, "-m", "bpc_rt", "status", "--state-dir", str(sd), "--json"],
                       capture_output=True, text=True, timeout=60)
    return r.returncode, (json.loads(r.stdout) if r.stdout.strip() else None), r.stderr


@pytest.mark.realtime
def test_notify_watchdog_sigterm_checkpoint_and_status(tmp_path):
    cfg = _merge_yaml(tmp_path, loopback={"paced": True},
                      control={"duration_s": 0, "off_s": 1.0})
    sd = tmp_path / "state"
    fake = FakeSystemd(tmp_path / "notify.sock")
    log = open(tmp_path / "log", "w")
    p = _start(["control", "--config", str(cfg), "--state-dir", str(sd),
                "--report", str(tmp_path / "r.json")],
               {"NOTIFY_SOCKET": str(fake.path), "WATCHDOG_USEC": "400000"}, log)
    try:
        deadline = time.monotonic() + 60
        while not fake.times("READY=1"):
            assert p.poll() is None, (tmp_path / "log").read_text()
            assert time.monotonic() < deadline, "no READY=1 within 60 s"
            fake.pump(0.2)
        fake.pump(4.0)                      # 1 s off, then adapting
        rc, st, err = _status(sd)
        assert rc == 0, err
        assert st["mode"] == "adapting" and st["running"] is True
        assert st["age_s"] < 3.0
        assert len(st["attenuation_mics_db"]) == 30
        assert st["mean_attenuation_mics_db"] > 10.0
        t_term = time.monotonic()
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=10)
        t_exit = time.monotonic()
        fake.pump(0.3)
    finally:
        if p.poll() is None:
            p.kill()
        log.close()
        fake.close()
    text = (tmp_path / "log").read_text()
    assert rc == 0, text
    assert t_exit - t_term < 1.0, f"stop took {t_exit - t_term:.2f} s"
    ready, dogs, stop = fake.times("READY=1"), fake.times("WATCHDOG=1"), fake.times("STOPPING=1")
    assert len(ready) == 1 and len(stop) == 1
    assert ready[0] < dogs[0] and dogs[-1] < stop[0] and stop[0] >= t_term
    gaps = np.diff(dogs)
    assert len(dogs) >= 15
    assert 0.12 < np.median(gaps) < 0.3, gaps         # WatchdogSec/2 = 0.2 s
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["stopped_by"] == "SIGTERM" and rep["tripped"] is None
    ckpts = StateDir(sd).checkpoints()
    assert ckpts
    ck = load_checkpoint(ckpts[-1])
    assert ck["weights"].shape == (30, 1, 10) and np.abs(ck["weights"]).max() > 0
    assert ck["step"] == pytest.approx(0.03)
    rc, st, err = _status(sd)
    assert rc == 1 and "not running" in err and st["mode"] == "stopped"


@pytest.mark.realtime
def test_stalled_callback_stops_the_watchdog(tmp_path):
    cfg = _merge_yaml(tmp_path, loopback={"paced": True, "faults": {
        "events": [{"kind": "stall", "at_s": 2.0, "duration_s": 2.0}]}},
        control={"duration_s": 6.0, "off_s": 1.0, "measure_s": 1.0})
    fake = FakeSystemd(tmp_path / "notify.sock")
    p = _start(["control", "--config", str(cfg)],
               {"NOTIFY_SOCKET": str(fake.path), "WATCHDOG_USEC": "300000"},
               subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90
        while p.poll() is None and time.monotonic() < deadline:
            fake.pump(0.2)
        fake.pump(0.2)
    finally:
        if p.poll() is None:
            p.kill()
        fake.close()
    assert p.returncode == 0
    ready = fake.times("READY=1")[0]
    dogs = np.array(fake.times("WATCHDOG=1"))
    gaps = np.diff(dogs)
    # pings every 0.15 s while the callback runs; none while it is stalled
    assert gaps.max() > 1.7, gaps
    i = int(np.argmax(gaps))
    assert 1.5 < dogs[i] - ready < 3.0                 # the stall began 2 s into the stream
    assert (gaps[np.arange(len(gaps)) != i] < 0.5).all()
    assert len(dogs) - i - 1 >= 5                      # and they came back


def test_warm_start_resumes_converged(tmp_path):
    sd = tmp_path / "state"
    report = tmp_path / "first.json"
    assert main(["control", "--duration", "20", "--state-dir", str(sd),
                 "--report", str(report)]) == 0
    first = json.loads(report.read_text())
    assert first["mean_attenuation_mics_db"] > 30.0
    from bpc_rt.config import load_config
    from bpc_rt.modes.control import run_control
    cfg = load_config(CONFIGS / "loopback.yaml")
    lines = []
    res = run_control(cfg, duration=5.0, state_dir=sd, warm_start=True, out=lines.append)
    assert any(s.startswith("warm start from ") for s in lines)
    # a run with only a state directory (the service) still leaves its picture there
    assert (sd / "report.json").is_file() and (sd / "report.png").stat().st_size > 10_000
    assert res.report["warm_start"].endswith(".npz")
    # control starts at off_s = 2 s; within 2 s of it the mics are at >= 30 dB
    at4 = [s for s in lines if s.startswith("t=   4.0 s")]
    assert at4, lines
    assert float(at4[0].split("mics")[1].split("dB")[0]) >= 30.0, at4[0]


def test_warm_start_refuses_a_checkpoint_of_another_setup(tmp_path, capsys):
    sd = tmp_path / "state"
    assert main(["control", "--duration", "4", "--state-dir", str(sd)]) == 0
    other = _merge_yaml(tmp_path, control={"filter_taps": 12})
    assert main(["control", "--config", str(other), "--duration", "4", "--state-dir", str(sd),
                 "--warm-start"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert err.startswith("CheckpointMismatch: --warm-start: no checkpoint") \
        and "another configuration" in err and "nothing started" in err


def test_memory_stays_flat_when_run_until_stopped(tmp_path):
    """The service's resident memory grows by less than 10 MB over 40 s of stream played
    after its first 5 (counted in stream seconds from its status, not in wall time)."""
    def rss_kb(pid):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    status = tmp_path / "s" / "status.json"

    def stream_s():
        try:
            return json.loads(status.read_text()).get("stream_s") or 0.0
        except (OSError, ValueError):
            return 0.0

    def wait_stream(s, p, deadline):
        while stream_s() < s:
            assert p.poll() is None and time.monotonic() < deadline, stream_s()
            time.sleep(0.1)

    p = _start(["control", "--duration", "0", "--state-dir", str(tmp_path / "s")],
               log=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        wait_stream(5.0, p, deadline)
        early = rss_kb(p.pid)
        wait_stream(45.0, p, deadline)
        late = rss_kb(p.pid)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0
    finally:
        if p.poll() is None:
            p.kill()
    assert late - early < 10 * 1024, (early, late)


@pytest.mark.realtime
def test_sighup_applies_live_tunables_and_names_the_rest(tmp_path):
    cfg = _merge_yaml(tmp_path, loopback={"paced": True},
                      control={"duration_s": 0, "off_s": 1.0})
    log_path = tmp_path / "log"
    with open(log_path, "w") as log:
        p = _start(["control", "--config", str(cfg)], log=log)
        try:
            deadline = time.monotonic() + 60
            while "t=   2.0 s" not in log_path.read_text():
                assert p.poll() is None and time.monotonic() < deadline, log_path.read_text()
                time.sleep(0.1)
            _merge_yaml(tmp_path, loopback={"paced": True},
                        control={"duration_s": 0, "off_s": 1.0, "step": 0.01,
                                 "filter_taps": 12})
            p.send_signal(signal.SIGHUP)
            deadline = time.monotonic() + 30      # the reload is logged when applied
            while "changed but not applied" not in log_path.read_text():
                assert p.poll() is None and time.monotonic() < deadline, log_path.read_text()
                time.sleep(0.1)
            p.send_signal(signal.SIGINT)
            assert p.wait(timeout=10) == 0
        finally:
            if p.poll() is None:
                p.kill()
    text = log_path.read_text()
    assert "SIGHUP: control.step: 0.03 -> 0.01" in text
    assert "SIGHUP: changed but not applied until a restart: control.filter_taps" in text
    assert "stopped by SIGINT" in text


def test_second_signal_mutes_and_exits_at_once(tmp_path):
    code = """
import os, signal, sys, time
from bpc_rt.service.lifecycle import Signals
muted = []
with Signals(emergency=lambda: muted.append(1), mute_wait_s=0.0) as s:
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(0.05)
    assert s.stop == "SIGTERM"
    sys.stdout.write("first\\n"); sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(1)
    print("not reached")
"""
    r = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=30)
    assert r.returncode == 128 + signal.SIGTERM
    assert r.stdout == "first\n"
    assert "SIGTERM again while stopping (SIGTERM): outputs muted" in r.stderr


def test_checkpoints_survive_sigkill_at_random_moments(tmp_path):
    """A short version of tools/checkpoint_kill.py (which runs hundreds)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from checkpoint_kill import kill_and_check
    rng = np.random.default_rng(3)
    for i in range(6):
        ok, why = kill_and_check(tmp_path / f"sd{i % 3}", delay_s=float(rng.uniform(0.5, 1.5)))
        assert ok, why


def test_run_mode_identify_then_control(tmp_path, capsys):
    paths = tmp_path / "paths.npz"
    common = {"geometry": {"n_mics": 8, "mic_layout": "fibonacci", "groups": None},
              "audio": {"block": 32, "inputs": {"reference": 1, "error_mics": "2-9",
                                                "interior_mics": "10-11"},
                        "outputs": {"sources": "1-8", "primary": 9}},
              "identify": {"duration_s": 6, "repetitions": 2, "out": str(paths)}}
    cfg = _merge_yaml(tmp_path, mode="control", control={"paths": str(paths),
                                                         "duration_s": 8}, **common)
    assert main(["run", "--config", str(cfg)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "run identification first (mode: identify" in err
    _merge_yaml(tmp_path, mode="identify", control={"paths": str(paths), "duration_s": 8},
                **common)
    assert main(["run", "--config", str(cfg)]) == 0
    assert paths.is_file()
    _merge_yaml(tmp_path, mode="control", control={"paths": str(paths), "duration_s": 8},
                **common)
    rep = tmp_path / "r.json"
    assert main(["run", "--config", str(cfg), "--report", str(rep)]) == 0
    r = json.loads(rep.read_text())
    assert r["paths"].startswith("identified") and r["mean_attenuation_mics_db"] > 20.0


def test_systemd_unit_and_lab_template(tmp_path):
    import configparser
    import shutil
    unit = Path(__file__).resolve().parents[1] / "configs" / "systemd" / "bpc-rt.service"
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read(unit)
    sv = cp["Service"]
    assert sv["Type"] == "notify" and sv["Restart"] == "on-failure"
    assert float(sv["WatchdogSec"]) > 0 and sv["User"] == "bpc-rt"
    assert sv["StateDirectory"] == "bpc-rt" and "LimitRTPRIO" in sv and "LimitMEMLOCK" in sv
    assert "RestrictRealtime" not in sv and "sound.target" in cp["Unit"]["After"]
    assert sv["ExecStart"].split()[1:3] == ["run", "--config"]
    assert sv["ExecStopPost"].split()[1:] == ["plot", "--if-stale"]
    assert "MPLCONFIGDIR=" in unit.read_text() and "jackd.service" in cp["Unit"]["After"]
    if shutil.which("systemd-analyze"):
        # the unit as systemd reads it, with ExecStart pointing at this bpc-rt
        exe = Path(sys.executable).with_name("bpc-rt")
        text = unit.read_text().replace("/opt/bpc-rt/.venv/bin/bpc-rt", str(exe))
        (tmp_path / "bpc-rt.service").write_text(text)
        r = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "bpc-rt.service")],
                           capture_output=True, text=True, timeout=60)
        bad = [ln for ln in (r.stdout + r.stderr).splitlines()
               if "bpc-rt.service:" in ln and ("Unknown" in ln or "Failed to parse" in ln
                                                 or "Invalid" in ln)]
        assert not bad, r.stderr
    text = (CONFIGS / "lab-30x30.yaml").read_text().replace('"FILL IN"', '"MADI"')
    (tmp_path / "lab.yaml").write_text(text)
    assert main(["config", "validate", str(tmp_path / "lab.yaml")]) == 0


def test_from_plant_is_refused_on_a_device(tmp_path, capsys):
    cfg = _merge_yaml(tmp_path, mode="control", audio={"backend": "device", "device": "x"})
    assert main(["run", "--config", str(cfg)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "from-plant exists only on the loopback card" in err
