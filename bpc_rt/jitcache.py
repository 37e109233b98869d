"""numba's on-disk cache folder, chosen before the first kernel is decorated.

numba decides at decoration where a ``cache=True`` function keeps its compiled
code, and raises ``RuntimeError: cannot cache function ...: no locator
available`` when it finds nowhere to write (a service user with no home, a
read-only install). :func:`ensure` runs first, once per process:

* ``$NUMBA_CACHE_DIR`` set and writable: numba uses it (the unit's
  ``CacheDirectory=``);
* unset: bpc-rt's cache folder (:func:`cache_dir`, e.g.
  ``~/.cache/bpc-rt/numba``) when it is writable;
* otherwise a temporary folder, removed at exit (:func:`cleanup`): the kernels
  compile at every start, and one line on stderr says so and why.

numba writes into a subfolder of that folder named by :func:`source_hash`, a
short hash of the bytes of every file of :mod:`bpc_rt.kernels` (every source
that defines jitted code or is inlined into it: helpers, intrinsics). numba's
own cache index checks only the file a function is defined in; keyed on all of
them, an edit of any kernel file compiles afresh, and nothing else needs to
track which file inlines which.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

__all__ = ["cache_dir", "choose", "ensure", "cleanup", "cache_state", "source_hash"]

_STATE: dict = {}
_HASH: list = []
_KERNELS = Path(__file__).with_name("kernels")


def cache_dir() -> Path | None:
    """bpc-rt's per-user cache folder: ``$BPC_RT_CACHE_DIR``, systemd's
    ``$CACHE_DIRECTORY``, ``$XDG_CACHE_HOME/bpc-rt`` or ``~/.cache/bpc-rt``
    (None when there is no home to put it in)."""
    for var, sub in (("BPC_RT_CACHE_DIR", ""), ("CACHE_DIRECTORY", ""),
                     ("XDG_CACHE_HOME", "bpc-rt")):
        v = os.environ.get(var)
        if v:
            return Path(v.split(":")[0]) / sub
    home = Path.home() if "HOME" in os.environ else None
    return None if home is None else home / ".cache" / "bpc-rt"


def source_hash() -> str:
    """12 hex digits of a SHA-256 over the names and bytes of ``bpc_rt/kernels/*.py``
    (computed once per process)."""
    if not _HASH:
        h = hashlib.sha256()
        for f in sorted(_KERNELS.glob("*.py")):
            h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
        _HASH.append(h.hexdigest()[:12])
    return _HASH[0]


def _keyed(folder: Path) -> Path:
    """``folder``'s subfolder for these kernel sources; a folder that already is one
    (a child process inherits its parent's ``NUMBA_CACHE_DIR``) stands for its parent."""
    if folder.name.startswith("src-"):
        folder = folder.parent
    return folder / f"src-{source_hash()}"


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(folder, os.W_OK | os.X_OK)


def choose() -> tuple[Path | None, bool, str | None]:
    """(folder, persistent, why not) as :func:`ensure` would choose, with no effect but
    making the folder: None and False when no writable folder is found."""
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given:
        folder, why = Path(given), f"NUMBA_CACHE_DIR={given} is not writable"
    else:
        base = cache_dir()
        folder = None if base is None else base / "numba"
        why = ("no cache folder (no $HOME, $XDG_CACHE_HOME or $BPC_RT_CACHE_DIR)"
               if folder is None else f"{folder} is not writable")
    if folder is not None and _writable(folder):
        return folder, True, None
    return folder, False, why


def ensure(stream=None) -> dict:
    """Point numba at a writable cache folder's subfolder for these kernel sources (before
    numba decorates anything); return ``{"dir", "base", "persistent", "why",
    "source_hash"}``."""
    if _STATE:
        return _STATE
    folder, persistent, why = choose()
    base = folder
    if not persistent:
        base = Path(tempfile.mkdtemp(prefix="bpc-rt-numba-"))
        print(f"numba cache: {why}; compiling into a temporary folder this time (tens of "
              f"seconds at every start; set NUMBA_CACHE_DIR to a writable folder to keep "
              f"the compiled kernels)", file=stream or sys.stderr, flush=True)
    folder = _keyed(base)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:                  # numba says so itself when it cannot write there
        pass
    # the variable itself: numba re-reads it when the environment changes
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    if "numba" in sys.modules:       # imported before us: its config has read the variable
        import numba
        numba.config.CACHE_DIR = str(folder)
    _STATE.update(dir=str(folder), base=str(base), persistent=persistent, why=why,
                  source_hash=source_hash())
    return _STATE


def cache_state() -> dict:
    """What :func:`ensure` chose (empty before it ran)."""
    return dict(_STATE)


def cleanup() -> None:
    """Remove the temporary cache folder, if :func:`ensure` made one."""
    if _STATE and not _STATE["persistent"]:
        shutil.rmtree(_STATE["base"], ignore_errors=True)
