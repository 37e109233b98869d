"""Shared fixtures: small synthetic configs and the repository's own files."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


@pytest.fixture
def paper_cfg():
    from bpc_rt.config import load_config
    return load_config(CONFIGS / "paper-sim.yaml")


@pytest.fixture
def write_yaml(tmp_path):
    def _write(text, name="cfg.yaml"):
        p = tmp_path / name
        p.write_text(text)
        return p
    return _write


@pytest.fixture
def run_counting_allocations():
    """Run a Python script in a fresh interpreter with numba's allocation counters on
    (``NUMBA_NRT_STATS=1``); returns the JSON its last stdout line prints."""
    import json
    import os
    import subprocess
    import sys

    def run(script):
        env = dict(os.environ, NUMBA_NRT_STATS="1")
        res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                             text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        return json.loads(res.stdout.strip().splitlines()[-1])

    return run


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of the live child processes of ``pid`` (from /proc)."""
    import os
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            if int(fields[1]) != pid or fields[0] == "Z":
                continue
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except (OSError, IndexError, ValueError):
            continue
        out.append((int(d), cmd))
    return out


@pytest.fixture(autouse=True, scope="module")
def _no_process_left_behind():
    """After each test module: no child process of the test run may outlive it (a server,
    a controller, a background plot drawer would compete with the next module's real-time
    processes). Any left is killed, and the module that left it named."""
    import os
    import signal
    import warnings
    yield
    # the interpreter's own helpers live as long as the test run: not a test's
    left = [(pid, cmd) for pid, cmd in _children(os.getpid())
            if "multiprocessing.resource_tracker" not in cmd
            and "multiprocessing.forkserver" not in cmd]
    for pid, _ in left:
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except (OSError, ChildProcessError):
            pass
    if left:
        warnings.warn(f"processes left behind, killed: {left}", stacklevel=1)
