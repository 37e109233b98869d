"""Faults a lab will meet (issue 29): outcomes that tell the truth, nothing lost when the
disk fills, safety a reload cannot undo, checkpoints and a lock that hold, a status page
that cannot be starved. The short versions of tools/fault_matrix.py's rows."""

import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
import yaml
from conftest import CONFIGS, ROOT

from bpc_rt.cli import main
from bpc_rt.config import validate_data
from bpc_rt.errors import BpcError, ConfigError
from bpc_rt.live import MAX_HEAD_BYTES, StatusServer
from bpc_rt.service.state import StateDir
from bpc_rt.service.status import status_rows

PY = sys.executable
SMALL_OFF_S = 2.0            # control.off_s of the embedded config


def _data(name="loopback.yaml", **sections):
    data = yaml.safe_load((CONFIGS / name).read_text())
    for sec, upd in sections.items():
        data.setdefault(sec, {}).update(upd)
    return data


def _write(tmp_path, data, name="c.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


# an unseen set-up: 12 mics in two groups, r = 0.25 m
SMALL = {"geometry": {"n_mics": 12, "mic_layout": "fibonacci", "sphere_radius": 0.25,
                      "source_radius": 0.5, "groups": [{"mics": "1-6", "sources": "1-6"},
                                                       {"mics": "7-12", "sources": "7-12"}]},
         "audio": {"block": 32, "inputs": {"reference": 1, "error_mics": "2-13",
                                           "interior_mics": "14-15"},
                   "outputs": {"sources": "1-12", "primary": 13}}}


# -- the outcome -------------------------------------------------------------------------

def test_a_loudspeaker_flipped_from_the_start_never_ends_converged(tmp_path, capsys):
    """The issue's case: source 6 wired backwards on the embedded set-up; 30 s, a fixed run.
    Caught by the outputs' growth before they reach 10 dB above their first second; the
    run ends tripped or degrading, exits 3 or 6, and leaves no warm-start candidate."""
    sd = tmp_path / "s"
    cfg = _write(tmp_path, _data(loopback={"faults": {"flip_sources": [6]}}))
    code = main(["control", "--config", str(cfg), "--duration", "30", "--state-dir", str(sd)])
    out = capsys.readouterr().out
    rep = json.loads((sd / "report.json").read_text())
    assert (rep["outcome"], code) in (("tripped", 3), ("degrading", 6)), out[-2000:]
    assert f"OUTCOME: {rep['outcome']}" in out
    first = rep["trips"][0]
    assert first["one_source"] == 5 and "source 6" in first["reason"]
    h = rep["history"]
    before = [o for t, o in zip(h["t_s"], h["output_ratio_db"], strict=True)
              if t <= first["t_s"]]
    assert max(before) - before[0] <= 10.0, before
    assert not list((sd / "checkpoints").glob("ckpt-*.npz"))    # no warm start from it
    assert "no final checkpoint: the run ended" in out
    # a warm start then starts from zero weights rather than from those
    assert main(["control", "--duration", "4", "--state-dir", str(sd), "--warm-start"]) == 0


def test_two_loudspeakers_flipped_on_another_setup_trip_and_exit_3(tmp_path, capsys):
    data = _data(**SMALL, loopback={"faults": {"flip_sources": [3, 9]}})
    cfg = _write(tmp_path, data)
    code = main(["control", "--config", str(cfg), "--duration", "90",
                 "--report", str(tmp_path / "r.json")])
    rep = json.loads((tmp_path / "r.json").read_text())
    assert code == 3 and rep["outcome"] == "tripped", capsys.readouterr().out[-2000:]
    assert rep["samples_over_full_scale"] == 0
    # (here the loop diverges within a second: the callback's fast trips stop it)
    assert rep["trips"][0]["t_s"] - SMALL_OFF_S < 2.0


def test_a_healthy_run_on_another_setup_converges_without_a_trip(tmp_path):
    from bpc_rt.modes.control import run_control
    rep = run_control(validate_data(_data(**SMALL)), duration=25, out=lambda s: None).report
    assert rep["outcome"] == "converged" and rep["trip_count"] == 0
    tr = rep["trend"]
    assert tr["best_median_db"] - tr["last_median_db"] <= 1.0 and tr["slope_db_s"] > -0.1


def test_a_dead_mic_is_left_out_of_every_headline(tmp_path):
    from bpc_rt.modes.control import run_control
    cfg = validate_data(_data(loopback={"faults": {"events": [
        {"kind": "dead_mic", "at_s": 4.0, "channel": 5}]}}))
    lines = []
    rep = run_control(cfg, duration=14, out=lines.append).report
    assert list(rep["excluded_mics"]) == ["5"]
    assert rep["attenuation_mics_db"][4] > 100.0          # its own figure, not believed
    others = np.delete(np.asarray(rep["tone"]["attenuation_mics_db"]), 4)
    assert rep["tone"]["mean_attenuation_mics_db"] == pytest.approx(others.mean())
    assert any("left out: mic 5" in s for s in lines)


# -- the end of a run, the state directory --------------------------------------------------

def _tmpfs(path, size="64k"):
    path.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                   check=True)
    return path


def _fill(path):
    """Fill a file system to its last byte."""
    try:
        with open(path / "filler", "wb") as f:
            while True:
                f.write(b"\0" * 4096)
                f.flush()
    except OSError:
        pass


@pytest.mark.skipif(os.geteuid() != 0, reason="mounts a 64 kB tmpfs (root)")
@pytest.mark.parametrize("fault", ["full", "read-only"])
def test_a_disk_that_fails_mid_run_loses_nothing_that_could_be_saved(tmp_path, fault):
    mnt = _tmpfs(tmp_path / "mnt", "4m")            # room for a few checkpoints, at first
    try:
        sd = mnt / "state"
        data = _data(service={"checkpoint_s": 1.0}, loopback={"paced": True})
        cfg = _write(tmp_path, data)
        p = subprocess.Popen([PY, "-m", "bpc_rt", "control", "--config", str(cfg),
                              "--state-dir", str(sd), "--duration", "7"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=ROOT)
        lines = []
        while True:
            line = p.stdout.readline()
            lines.append(line)
            if not line or line.startswith("checkpoint") or line.startswith("t=   4.0"):
                break
        before = sorted((sd / "checkpoints").glob("ckpt-*.npz"))
        if fault == "full":
            _fill(mnt)
        else:
            subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        out, err = p.communicate(timeout=60)
        out = "".join(lines) + out
        assert p.returncode == 4, out[-3000:] + err
        assert err.strip().count("\n") == 0 and err.startswith("NotSaved: "), err
        assert out.count("WARNING: checkpoint") <= 1           # said once, not every second
        assert "Traceback" not in out + err
        not_saved = [s for s in out.splitlines() if s.startswith("NOT SAVED: ")]
        assert not_saved and all(("report" in s or "checkpoint" in s or "plot" in s)
                                 for s in not_saved)
        assert before and all(b.exists() for b in before[-1:])  # the old ones are kept
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_damaged_newest_checkpoint_is_named_and_the_one_before_taken(tmp_path):
    sd = StateDir(tmp_path / "s", keep=5).open()
    meta = {"config_digest": "c", "paths_sha256": "p", "mean_attenuation_mics_db": 20.0}
    a = sd.save_checkpoint(np.full((2, 1, 3), 1.0), meta=meta)
    b = sd.save_checkpoint(np.full((2, 1, 3), 2.0), meta=meta)
    c = sd.save_checkpoint(np.zeros((2, 1, 3)), meta=dict(meta, outcome="tripped"))
    d = sd.save_checkpoint(np.zeros((2, 1, 3)), meta=dict(meta, mean_attenuation_mics_db=-3.0))
    e = sd.save_checkpoint(np.zeros((2, 1, 3)), meta=meta)
    e.write_bytes(e.read_bytes()[:100])                          # cut short
    said = []
    ck = sd.newest_matching(config_digest="c", paths_sha256="p", log=said.append)
    assert ck["path"] == str(b) and np.all(ck["weights"] == 2.0)
    assert len(said) == 3 and e.name in said[0] and "not a readable" in said[0]
    assert d.name in said[1] and "-3.0 dB" in said[1]
    assert c.name in said[2] and "ended tripped" in said[2]
    b.write_bytes(os.urandom(500))                               # random bytes
    said.clear()
    assert sd.newest_matching(config_digest="c", paths_sha256="p",
                              log=said.append)["path"] == str(a)
    assert b.name in said[-1]
    sd.close()


def test_the_lock_is_the_directorys_own(tmp_path):
    one = StateDir(tmp_path / "s").open()
    (tmp_path / "s" / "lock").unlink()                  # deleting the file releases nothing
    with pytest.raises(BpcError, match="in use by another bpc-rt"):
        StateDir(tmp_path / "s").open()
    one.close()
    StateDir(tmp_path / "s").open().close()             # free once the first one closes


def test_status_gives_the_checkpoints_age_from_now(tmp_path):
    now = time.time()
    st = {"checkpoint": "ck", "checkpoint_unix": now - 40.0, "checkpoint_age_s": 0.0}
    row = dict(status_rows(st, 25.0, tmp_path))["checkpoint"]
    assert row == "ck (40 s old)"
    row = dict(status_rows({"checkpoint": "ck", "checkpoint_age_s": 5.0}, 25.0,
                           tmp_path))["checkpoint"]
    assert row == "ck (30 s old)"


# -- the config ----------------------------------------------------------------------------

@pytest.mark.parametrize("step", [2.0, 1e300])
def test_a_normalised_step_that_cannot_converge_is_refused(step):
    with pytest.raises(ConfigError) as e:
        validate_data(_data(control={"step": step}))
    assert len(e.value.errors) == 1 and "control.step" in e.value.errors[0]
    assert "(0, 2)" in e.value.errors[0]
    validate_data(_data(control={"step": 1.9}))
    validate_data(_data(control={"step": 50.0, "normalized": False}))


def test_positions_off_their_sphere_by_a_few_cm_are_named(tmp_path, capsys):
    from bpc_rt.geometry import build_geometry, fibonacci_sphere
    mics = fibonacci_sphere(30, 0.30)
    mics[4] *= 0.33 / 0.30                                 # 3 cm outside
    rows = ["role,x,y,z"] + [f"mic,{x},{y},{z}" for x, y, z in mics]
    f = tmp_path / "pos.csv"
    f.write_text("\n".join(rows) + "\n")
    data = _data(geometry={"positions_file": str(f), "mic_layout": "fibonacci"})
    geo = build_geometry(validate_data(data).geometry)
    assert len(geo.notes) == 1 and "mic 5 is 30 mm outside" in geo.notes[0]
    cfg = _write(tmp_path, data)
    assert main(["config", "validate", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "mic 5 is 30 mm outside" in out and out.strip().endswith("ok")
    # validate reads the file: a mic 20 % off is refused there, not only at the run
    mics[4] *= 1.2
    f.write_text("\n".join(["role,x,y,z"] + [f"mic,{x},{y},{z}" for x, y, z in mics]) + "\n")
    assert main(["config", "validate", str(cfg)]) == 1
    assert "by more than 15 %" in capsys.readouterr().err


# -- the status page -------------------------------------------------------------------------

@pytest.fixture
def page(tmp_path):
    (tmp_path / "status.json").write_text(json.dumps(
        {"pid": os.getpid(), "life": "running", "updated_unix": time.time(), "status_s": 1e9}))
    servers = []

    def start(host="127.0.0.1", **kw):
        srv = StatusServer(tmp_path, host, 0, **kw)
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        servers.append(srv)
        return srv
    yield start
    for srv in servers:
        srv.shutdown()
        srv.server_close()


def _raw(host, port, data: bytes, timeout=10.0) -> bytes:
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam) as s:
        s.settimeout(timeout)
        s.connect((host, port))
        s.sendall(data)
        got = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                return got
            got += chunk


def test_the_status_page_cannot_be_starved(page):
    srv = page(timeout_s=1.0)
    port = srv.server_address[1]
    url = f"http://127.0.0.1:{port}/status.json"
    silent = [socket.create_connection(("127.0.0.1", port)) for _ in range(100)]
    try:
        times = []
        for _ in range(50):
            t0 = time.perf_counter()
            assert urllib.request.urlopen(url, timeout=5).status == 200
            times.append(time.perf_counter() - t0)
        assert max(times) < 1.0
        # a silent client is closed after the read timeout, with 408
        silent[0].settimeout(5.0)
        assert silent[0].recv(100).startswith(b"HTTP/1.1 408")
    finally:
        for s in silent:
            s.close()
    big = b"GET / HTTP/1.1\r\n" + b"X-A: " + b"a" * MAX_HEAD_BYTES + b"\r\n\r\n"
    assert _raw("127.0.0.1", port, big).startswith(b"HTTP/1.1 431")
    assert _raw("127.0.0.1", port, b"GET /\r\n").startswith(b"HTTP/1.1 400")   # HTTP/0.9
    assert _raw("127.0.0.1", port, b"GET / HTTP/2.0\r\n\r\n").startswith(b"HTTP/1.1 505")
    # a client that hangs up before its answer leaves no trace
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(b"GET /status.json HTTP/1.1\r\n")
    assert urllib.request.urlopen(url, timeout=5).status == 200


def test_connections_beyond_the_bound_get_503(page):
    srv = page(max_connections=4, timeout_s=3.0)
    port = srv.server_address[1]
    held = [socket.create_connection(("127.0.0.1", port)) for _ in range(4)]
    try:
        time.sleep(0.2)
        got = _raw("127.0.0.1", port, b"GET /status.json HTTP/1.1\r\n\r\n")
        assert got.startswith(b"HTTP/1.1 503")
    finally:
        for s in held:
            s.close()
    time.sleep(0.3)
    assert _raw("127.0.0.1", port, b"GET /status.json HTTP/1.1\r\n\r\n").startswith(
        b"HTTP/1.1 200")


def test_the_status_page_listens_on_ipv6_loopback(page):
    if not socket.has_ipv6:
        pytest.fail("no IPv6 on this machine")
    srv = page("::1")
    got = _raw("::1", srv.server_address[1], b"GET /status.json HTTP/1.1\r\n\r\n")
    assert got.startswith(b"HTTP/1.1 200") and b'"running": true' in got


# -- the rows of tools/fault_matrix.py that need a process and a signal (the damaged
# checkpoint's row is the unit test above, through StateDir) -----------------------------

def test_fault_matrix_rows_on_another_setup(tmp_path):
    cfg = _write(tmp_path, _data(**SMALL))
    rows = tmp_path / "rows.json"
    p = subprocess.run([PY, str(ROOT / "tools" / "fault_matrix.py"), "--config", str(cfg),
                        "--only", "sighup-after-trip,lock-file-deleted", "--json", str(rows)],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    got = {r["fault"]: r for r in json.loads(rows.read_text())}
    assert p.returncode == 0, p.stdout + p.stderr
    assert set(got) == {"sighup-after-trip", "lock-file-deleted"}
    assert all(r["ok"] for r in got.values()), got
