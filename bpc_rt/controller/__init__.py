"""The FXLMS controllers: the Python face of :mod:`bpc_rt.kernels`.

* :mod:`.base`: the checks and API every variant shares, :class:`BlockError`;
* :mod:`.time_domain`: :class:`FxlmsController`, variants ``sample`` and
  ``block``, serial or parallel (worker threads in :mod:`.pool`);
* :mod:`.fd`: :class:`FdBlockController`, variant ``fd-block`` (by FFTs);
* :mod:`.factory`: :func:`make_controller` (the class by variant) and
  :func:`warm_up`;
* :mod:`.sizing`: sizes, layouts and group checks, no kernel.

``from bpc_rt.controller import X`` works for every public name. The sizing
and the base load eagerly; the names that need a kernel load their module on
first use (PEP 562), so that sizing a controller (``bpc-rt config
validate``, the preflight) imports no numba.
"""

from .base import BlockError, ControllerBase
from .sizing import (PARALLEL_MIN_MACS, RING_BLOCKS, fd_macs_per_block, fd_sizes, work_per_block,
                     working_set_bytes)

_LAZY = {
    "FxlmsController": "time_domain", "FdBlockController": "fd",
    "make_controller": "factory", "warm_up": "factory", "VARIANTS": "factory",
}

__all__ = ["BlockError", "ControllerBase", "FdBlockController", "FxlmsController",
           "PARALLEL_MIN_MACS", "RING_BLOCKS", "VARIANTS", "fd_macs_per_block", "fd_sizes",
           "make_controller", "warm_up", "work_per_block", "working_set_bytes"]


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
