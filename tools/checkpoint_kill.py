"""Kill a checkpoint writer with SIGKILL at random moments; check what survives.

Each round starts a process that writes checkpoints into a state directory as
fast as it can (the weights of version v are all equal to v, and it prints v
once the file is renamed into place), kills it with SIGKILL after a random
delay, then opens the state directory as the next run would: the newest
checkpoint must load, and be one of the versions written (printed, or the one
being written at the kill, which is complete if it was renamed).

    python tools/checkpoint_kill.py --runs 200 [--dir /tmp/ck]

prints the number of rounds, failures, checkpoints written per round and the
leftover temporary files removed.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WRITER = r"""
import sys, numpy as np
from bpc_rt.service.state import StateDir
sd = StateDir(sys.argv[1], keep=3).open()
v = sd.seq
w = np.zeros((30, 1, 10))
print("ready", flush=True)
while True:
    v += 1
    w[:] = v
    sd.save_checkpoint(w, meta={"version": v})
    print(v, flush=True)
"""


def kill_and_check(state_dir, *, delay_s: float) -> tuple[bool, str]:
    """One round; (ok, why not)."""
    from bpc_rt.service.state import StateDir, load_checkpoint
    state_dir = Path(state_dir)
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(state_dir)],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    time.sleep(delay_s)
    os.kill(p.pid, signal.SIGKILL)
    out, _ = p.communicate()
    written = {int(v) for v in out.split() if v.isdigit()}
    sd = StateDir(state_dir).open()
    try:
        files = sd.checkpoints()
        if not files:
            return False, "no checkpoint survived"
        ck = load_checkpoint(files[-1])
        v = int(ck["version"])
        if not (ck["weights"] == v).all():
            return False, f"{files[-1].name}: weights do not match version {v}"
        if written and v not in written and v != max(written) + 1:
            return False, f"newest is version {v}, written were up to {max(written)}"
        if list(sd.ckpt_dir.glob(".*.tmp")):
            return False, "temporary files left after open()"
    finally:
        sd.close()
    return True, f"{len(written)} written"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--dir", default=None)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    import numpy as np
    rng = np.random.default_rng(a.seed)
    base = Path(a.dir or tempfile.mkdtemp(prefix="bpc-ck-"))
    fails = []
    t0 = time.monotonic()
    for i in range(a.runs):
        ok, why = kill_and_check(base / f"sd{i % 4}", delay_s=float(rng.uniform(0.3, 1.2)))
        if not ok:
            fails.append((i, why))
        if (i + 1) % 20 == 0:
            print(f"{i + 1}/{a.runs} rounds, {len(fails)} failures", flush=True)
    print(f"checkpoint kill test: {a.runs} SIGKILLs at random moments, {len(fails)} failures, "
          f"{time.monotonic() - t0:.0f} s")
    for i, why in fails[:10]:
        print(f"  round {i}: {why}")
    return 1 if fails else 0


if __name__ == "__main__":
    sys.exit(main())
