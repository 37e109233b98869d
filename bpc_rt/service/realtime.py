"""Real-time scheduling and the memory lock: what this process may have, and took.

A real card's callback runs in the audio server's or PortAudio's thread; what
bpc-rt asks for itself is SCHED_FIFO for its main thread while a stream runs
(``bpc_rt.engine.audio_thread_first``) and, on a device, its memory locked
(``mlockall``), so that no page fault delays a callback. Both need rights the
systemd unit grants (``LimitRTPRIO=``, ``LimitMEMLOCK=``) or, outside systemd,
``/etc/security/limits.d`` for the audio group. :func:`probe` says what this
process may do without changing anything; :func:`lock_memory` takes the lock;
:func:`summary` is the line every start of the service logs.
"""

from __future__ import annotations

import ctypes
import os
import resource

__all__ = ["probe", "lock_memory", "summary", "limit_text"]

_MCL_CURRENT, _MCL_FUTURE = 1, 2


def limit_text(v: int, *, size: bool = False) -> str:
    if v == resource.RLIM_INFINITY:
        return "unlimited"
    return f"{v / 2 ** 20:g} MiB" if size else str(v)


def _fifo_allowed() -> tuple[bool, str]:
    """Whether this thread may enter SCHED_FIFO (tried at priority 1, then put back)."""
    if not hasattr(os, "sched_setscheduler"):
        return False, "no SCHED_FIFO on this system"
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError as exc:
        return False, exc.strerror or str(exc)
    os.sched_setscheduler(0, policy, param)
    return True, ""


def probe() -> dict:
    """What this process may have: ``rtprio`` (the RLIMIT_RTPRIO soft limit), ``fifo``
    (SCHED_FIFO tried and undone), ``memlock`` (the RLIMIT_MEMLOCK soft limit, bytes)."""
    rt_soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    ml_soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    fifo, why = _fifo_allowed()
    return {"rtprio": rt_soft, "fifo": fifo, "fifo_error": why, "memlock": ml_soft,
            "memlock_unlimited": ml_soft == resource.RLIM_INFINITY}


def lock_memory() -> tuple[bool, str]:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)`` when RLIMIT_MEMLOCK is unlimited; (locked,
    why not). Under a finite limit nothing is locked: with MCL_FUTURE, an allocation
    beyond the limit would fail later instead of paging."""
    ml_soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if ml_soft != resource.RLIM_INFINITY:
        return False, f"RLIMIT_MEMLOCK is {limit_text(ml_soft, size=True)}, not unlimited"
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            return False, os.strerror(ctypes.get_errno())
    except (OSError, AttributeError) as exc:
        return False, str(exc)
    return True, ""


def summary(p: dict, *, locked: tuple[bool, str] | None) -> str:
    """The start's line: real-time scheduling and the memory lock, obtained or not, why,
    and where the right comes from."""
    if p["fifo"]:
        rt = (f"real-time scheduling obtained (RLIMIT_RTPRIO {limit_text(p['rtprio'])}"
              + (", CAP_SYS_NICE" if p["rtprio"] == 0 else "") + ")")
    else:
        rt = (f"real-time scheduling NOT obtained ({p['fifo_error']}; RLIMIT_RTPRIO "
              f"{limit_text(p['rtprio'])}: the unit's LimitRTPRIO=95, or rtprio for the "
              f"audio group in /etc/security/limits.d)")
    if locked is None:
        ml = (f"memory lock not needed (no sound card; RLIMIT_MEMLOCK "
              f"{limit_text(p['memlock'], size=True)})")
    elif locked[0]:
        ml = "memory locked (mlockall)"
    else:
        ml = (f"memory NOT locked ({locked[1]}: the unit's LimitMEMLOCK=infinity, or memlock "
              f"unlimited for the audio group in /etc/security/limits.d)")
    return f"{rt}; {ml}"
