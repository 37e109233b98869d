"""Let numba's LLVM use full-width (512-bit) vectors on AVX-512 CPUs.

LLVM tunes Intel AVX-512 CPUs (Skylake-SP and later, including Ice Lake,
Rocket Lake and Sapphire Rapids) with ``prefer-256-bit``: its vectorisers then
emit 256-bit code only, which halves the floating-point peak of the kernels
here compared with the matrix product of the BLAS they are measured against.
Adding ``-prefer-256-bit`` to numba's CPU feature string lifts that
preference; it changes no ISA and no result, only the vector width LLVM picks.

numba reads the feature string once, when it creates its code generator, which
happens at the first ``@njit`` decoration in the process. :func:`configure`
must therefore run before any jitted function is defined; ``bpc_rt.kernels``
calls it on import. It does nothing when

* ``NUMBA_CPU_FEATURES`` (or ``NUMBA_CPU_NAME``) is set by the user,
* ``BPC_RT_WIDE_VECTORS=0`` is set in the environment,
* the CPU has no AVX-512F,
* numba's code generator already exists (something jitted earlier): the
  kernels then still work, with 256-bit vectors.

numba keys its on-disk cache on the feature string, so code compiled with and
without the tweak never mixes.
"""

import os

_STATE = {"applied": False, "reason": "not run"}


def _codegen_exists():
    from numba.core.registry import cpu_target

    return "_toplevel_target_context" in vars(cpu_target)


def configure():
    """Add ``-prefer-256-bit`` to numba's CPU features when that is safe.

    Returns
    -------
    applied : bool
        True if the feature string now asks for 512-bit vectors.
    """
    if _STATE["reason"] != "not run":
        return _STATE["applied"]
    import numba
    from numba.core import config

    if os.environ.get("BPC_RT_WIDE_VECTORS", "1") == "0":
        reason = "disabled by BPC_RT_WIDE_VECTORS=0"
    elif config.CPU_FEATURES is not None or config.CPU_NAME is not None:
        reason = "NUMBA_CPU_FEATURES/NUMBA_CPU_NAME set by the user"
    elif _codegen_exists():
        reason = "numba code generator created before bpc_rt.kernels was imported"
    else:
        import llvmlite.binding as ll

        try:
            feats = ll.get_host_cpu_features().flatten()
        except RuntimeError:  # pragma: no cover - LLVM could not read the CPU
            feats = ""
        if "+avx512f" not in feats.split(","):
            reason = "CPU has no AVX-512"
        else:
            config.CPU_FEATURES = feats + ",-prefer-256-bit"
            reason = "512-bit vectors enabled"
            _STATE["applied"] = True
    _STATE["reason"] = reason
    del numba
    return _STATE["applied"]


def simd_status():
    """Say whether the kernels were compiled for 512-bit vectors, and why.

    Returns
    -------
    status : dict
        ``{"wide_vectors": bool, "reason": str}``.
    """
    return {"wide_vectors": _STATE["applied"], "reason": _STATE["reason"]}
