"""Progress lines: the remaining-time estimate and the notice for slow work; the
benchmarks' meter of the host's stolen CPU time."""

import io
import time

import pytest

from bpc_rt.progress import Progress, SlowNotice


def test_slow_notice_speaks_only_when_slow():
    quiet = io.StringIO()
    with SlowNotice("loading", after_s=0.5, stream=quiet):
        pass
    assert quiet.getvalue() == ""
    loud = io.StringIO()
    with SlowNotice("compiling", after_s=0.05, every_s=0.05, stream=loud) as n:
        time.sleep(0.2)
    lines = loud.getvalue().splitlines()
    assert n.spoke and len(lines) >= 3
    assert lines[0].startswith("compiling (") and "so far" in lines[0]
    assert lines[-1].startswith("compiling: done in ")


def test_progress_says_the_time_left():
    """The time left comes from the rate since the first update: 10 s of set-up before
    it (a stream opening) are not the work's rate. From the bar's making, the second
    line would say 11 * 0.88 / 0.12 = 81 s; the work's rate says 8.8 s."""
    s = io.StringIO()
    now = [100.0]
    bar = Progress("solving", 1.0, stream=s, eta=True, clock=lambda: now[0])
    now[0] = 110.0
    bar.update(0.02)            # the first update: no rate yet, no time
    now[0] = 111.0
    bar.update(0.12)            # 10 % in 1 s
    now[0] = 111.5
    bar.update(0.15)            # the same tenth: no line
    lines = s.getvalue().splitlines()
    assert lines == ["solving: 2%", "solving: 12%, ~9 s left"]
    assert bar.left_s(0.12, 111.0) == pytest.approx(8.8)
    assert bar.left_s(0.02, 120.0) is None          # no progress since the first: no rate


def test_steal_meter_is_the_stolen_share_of_all_cpu_time(tmp_path, monkeypatch):
    """bpc_rt.hoststeal: stolen / total CPU time between two reads of /proc/stat (guest
    time, counted in user already, left out); None without the file."""
    from bpc_rt import hoststeal
    stat = tmp_path / "stat"
    #                  user nice sys idle iowait irq softirq steal guest guest_nice
    stat.write_text("cpu  100 0 50 800 0 0 0 50 30 0\ncpu0 1 2 3\n")
    monkeypatch.setattr(hoststeal, "_STAT", stat)
    m = hoststeal.StealMeter()
    stat.write_text("cpu  160 0 70 900 0 0 0 70 90 0\ncpu0 1 2 3\n")
    assert m.share() == pytest.approx(20 / 200)
    assert hoststeal.steal_text(m.share()) == "host's stolen CPU time 10.0 %"
    monkeypatch.setattr(hoststeal, "_STAT", tmp_path / "missing")
    assert m.share() is None and "unknown" in hoststeal.steal_text(m.share())


def test_summary_names_the_hosts_stolen_time_when_there_is_some():
    """bpc_rt.hoststeal.steal_note: the summary lines' word on it, from STEAL_NOTED on."""
    from bpc_rt.hoststeal import STEAL_NOTED, steal_note
    assert steal_note(None) == "" and steal_note(0.0) == ""
    assert steal_note(0.99 * STEAL_NOTED) == ""
    assert steal_note(0.075) == "; host's stolen CPU time 7.5 % (wall times include it)"
