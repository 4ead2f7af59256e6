"""Geometry: 1-D grids on [0, 1], their quadrature and interpolation (fields are plain arrays)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import scipy.sparse as sp

__all__ = ["UniformGrid", "gauss_legendre"]


@lru_cache(maxsize=64)
def _gauss_legendre(order: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(order)
    x.setflags(write=False)
    w.setflags(write=False)
    return x, w


def gauss_legendre(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of the ``order``-point Gauss-Legendre rule on [-1, 1] (read-only arrays,
    computed once per order: ``numpy.polynomial.legendre.leggauss`` solves an eigenproblem per call)."""
    return _gauss_legendre(int(order))


@dataclass(frozen=True)
class UniformGrid:
    """The uniform grid z_k = k/n, k = 0..n, on [0, 1].

    ``weights`` are the composite trapezoidal weights (O(h^2)); :meth:`interpolation` is the
    matrix of piecewise-linear interpolation (the P1 interpolant) at arbitrary points, and
    :meth:`volterra` the matrix of int_0^{z} g(z, zeta) v(zeta) dzeta with v piecewise linear.
    """

    n: int

    def __post_init__(self) -> None:
        if self.n < 2:
            raise ValueError(f"a grid needs at least 2 cells, got n = {self.n}")

    @property
    def h(self) -> float:
        return 1.0 / self.n

    @cached_property
    def nodes(self) -> np.ndarray:
        return np.linspace(0.0, 1.0, self.n + 1)

    @property
    def size(self) -> int:
        return self.n + 1

    @cached_property
    def weights(self) -> np.ndarray:
        w = np.full(self.n + 1, self.h)
        w[0] = w[-1] = 0.5 * self.h
        return w

    def integrate(self, values: np.ndarray) -> np.ndarray:
        """Trapezoidal rule over the last axis."""
        return values @ self.weights

    def interpolation(self, points: np.ndarray) -> sp.csr_matrix:
        """Sparse matrix E with (E v)(p) = P1 interpolant of nodal values v at ``points``."""
        p = np.clip(np.asarray(points, dtype=float), 0.0, 1.0)
        k = np.minimum(np.floor(p * self.n).astype(int), self.n - 1)
        s = p * self.n - k
        rows = np.repeat(np.arange(p.size), 2)
        cols = np.stack([k, k + 1], axis=1).ravel()
        vals = np.stack([1.0 - s, s], axis=1).ravel()
        return sp.csr_matrix((vals, (rows, cols)), shape=(p.size, self.size))

    def volterra(self, points: np.ndarray, kernel: np.ndarray) -> np.ndarray:
        """Weights W with (W v)_k ~ int_0^{p_k} g(p_k, zeta) v(zeta) dzeta.

        ``kernel[k, l]`` holds g(p_k, z_l) on this grid's nodes ``z_l`` and ``kernel[k, -1]`` is
        ignored; the integrand is the product of nodal values, integrated by the trapezoidal rule
        on the nodes below p_k and on the last partial cell [z_L, p_k], where g(p_k, p_k) v(p_k)
        is replaced by linear interpolation of the nodal products.  O(h^2) for smooth g, v.
        """
        p = np.ascontiguousarray(points, dtype=float).ravel()
        # the weights depend on the points only: kept per grid object (a discretisation asks for
        # the same points once per coupling entry)
        cache: dict[bytes, np.ndarray] = self.__dict__.setdefault("_volterra_cache", {})
        key = p.tobytes()
        if key not in cache:
            cache[key] = self._volterra_weights(p)
        return cache[key] * kernel

    def _volterra_weights(self, p: np.ndarray) -> np.ndarray:
        """The weights of :meth:`volterra` without the kernel (read-only; vectorised over the points)."""
        h = self.h
        k = np.arange(p.size)
        L = np.minimum(np.floor(p * self.n + 1e-12).astype(int), self.n)
        full = L >= 1
        W = np.where(full[:, None] & (np.arange(self.size)[None, :] <= L[:, None]), h, 0.0)
        W[full, 0] -= 0.5 * h
        W[k[full], L[full]] -= 0.5 * h
        r = p - L * h
        part = (r > 1e-14) & (L < self.n)
        kp, Lp, rp = k[part], L[part], r[part]
        sp_ = rp / h
        # trapezoid on [z_L, p_k] with the product at p_k interpolated linearly
        W[kp, Lp] += 0.5 * rp * (1.0 + (1.0 - sp_))
        W[kp, Lp + 1] += 0.5 * rp * sp_
        W.setflags(write=False)
        return W
