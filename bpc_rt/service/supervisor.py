"""The main thread's side of every real-time run: one loop that control, reproduce
and identify share.

The :class:`Supervisor` drives a backend in ticks of about ``tick_s`` of
stream time and, between ticks, does everything that is not the callback's:

- the run's own bookkeeping (``run.tick``: drain the callback's ring, metrics,
  safety decisions) and, once per second of stream, its log line;
- the OS-facing duties of a :class:`Service`: signals (stop, reload), sd_notify
  (READY=1 once the stream runs, STATUS=, WATCHDOG=1 only while the callback's
  heartbeat moves, STOPPING=1), the status file and the checkpoints in the state
  directory, on the wall clock;
- the stop: fade the outputs out (at most 200 ms of stream), stop the
  stream, write the final checkpoint, let the run write its report.

A run (control, identify, ...) is an object with these members::

    engine                 .callback, .blocks_done(), .mute(), .fade_out(s)
    total_blocks           int, or None to run until stopped
    next_event(k)          blocks until the run must be called at an exact block, or None
    tick(k)                after every advance: drain, metrics, safety
    second(k) -> str|None  once per second of stream: the log line (None: none)
    finished(k) -> bool    the run is over (its blocks ran, or it tripped)
    status() -> dict       the run's part of the status file
    notify_text() -> str   one short line for systemd's STATUS=
    checkpoint() -> (weights, meta) or None
    reload(cfg) -> list of str   apply a new config's live tunables; what changed
    fade_s                 how long the stop's fade-out lasts (<= 0.2 s)

Nothing here runs in the audio thread.
"""

from __future__ import annotations

import gc
import os
import time

from ..errors import BpcError
from ..hoststeal import StealMeter
from .lifecycle import Signals
from .notify import Notifier
from .state import StateDir

__all__ = ["Service", "Supervisor", "StopInfo"]

MAX_FADE_S = 0.2


class Service:
    """The operating system's side of a run: signals, the notify socket, the state dir.

    Parameters
    ----------
    state_dir : path-like or None
        Checkpoints and the status file go here (None: neither).
    keep : int
        Checkpoints kept.
    checkpoint_s : float
        Wall seconds between checkpoints.
    status_s : float
        Wall seconds between status-file writes.
    config_path : path-like or None
        Re-read on SIGHUP.
    env : mapping, optional
        The environment (NOTIFY_SOCKET, WATCHDOG_USEC); default os.environ.
    signals : bool
        Install the signal handlers (main thread only).
    """

    def __init__(self, *, state_dir=None, keep: int = 3, checkpoint_s: float = 60.0,
                 status_s: float = 1.0, config_path=None, env=None, signals: bool = True):
        self.notify = Notifier(env)
        self.state = StateDir(state_dir, keep=keep) if state_dir else None
        self.checkpoint_s = float(checkpoint_s)
        self.status_s = float(status_s)
        self.config_path = config_path
        self._want_signals = signals
        self.signals = Signals()
        self.started_unix = time.time()

    def __enter__(self):
        if self.state is not None:
            self.state.open()
        if self._want_signals:
            self.signals.__enter__()
        return self

    def __exit__(self, *exc):
        self.signals.__exit__(*exc)
        if self.state is not None:
            self.state.close()
        self.notify.close()
        return False


class StopInfo:
    """How a supervised run ended."""

    def __init__(self):
        self.signal: str | None = None       # SIGTERM / SIGINT, if one stopped it
        self.blocks = 0                      # blocks of the run (the stop's fade-out not counted)
        self.wall_s = 0.0                    # wall time of the loop, the fade-out included
        self.stream_blocks = 0               # blocks the callback ran in wall_s (fade-out too)
        self.stop_s = 0.0                    # wall time from the stop request to the end
        # the share of all CPU time the host (a VM's hypervisor) stole over wall_s: the
        # callback's wall times hold it, its CPU times do not (None off Linux)
        self.host_steal_share: float | None = None
        self.checkpoint: str | None = None


class Supervisor:
    """Drive ``backend`` for ``run`` under ``service``; see the module docstring."""

    def __init__(self, backend, run, service: Service, *, tick_s: float = 0.1, log=print,
                 reload=None, paced: bool | None = None):
        self.be = backend
        self.run = run
        self.svc = service
        self.log = log
        self.reload_fn = reload
        fs, B = backend.fs, backend.block
        self.fs, self.B = fs, B
        self.per_s = max(1, int(round(fs / B)))
        self.tick_blocks = max(1, int(round(tick_s * fs / B)))
        # is stream time wall time? (a device, or a paced loopback card)
        self.realtime = paced if paced is not None else getattr(backend, "realtime", True)
        self.info = StopInfo()
        self._failing = {}         # the state directory's writes that fail ("checkpoint", ...)

    # -- the loop --------------------------------------------------------------
    def run_loop(self) -> StopInfo:
        run, be, svc, eng = self.run, self.be, self.svc, self.run.engine
        sig = svc.signals
        sig.emergency = eng.mute
        sig.mute_wait_s = 2.0 * self.B / self.fs + 0.01
        t0 = time.monotonic()
        steal = StealMeter()
        next_status = t0
        next_ckpt = t0 + svc.checkpoint_s
        ping = svc.notify.ping_interval_s
        next_ping = t0
        last_beat = -1
        next_log_wall = t0
        next_gc = t0 + 10.0
        next_second = self.per_s
        ready = False
        tick_wall = self.tick_blocks * self.B / self.fs
        be.start(eng.callback)
        try:
            while True:
                k = eng.blocks_done()
                if sig.stop is not None or run.finished(k):
                    break
                n = self.tick_blocks
                ev = run.next_event(k)
                if ev is not None and ev > 0:
                    n = min(n, ev)
                if run.total_blocks is not None:
                    n = min(n, run.total_blocks - k)
                if n <= 0:
                    break
                be.advance(n, eng.blocks_done, timeout_s=max(0.25, 2.5 * tick_wall))
                k = eng.blocks_done()
                run.tick(k)
                if not ready and k > 0:
                    ready = True
                    svc.notify.ready(run.notify_text())
                while k >= next_second:
                    line = run.second(next_second)
                    now = time.monotonic()
                    finite = run.total_blocks is not None
                    if line and (finite or self.realtime or now >= next_log_wall):
                        self.log(line)
                        next_log_wall = now + 1.0
                    next_second += self.per_s
                now = time.monotonic()
                if ping is not None and now >= next_ping:
                    beat = eng.blocks_done()
                    if beat != last_beat:          # the callback is alive
                        svc.notify.watchdog()
                        last_beat = beat
                        next_ping = now + ping
                    else:
                        next_ping = now + min(ping, 0.1)
                if now >= next_status:
                    self._status(k, "running")
                    next_status = now + svc.status_s
                if svc.state is not None and now >= next_ckpt:
                    self._checkpoint()
                    next_ckpt = now + svc.checkpoint_s
                if sig.take_reload():
                    self._reload()
                if now >= next_gc:                  # gc is paused while a stream runs
                    gc.collect()
                    next_gc = now + 10.0
        except BaseException:
            # a crash in the main thread: outputs to zero before anything else
            eng.mute()
            raise
        finally:
            t_stop = time.monotonic()
            self.info.signal = sig.stop
            self.info.blocks = eng.blocks_done()
            try:
                run.tick(self.info.blocks)       # the last of the run, before the fade
            except Exception:  # noqa: BLE001 - the stop goes on
                pass
            svc.notify.keepalive()               # the stream's end is progress too
            try:
                if sig.stop is not None:
                    svc.notify.stopping(f"stopping on {sig.stop}")
                    self._status(eng.blocks_done(), "stopping")
                self._fade_out()
            finally:
                be.stop()
                svc.notify.keepalive()
            self.info.wall_s = time.monotonic() - t0
            self.info.host_steal_share = steal.share()
            self.info.stream_blocks = eng.blocks_done()
            self.info.stop_s = time.monotonic() - t_stop
        return self.info

    def _fade_out(self) -> None:
        """Fade the control outputs to zero (at most MAX_FADE_S of stream) and play it."""
        eng = self.run.engine
        fade = min(MAX_FADE_S, max(0.0, float(getattr(self.run, "fade_s", 0.05))))
        if hasattr(eng, "hold"):
            eng.hold()          # the weights learnt so far, not those of a fading output
        eng.fade_out(fade)
        n = int(fade * self.fs / self.B) + 2
        try:
            self.be.advance(n, eng.blocks_done, timeout_s=fade + 0.1)
        except BpcError:
            eng.mute()

    def finish(self, *, final_checkpoint: bool = True, extra: dict | None = None) -> bool:
        """After the run wrote its report: the final checkpoint (unless the run saved
        its own) and the status; False when the status could not be written."""
        if final_checkpoint and self.svc.state is not None:
            self._checkpoint()
        return self._status(self.info.blocks, "stopped", extra=extra)

    # -- duties ------------------------------------------------------------------
    def _checkpoint(self) -> None:
        """A checkpoint of the run's weights; a failing disk is said once, not at every
        checkpoint, and the run goes on (the older checkpoints stay)."""
        got = self.run.checkpoint()
        if got is None:
            return
        weights, meta = got
        try:
            p = self.svc.state.save_checkpoint(weights, meta=meta)
        except BpcError as exc:
            if not self._failing.get("checkpoint"):
                self.log(f"WARNING: {exc}; checkpoints stop until the disk takes them again "
                         f"(the run goes on; older checkpoints are kept)")
            self._failing["checkpoint"] = True
            return
        if self._failing.pop("checkpoint", False):
            self.log(f"checkpoints resumed: {p}")
        self.info.checkpoint = str(p)

    def _status(self, k: int, life: str, extra: dict | None = None) -> bool:
        st = self.svc.state
        text = self.run.notify_text()
        if life == "running":
            self.svc.notify.status(text)
        if st is None:
            return
        now = time.time()
        ck_age = None if st.last_checkpoint_t is None else now - st.last_checkpoint_t
        status = {
            "pid": os.getpid(),
            "life": life,
            "updated_unix": now,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(now)),
            "uptime_s": now - self.svc.started_unix,
            "stream_s": k * self.B / self.fs,
            "checkpoint_age_s": ck_age,
            "checkpoint_unix": st.last_checkpoint_t,
            "checkpoint": st.last_checkpoint_path,
            "summary": text,
            "status_s": self.svc.status_s,
            "realtime": self.realtime,
        }
        status.update(self.run.status())
        if life != "running":
            status["mode"] = life if life == "stopped" else "stopping"
        status.update(extra or {})
        try:
            st.write_status(status)
        except OSError as exc:
            if not self._failing.get("status") or life != "running":
                self.log(f"WARNING: status file {st.status_path} not written: "
                         f"{exc.strerror or exc}" + ("; said once while it lasts"
                                                     if life == "running" else ""))
            self._failing["status"] = True
            return False
        if self._failing.pop("status", False) and life == "running":
            self.log(f"status file {st.status_path} written again")
        return True

    def _reload(self) -> None:
        self.svc.notify.reloading()
        try:
            if self.reload_fn is None or self.svc.config_path is None:
                self.log("SIGHUP: no configuration file to re-read (the embedded default "
                         "runs); nothing changed")
                return
            new = self.reload_fn(self.svc.config_path)
            for line in self.run.reload(new):
                self.log(f"SIGHUP: {line}")
        except BpcError as exc:
            self.log(f"SIGHUP: {self.svc.config_path} not applied: {exc}")
        finally:
            self.svc.notify.ready(self.run.notify_text())
