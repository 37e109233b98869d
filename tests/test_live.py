"""The live view against a real running controller: the read-only page's JSON and
page over real HTTP, what it refuses, where it listens, and the terminal watch.

The headless-browser check of the same page (two screenshots) is
tools/check_live_page.py: chromium is too heavy for CI."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import pytest

from conftest import ROOT

from bpc_rt.live import make_server, parse_listen

pytestmark = pytest.mark.realtime   # streams against the wall clock

BPC = [sys.executable, "-m", "bpc_rt"]
KEYS = ("mode", "attenuation_mics_db", "mean_attenuation_mics_db", "attenuation_interior_db",
        "output_peak", "output_peak_per_source", "step", "trips", "xruns", "callback_ms",
        "checkpoint_age_s", "stream_s")


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    """A real ``bpc-rt control --duration 0 --state-dir D`` on the paced loopback card: in
    real time, as on a lab PC, so that it leaves the CPUs to the status commands under
    test (unpaced, it would take a whole CPU of this machine's two)."""
    import yaml
    d = tmp_path_factory.mktemp("state")
    data = yaml.safe_load((ROOT / "configs" / "loopback.yaml").read_text())
    data["loopback"]["paced"] = True
    cfg = d.parent / "paced.yaml"
    cfg.write_text(yaml.safe_dump(data))
    p = subprocess.Popen(BPC + ["control", "--config", str(cfg), "--duration", "0",
                                "--state-dir", str(d)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not (d / "status.json").exists() or json.loads(
            (d / "status.json").read_text()).get("mode") != "adapting":
        assert p.poll() is None, p.stderr.read()
        assert time.monotonic() - t0 < 120, "not adapting after 120 s"
        time.sleep(0.2)
    yield d
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def _get(url, method="GET"):
    req = urllib.request.Request(url, method=method, data=b"x=1" if method in
                                 ("POST", "PUT", "PATCH") else None)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def _cli_status(d):
    r = subprocess.run(BPC + ["status", "--state-dir", str(d), "--json"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _ctrl_c_able():
    """SIGINT at its default in the child: a test run started in the background (a
    non-interactive shell's ``&``) ignores SIGINT, and its children would inherit that."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _listening_addresses(port):
    """Local addresses (hex, as in /proc/net/tcp*) of sockets listening on ``port``."""
    out = []
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(f).read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            local, st = ln.split()[1], ln.split()[3]
            addr, prt = local.split(":")
            if st == "0A" and int(prt, 16) == port:
                out.append(addr)
    return out


def test_page_json_changes_and_matches_status_json(running):
    srv = make_server(running, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.1},
                     daemon=True).start()
    base = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        seen, stop = {}, threading.Event()

        def poll():                           # what the page's script fetches, 5 times a second
            while not stop.is_set():
                code, hdr, body = _get(base + "/status.json")
                assert code == 200 and hdr["Content-Type"] == "application/json"
                s = json.loads(body)
                seen.setdefault(s["updated_unix"], s)
                time.sleep(0.2)
        th = threading.Thread(target=poll, daemon=True)
        th.start()
        cli = [_cli_status(running)]
        time.sleep(2.5)
        cli.append(_cli_status(running))
        time.sleep(0.5)
        stop.set()
        th.join(timeout=10)
        matched = [c for c in cli if c["updated_unix"] in seen]
        assert len(matched) == 2, (sorted(seen), [c["updated_unix"] for c in cli])
        for c in matched:
            page = seen[c["updated_unix"]]
            assert page["running"] is True and c["running"] is True
            for k in KEYS:
                assert page[k] == c[k], k
        a, b = matched
        assert b["stream_s"] > a["stream_s"] and b["uptime_s"] > a["uptime_s"]
        assert b["attenuation_mics_db"] != a["attenuation_mics_db"]
        assert len(b["attenuation_mics_db"]) == 30 and b["mode"] == "adapting"

        code, hdr, body = _get(base + "/")
        assert code == 200 and hdr["Content-Type"].startswith("text/html")
        assert b'id="mean_attenuation_mics_db"' in body and b'src="/app.js"' in body
        assert "script-src 'self'" in hdr["Content-Security-Policy"]
        code, _, js = _get(base + "/app.js")
        assert code == 200 and b"fetch('/status.json'" in js
        code, hdr, body = _get(base + "/status.json", "HEAD")
        assert code == 200 and body == b"" and int(hdr["Content-Length"]) > 100
    finally:
        srv.shutdown()
        srv.server_close()


def test_only_plain_reads_of_its_own_paths(running):
    srv = make_server(running, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.1},
                     daemon=True).start()
    base = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        for m in ("POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "BREW"):
            code, hdr, _ = _get(base + "/status.json", m)
            assert code == 405, m
            assert hdr["Allow"] == "GET, HEAD"
        for path in ("/lock", "/checkpoints/", "/../status.json", "/%2e%2e/etc/passwd",
                     "/status.json/x", "/report.json", "/favicon.ico"):
            assert _get(base + path)[0] == 404, path
    finally:
        srv.shutdown()
        srv.server_close()


def test_serve_listens_on_localhost_by_default(running):
    assert parse_listen(None) == ("127.0.0.1", 8765)
    assert parse_listen("9000") == ("127.0.0.1", 9000)
    p = subprocess.Popen(BPC + ["status", "--state-dir", str(running), "--serve", "0"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=_ctrl_c_able)
    try:
        line = p.stdout.readline()
        assert line.startswith("serving http://127.0.0.1:"), line + p.stderr.read()
        port = int(line.split("http://127.0.0.1:")[1].split("/")[0])
        assert _listening_addresses(port) == ["0100007F"]      # 127.0.0.1, nothing else
        assert _get(f"http://127.0.0.1:{port}/status.json")[0] == 200
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=20) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_watch_redraws_and_ctrl_c_exits_0(running):
    p = subprocess.Popen(BPC + ["status", "--state-dir", str(running), "--watch"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, COLUMNS="120", TERM="xterm",
                                  FORCE_COLOR="1", TTY_INTERACTIVE="1"),
                         preexec_fn=_ctrl_c_able)
    try:
        time.sleep(4.0)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    # rich forced to a terminal redraws in place: the table is drawn more than once
    assert out.count("attenuation per error mic") >= 2, out[-2000:]
    assert "adapting" in out
