"""numba kernels of bpc-rt: functions over caller-owned arrays, no classes, no config.

Importing this package (which importing any of its modules does) prepares
numba before any jitted function exists: a writable cache folder
(:mod:`bpc_rt.jitcache`) and, on AVX-512 CPUs, 512-bit vectors
(:mod:`bpc_rt.kernels._simd`). Every module of bpc-rt that defines a jitted
function therefore imports from this package before its first ``@njit``;
nothing else in bpc-rt imports numba, so ``import bpc_rt`` and the light
commands (status, devices, config validate) load no kernel.

Import-order rule: :mod:`bpc_rt.jitcache` and :mod:`._simd` are the only
code that writes numba's configuration (the cache folder, the CPU feature
string), and both must run before the first ``@njit`` decoration in the
process; this ``__init__`` runs them first. The kernels import nothing of
bpc-rt outside this package but :mod:`bpc_rt.jitcache` (here). The
hand-written LLVM IR is all in :mod:`._llvm`, which checks the numba and
llvmlite versions it supports.
"""

from ..jitcache import ensure as _ensure_cache
from ._simd import configure as _configure
from ._simd import simd_status

_ensure_cache()
_configure()

__all__ = ["simd_status"]
