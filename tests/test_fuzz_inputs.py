"""A short run of tools/fuzz_inputs.py: the quick cases, each in a subprocess under a 4 GB
address-space limit, every one refused in one line before any heavy work."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import fuzz_inputs  # noqa: E402

QUICK = [c for c in fuzz_inputs.cases() if c.quick]
VALID = [c for c in fuzz_inputs.cases() if c.name == "valid: default validate"]


def test_the_short_version_is_a_dozen_cases():
    assert 12 <= len(QUICK) <= 20
    assert {c.argv[0] for c in QUICK} >= {"config", "control", "simulate"}


@pytest.mark.parametrize("case", QUICK, ids=[c.name for c in QUICK])
def test_bad_input_is_one_line_and_leaves_nothing(case, tmp_path):
    r = fuzz_inputs.run_case(case, tmp_path / "case")
    assert r["rc"] in (1, 2), r
    assert not r["traceback"] and not r["left_behind"], r
    assert r["passed"], r
    assert r["seconds"] < 15.0, r


@pytest.mark.parametrize("case", VALID, ids=[c.name for c in VALID])
def test_the_default_config_fits_under_the_same_limit(case, tmp_path):
    # config validate runs the memory estimate of control, identify and simulate freq
    r = fuzz_inputs.run_case(case, tmp_path / "case")
    assert r["rc"] == 0 and r["passed"], r
