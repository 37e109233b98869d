"""Files that must never be half-written: every write goes to a temporary file
in the same folder, is flushed to disk, and is renamed over the target."""

from __future__ import annotations

import glob
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .jitcache import cache_dir

__all__ = ["atomic_savez", "atomic_write_bytes", "atomic_write_json", "atomic_writer",
           "load_paths", "read_paths", "remove_stale_temporaries", "save_figure", "save_paths",
           "to_jsonable"]


def _umask() -> int:
    """The process's umask (read from /proc where it can be, without changing it)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(path) -> list[Path]:
    """Remove ``.NAME.PID.*.tmp`` beside ``path`` left by a process that is gone (SIGKILL)."""
    path = Path(path)
    gone = []
    try:
        names = list(path.parent.glob(f".{glob.escape(path.name)}.*.tmp"))
    except OSError:
        return gone
    for q in names:
        rest = q.name[len(path.name) + 2:-4]
        pid = rest.split(".", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            try:
                q.unlink()
                gone.append(q)
            except OSError:
                pass
    return gone


class atomic_writer:
    """``with atomic_writer(path) as f: ...`` writes ``path`` whole or not at all.

    The temporary file ``.NAME.PID.XXXX.tmp`` is removed on every exit the
    process survives; one left by a killed process is removed at the next
    write of the same file. The file gets the mode a plain ``open`` would
    give it (0666 less the umask), not mkstemp's 0600.
    """

    def __init__(self, path, mode: str = "wb"):
        self.path = Path(path)
        self.mode = mode

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(self.path)
        fd, self.tmp = tempfile.mkstemp(prefix=f".{self.path.name}.{os.getpid()}.",
                                        suffix=".tmp", dir=self.path.parent)
        try:
            os.fchmod(fd, 0o666 & ~_umask())
            self.f = os.fdopen(fd, self.mode)
        except BaseException:
            os.close(fd)
            os.unlink(self.tmp)
            raise
        return self.f

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                self.f.flush()
                os.fsync(self.f.fileno())
            self.f.close()
            if exc_type is None:
                os.replace(self.tmp, self.path)
        finally:
            if os.path.exists(self.tmp):
                os.unlink(self.tmp)
        return False


def save_figure(fig, path) -> None:
    """Save a matplotlib figure as PNG, atomically."""
    with atomic_writer(path, "wb") as f:
        fig.savefig(f, format="png")


def atomic_savez(path, **arrays) -> None:
    """``numpy.savez`` into ``path``, atomically."""
    with atomic_writer(path, "wb") as f:
        np.savez(f, **arrays)


def atomic_write_bytes(path, data: bytes) -> None:
    with atomic_writer(path, "wb") as f:
        f.write(data)


def cached_array(name: str, key: bytes, compute, *, valid) -> np.ndarray:
    """``compute()``, kept in :func:`cache_dir` as ``{name}-{sha256(key)}.npy``.

    A file that cannot be read, or whose array ``valid(a)`` refuses, is
    recomputed and rewritten (atomically); any failure to read or write the
    cache costs only the computation.
    """
    import hashlib
    import io

    folder = cache_dir()
    path = None if folder is None else folder / f"{name}-{hashlib.sha256(key).hexdigest()[:24]}.npy"
    if path is not None:
        try:
            a = np.load(path, allow_pickle=False)
            if valid(a):
                return a
        except (OSError, ValueError):
            pass
    a = compute()
    if path is not None:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            buf = io.BytesIO()
            np.save(buf, a, allow_pickle=False)
            atomic_write_bytes(path, buf.getvalue())
        except OSError:
            pass
    return a


def to_jsonable(obj):
    """numpy arrays and scalars to plain lists and numbers; NaN and inf to None."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def atomic_write_json(path, obj) -> None:
    text = json.dumps(to_jsonable(obj), indent=1, allow_nan=False)
    atomic_write_bytes(path, (text + "\n").encode("utf-8"))


# --- secondary-path files -----------------------------------------------------

PATHS_FORMAT = "bpc-rt-paths/1"


def save_paths(path, g_hat: np.ndarray, *, fs: float, block: int, meta: dict) -> None:
    """Write a secondary-path model G_hat (M, J, I) and its metadata as .npz, atomically."""
    atomic_savez(path, g_hat=np.asarray(g_hat, dtype=np.float64), fs=float(fs),
                 block=int(block), format=PATHS_FORMAT, meta=json.dumps(to_jsonable(meta)))


#: a path's largest tap outside this range is a unit mistake, not a measurement (a card's
#: digital gain from an output sample to an input sample, both full scale 1, lies far inside)
PATH_PEAK_RANGE = (1e-7, 1e4)
#: the metadata a paths file must hold to be checked against a config
REQUIRED_META = ("fs", "block", "format", "channels", "mic_positions_m", "source_positions_m")


def _not_ours(p: Path, why: str):
    from .errors import PathModelError
    return PathModelError(f"{p}: not a bpc-rt secondary-path file ({why})")


def _g_header(z, p: Path):
    """Shape and dtype of ``g_hat`` from its .npy header, before reading any data."""
    try:
        with z.zip.open("g_hat.npy") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    except Exception as exc:  # noqa: BLE001 - a damaged member: one line, whatever numpy says
        raise _not_ours(p, f"g_hat is not a readable array: {type(exc).__name__}") from None
    return tuple(shape), np.dtype(dtype)


def read_paths(path) -> tuple[np.ndarray, dict]:
    """G_hat and its metadata from a paths file; PathModelError on anything unreadable.

    Never unpickles: a file that holds Python objects is not a paths file. The
    array's header is read first, so a wrong dtype (integers, strings) or a
    size beyond the free memory is refused before any data is loaded.
    """
    from .errors import PathModelError
    from .preflight import available_bytes
    p = Path(path)
    if p.is_dir():
        raise PathModelError(f"{p} is a directory, not a secondary-path file")
    if not p.is_file():
        raise PathModelError(f"{p}: no such secondary-path file (run bpc-rt identify first)")
    try:
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError as exc:
        raise PathModelError(f"{p}: cannot read secondary-path file: {exc.strerror}") from None
    if head != b"PK\x03\x04":
        raise _not_ours(p, "not an .npz archive; cannot read secondary-path file")
    try:
        with np.load(p, allow_pickle=False) as z:
            if "g_hat" not in z.files:
                raise _not_ours(p, "no g_hat")
            shape, dtype = _g_header(z, p)
            if dtype.kind != "f" or dtype.itemsize not in (4, 8):
                raise PathModelError(f"{p}: g_hat is of dtype {dtype}; a secondary-path model "
                                     f"is float32 or float64")
            if len(shape) != 3:
                raise PathModelError(f"{p}: g_hat has shape {shape}, expected "
                                     f"(mics, sources, taps)")
            nbytes = 8.0 * float(np.prod(shape, dtype=np.float64))
            if nbytes > available_bytes()[0] / 2:
                raise PathModelError(f"{p}: g_hat {shape} would take {nbytes / 2**30:.1f} GiB, "
                                     f"more than the free memory allows")
            g = np.array(z["g_hat"], dtype=np.float64)
            meta = {}
            if "meta" in z.files:
                meta = json.loads(str(z["meta"][()]))
                if not isinstance(meta, dict):
                    raise _not_ours(p, "its metadata is not a mapping")
            meta["fs"] = float(z["fs"]) if "fs" in z.files else None
            meta["block"] = int(z["block"]) if "block" in z.files else None
            meta["format"] = str(z["format"]) if "format" in z.files else None
    except PathModelError:
        raise
    except json.JSONDecodeError:
        raise _not_ours(p, "its metadata is not JSON") from None
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign file: say so, in one line
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "pickle" in why.lower():
            why = "it holds Python objects, which bpc-rt never loads"
        raise _not_ours(p, f"cannot read secondary-path file: {why}") from None
    return g, meta


def _differs(a, b, tol) -> float | None:
    """Largest difference of two position arrays, or None when equal within ``tol``."""
    try:
        a = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        return np.inf
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape or not np.isfinite(a).all():
        return np.inf
    d = float(np.abs(a - b).max()) if a.size else 0.0
    return d if d > tol else None


def _compare(meta: dict, g: np.ndarray, plan, geo) -> list[str]:
    problems = []
    if meta.get("fs") is not None and abs(meta["fs"] - plan.fs) > 1e-6:
        problems.append(f"fs {meta['fs']:g} Hz, the config {plan.fs:g} Hz")
    if g.shape[0] != plan.n_mics:
        problems.append(f"{g.shape[0]} mics, the config {plan.n_mics}")
    if g.shape[1] != plan.n_sources:
        problems.append(f"{g.shape[1]} sources, the config {plan.n_sources}")
    if g.shape[2] != plan.path_taps:
        problems.append(f"{g.shape[2]} taps, control.path_taps {plan.path_taps}")
    if meta.get("block") is not None and meta["block"] != plan.block:
        problems.append(f"block {meta['block']}, the config {plan.block} "
                        f"(the I/O latency it holds depends on it)")
    if geo is not None:
        for key, ours, what in (("mic_positions_m", geo.mics, "microphone"),
                                ("source_positions_m", geo.sources, "source")):
            if key in meta:
                d = _differs(meta[key], ours, 1e-3)
                if d is not None:
                    problems.append(f"another {what} geometry ("
                                    + ("other counts" if not np.isfinite(d)
                                       else f"positions differ by up to {d:.3g} m") + ")")
    if "channels" in meta and hasattr(plan, "describe"):
        mine, theirs = plan.describe(), meta["channels"]
        for side in ("inputs", "outputs"):
            for role, chans in mine.get(side, {}).items():
                other = (theirs.get(side) or {}).get(role) if isinstance(theirs, dict) else None
                if other != chans:
                    problems.append(f"audio.{side}.{role} {_short(other)}, the config "
                                    f"{_short(chans)}")
    return problems


def _short(v) -> str:
    text = json.dumps(v)
    return text if len(text) <= 40 else text[:36] + " ..."


def load_paths(path, *, plan, geo=None, trust: bool = False,
               accept_weak: bool = False) -> np.ndarray:
    """G_hat (M, J, I) from a paths file, checked against the run's plan and geometry.

    Every stored fact (fs, block, counts, taps, mic and source positions,
    channel maps) is compared with the config and the differences named in
    one line. A file without that metadata is refused unless ``trust``; one
    that ``identify`` marked weak (paths below their gates) unless
    ``accept_weak``. The model itself must be finite, not all zero, of a
    sane scale, and its main peaks inside its taps.
    """
    from .errors import PathModelError
    g, meta = read_paths(path)
    p = Path(path)
    problems = _compare(meta, g, plan, geo)
    if problems:
        raise PathModelError(f"{p} does not fit this config: " + "; ".join(problems))
    missing = [k for k in REQUIRED_META if meta.get(k) is None]
    if missing and not trust:
        raise PathModelError(f"{p} lacks the metadata to check it against the config "
                             f"({', '.join(missing)}): not written by bpc-rt identify; "
                             f"pass --trust-paths to use it unchecked")
    if not np.isfinite(g).all():
        raise PathModelError(f"{p}: g_hat holds NaN or inf")
    peak = float(np.abs(g).max()) if g.size else 0.0
    if peak == 0.0:
        raise PathModelError(f"{p}: g_hat is all zero (no path was measured)")
    lo, hi = PATH_PEAK_RANGE
    if not lo <= peak <= hi:
        raise PathModelError(f"{p}: g_hat's largest tap is {peak:.3g}, outside "
                             f"[{lo:g}, {hi:g}]: a unit or scaling mistake, not a measurement")
    energy = np.sum(g * g, axis=-1)
    live = energy > 1e-6 * energy.max()
    late = int(np.argmax(np.abs(g), axis=-1)[live].max())
    if late + 2 > g.shape[-1]:
        raise PathModelError(f"{p}: a path's main peak is at tap {late} of {g.shape[-1]}: "
                             f"the responses are cut; raise control.path_taps and identify "
                             f"again")
    weak = meta.get("weak")
    if weak and not accept_weak:
        raise PathModelError(f"{p}: identify marked these paths weak ({weak}); identify "
                             f"again, or pass --accept-weak-paths to control with them")
    return g
