"""Resident memory of `bpc-rt control --duration 0` over a long unpaced run.

    python tools/soak_memory.py --seconds 60 [--config F]

Starts the controller on the unpaced loopback (thousands of simulated seconds
per minute), samples its VmRSS every few seconds, stops it with SIGTERM, and
prints the RSS after 5 s, at the end, the difference, the simulated seconds,
the exit code and the stop time.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--config", default=None)
    a = ap.parse_args(argv)
    sd = Path(tempfile.mkdtemp(prefix="bpc-soak-"))
    cmd = [sys.executable, "-m", "bpc_rt", "control", "--duration", "0", "--state-dir", str(sd)]
    if a.config:
        cmd += ["--config", a.config]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    while not (sd / "status.json").exists():
        if p.poll() is not None:
            print("the controller exited early", file=sys.stderr)
            return 1
        time.sleep(0.1)
    t0 = time.monotonic()
    samples = []
    while time.monotonic() - t0 < a.seconds:
        time.sleep(min(5.0, a.seconds / 12))
        samples.append((time.monotonic() - t0, rss_kb(p.pid)))
    st = json.loads((sd / "status.json").read_text())
    t_term = time.monotonic()
    p.send_signal(signal.SIGTERM)
    rc = p.wait(timeout=30)
    stop = time.monotonic() - t_term
    after5 = next((kb for t, kb in samples if t >= 5.0), samples[0][1])
    end = samples[-1][1]
    for t, kb in samples:
        print(f"  t={t:6.1f} s  RSS {kb / 1024:8.1f} MiB")
    print(f"soak: {a.seconds:g} s wall, {st['stream_s']:.0f} s simulated; RSS after 5 s "
          f"{after5 / 1024:.1f} MiB, at the end {end / 1024:.1f} MiB, growth "
          f"{(end - after5) / 1024:+.2f} MiB; SIGTERM -> exit {rc} in {stop:.2f} s")
    return 0 if rc == 0 and end - after5 < 10 * 1024 else 1


if __name__ == "__main__":
    sys.exit(main())
