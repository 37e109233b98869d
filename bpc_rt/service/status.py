"""Reading a controller's status file: is it running, and what is it doing."""

from __future__ import annotations

import os
import time

__all__ = ["judge", "format_status", "status_rows", "STALE_S"]

STALE_S = 5.0   # a status older than this (or 3 status periods) means the run is stuck or gone


def _alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except PermissionError:     # alive, another user's (the service's, to a lab user)
        return True
    except (OSError, TypeError, ValueError):
        return False
    return True


def judge(status: dict, age: float) -> tuple[bool, str]:
    """(running, why not): running means fresh, alive and not stopped."""
    life = status.get("life")
    if life == "stopped":
        return False, f"not running: the last run stopped {age:.0f} s ago"
    if not _alive(status.get("pid")):
        return False, f"not running: process {status.get('pid')} is gone " \
                      f"(status {age:.0f} s old)"
    if age > max(STALE_S, 3.0 * float(status.get("status_s", 1.0))):
        return False, f"stale: the status is {age:.1f} s old (process {status.get('pid')} " \
                      f"is alive but not writing it)"
    return True, ""


def _f(v, fmt="{:.1f}", unit=""):
    if v is None:
        return "-"
    try:
        return fmt.format(v) + unit
    except (TypeError, ValueError):
        return str(v)


def format_status(st: dict, age: float, state_dir) -> str:
    """The status as a short two-column table."""
    rows = status_rows(st, age, state_dir)
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def status_rows(st: dict, age: float, state_dir) -> list[tuple[str, str]]:
    """The status as (name, value) rows, for the table and the live view."""
    cb = st.get("callback_ms") or {}
    att = st.get("attenuation_mics_db") or []
    rows = [
        ("state dir", str(state_dir)),
        ("updated", f"{st.get('updated', '?')} ({age:.1f} s ago)"),
        ("pid", str(st.get("pid"))),
        ("run", str(st.get("run", "?"))),
        ("mode", str(st.get("mode", "?"))),
        ("uptime", _f(st.get("uptime_s"), unit=" s")),
        ("stream time", _f(st.get("stream_s"), unit=" s")
         + ("" if st.get("realtime", True) else
            " (an unpaced simulated card: stream time runs ahead of the clock)")),
    ]
    if st.get("run") == "control":
        worst = min(att) if att else None
        rows += [
            ("signal", str(st.get("signal"))),
            ("error mics", f"{_f(st.get('mean_attenuation_mics_db'), unit=' dB')} mean, "
                           f"worst {_f(worst, unit=' dB')} ({len(att)} mics)"),
        ]
        for name, a in (st.get("attenuation_interior_db") or {}).items():
            rows.append((f"  {name}", _f(a, unit=" dB")))
        rows += [
            ("output peak", _f(st.get("output_peak"), "{:.3f}")),
            ("step", _f(st.get("step"), "{:g}")),
            ("trips", str(st.get("trips"))),
            ("clipped", str(st.get("clipped_samples"))),
        ]
        if st.get("tripped"):
            rows.append(("tripped", str(st["tripped"])))
    elif st.get("run") == "identify":
        rows.append(("progress", _f(100 * (st.get("progress") or 0), "{:.0f}", " %")))
    if st.get("card_fs") and st.get("card_fs") != st.get("fs"):
        rows.append(("rates", f"control {st['fs']:g} Hz, card {st['card_fs']:g} Hz"))
    rows += [
        ("xruns", str(st.get("xruns"))),
        ("callback", f"median {_f(cb.get('median'), '{:.3f}')} ms, p99.9 "
                     f"{_f(cb.get('p999'), '{:.3f}')} ms, max {_f(cb.get('max'), '{:.3f}')} ms"
                     f" of {_f(st.get('block_period_ms'), '{:.2f}')} ms; its thread's CPU"
                     f" p99.9 {_f((cb.get('cpu') or {}).get('p999'), '{:.3f}')} ms"),
        ("checkpoint", f"{st.get('checkpoint') or '-'} ({_checkpoint_age(st, age)})"),
    ]
    if st.get("outcome"):
        rows.insert(5, ("outcome", str(st["outcome"]) + (f": {st['outcome_reason']}"
                                                         if st.get("outcome_reason") else "")))
    if st.get("not_saved"):
        rows.append(("NOT SAVED", "; ".join(st["not_saved"])))
    return rows


def _checkpoint_age(st: dict, age: float) -> str:
    """The checkpoint's age from now: its time when the status has it, else the age
    it had when the status was written plus the status's own age."""
    t = st.get("checkpoint_unix")
    if t is not None:
        return _f(time.time() - float(t), "{:.0f}", " s old")
    a = st.get("checkpoint_age_s")
    return _f(None if a is None else float(a) + age, "{:.0f}", " s old")
