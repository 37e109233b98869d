"""A short run of tools/host_jitter.py: the fixed loop is paced at the period, takes about
the CPU time asked for, and counts its slowed calls against half the period."""

import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import host_jitter  # noqa: E402


def test_calls_are_paced_one_per_period():
    a = np.ones(256, np.float32)
    t = time.monotonic()
    cpu, wall = host_jitter.paced(a, a, 1, 0.004, 50)
    took = time.monotonic() - t
    assert cpu.shape == wall.shape == (50,)
    assert took >= 49 * 0.004                      # it slept to each period's start
    assert np.all(wall >= 0) and np.all(cpu >= 0)


def test_one_set_takes_the_cpu_time_asked_for_and_counts_against_half_the_period():
    f = host_jitter.one_set(0.05, cpu_ms=0.4, period=0.004, seconds=0.4)
    assert f["calls"] == 100
    assert 0.15 < f["cpu_median_ms"] < 1.2, f      # calibrated to the paced median
    assert f["cpu_p999_ms"] <= f["cpu_max_ms"]
    assert f["cpu_over_half"] <= f["wall_over_half"]   # a thread's CPU time is in its wall time
    # a budget below the work: every call reaches it
    g = host_jitter.one_set(0.05, cpu_ms=0.4, period=0.0004, seconds=0.04)
    assert g["cpu_over_half"] == g["calls"] == 100


def test_refuses_work_at_or_above_the_budget(capsys):
    with pytest.raises(SystemExit) as e:
        host_jitter.main(["--cpu-ms", "3", "--block", "256", "--fs", "48000"])
    assert e.value.code == 2
    assert "half the block period" in capsys.readouterr().err
