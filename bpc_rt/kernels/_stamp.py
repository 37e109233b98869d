"""The source stamp that keys numba's disk cache on files a jitted function inlines.

numba's cache checks only the file a function is defined in; code inlined from
other files (another module's ``@njit(inline=...)`` helpers, intrinsics) does
not invalidate it. numba does hash a function's closure cells into its cache
key, so the kernels that inline code from other files close over
:func:`files_stamp` of those files: an edit of any of them recompiles them, and
otherwise they load from the cache (an int cell pickles the same in every
process; a dispatcher in a cell does not).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["files_stamp"]


def files_stamp(*paths) -> int:
    """A 62-bit hash of the files' bytes, in order."""
    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).read_bytes())
    return int(h.hexdigest()[:15], 16)
