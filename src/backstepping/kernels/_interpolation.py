"""Compiled point interpolation of a hyperbolic kernel entry (the hot loop of every K evaluation).

``point_weights`` is ``hyperbolic._point_weights_numpy`` point by point: cubic Lagrange across
z-levels (in |Phi_i(z)|/g) of cubic Lagrange values within the levels (in |Phi_j(zeta)|/g), with the
levels and the in-level stencils kept on the query's side of every jump and kink line.  The numpy
version stays the readable reference (``tests/kernels/test_interpolation.py`` asserts that the two
agree to rounding); this one does the same arithmetic in one pass per point instead of ~100
temporaries of width 10 per point: the design evaluates K at ~10^5 points (``docs/performance.md``).

Numba is the one compiled dependency: a profile showed the numpy version spending 2-3 us per
point and entry in array overhead, not arithmetic (``docs/performance.md``).  Compiled once per
machine (``cache=True``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["point_weights"]


@njit(cache=True)
def _lagrange_into(absc: np.ndarray, u: float, valid: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover
    """Weights of the Lagrange interpolant through the valid abscissae, evaluated at u (zeros
    where not valid); the products in the order of ``hyperbolic._lagrange``."""
    p = absc.shape[0]
    for r in range(p):
        w = 1.0
        for s in range(p):
            if r == s:
                continue
            if valid[r] and valid[s]:
                w *= (u - absc[s]) / (absc[r] - absc[s])
        out[r] = w if valid[r] else 0.0


@njit(cache=True)
def _stencil_start(lo: int, m: int, u: float, order: int) -> tuple[int, int]:  # pragma: no cover
    """(t0, P) of ``hyperbolic._stencil_1d``: the stencil is lo + t0 + (0..P-1)."""
    P = min(order, m)
    tf = int(np.floor(u - lo))
    t0 = tf - (P - 1) // 2
    hi = max(m - P, 0)
    if t0 < 0:
        t0 = 0
    if t0 > hi:
        t0 = hi
    return t0, P


@njit(cache=True)
def point_weights(ux: np.ndarray, uy: np.ndarray, piece: np.ndarray, sides: np.ndarray,
                  row_lo: np.ndarray, row_hi: np.ndarray, has_diag: np.ndarray, u_diag: np.ndarray,
                  base: np.ndarray, break_u: np.ndarray, diag_value: np.ndarray, N: int, M: int,
                  order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    """(cols, w, const) of ``hyperbolic._point_weights_numpy`` for queries at level coordinates
    ux = |Phi_i(z)|/g, uy = |Phi_j(zeta)|/g in the given pieces; ``sides[b]`` is +1 where the query
    lies below kink line b of the entry, -1 above (``break_u[b, k]``: where line b crosses level k)."""
    n = ux.shape[0]
    nb = sides.shape[0]
    ns = 2 * order + 2
    cols = np.zeros((n, order * order), dtype=np.intp)
    w = np.zeros((n, order * order))
    const = np.zeros(n)
    cov = np.zeros(ns, dtype=np.bool_)
    loose = np.zeros(ns, dtype=np.bool_)
    absc = np.zeros(order)
    valid = np.zeros(order, dtype=np.bool_)
    absc_l = np.zeros(order)
    valid_l = np.zeros(order, dtype=np.bool_)
    wx = np.zeros(order)
    wl = np.zeros(order)
    lev = np.zeros(order, dtype=np.intp)
    for q in range(n):
        p = piece[q]
        u = ux[q]
        v = uy[q]
        kf = int(np.floor(u))
        kf = min(max(kf, 0), N)
        # the candidate levels kf - order .. kf + order + 1: which cover the query (cov), which
        # miss it by less than a cell with at least two points (loose), on its side of every kink
        any_cov = False
        any_loose = False
        best_cov = np.inf
        best_loose = np.inf
        home_cov = 0
        home_loose = 0
        for c in range(ns):
            cand = kf - order + c
            inr = cand >= 0 and cand <= N
            cc = min(max(cand, 0), N)
            rlo = row_lo[p, cc]
            rhi = row_hi[p, cc]
            hd = has_diag[p, cc]
            end = u_diag[cc] if hd else float(rhi)
            npts = (rhi - rlo + 1 if rhi >= 0 else 0) + (1 if hd else 0)
            cv = inr and rhi >= 0 and rlo <= v + 1e-9 and end >= v - 1e-9
            ls = inr and npts >= 2 and rlo <= v + 1.0 and end >= v - 1.0
            for b in range(nb):
                ubc = break_u[b, cc]
                same = (v <= ubc + 1e-9) if sides[b, q] > 0 else (v >= ubc - 1e-9)
                cv = cv and same
                ls = ls and same
            cov[c] = cv
            loose[c] = ls
            dist = abs(cand - u)
            if cv:
                any_cov = True
                if dist < best_cov:
                    best_cov = dist
                    home_cov = c
            if ls:
                any_loose = True
                if dist < best_loose:
                    best_loose = dist
                    home_loose = c
        home = home_cov if any_cov else (home_loose if any_loose else order)
        # the run of covering levels through home (of covering-or-loose ones if that is short)
        ca = home
        while ca - 1 >= 0 and cov[ca - 1]:
            ca -= 1
        cb = home
        while cb + 1 < ns and cov[cb + 1]:
            cb += 1
        if cb - ca + 1 < order:
            ca = home
            while ca - 1 >= 0 and (cov[ca - 1] or loose[ca - 1]):
                ca -= 1
            cb = home
            while cb + 1 < ns and (cov[cb + 1] or loose[cb + 1]):
                cb += 1
        a = kf - order + ca
        b_ = kf - order + cb
        t0, P = _stencil_start(a, b_ - a + 1, u, order)
        for r in range(order):
            lev[r] = a + t0 + r
            absc[r] = float(lev[r])
            valid[r] = r < P
        _lagrange_into(absc, u, valid, wx)
        acc = 0.0
        for r in range(order):
            if not valid[r] or wx[r] == 0.0:
                continue
            k = min(max(lev[r], 0), N)
            # _break_bounds, then _level_weights: the in-level stencil on the query's side of the kinks
            lo0 = row_lo[p, k]
            lo = lo0
            hi = row_hi[p, k]
            hd = has_diag[p, k]
            if nb > 0:
                blo = -np.inf
                bhi = np.inf
                for b in range(nb):
                    ub = break_u[b, k]
                    if sides[b, q] > 0:
                        bhi = min(bhi, ub)
                    else:
                        blo = max(blo, ub)
                M2 = float(M + 2)
                lo2 = max(lo, int(np.ceil(min(max(blo, -1.0), M2) - 1e-9)))
                hi2 = min(hi, int(np.floor(min(max(bhi, -1.0), M2) + 1e-9)))
                hd2 = hd and (u_diag[k] <= bhi + 1e-9) and (hi2 == hi)
                if max(hi2 - lo2 + 1, 0) + (1 if hd2 else 0) >= 2:
                    lo, hi, hd = lo2, hi2, hd2
            m = max(hi - lo + 1, 0) + (1 if hd else 0)
            s0, Pl = _stencil_start(lo, m, v, order)
            for s in range(order):
                t = s0 + s
                valid_l[s] = s < Pl
                if valid_l[s] and hd and t == m - 1:
                    absc_l[s] = u_diag[k]
                else:
                    absc_l[s] = float(lo + t)
            _lagrange_into(absc_l, v, valid_l, wl)
            kd = 0.0
            for s in range(order):
                t = s0 + s
                j = r * order + s
                if valid_l[s] and hd and t == m - 1:
                    kd += wl[s]
                elif valid_l[s]:
                    cols[q, j] = base[p, k] + lo - lo0 + t
                    w[q, j] = wx[r] * wl[s]
            acc += wx[r] * (kd * diag_value[k])
        const[q] = acc
    return cols, w, const


# ------------------------------------------------------------------------------------------------
# the transit-time tables (hyperbolic._Hermite): values and inverses, point by point
# ------------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _hermite_at(v: np.ndarray, d: np.ndarray, H: float, idx: int, t: float) -> float:  # pragma: no cover
    """``hyperbolic._Hermite._eval`` at one point (the same operations in the same order)."""
    t2 = t * t
    t3 = t2 * t
    h00 = 2 * t3 - 3 * t2 + 1
    h10 = t3 - 2 * t2 + t
    h01 = -2 * t3 + 3 * t2
    h11 = t3 - t2
    return h00 * v[idx] + h10 * H * d[idx] + h01 * v[idx + 1] + h11 * H * d[idx + 1]


@njit(cache=True, inline="always")
def _hermite_slope(v: np.ndarray, d: np.ndarray, H: float, idx: int, t: float) -> float:  # pragma: no cover
    """``hyperbolic._Hermite._deval`` at one point."""
    t2 = t * t
    g00 = (6 * t2 - 6 * t) / H
    g10 = 3 * t2 - 4 * t + 1
    g01 = (-6 * t2 + 6 * t) / H
    g11 = 3 * t2 - 2 * t
    return g00 * v[idx] + g10 * d[idx] + g01 * v[idx + 1] + g11 * d[idx + 1]


@njit(cache=True, error_model="numpy")
def hermite_values(v: np.ndarray, d: np.ndarray, s: np.ndarray) -> np.ndarray:  # pragma: no cover
    """The cubic Hermite table (values v, derivatives d on a uniform grid of [0, 1]) at the points
    s (flat), as ``hyperbolic._Hermite.__call___numpy``."""
    n = v.shape[0] - 1
    H = 1.0 / n
    out = np.empty(s.shape[0])
    for q in range(s.shape[0]):
        t = min(max(s[q], 0.0), 1.0) * n
        idx = min(int(t), n - 1)
        out[q] = _hermite_at(v, d, H, idx, t - idx)
    return out


@njit(cache=True, error_model="numpy")
def hermite_inverse(v: np.ndarray, d: np.ndarray, inc: np.ndarray, sign: float, y: np.ndarray) -> np.ndarray:  # pragma: no cover
    """The s in [0, 1] with f(s) = y (flat; clipped to the range) for the monotone table (v, d),
    ``inc = sign v`` increasing: ``hyperbolic._Hermite.inv_numpy`` point by point (a cell by
    bisection, the linear guess, six Newton steps clipped to the cell)."""
    n = v.shape[0] - 1
    H = 1.0 / n
    out = np.empty(y.shape[0])
    for q in range(y.shape[0]):
        yi = min(max(sign * y[q], inc[0]), inc[n])
        # searchsorted(inc, yi, side="right") - 1, clipped to 0..n-1
        a, b = 0, n + 1
        while a < b:
            mid = (a + b) // 2
            if inc[mid] <= yi:
                a = mid + 1
            else:
                b = mid
        idx = min(max(a - 1, 0), n - 1)
        lo, hi = inc[idx], inc[idx + 1]
        t = (yi - lo) / (hi - lo)
        target = sign * yi
        for _ in range(6):
            fval = _hermite_at(v, d, H, idx, t) - target
            der = _hermite_slope(v, d, H, idx, t) * H
            t = min(max(t - fval / der, 0.0), 1.0)
        out[q] = (idx + t) * H
    return out


# ------------------------------------------------------------------------------------------------
# Chebyshev series (kernels._base.chebfun): Clenshaw's recurrence, point by point
# ------------------------------------------------------------------------------------------------


@njit(cache=True)
def chebyshev_values(c: np.ndarray, x: np.ndarray) -> np.ndarray:  # pragma: no cover
    """sum_k c_k T_k(x) at the points x (flat, in the window [-1, 1]): ``numpy.polynomial.
    chebyshev.chebval``'s recurrence, the same operations in the same order, point by point
    (numpy's loops over the coefficients with one temporary array per step: ~40 us a call for
    the short arrays of the kernel solvers)."""
    n = c.shape[0]
    out = np.empty(x.shape[0])
    for q in range(x.shape[0]):
        xq = x[q]
        if n == 1:
            c0 = c[0]
            c1 = 0.0
        elif n == 2:
            c0 = c[0]
            c1 = c[1]
        else:
            x2 = 2 * xq
            c0 = c[n - 2]
            c1 = c[n - 1]
            for i in range(3, n + 1):
                tmp = c0
                c0 = c[n - i] - c1
                c1 = tmp + c1 * x2
        out[q] = c0 + c1 * xq
    return out


@njit(cache=True)
def lagrange_rows(absc: np.ndarray, u: np.ndarray, valid: np.ndarray) -> np.ndarray:  # pragma: no cover
    """``hyperbolic._lagrange_numpy`` row by row: the weights of the Lagrange interpolant through
    the valid abscissae of each row, at that row's u (0 where not valid)."""
    n, p = absc.shape
    w = np.empty((n, p))
    for q in range(n):
        _lagrange_into(absc[q], u[q], valid[q], w[q])
    return w
