"""Start and stop a private JACK server (dummy backend) for tests and simulation.

``JackServer`` runs ``jackd -n NAME -d dummy -r FS -p PERIOD -C NC -P NP`` as
a child process: a real audio server with ``NC`` capture and ``NP`` playback
"system" ports and no sound card, paced by the system clock.  Clients find
it through ``JACK_DEFAULT_SERVER=NAME`` (see ``jack_env``); PortAudio (and
so ``sounddevice``) reads that variable once, when it initializes, i.e. when
``sounddevice`` is imported, so set it before the import, or in the
environment of a child process.

Pitfalls found on Debian's jackd2 1.9.21 (all handled or documented here):

* ``jack_wait -c`` exits 0 whether or not the server runs; it prints
  ``running`` / ``not running``.  Readiness is polled by parsing that.
* Realtime: jackd defaults to ``--realtime``.  Without ``CAP_SYS_NICE`` (the
  default in Docker, even as root) or an RLIMIT_RTPRIO > 0 it prints
  ``Cannot use real-time scheduling (RR/10) (1: Operation not permitted)`` and
  goes on without it.  ``realtime=None`` (default) asks for realtime only
  when the process has one of the two, else passes ``--no-realtime``.
* ``--no-mlock`` is a JACK1 option; jackd2 needs nothing for memory locking.
* ``/dev/shm``: jackd2 keeps its engine segment there; its size grows with
  ``--port-max`` (about 107 MB at the default of 2048 ports, 55 MB at 512,
  47 MB at 256, measured), more than Docker's default 64 MB ``/dev/shm``
  with the default, so ``port_max`` defaults to 256 (this project needs
  34 + 31 system, 65 plant and 65 controller ports).  A jackd killed with
  SIGKILL leaves its segment, socket and semaphores behind; a later server
  of the same name starts anyway (measured), and a clean stop removes them.
* libjack starts a server by itself when a client opens one that is not
  running, unless the client passes JackNoStartServer or the environment
  has ``JACK_NO_START_SERVER``; ``jack_env`` sets it.  (PortAudio passes the
  flag; ``jack.Client`` does not by default: pass ``no_start_server=True``.)
* Running as root is fine; ``JACK_PROMISCUOUS_SERVER`` is only needed when
  clients of other users must share the server.
"""

from __future__ import annotations

import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
import weakref

from bpc_rt.errors import DeviceError

__all__ = ["JackServer", "jack_env", "server_running", "unique_server_name"]

_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,60}$")
_CAP_SYS_NICE = 23


def unique_server_name(prefix: str = "bpc") -> str:
    """A server name no other process will pick: ``PREFIX<pid>_<random>``."""
    return f"{prefix}{os.getpid()}_{uuid.uuid4().hex[:8]}"


def jack_env(name: str, base=None) -> dict:
    """Environment for a child process that must use the JACK server ``name``.

    Copies ``base`` (default ``os.environ``), sets ``JACK_DEFAULT_SERVER`` and
    ``JACK_NO_START_SERVER=1`` (so that a client never starts a server of its
    own when this one is gone).
    """
    env = dict(os.environ if base is None else base)
    env["JACK_DEFAULT_SERVER"] = name
    env["JACK_NO_START_SERVER"] = "1"
    return env


def server_running(name: str, jack_wait: str | None = None) -> bool:
    """True if a JACK server called ``name`` accepts clients right now."""
    jack_wait = jack_wait or shutil.which("jack_wait")
    if jack_wait:
        try:
            res = subprocess.run([jack_wait, "-s", name, "-c"], capture_output=True,
                                 text=True, timeout=10, env=jack_env(name))
        except (OSError, subprocess.TimeoutExpired):
            return False
        return res.stdout.strip().splitlines()[-1:] == ["running"]
    try:
        import jack
    except ImportError as exc:
        raise DeviceError("cannot probe JACK servers: neither jack_wait (Debian package "
                          "jackd2) nor the JACK-Client Python package is installed") from exc
    try:
        client = jack.Client("bpc_probe", servername=name, no_start_server=True)
    except jack.JackOpenError:
        return False
    client.close()
    return True


def _realtime_allowed() -> bool:
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if soft == resource.RLIM_INFINITY or soft > 0:
        return True
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> _CAP_SYS_NICE & 1)
    except OSError:
        pass
    return False


def _die_with_parent():  # runs in the child between fork and exec
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # best effort, Linux only
        pass


def _reap(proc):
    """Stop a jackd that its JackServer forgot (garbage or interpreter exit)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(3)
        except subprocess.TimeoutExpired:
            proc.kill()
            try:
                proc.wait(3)
            except subprocess.TimeoutExpired:
                pass


class JackServer:
    """A private ``jackd`` with the dummy backend, as a context manager.

    >>> with JackServer(unique_server_name()) as srv:      # doctest: +SKIP
    ...     subprocess.run([...], env=srv.env())

    Parameters
    ----------
    name : str
        Server name (``jackd -n``); letters, digits, ``_.-``.  Use
        ``unique_server_name()`` so that tests never meet a user's server.
    fs, period : int
        Sample rate and frames per period.
    n_capture, n_playback : int
        Number of ``system:capture_*`` and ``system:playback_*`` ports.
    realtime : bool or None
        Ask jackd for realtime scheduling; None: only if the process may.
    port_max : int
        ``jackd --port-max``; sets the size of the /dev/shm segment.
    timeout : float
        Seconds to wait for the server to accept clients.
    jackd : str
        The jackd executable.
    extra_args : sequence of str
        More server options, placed before ``-d dummy``.
    """

    def __init__(self, name: str, fs: int = 2048, period: int = 32, n_capture: int = 34,
                 n_playback: int = 31, *, realtime: bool | None = None, port_max: int = 256,
                 timeout: float = 10.0, jackd: str = "jackd", extra_args=()):
        if not _NAME_RE.match(name or ""):
            raise ValueError(f"bad JACK server name {name!r}: use 1-60 of [A-Za-z0-9_.-]")
        if min(int(fs), int(period), int(n_capture) + 1, int(n_playback) + 1) < 1:
            raise ValueError(f"bad JACK server parameters fs={fs} period={period} "
                             f"n_capture={n_capture} n_playback={n_playback}")
        self.name = name
        self.fs = int(fs)
        self.period = int(period)
        self.n_capture = int(n_capture)
        self.n_playback = int(n_playback)
        self.realtime = _realtime_allowed() if realtime is None else bool(realtime)
        self.port_max = int(port_max)
        self.timeout = float(timeout)
        self.jackd = jackd
        self.extra_args = list(extra_args)
        self.proc: subprocess.Popen | None = None
        self._log = None
        self._finalizer = None

    @property
    def args(self) -> list[str]:
        """The jackd command line."""
        return [self.jackd, "-n", self.name, "--realtime" if self.realtime else "--no-realtime",
                "--port-max", str(self.port_max), *self.extra_args,
                "-d", "dummy", "-r", str(self.fs), "-p", str(self.period),
                "-C", str(self.n_capture), "-P", str(self.n_playback)]

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def env(self, base=None) -> dict:
        """Environment for child processes that must use this server."""
        return jack_env(self.name, base)

    def log_tail(self, n_lines: int = 20) -> str:
        """The last lines jackd printed (stdout and stderr)."""
        if self._log is None:
            return ""
        try:
            with open(self._log.name, errors="replace") as fh:
                return "".join(fh.readlines()[-n_lines:]).strip()
        except OSError:
            return ""

    def _fail(self, what: str):
        tail = self.log_tail()
        self.stop()
        raise DeviceError(f"jackd ({' '.join(self.args)}) {what}"
                          + (f"; its last output:\n{tail}" if tail else ""))

    def start(self) -> JackServer:
        """Start jackd and wait until it accepts clients; DeviceError if not."""
        if self.running:
            return self
        exe = shutil.which(self.jackd)
        if exe is None:
            raise DeviceError(f"{self.jackd!r} not found: install the JACK server "
                              "(Debian/Ubuntu: apt-get install jackd2)")
        if not os.path.isdir("/dev/shm") or not os.access("/dev/shm", os.W_OK):
            raise DeviceError("jackd needs a writable /dev/shm (tmpfs); it is missing or "
                              "read-only here")
        if server_running(self.name):
            raise DeviceError(f"a JACK server named {self.name!r} is already running")
        self._log = tempfile.NamedTemporaryFile(prefix=f"jackd-{self.name}-", suffix=".log",
                                                delete=False)
        env = dict(os.environ)
        env.pop("JACK_DEFAULT_SERVER", None)
        try:
            self.proc = subprocess.Popen(
                [exe, *self.args[1:]], stdin=subprocess.DEVNULL, stdout=self._log,
                stderr=subprocess.STDOUT, env=env, start_new_session=True,
                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        except OSError as exc:
            raise DeviceError(f"cannot run {exe}: {exc}") from exc
        self._finalizer = weakref.finalize(self, _reap, self.proc)
        deadline = time.monotonic() + self.timeout
        while True:
            if self.proc.poll() is not None:
                self._fail(f"exited with status {self.proc.returncode} while starting")
            if server_running(self.name):
                return self
            if time.monotonic() > deadline:
                self._fail(f"did not accept clients within {self.timeout:g} s")
            time.sleep(0.05)

    def stop(self, timeout: float = 5.0) -> int | None:
        """Stop jackd (SIGTERM, then SIGKILL after ``timeout`` s); its exit status."""
        proc, self.proc = self.proc, None
        rc = None
        if proc is not None:
            if proc.poll() is None:
                try:
                    proc.terminate()
                    rc = proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    rc = proc.wait(timeout)
            else:
                rc = proc.returncode
        if self._finalizer is not None:
            self._finalizer.detach()
            self._finalizer = None
        if self._log is not None:
            self._log.close()
        return rc

    def cleanup_log(self) -> None:
        """Delete jackd's log file (kept after stop so that it can be read)."""
        if self._log is not None:
            try:
                os.unlink(self._log.name)
            except OSError:
                pass
            self._log = None

    def __enter__(self) -> JackServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
        self.cleanup_log()

    def __repr__(self) -> str:
        state = "running" if self.running else "stopped"
        return f"JackServer({self.name!r}, fs={self.fs}, period={self.period}, {state})"
