"""Files that must never be half-written: every write goes to a temporary file
in the same folder, is flushed to disk, and is renamed over the target."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["atomic_savez", "atomic_write_bytes", "atomic_write_json", "atomic_writer",
           "load_paths", "read_paths", "save_figure", "save_paths", "to_jsonable"]


class atomic_writer:
    """``with atomic_writer(path) as f: ...`` writes ``path`` whole or not at all."""

    def __init__(self, path, mode: str = "wb"):
        self.path = Path(path)
        self.mode = mode

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self.tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp",
                                        dir=self.path.parent)
        self.f = os.fdopen(fd, self.mode)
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


def read_paths(path) -> tuple[np.ndarray, dict]:
    """G_hat and its metadata from a paths file; PathModelError on anything unreadable."""
    from .errors import PathModelError
    p = Path(path)
    if not p.is_file():
        raise PathModelError(f"{p}: no such secondary-path file (run bpc-rt identify first)")
    try:
        with np.load(p, allow_pickle=False) as z:
            if "g_hat" not in z.files:
                raise PathModelError(f"{p}: not a bpc-rt secondary-path file (no g_hat)")
            g = np.array(z["g_hat"])
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
            meta["fs"] = float(z["fs"]) if "fs" in z.files else None
            meta["block"] = int(z["block"]) if "block" in z.files else None
            meta["format"] = str(z["format"]) if "format" in z.files else None
    except PathModelError:
        raise
    except Exception as exc:  # a damaged or foreign file: say so, in one line
        raise PathModelError(f"{p}: cannot read secondary-path file: {exc}") from None
    return g, meta


def load_paths(path, *, plan, geo=None) -> np.ndarray:
    """G_hat (M, J, I) from a paths file, checked against the run's plan and geometry."""
    from .errors import PathModelError
    g, meta = read_paths(path)
    p = Path(path)
    if g.ndim != 3:
        raise PathModelError(f"{p}: g_hat has shape {g.shape}, expected (mics, sources, taps)")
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
    if geo is not None and "mic_positions_m" in meta:
        mp = np.asarray(meta["mic_positions_m"], dtype=float)
        if mp.shape != geo.mics.shape or np.abs(mp - geo.mics).max() > 1e-3:
            problems.append("another microphone geometry")
    if problems:
        raise PathModelError(f"{p} does not fit this config: " + "; ".join(problems))
    if not np.isfinite(g).all():
        raise PathModelError(f"{p}: g_hat holds NaN or inf")
    return g
