"""The lab install (issue 28): one table of exit codes, identification as a one-shot that
never records while it compiles and feeds the watchdog while it solves, a warm start with
no checkpoint yet, the report's picture after a stop, light commands, and doctor.

Real processes and a real Unix datagram socket standing in for systemd's (as in
test_service.py); the paced loopback card where time matters.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from conftest import CONFIGS, ROOT
from test_service import FakeSystemd, _merge_yaml

from bpc_rt.cli import main
from bpc_rt.errors import EXIT_CODES

PY = sys.executable
SMALL = {"geometry": {"n_mics": 8, "mic_layout": "fibonacci", "groups": None},
         "audio": {"block": 32, "inputs": {"reference": 1, "error_mics": "2-9",
                                           "interior_mics": "10-11"},
                   "outputs": {"sources": "1-8", "primary": 9}}}


def _cfg(tmp_path, name="lab.yaml", **sections):
    """The embedded loopback at 8 mics, with ``sections`` merged in (test_service's)."""
    return _merge_yaml(tmp_path, name, **{**SMALL, **sections})


def _bpc(args, *, env=None, timeout=300):
    return subprocess.run([PY, "-m", "bpc_rt", *args], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, **(env or {})),
                          stdin=subprocess.DEVNULL)


# -- the exit codes ---------------------------------------------------------------------

def test_one_table_of_exit_codes_in_the_unit_and_the_docs():
    unit = (ROOT / "configs" / "systemd" / "bpc-rt.service").read_text()
    prevent = re.search(r"^RestartPreventExitStatus=(.*)$", unit, re.M).group(1).split()
    assert sorted(map(int, prevent)) == sorted(c for c, (_, _, again) in EXIT_CODES.items()
                                               if c != 0 and not again)
    doc = (ROOT / "docs" / "service.md").read_text()
    table = dict(re.findall(r"^\| (\d+) \| `([a-z-]+)` \|", doc, re.M))
    assert {int(c): n for c, n in table.items()} == {c: n for c, (n, _, _) in
                                                     EXIT_CODES.items()}
    for code, (name, _, again) in EXIT_CODES.items():
        row = re.search(rf"^\| {code} \| `{name}` \|.*\| (yes|no) \|$", doc, re.M)
        assert row and (row.group(1) == "yes") == again, code
        assert re.search(rf"^#\s+{code}\s", unit, re.M), code      # the unit's own table


def test_a_bug_exits_70_with_its_traceback(tmp_path):
    r = _bpc(["plot", str(tmp_path / "missing.json")])
    assert r.returncode == 1 and r.stderr.startswith("BpcError: plot: cannot read")
    # a report whose history is of the wrong shape: an unexpected error, not a user's
    bad = tmp_path / "r.json"
    bad.write_text(json.dumps({"history": 3}))
    r = _bpc(["plot", str(bad)])
    assert r.returncode == 70, r.stderr
    assert "Traceback" in r.stderr and "unexpected error (a bug" in r.stderr


# -- identification as a one-shot ----------------------------------------------------------

def test_service_identifies_once_per_setup_and_never_replays(tmp_path, capsys):
    sd = tmp_path / "state"
    paths = tmp_path / "paths.npz"
    cfg = _cfg(tmp_path, mode="identify", identify={"duration_s": 4, "out": str(paths)},
               service={"state_dir": str(sd)})
    assert main(["run", "--config", str(cfg)]) == 0
    rec = json.loads((sd / "identify.json").read_text())
    assert rec["outcome"] == "written" and rec["paths_file"] == str(paths)
    stamp = paths.stat().st_mtime_ns
    capsys.readouterr()
    # a restart, or a reboot: nothing played, in one line, exit 0
    assert main(["run", "--config", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "identification done for this set-up" in out and "nothing played" in out
    assert "identify: " not in out and paths.stat().st_mtime_ns == stamp
    # a process killed while it measured: the record says so, and still nothing plays
    (sd / "identify.json").write_text(json.dumps(dict(rec, outcome="measuring", pid=1)))
    assert main(["run", "--config", str(cfg)]) == 0
    assert "never finished" in capsys.readouterr().out
    # another set-up (a longer excitation): measured again
    cfg2 = _cfg(tmp_path, mode="identify", identify={"duration_s": 5, "out": str(paths)},
                service={"state_dir": str(sd)})
    assert main(["run", "--config", str(cfg2)]) == 0
    assert paths.stat().st_mtime_ns != stamp
    assert json.loads((sd / "identify.json").read_text())["outcome"] == "written"


@pytest.mark.realtime
def test_identification_that_loses_blocks_writes_no_paths(tmp_path, monkeypatch):
    """A main thread that falls behind the paced card (here: asleep 0.4 s a tick, beside
    a ring of 8 blocks of 16 ms) loses recorded blocks: the run fails in one line and no
    paths file exists, instead of weak paths."""
    from bpc_rt.config import load_config
    from bpc_rt.errors import PathModelError
    from bpc_rt.modes import identify

    real_tick = identify.IdentifyRun.tick
    monkeypatch.setattr(identify.IdentifyRun, "tick",
                        lambda self, k: (time.sleep(0.4), real_tick(self, k)))
    monkeypatch.setattr(identify.IdentifyEngine, "__init__", _small_ring(
        identify.IdentifyEngine.__init__))
    paths = tmp_path / "p.npz"
    cfg = load_config(_cfg(tmp_path, loopback={"paced": True},
                           identify={"duration_s": 1, "repetitions": 1, "silence_s": 0.5}))
    with pytest.raises(PathModelError, match=r"lost \d+ recorded block\(s\).* not written"):
        identify.run_identify(cfg, out=paths, log=lambda s: None)
    assert not paths.exists()


def _small_ring(init):
    def small(self, plan, table, ring_seconds=4.0):
        init(self, plan, table, ring_seconds=0.0)      # the 8-slot minimum
    return small


@pytest.mark.realtime
def test_identify_compiles_before_the_stream_on_a_cold_cache(tmp_path):
    """With a cold numba cache, nothing compiles once the paced card streams: every block
    recorded, every gate passed (the card's kernels compiled in ``prepare``)."""
    cfg = _cfg(tmp_path, loopback={"paced": True},
               identify={"duration_s": 2, "repetitions": 2, "silence_s": 0.5})
    r = _bpc(["identify", "--config", str(cfg), "--out", str(tmp_path / "p.npz"), "--report",
              str(tmp_path / "r.json"), "--strict"],
             env={"NUMBA_CACHE_DIR": str(tmp_path / "cold")}, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["recorder_lost_blocks"] == 0 and rep["weak"] is None
    assert "compiling the loopback card's kernels" in r.stderr


@pytest.mark.realtime
def test_watchdog_fed_through_the_solve_and_a_signal_stops_cleanly(tmp_path):
    """WatchdogSec=2 s: identification's pings never leave a gap of 2 s, the solve after
    the stream included (a 30 x 30 solve of several seconds); SIGTERM while it measures
    ends it with exit 0, no paths file and the record ``stopped``."""
    sock = FakeSystemd(tmp_path / "notify.sock")
    sd = tmp_path / "state"
    data = yaml.safe_load((CONFIGS / "loopback.yaml").read_text())
    data.update(mode="identify", service={"state_dir": str(sd)})
    data["identify"] = {"duration_s": 6, "repetitions": 2, "out": str(tmp_path / "p.npz")}
    data["loopback"]["paced"] = True
    cfg = tmp_path / "big.yaml"
    cfg.write_text(yaml.safe_dump(data))
    env = dict(os.environ, NOTIFY_SOCKET=str(sock.path), WATCHDOG_USEC="2000000")
    p = subprocess.Popen([PY, "-m", "bpc_rt", "run", "--config", str(cfg)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        while p.poll() is None:
            sock.pump(0.2)
        sock.pump(0.2)
    finally:
        out = p.stdout.read()
    assert p.returncode == 0, out[-3000:]
    ready, pings = sock.times("READY=1"), sock.times("WATCHDOG=1")
    solving = [t for t, m in sock.msgs if "STATUS=identify: solving" in m]
    assert ready and solving, sock.msgs[:5]
    assert any(t > solving[0] + 0.5 for t in pings)            # fed while it solves
    gaps = [b - a for a, b in zip([ready[0]] + pings, pings + [sock.msgs[-1][0]],
                                      strict=True)]
    worst = int(np.argmax(gaps))
    t_end = ([ready[0]] + pings)[worst] + gaps[worst]
    assert max(gaps) < 2.0, (max(gaps), [(round(t - ready[0], 2), m) for t, m in sock.msgs
                                         if t_end - 3.0 <= t <= t_end + 0.5])
    assert json.loads((sd / "identify.json").read_text())["outcome"] in ("written", "weak")

    (sd / "identify.json").unlink()
    (tmp_path / "p.npz").unlink()
    p = subprocess.Popen([PY, "-m", "bpc_rt", "run", "--config", str(cfg)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        while not sock.times("READY=1")[1:] and p.poll() is None:
            sock.pump(0.1)
        time.sleep(1.0)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0
    finally:
        out = p.stdout.read()
        sock.close()
    assert "identification stopped by SIGTERM" in out and not (tmp_path / "p.npz").exists()
    assert json.loads((sd / "identify.json").read_text())["outcome"] == "stopped"


# -- control under the service ------------------------------------------------------------

def test_warm_start_with_no_checkpoint_yet_starts_from_zero(tmp_path, capsys):
    sd = tmp_path / "state"
    cfg = _cfg(tmp_path, mode="control", control={"duration_s": 4, "off_s": 1, "measure_s": 2},
               service={"state_dir": str(sd), "warm_start": True})
    assert main(["run", "--config", str(cfg)]) == 0
    assert "no checkpoint yet" in capsys.readouterr().out
    assert list((sd / "checkpoints").glob("ckpt-*.npz"))
    # a checkpoint that exists but does not fit is still refused
    other = _cfg(tmp_path, "other.yaml", mode="control",
                 control={"duration_s": 4, "off_s": 1, "measure_s": 2, "filter_taps": 12},
                 service={"state_dir": str(sd), "warm_start": True})
    assert main(["run", "--config", str(other)]) == 1
    assert "CheckpointMismatch" in capsys.readouterr().err


def test_a_signal_stop_leaves_the_picture_to_bpc_rt_plot(tmp_path):
    """``bpc-rt run`` stopped by SIGTERM exits 0 within its budget and starts no drawing
    process (systemd would kill it with the unit); ``bpc-rt plot --if-stale`` then draws
    report.png, and does nothing the second time."""
    sd = tmp_path / "state"
    cfg = _cfg(tmp_path, mode="control", control={"duration_s": 0},
               loopback={"paced": True}, service={"state_dir": str(sd)})
    p = subprocess.Popen([PY, "-m", "bpc_rt", "run", "--config", str(cfg)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t0 = time.monotonic()
        while not (sd / "status.json").exists() or json.loads(
                (sd / "status.json").read_text()).get("mode") != "adapting":
            assert p.poll() is None and time.monotonic() - t0 < 120
            time.sleep(0.2)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0
    finally:
        out = p.stdout.read()
    assert "left to `bpc-rt plot" in out and "in the background" not in out
    report, png = sd / "report.json", sd / "report.png"
    assert report.is_file() and not png.exists()
    r = _bpc(["plot", "--if-stale"], env={"STATE_DIRECTORY": str(sd)})
    assert r.returncode == 0 and png.stat().st_size > 20000, r.stderr
    stamp = png.stat().st_mtime_ns
    r = _bpc(["plot", "--if-stale", "--state-dir", str(sd)])
    assert r.returncode == 0 and r.stdout == "" and png.stat().st_mtime_ns == stamp
    r = _bpc(["plot", "--if-stale", "--state-dir", str(tmp_path / "none")])
    assert r.returncode == 0 and r.stdout == ""          # no report: nothing to draw


# -- light commands -----------------------------------------------------------------------

_LIGHT = """
import sys
from bpc_rt.cli import main
try:
    rc = main(sys.argv[1:])
except SystemExit as e:
    rc = e.code
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite", "matplotlib")
               or m.startswith("bpc_rt.kernels"))
print("RESULT", rc, heavy)
"""


@pytest.mark.parametrize("args", [["--help"], ["status", "--json"], ["devices"],
                                  ["config", "validate", str(CONFIGS / "loopback-48k.yaml")]])
def test_light_commands_import_no_kernel_and_need_no_cache(tmp_path, args):
    """As a service user with no home and an unwritable cache: no numba, no kernel."""
    sd = tmp_path / "state"
    sd.mkdir()
    (sd / "status.json").write_text(json.dumps({"pid": os.getpid(), "life": "running",
                                                "updated_unix": time.time()}))
    if args[0] == "status":
        args = args + ["--state-dir", str(sd)]
    env = {k: v for k, v in os.environ.items() if k not in ("HOME", "XDG_CACHE_HOME")}
    env["NUMBA_CACHE_DIR"] = "/proc/no-such-cache"
    r = subprocess.run([PY, "-c", _LIGHT, *args], capture_output=True, text=True, env=env,
                       timeout=60)
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")][-1]
    assert line.endswith("[]"), line
    assert line.split()[1] in ("0", "None"), r.stdout + r.stderr


def test_kernels_with_an_unwritable_cache_compile_and_say_so_once(tmp_path):
    script = ("import numpy as np\nfrom bpc_rt.engine import RingReader\n"
              "r = RingReader(np.zeros((8, 2, 4), np.float32), lambda: 3)\n"
              "print('read', r.read()[1].shape)\n"
              "from bpc_rt.kernels import engine_io\n")
    env = {k: v for k, v in os.environ.items() if k not in ("HOME", "XDG_CACHE_HOME")}
    env["NUMBA_CACHE_DIR"] = "/proc/no-such-cache"
    r = subprocess.run([PY, "-c", script], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "read (2, 12)" in r.stdout
    assert r.stderr.count("numba cache: NUMBA_CACHE_DIR=/proc/no-such-cache is not "
                          "writable") == 1


# -- doctor and the placeholders ------------------------------------------------------------

def test_config_validate_refuses_the_templates_placeholder(tmp_path, capsys):
    assert main(["config", "validate", str(CONFIGS / "lab-30x30.yaml")]) == 1
    err = capsys.readouterr().err
    assert "audio.device: still the template's placeholder 'FILL IN'" in err
    text = (CONFIGS / "lab-30x30.yaml").read_text().replace('"FILL IN"', '"MADI"')
    (tmp_path / "lab.yaml").write_text(text)
    assert main(["config", "validate", str(tmp_path / "lab.yaml")]) == 0


def test_doctor_names_what_blocks_a_run(tmp_path):
    text = (CONFIGS / "lab-30x30.yaml").read_text().replace('"FILL IN"', '"no-such-card"')
    (tmp_path / "lab.yaml").write_text(text)
    unit = (ROOT / "configs" / "systemd" / "bpc-rt.service").read_text()
    (tmp_path / "good.service").write_text(unit)
    (tmp_path / "nort.service").write_text(unit.replace("LimitRTPRIO=95\n", ""))
    r = _bpc(["doctor", "--config", str(tmp_path / "lab.yaml"), "--unit",
              str(tmp_path / "nort.service")])
    assert r.returncode == 1
    fails = [ln for ln in r.stdout.splitlines() if ln.strip().startswith("FAIL")]
    assert any("real-time" in ln and "LimitRTPRIO=unset" in ln for ln in fails), r.stdout
    assert any(re.match(r"\s*FAIL\s+card\s", ln) for ln in fails), r.stdout
    assert "fix: LimitRTPRIO=95" in r.stdout
    # the embedded loopback with the shipped unit: nothing blocks it
    r = _bpc(["doctor", "--config", str(CONFIGS / "loopback.yaml"), "--unit",
              str(tmp_path / "good.service")])
    assert r.returncode == 0, r.stdout
    assert "nothing blocks a run" in r.stdout and "FAIL" not in r.stdout


def test_groups_check_uses_the_embedded_default_like_every_command(tmp_path, capsys):
    from bpc_rt.audio.plant import model_paths
    from bpc_rt.config import load_config
    from bpc_rt.geometry import build_geometry
    from bpc_rt.plan import make_plan
    from bpc_rt.store import save_paths
    cfg = load_config(CONFIGS / "loopback.yaml")
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    p = tmp_path / "paths.npz"
    save_paths(p, model_paths(cfg, geo, plan), fs=plan.fs, block=plan.block, meta={})
    assert main(["groups", "check", "--paths", str(p)]) == 0
    out = capsys.readouterr().out
    assert "2 group(s), band 300 Hz" in out and "band 300 Hz: margin worst +" in out
