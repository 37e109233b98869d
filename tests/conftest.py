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
