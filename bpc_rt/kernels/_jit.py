"""The options every kernel is compiled with.

``_nrt=False`` is numba's one private option in bpc-rt (numba is pinned to the
minor version tested, see :mod:`bpc_rt.kernels._llvm`): a kernel called from
Python then wraps no array argument in a reference-counted meminfo (a malloc
each, in the audio callback; docs/perf.md), and numba refuses to compile a
kernel that would allocate.
"""

#: Every kernel: cached on disk, without the GIL, with no runtime allocation.
KERNEL = dict(cache=True, nogil=True, _nrt=False)
#: The arithmetic kernels: re-association and fused multiply-adds allowed, no
#: signed zeros, numpy's errors (no division check).
FAST = dict(KERNEL, fastmath={"reassoc", "contract", "nsz"}, error_model="numpy")
