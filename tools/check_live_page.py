#!/usr/bin/env python3
"""The live page in a real headless browser, against a real running controller.

Starts ``bpc-rt control --duration 0 --state-dir D`` (unpaced loopback) and
``bpc-rt status --state-dir D --serve 0``, then, twice a few seconds apart,
has chromium (Debian ``chromium``; ``apt-get install -y chromium``) run the
page's script and dump the DOM and take a screenshot. It checks that the numbers the
browser rendered changed between the two and equal those of ``bpc-rt status
--json`` for the same status (matched by its ``updated_unix``), that POST,
PUT and DELETE are refused with 405, and that the socket is bound to
127.0.0.1 only. Prints what it saw; exit 0 when every check holds.

    python tools/check_live_page.py [--out DIR] [--chromium /usr/bin/chromium]

(Not in the test suite: chromium is a heavy package for CI. The suite's
tests/test_live.py checks the same server over real HTTP.)
"""

from __future__ import annotations

import argparse
import html.parser
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

BPC = [sys.executable, "-m", "bpc_rt"]


class _Dom(html.parser.HTMLParser):
    """Text of every element with an id, and the body's data-updated-unix."""

    def __init__(self):
        super().__init__()
        self.text, self.stack, self.updated = {}, [], None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "body":
            self.updated = a.get("data-updated-unix")
        self.stack.append(a.get("id"))
        if a.get("id"):
            self.text.setdefault(a["id"], "")

    def handle_endtag(self, tag):
        if self.stack:
            self.stack.pop()

    def handle_data(self, data):
        for i in self.stack:
            if i:
                self.text[i] = self.text.get(i, "") + data


def _browser(chromium, url, shot: Path) -> _Dom:
    common = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
              "--virtual-time-budget=2500", "--window-size=1000,1250"]
    dom = subprocess.run(common + ["--dump-dom", url], capture_output=True, text=True,
                         timeout=120).stdout
    subprocess.run(common + [f"--screenshot={shot}", url], capture_output=True, timeout=120)
    p = _Dom()
    p.feed(dom)
    return p


def _status_json(d):
    r = subprocess.run(BPC + ["status", "--state-dir", str(d), "--json"], capture_output=True,
                       text=True, timeout=30)
    return json.loads(r.stdout) if r.returncode == 0 else None


def _expect(st) -> dict:
    """What the page should show for status ``st`` (the script's formatting)."""
    att = st["attenuation_mics_db"]
    w = min(range(len(att)), key=lambda i: att[i])
    e = {"mean_attenuation_mics_db": f"{st['mean_attenuation_mics_db']:.1f} dB",
         "output_peak": f"{st['output_peak']:.3f}", "step": f"{st['step']:g}",
         "xruns": str(st["xruns"]), "trips": str(st["trips"]), "mode": st["mode"],
         "worst": f"mic {w + 1}: {att[w]:.1f} dB"}
    for i, a in enumerate(att):
        e[f"mic-{i + 1}"] = f"{i + 1}{a:.1f}"
    return e


def _refused(base) -> dict:
    out = {}
    for m in ("POST", "PUT", "DELETE"):
        req = urllib.request.Request(base + "/status.json", method=m, data=b"x")
        try:
            out[m] = urllib.request.urlopen(req, timeout=10).status
        except urllib.error.HTTPError as e:
            out[m] = e.code
    return out


def _bound(port) -> list[str]:
    addrs = []
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        for ln in Path(f).read_text().splitlines()[1:]:
            local, st = ln.split()[1], ln.split()[3]
            if st == "0A" and int(local.split(":")[1], 16) == port:
                addrs.append(local.split(":")[0])
    return addrs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/live-page", help="screenshots go here")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    ap.add_argument("--gap", type=float, default=4.0, help="seconds between the two shots")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    d = Path(tempfile.mkdtemp(prefix="bpc-live-"))
    ctl = subprocess.Popen(BPC + ["control", "--duration", "0", "--state-dir", str(d)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    srv = None
    ok = True
    try:
        t0 = time.monotonic()
        while not (d / "status.json").exists():
            if ctl.poll() is not None or time.monotonic() - t0 > 120:
                print("FAIL: the controller wrote no status")
                return 1
            time.sleep(0.2)
        srv = subprocess.Popen(BPC + ["status", "--state-dir", str(d), "--serve", "0"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = srv.stdout.readline()
        print(line.strip())
        base = line.split()[1].rstrip("/")
        port = int(base.rsplit(":", 1)[1])
        # every status the controller writes, read straight from the file (cheap, 10 a
        # second), and `bpc-rt status --json` as often as it runs (about a second each):
        # the page must equal the file's status of the same updated_unix, and so must the
        # CLI's, so the page shows what `bpc-rt status --json` says
        files, seen, stop = {}, {}, threading.Event()

        def tail():
            while not stop.is_set():
                try:
                    st = json.loads((d / "status.json").read_text())
                    files.setdefault(st["updated_unix"], st)
                except (OSError, ValueError):
                    pass
                time.sleep(0.1)

        def poll():
            while not stop.is_set():
                st = _status_json(d)
                if st:
                    seen[st["updated_unix"]] = st
        ths = [threading.Thread(target=tail, daemon=True)]
        ths += [threading.Thread(target=poll, daemon=True) for _ in range(2)]
        for th in ths:
            th.start()
            time.sleep(0.3)
        time.sleep(2.0)
        shots = []
        for k in (1, 2):
            if k == 2:
                time.sleep(a.gap)
            shot = out / f"live-page-{k}.png"
            dom = _browser(a.chromium, base + "/", shot)
            shots.append((dom, shot))
        time.sleep(1.5)
        stop.set()
        for th in ths:
            th.join(timeout=30)
        shown = []
        for dom, shot in shots:
            u = float(dom.updated) if dom.updated else None
            st = files.get(u)
            print(f"{shot}: updated_unix {u}, state {dom.text.get('state')!r}, mean "
                  f"{dom.text.get('mean_attenuation_mics_db')!r}, worst "
                  f"{dom.text.get('worst')!r}, uptime {dom.text.get('uptime_s')!r}")
            if st is None:
                print(f"  FAIL: no status with updated_unix {u} seen in the file")
                ok = False
                continue
            bad = {k: (dom.text.get(k), v) for k, v in _expect(st).items()
                   if (dom.text.get(k) or "").strip() != v}
            print(f"  matches the status of that second: {not bad}"
                  + (f"; differs: {dict(list(bad.items())[:5])}" if bad else ""))
            ok &= not bad
            shown.append(dom.text)
        both = [u for u in seen if u in files]
        agree = [u for u in both if all(seen[u].get(k) == files[u].get(k) for k in files[u])]
        print(f"`bpc-rt status --json`: {len(seen)} snapshots, {len(agree)} of {len(both)} "
              f"equal, field for field, to status.json of the same second")
        ok &= len(both) >= 2 and len(agree) == len(both)
        if len(shown) == 2:
            changed = [k for k in shown[0] if k.startswith(("mic-", "uptime", "updated"))
                       and shown[0][k] != shown[1].get(k)]
            print(f"fields that changed between the shots: {len(changed)} "
                  f"(e.g. {changed[:4]})")
            ok &= len(changed) >= 2
        ref = _refused(base)
        print(f"refused: {ref}")
        ok &= all(v == 405 for v in ref.values())
        addrs = _bound(port)
        print(f"listening addresses on port {port}: {addrs} (0100007F = 127.0.0.1)")
        ok &= addrs == ["0100007F"]
    finally:
        for p in (srv, ctl):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=30)
        shutil.rmtree(d, ignore_errors=True)
    print("OK" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
