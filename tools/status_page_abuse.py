#!/usr/bin/env python3
"""The status page under abuse: silent, slow and oversized clients, with normal GETs.

    python tools/status_page_abuse.py STATE_DIR [HOST]      (HOST 127.0.0.1 or ::1)

Starts ``bpc-rt status --serve`` on a fake running status in STATE_DIR, holds 200
silent connections, 20 clients sending a byte every 0.5 s, 20 requests of 99
header lines of 65 kB and one HTTP/0.9 request; meanwhile it times 200 normal
GETs. Prints their median, p95 and max, the time of 200 connects, and the
server's RSS idle and once every abusive client has closed.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    sd = Path(sys.argv[1])
    host = sys.argv[2] if len(sys.argv) > 2 else "127.0.0.1"
    sd.mkdir(parents=True, exist_ok=True)
    (sd / "status.json").write_text(json.dumps({"pid": os.getpid(), "life": "running",
                                                "updated_unix": time.time(),
                                                "status_s": 1e9}))
    v6 = ":" in host
    listen = f"[{host}]:0" if v6 else f"{host}:0"
    proc = subprocess.Popen([sys.executable, "-m", "bpc_rt", "status", "--state-dir",
                             str(sd), "--serve", listen], stdout=subprocess.PIPE, text=True,
                            cwd=ROOT)
    line = proc.stdout.readline()
    print(line.strip())
    port = int(line.split("]:" if v6 else f"{host}:")[1].split("/")[0])
    url = f"http://[{host}]:{port}/status.json" if v6 else f"http://{host}:{port}/status.json"

    def rss() -> float:
        return int(Path(f"/proc/{proc.pid}/statm").read_text().split()[1]) * 4096 / 2 ** 20

    def get() -> float:
        t = time.perf_counter()
        assert urllib.request.urlopen(url, timeout=5).status == 200
        return time.perf_counter() - t

    def slow():
        try:
            with socket.create_connection((host, port)) as s:
                for ch in b"GET /status.json HTTP/1.1\r\nHost: x\r\n":
                    s.send(bytes([ch]))
                    time.sleep(0.5)
        except OSError:
            pass

    def big():
        head = b"".join(b"X-A: " + b"a" * 65000 + b"\r\n" for _ in range(99))
        try:
            with socket.create_connection((host, port)) as s:
                s.sendall(b"GET / HTTP/1.1\r\n" + head + b"\r\n")
                s.recv(100)
        except OSError:
            pass

    for _ in range(20):
        get()
    idle = rss()
    silent = [socket.create_connection((host, port)) for _ in range(200)]
    for fn in [slow] * 20 + [big] * 20:
        threading.Thread(target=fn, daemon=True).start()
    with socket.create_connection((host, port)) as s09:
        s09.sendall(b"GET /\r\n")
        s09.settimeout(3)
        r09 = s09.recv(100)
    times = sorted(get() for _ in range(200))
    t = time.perf_counter()
    conns = [socket.create_connection((host, port)) for _ in range(200)]
    seq = time.perf_counter() - t
    for c in silent + conns:
        c.close()
    time.sleep(6)
    print(f"HTTP/0.9: {r09[:40]!r}")
    print(f"200 GETs under abuse: median {1e3 * times[100]:.1f} ms, p95 "
          f"{1e3 * times[189]:.1f} ms, max {1e3 * times[-1]:.1f} ms")
    print(f"200 connects: {seq:.2f} s; RSS idle {idle:.1f} MiB, after {rss():.1f} MiB")
    proc.send_signal(signal.SIGINT)
    print("exit", proc.wait(10))
    return 0


if __name__ == "__main__":
    sys.exit(main())
