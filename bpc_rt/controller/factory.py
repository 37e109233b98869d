"""The controller factory, and the warm-up of every kernel signature in use.

:func:`make_controller` is the one place that maps a variant name to its
class: ``"sample"`` and ``"block"`` to :class:`FxlmsController`,
``"fd-block"`` to :class:`FdBlockController` (siblings, both over
:class:`~bpc_rt.controller.base.ControllerBase`). Any other name is refused
with the time-domain controller's :class:`~bpc_rt.errors.ConfigError`.
"""

from __future__ import annotations

from .fd import FdBlockController
from .time_domain import FxlmsController

__all__ = ["VARIANTS", "make_controller", "warm_up"]

#: Variant name -> controller class.
VARIANTS = {"sample": FxlmsController, "block": FxlmsController, "fd-block": FdBlockController}


def make_controller(g_hat, *, variant="sample", **kw):
    """The controller of ``variant``: ``cls(g_hat, variant=variant, **kw)``.

    Takes the keyword arguments of :class:`FxlmsController` (``n_taps``,
    ``step``, ``leakage``, ``groups``, ...); the fd-block variant refuses
    ``parallel=True``.
    """
    cls = VARIANTS.get(variant, FxlmsController)
    return cls(g_hat, variant=variant, **kw)


def warm_up(dtypes=("float64", "float32"), variants=("sample", "block"),
            parallel=(False, True), normalized=(False, True)):
    """Compile (or load from numba's disk cache) every kernel signature in use.

    Runs one tiny block through each combination; the compiled code depends
    only on the dtype and on ``parallel`` (variants and normalisation are
    run-time switches of the same kernels), so this covers controllers of any
    size. Call it before opening a stream. (A parallel controller's worker
    threads also load their kernel when it is built.)

    Parameters
    ----------
    dtypes : sequence of {"float64", "float32"}
    variants : sequence of {"sample", "block", "fd-block"}
    parallel : sequence of bool
    normalized : sequence of bool

    Returns
    -------
    n : int
        Number of combinations run.
    """
    n = 0
    for dt in dtypes:
        for par in parallel:
            for var in variants:
                if var == "fd-block" and par:
                    continue                      # serial only
                for norm in normalized:
                    VARIANTS[var].warm(dtype=dt, variant=var, parallel=bool(par),
                                       normalized=norm)
                    n += 1
    return n
