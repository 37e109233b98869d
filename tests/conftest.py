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
