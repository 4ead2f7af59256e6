"""What every kernel solver shares: its diagnostics, its failure, and the coercion and Chebyshev
interpolation of coefficient functions."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import Chebyshev

__all__ = ["Chebfun", "ConvergenceError", "SolverDiagnostics", "as_scalar_function", "chebfun"]


class ConvergenceError(RuntimeError):
    """A solver that did not converge: it raises, it never returns garbage."""


@dataclass(frozen=True, kw_only=True)
class SolverDiagnostics:
    """Diagnostics of an iterative kernel solver (like scipy's ``OdeResult`` fields).

    ``iterations``: sweeps (successive approximations) done; ``last_update``: max-norm of the last
    sweep's change; ``error_estimate``: an estimate of the discretisation error (for example from a
    Richardson comparison with a coarser grid), NaN where none was computed; ``residual``: a
    residual of the discrete equations where one is available.
    """

    iterations: int
    last_update: float
    error_estimate: float = float("nan")
    residual: float = float("nan")


def as_scalar_function(f: Callable[..., np.ndarray] | float) -> Callable[[np.ndarray], np.ndarray]:
    """A vectorised scalar function of z returning an array of z's shape."""
    if callable(f):

        def g(z: np.ndarray) -> np.ndarray:
            z = np.asarray(z, dtype=float)
            return np.broadcast_to(np.asarray(f(z), dtype=float), z.shape).copy()

        return g
    v = float(f)
    return lambda z: np.full(np.shape(z), v)


class Chebfun(Chebyshev):
    """A :class:`numpy.polynomial.Chebyshev` series whose evaluation at float arrays is compiled
    (``_interpolation.chebyshev_values``: numpy's Clenshaw recurrence point by point, bit-identical
    to ``Chebyshev.__call__``, ``tests/kernels/test_interpolation.py``).  Its derivatives and
    integrals are Chebfuns too (numpy builds them with ``self.__class__``)."""

    def __call__(self, arg):  # type: ignore[no-untyped-def]
        x = np.asarray(arg)
        if x.dtype != np.float64 or self.coef.ndim != 1 or self.coef.dtype != np.float64:
            return super().__call__(arg)
        from ._interpolation import chebyshev_values

        off, scl = self.mapparms()
        y = off + scl * x
        out = chebyshev_values(self.coef, np.ascontiguousarray(y).ravel()).reshape(y.shape)
        return out[()] if out.ndim == 0 else out


def chebfun(f: Callable[[np.ndarray], np.ndarray], *, max_degree: int = 1024, domain: tuple[float, float] = (0.0, 1.0)) -> Chebyshev:
    """Chebyshev interpolant of a smooth function on [0, 1], degree chosen adaptively.

    Coefficients from a DCT of the values at Chebyshev points of the first kind; the degree is
    doubled until the last quarter of the coefficients is at rounding level, then the tail is
    chopped.
    """
    from scipy.fft import dct

    deg = 16
    while True:
        npt = deg + 1
        t = np.cos(np.pi * (2 * np.arange(npt) + 1) / (2 * npt))
        lo, hi = domain
        c = dct(np.asarray(f(lo + 0.5 * (hi - lo) * (t + 1.0)), dtype=float), type=2) / npt
        c[0] /= 2.0
        scale = max(float(np.max(np.abs(c))), 1e-300)
        if float(np.max(np.abs(c[-(npt // 4):]))) <= 4e-14 * scale or deg >= max_degree:
            big = np.nonzero(np.abs(c) > 1e-16 * scale)[0]
            c = c[: (big[-1] + 1 if len(big) else 1)]
            return Chebfun(c, domain=list(domain))
        deg *= 2
