"""numba kernels of bpc-rt: functions over caller-owned arrays, no classes, no config.

Importing this package first lets numba use 512-bit vectors on AVX-512 CPUs
(see :mod:`bpc_rt.kernels._simd`); it must therefore be imported before any
other module defines a jitted function.
"""

from ._simd import configure as _configure
from ._simd import simd_status

_configure()

from .fxlms import (  # noqa: E402
    fxlms_block,
    par_block,
    par_end,
    par_wait,
    pause_loop,
    worker_loop,
)

__all__ = ["fxlms_block", "par_block", "par_end", "par_wait", "pause_loop", "worker_loop",
           "simd_status"]
