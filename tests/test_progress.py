"""Progress lines: the remaining-time estimate and the notice for slow work."""

import io
import time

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
    s = io.StringIO()
    bar = Progress("solving", 1.0, stream=s, eta=True)
    time.sleep(0.1)
    bar.update(0.5)
    line = s.getvalue().strip()
    assert line.startswith("solving: 50%, ~") and line.endswith(" s left")
    assert float(line.split("~")[1].split()[0]) >= 0
