"""The state directory of a controller: checkpoints of the weights and a status file.

Layout of ``DIR``::

    DIR/lock                         held (flock) by the running controller
    DIR/status.json                  rewritten atomically about once a second
    DIR/checkpoints/ckpt-00000042.npz  the last ``keep`` checkpoints

A checkpoint is written to a temporary file in the same folder, flushed and
fsync'ed, renamed over its name, and the folder is fsync'ed, so a crash at
any moment leaves the previous checkpoints whole and the newest one either
whole or absent. Temporary files of a process that died are removed when
the folder is next opened.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from ..errors import BpcError
from ..store import atomic_write_bytes, atomic_write_json, to_jsonable

__all__ = ["CheckpointMismatch", "StateDir", "config_digest", "file_sha256", "array_sha256",
           "load_checkpoint", "read_status", "CKPT_FORMAT", "identify_digest",
           "read_identify_record", "write_identify_record", "IDENTIFY_RECORD"]

#: the state directory's record of the last identification (see :func:`identify_digest`)
IDENTIFY_RECORD = "identify.json"

CKPT_FORMAT = "bpc-rt-checkpoint/1"

# tunables and run bookkeeping: they may differ between a checkpoint and the run
# that loads it (everything else in the config must match)
_DIGEST_EXCLUDE = {
    ("mode",), ("service",), ("identify",), ("simulate",),
    ("control", "paths"), ("control", "duration_s"), ("control", "off_s"),
    ("control", "fade_s"), ("control", "measure_s"), ("control", "step"),
    ("control", "leakage"), ("control", "output_limit"), ("control", "divergence_db"),
    ("control", "safety"), ("control", "eps_rel"),
    ("loopback", "paced"), ("loopback", "faults"),
}


class CheckpointMismatch(BpcError):
    """No checkpoint in the state directory fits this config and paths file."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _strip(tree, prefix=()):
    if not isinstance(tree, dict):
        return tree
    return {k: _strip(v, prefix + (k,)) for k, v in sorted(tree.items())
            if prefix + (k,) not in _DIGEST_EXCLUDE}


def config_digest(cfg) -> str:
    """sha256 of what in ``cfg`` gives the weights their meaning (not the tunables)."""
    from ..config import to_plain
    plain = _strip(to_jsonable(to_plain(cfg)))
    text = json.dumps(plain, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


# what an identification's result depends on: a change in any of these asks for a new one
_IDENTIFY_KEYS = ("fs", "geometry", "acoustics", "audio", "loopback", "identify")


def identify_digest(cfg) -> str:
    """sha256 of what identification's paths depend on (the set-up, the excitation,
    ``control.path_taps``), not of the control settings or the mode."""
    from ..config import to_plain
    plain = to_jsonable(to_plain(cfg))
    sub = {k: plain.get(k) for k in _IDENTIFY_KEYS}
    sub["path_taps"] = plain["control"]["path_taps"]
    text = json.dumps(sub, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def read_identify_record(state_dir) -> dict | None:
    """The state directory's record of its last identification, or None (none, or not
    readable: then it is as if none had run)."""
    try:
        return json.loads((Path(state_dir) / IDENTIFY_RECORD).read_text())
    except (OSError, ValueError):
        return None


def write_identify_record(state_dir, record: dict) -> None:
    atomic_write_json(Path(state_dir) / IDENTIFY_RECORD, record)


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def array_sha256(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a, dtype=np.float64)
    return hashlib.sha256(a.tobytes()).hexdigest()


def load_checkpoint(path) -> dict:
    """A checkpoint file's weights and metadata; BpcError if it is not one."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            if str(z["format"]) != CKPT_FORMAT:
                raise ValueError(f"format {z['format']}")
            out = json.loads(str(z["meta"]))
            out["weights"] = np.array(z["weights"], dtype=np.float64)
    except BpcError:
        raise
    except Exception as exc:  # damaged or foreign: one line
        raise BpcError(f"{p}: not a readable bpc-rt checkpoint ({exc})") from None
    out["path"] = str(p)
    return out


#: outcomes whose weights are never a warm start
BAD_OUTCOMES = ("tripped", "diverged", "degrading")


def _bad_record(ck: dict) -> str | None:
    """Why a checkpoint's own record rules it out as a warm start, or None."""
    if ck.get("outcome") in BAD_OUTCOMES:
        return f"its run ended {ck['outcome']}"
    a = ck.get("mean_attenuation_mics_db")
    if a is not None and not a > 0.0:
        return f"its recorded attenuation is {a:.1f} dB (louder than control off)"
    return None


class StateDir:
    """A controller's state directory, locked for the life of the run.

    Parameters
    ----------
    path : path-like
    keep : int
        Checkpoints kept (older ones are removed after each write).
    """

    def __init__(self, path, *, keep: int = 3):
        self.path = Path(path)
        self.keep = max(1, int(keep))
        self.ckpt_dir = self.path / "checkpoints"
        self.status_path = self.path / "status.json"
        self._lock_fd = None
        self.seq = 0
        self.last_checkpoint_t: float | None = None
        self.last_checkpoint_path: str | None = None

    # -- life ------------------------------------------------------------------
    def open(self) -> StateDir:
        """Lock the directory (``flock`` on its own descriptor: no file deleted or made
        inside it can release the lock) and tidy what a killed process left."""
        try:
            self.ckpt_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as exc:
            raise BpcError(f"state directory {self.path}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            other = "?"
            with contextlib.suppress(OSError):
                other = (self.path / "lock").read_text().strip() or "?"
            raise BpcError(f"state directory {self.path} is in use by another bpc-rt "
                           f"(pid {other})") from None
        self._lock_fd = fd
        # who holds it, for the message above (the lock is the directory's, not this file's;
        # a full or read-only disk only loses the name)
        with contextlib.suppress(OSError):
            atomic_write_bytes(self.path / "lock", f"{os.getpid()}\n".encode())
        for tmp in self.ckpt_dir.glob(".*.tmp"):      # left by a process that died
            with contextlib.suppress(OSError):
                tmp.unlink()
        existing = self.checkpoints()
        self.seq = (int(existing[-1].stem.split("-")[-1]) if existing else 0)
        return self

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
        return False

    # -- checkpoints -----------------------------------------------------------
    def checkpoints(self) -> list[Path]:
        """Checkpoint files, oldest first."""
        return sorted(self.ckpt_dir.glob("ckpt-*.npz"))

    def save_checkpoint(self, weights: np.ndarray, *, meta: dict) -> Path:
        """Write the next checkpoint durably; prune to the last ``keep``."""
        self.seq += 1
        path = self.ckpt_dir / f"ckpt-{self.seq:08d}.npz"
        full = dict(meta, seq=self.seq, time=time.time(),
                    date=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        tmp = self.ckpt_dir / f".{path.name}.{os.getpid()}.tmp"
        try:
            with open(tmp, "wb") as f:
                np.savez(f, weights=np.asarray(weights, dtype=np.float64),
                         format=CKPT_FORMAT, meta=json.dumps(to_jsonable(full)))
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
            _fsync_dir(self.ckpt_dir)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise BpcError(f"checkpoint {path}: {exc.strerror}") from None
        for old in self.checkpoints()[:-self.keep]:
            with contextlib.suppress(OSError):
                old.unlink()
        self.last_checkpoint_t = time.time()
        self.last_checkpoint_path = str(path)
        return path

    def newest_matching(self, *, config_digest: str, paths_sha256: str,
                        log=None) -> dict | None:
        """The newest checkpoint whose config digest and paths checksum match, and whose
        run had not gone wrong (its outcome tripped, diverged or degrading, or its
        recorded attenuation below zero: such weights are never a warm start).

        Each checkpoint passed over for damage or a bad record is named through
        ``log`` (one line each); when those are all there is, None (start from zero
        weights). Raises CheckpointMismatch naming why the newest one does not fit
        when one was made for another configuration or paths file (or there is none).
        """
        log = log or (lambda s: None)
        files = self.checkpoints()
        if not files:
            raise CheckpointMismatch(f"--warm-start: no checkpoint in {self.ckpt_dir}")
        mismatch = None
        for p in reversed(files):
            try:
                ck = load_checkpoint(p)
            except BpcError as exc:
                log(f"warm start: skipped {exc}")
                continue
            why = []
            if ck.get("config_digest") != config_digest:
                why.append("another configuration (geometry, channels, filter sizes or "
                           "signal differ)")
            if ck.get("paths_sha256") != paths_sha256:
                why.append(f"another secondary-path model ({ck.get('paths', '?')})")
            if why:
                mismatch = mismatch or f"{p.name} was made with " + " and ".join(why)
                continue
            bad = _bad_record(ck)
            if bad:
                log(f"warm start: skipped {p.name}: {bad}")
                continue
            return ck
        if mismatch is None:
            return None
        raise CheckpointMismatch(f"--warm-start: no checkpoint in {self.ckpt_dir} fits this "
                                 f"run: {mismatch}; nothing started (remove the state "
                                 f"directory's checkpoints, or run without --warm-start)")

    # -- status ----------------------------------------------------------------
    def write_status(self, status: dict) -> None:
        atomic_write_json(self.status_path, status)


def read_status(state_dir) -> tuple[dict, float]:
    """(status dict, age in seconds) from a state directory; BpcError if there is none."""
    p = Path(state_dir) / "status.json"
    try:
        st = json.loads(p.read_text())
    except FileNotFoundError:
        raise BpcError(f"no status in {state_dir} (is bpc-rt running with --state-dir "
                       f"{state_dir}?)") from None
    except (OSError, ValueError) as exc:
        raise BpcError(f"{p}: cannot read the status: {exc}") from None
    age = time.time() - float(st.get("updated_unix", 0.0))
    return st, age
