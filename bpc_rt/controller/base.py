"""What every FXLMS controller variant shares: argument checks, block staging, the API.

:class:`ControllerBase` checks the arguments all variants take (model, sizes,
step, leakage, eps), stages blocks that are not C-contiguous, aligned and
writeable into preallocated buffers, and gives the common API (weights in and
out, live tunables, close and the context manager). A subclass builds its
arrays and provides ``_run_block``, the per-block kernel call, and the layout
of its weights (``weights``, ``pack_weights``). No kernel is imported here:
every check happens before anything is compiled, and the kernels trust what
they are given.
"""

from __future__ import annotations

import numpy as np

from ..errors import BpcError, ConfigError, PathModelError

__all__ = ["BlockError", "ControllerBase"]


class BlockError(BpcError, ValueError):
    """A block handed to :meth:`FxlmsController.process` does not fit the controller."""


class ControllerBase:
    """Shared checks and API of the controller variants (not instantiated itself).

    A subclass sets, in its ``__init__``: the attributes that
    :meth:`_check_common` sets, ``dtype``, ``_a`` (its arrays, the weights at
    ``_a["w"]``), ``_par`` (step and leakage at ``[0]`` and ``[1]``, in the
    kernel's parameter array) and the staging buffers ``_stage_x``,
    ``_stage_e``, ``_stage_y``.
    """

    # ---------------------------------------------------------------- checks
    def _check_common(self, g_hat, n_taps, n_refs, max_block, step, leakage, eps):
        """Check and set what every variant shares; returns the model as float64."""
        g = self._check_model(g_hat)
        self.n_mics, self.n_sources, self.n_path = (int(s) for s in g.shape)
        self.n_taps = self._check_int(n_taps, "n_taps", 1)
        self.n_refs = self._check_int(n_refs, "n_refs", 1)
        self.max_block = self._check_int(max_block, "max_block", 1)
        self.step = self._check_float(step, "step", 0.0, False)
        self.leakage = self._check_float(leakage, "leakage", 0.0, False)
        self.eps = self._check_float(eps, "eps", 0.0, True)
        return g

    @staticmethod
    def _check_model(g_hat):
        if np.iscomplexobj(g_hat):
            raise PathModelError("g_hat: complex values (expected a real impulse response)")
        try:
            g = np.asarray(g_hat, dtype=np.float64)
        except (TypeError, ValueError):
            raise PathModelError("g_hat: not a numeric array") from None
        if g.ndim != 3:
            raise PathModelError(f"g_hat: expected shape (M, J, I), got {g.ndim} dimension(s) "
                                 f"{g.shape}")
        if min(g.shape) < 1:
            raise PathModelError(f"g_hat: empty dimension in shape (M, J, I) = {g.shape}")
        if not np.all(np.isfinite(g)):
            bad = np.argwhere(~np.isfinite(g))[0]
            raise PathModelError(f"g_hat: non-finite value {g[tuple(bad)]} at "
                                 f"[m={bad[0]}, j={bad[1]}, i={bad[2]}]")
        return np.ascontiguousarray(g)

    @staticmethod
    def _check_int(v, name, lo):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ConfigError(f"{name}: expected an integer, got {v!r}")
        if v < lo:
            raise ConfigError(f"{name}: must be >= {lo}, got {v}")
        return int(v)

    @staticmethod
    def _check_float(v, name, lo, strict):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected a number, got {v!r}") from None
        if not np.isfinite(f) or f < lo or (strict and f == lo):
            rel = ">" if strict else ">="
            raise ConfigError(f"{name}: must be finite and {rel} {lo:g}, got {v!r}")
        return f

    def _check_weights(self, weights):
        """(J, K, L) weights as a finite float64 array; ConfigError otherwise."""
        w = np.asarray(weights, dtype=np.float64)
        want = (self.n_sources, self.n_refs, self.n_taps)
        if w.shape != want:
            raise ConfigError(f"set_weights: expected shape (J, K, L) = {want}, got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ConfigError("set_weights: weights contain NaN or infinity")
        return w

    # ---------------------------------------------------------------- public
    def set_weights(self, weights):
        """Set the control filters (e.g. from a checkpoint), while no block runs.

        Parameters
        ----------
        weights : (J, K, L) array_like
            Finite values; cast to the controller's dtype.
        """
        self.pack_weights(weights, out=self._a["w"])

    def set_tunables(self, *, step=None, leakage=None):
        """Change the step and the leakage live (the kernels read them every block).

        Safe while a stream runs: two scalar writes in the kernel's parameter
        array, which the main thread owns.
        """
        if step is not None:
            self.step = self._check_float(step, "step", 0.0, False)
            self._par[0] = self.step
        if leakage is not None:
            self.leakage = self._check_float(leakage, "leakage", 0.0, False)
            self._par[1] = self.leakage

    def _block_arg(self, a, rows, name, stage):
        if not isinstance(a, np.ndarray):
            raise BlockError(f"{name}: expected a numpy array, got {type(a).__name__}")
        if a.dtype != self.dtype:
            raise BlockError(f"{name}: dtype {a.dtype} does not match the controller's "
                             f"{self.dtype} (convert once, outside the real-time path)")
        if a.ndim != 2 or a.shape[0] != rows:
            raise BlockError(f"{name}: expected shape ({rows}, B), got {a.shape}")
        if not (a.flags.c_contiguous and a.flags.aligned and a.flags.writeable):
            v = stage[:a.size].reshape(a.shape)
            v[...] = a
            return v
        return a

    def _block_args(self, x, e, out):
        """``process``'s arguments checked and staged: ``(x, e, y, target)``, where
        the kernel writes ``target`` and the caller gets ``y`` (``out`` if given)."""
        x = self._block_arg(x, self.n_refs, "x", self._stage_x)
        nb = x.shape[1]
        if nb < 1 or nb > self.max_block:
            raise BlockError(f"x: block length {nb} not in 1..max_block={self.max_block}")
        e = self._block_arg(e, self.n_mics, "e", self._stage_e)
        if e.shape[1] != nb:
            raise BlockError(f"e: block length {e.shape[1]} differs from x's {nb}")
        if out is None:
            y = np.empty((self.n_sources, nb), self.dtype)
            target = y
        else:
            if not isinstance(out, np.ndarray) or out.dtype != self.dtype:
                raise BlockError(f"out: expected a {self.dtype} ndarray, got "
                                 f"{getattr(out, 'dtype', type(out).__name__)}")
            if out.shape != (self.n_sources, nb):
                raise BlockError(f"out: expected shape (J, B) = {(self.n_sources, nb)}, "
                                 f"got {out.shape}")
            if not out.flags.writeable:
                raise BlockError("out: array is read-only")
            y = out
            target = out if (out.flags.c_contiguous and out.flags.aligned) else \
                self._stage_y[:out.size].reshape(out.shape)
        return x, e, y, target

    def _run_block(self, x, e, target):
        """Run the kernel on one checked block (``target`` is written)."""
        raise NotImplementedError

    def process(self, x, e, out=None):
        """Run one block: output with the current weights, then adapt.

        Parameters
        ----------
        x : (K, B) ndarray
            Reference block, in the controller's dtype, ``B <= max_block``.
        e : (M, B) ndarray
            Error-mic block, measured during the same samples.
        out : (J, B) ndarray, optional
            Caller-owned output; with it nothing is allocated (C-contiguous
            arrays avoid a staging copy).

        Returns
        -------
        y : (J, B) ndarray
            The secondary-source signals (``out`` if given).
        """
        x, e, y, target = self._block_args(x, e, out)
        self._run_block(x, e, target)
        if target is not y:
            y[...] = target
        return y

    @classmethod
    def warm(cls, *, dtype, variant, parallel, normalized) -> None:
        """Compile (or load from numba's cache) the kernels of one combination: one block
        through a tiny controller of this class (the compiled code depends on the dtype
        and ``parallel`` only, not on the sizes)."""
        g = np.full((2, 2, 3), 0.1)
        threads = dict(n_threads=2, min_parallel_macs=0.0) if parallel else {}
        ctl = cls(g, n_taps=3, step=1e-3, leakage=1e-3, groups=[([0], [0]), ([1], [1])],
                  dtype=dtype, normalized=normalized, variant=variant, parallel=parallel,
                  max_block=4, **threads)
        try:
            ctl.process(np.ones((1, 4), ctl.dtype), np.ones((2, 4), ctl.dtype),
                        out=np.empty((2, 4), ctl.dtype))
        finally:
            ctl.close()

    def close(self):
        """Release what the controller holds (threads); nothing for a serial one."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
