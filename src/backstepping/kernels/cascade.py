"""The cascade kernel Q of the controller decoupling/backstepping transformation (firstdecouplp).

``solve_cascade_kernel`` solves the controller kernel equations (app:k2) of Section III.B,

    Lambda^-(z) Q_z(z, zeta) + (Q(z, .) Lambda^-)_zeta(zeta) = 0,          0 < zeta < z < 1
    Q(z, 0) Lambda^-(0) - int_0^z Q(z, zeta) Gamma_0(zeta) dzeta = A0_check(z) - Gamma_0(z)
    Q(z, z) Lambda^-(z) - Lambda^-(z) Q(z, z) = 0,

for Q(z, zeta) in R^{m x m}, where A0_check (strictly lower triangular) is *free*: its entries
i > j are an output, its entries j >= i are the conditions A0_check_ij = 0.  The kernel maps

    eps_t = Lambda^-(z) eps_z + Gamma_0(z) eps(0, t),       eps(1, t) = U(t)

(the x_- part of (plantt) after the decoupling eps_- = x~_- - int_0^1 N w~, in which
w~(1) = H_3^1 eps_-(0)) by  eps~ = eps - int_0^z Q(z, zeta) eps(zeta) dzeta  (firstdecouplp) into
the cascade (hypsysttf)-(hyprfref3ttf)

    eps~_t = Lambda^-(z) eps~_z + A0_check(z) eps~(0, t),   eps~(1, t) = U - int_0^1 Q(1, .) eps,

so that the feedback (sfb2) (its part U = int_0^1 Q(1, zeta) eps(zeta) dzeta) makes eps~ vanish
after sum_i int_0^1 dzeta / lambda_i.  The observer kernel (app:k2o) has the same structure after
the reflection of ``docs/methods-cascade.md`` (numerics.md section 3).

Gamma_0 is given as Gamma_0(z) = Gamma_reg(z) + Gamma_sing z^{-1/2} (Gamma_sing constant; the
weak singularity comes from the inconsistent corner of the decoupling equations (Ke:fs)), with
Gamma_reg possibly discontinuous at known ``breakpoints``.

Method (derived in ``docs/methods-cascade.md``):

* Q_ij = 0 for i > j (admissible: A0_check_ij is free there).  For j >= i the PDE is transport
  along Phi_i(z) - Phi_j(zeta) = const, Phi_k(s) = int_0^s 1/lambda_k, so
  Q_ij(z, zeta) = lambda_j(0) / lambda_j(zeta) q_ij(eta),  Phi_i(eta) = Phi_i(z) - Phi_j(zeta),
  where Phi_j(zeta) <= Phi_i(z), and Q_ij = 0 elsewhere (data from the diagonal, where
  Q_ij(z, z) = 0 for i != j; for i = j the diagonal condition holds identically).
* The boundary condition becomes, row by row, a Volterra equation of the second kind for the
  traces q_ik = Q_ik(., 0), k >= i (zeta_k(z, eta) = Phi_k^{-1}(Phi_i(z) - Phi_i(eta))):
  lambda_j(0) q_ij(z) = -Gamma_0,ij(z) + sum_{k>=i} lambda_k(0) int_0^z q_ik(eta)
  Gamma_0,kj(zeta_k(z, eta)) / lambda_i(eta) deta, j >= i; the same integral with j < i gives
  A0_check_ij.
* q_ik ~ z^{-1/2} and Gamma_0,kj(zeta_k) ~ (z - eta)^{-1/2}: with z = s^2, eta = sigma^2 the
  unknowns v = s q(s^2) are smooth in s (they are series in sqrt(z)), and sigma = s sin(theta)
  turns each integral into one of a smooth function of theta in [0, pi/2].  Nystrom on a grid
  uniform in s, composite 4-point Gauss in theta, local cubic Lagrange interpolation of v, the first
  three nodes of a segment solved as one block: a single march in s, O(h^4), O(N^2) work.
* Breakpoints b of Gamma_reg: q jumps at b, and where the moving jump of Gamma_0,kj(zeta_k(z, .))
  meets a jump or the sqrt-end of q_ik (z = Phi_i^{-1}(Phi_i(b1) + Phi_k(b)), b1 in {0} u B) it has
  kinks or sqrt(z - c) behaviour.  All these points c are segment ends of the grid (a double node
  at sqrt(c)); a segment after a cut is uniform in u = sqrt(s - sqrt(c)) (v is smooth in u), the
  theta integrals are split there (with theta = theta_c + (.) t^2 after a cut) and where
  Gamma_reg jumps.  Still O(h^4) in the examples tested.
* The transformation (firstdecouplp) is applied to the piecewise-linear interpolant of eps on a
  grid by the same substitution (zeta -> eta -> sigma, exact Gauss panels between the images of the
  grid nodes); its inverse is the exact inverse of that discrete operator (block forward
  substitution = the Nystrom form of the reciprocity relation).  Own implementation: the generic
  trapezoid resolvent of ``volterra.py`` samples the kernel at grid nodes and cannot handle the
  (z - zeta)^{-1/2} singularity of Q_ii on the diagonal or the jump lines of Q_ij.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular

from ..grids import gauss_legendre
from ._base import ConvergenceError, SolverDiagnostics

__all__ = [
    "BoundaryTrace",
    "CascadeKernel",
    "CascadeTransform",
    "ObserverCascadeKernel",
    "cascade_transform",
    "inverse_cascade_transform",
    "solve_cascade_kernel",
    "solve_observer_cascade_kernel",
]

#: cells of the transit-time tables Phi_k (cubic Hermite with exact derivatives 1/lambda_k)
_TABLE = 1024
#: intervals shorter than this get Phi_k(b) - Phi_k(a) by direct Gauss quadrature (no cancellation)
_SHORT = 1.0 / 16.0
#: Gauss-Legendre points per theta panel of the Nystrom quadrature
_GAUSS = 4
#: theta panels per step: ceil(n / _PANEL_DIV)
_PANEL_DIV = 8
#: Gauss-Legendre points per panel of the transformation quadrature
_GAUSS_T = 3

_X8, _W8 = np.polynomial.legendre.leggauss(8)


# --------------------------------------------------------------------------------------------
# input callables
# --------------------------------------------------------------------------------------------


def _call(f: Callable[..., object], x: np.ndarray) -> np.ndarray:
    """f at the points x (flat), for callables taking the array positionally or as keyword z."""
    try:
        out = f(x)
    except TypeError:
        out = f(z=x)
    return np.asarray(out, dtype=float)


def _lam(f: Callable[..., object], x: np.ndarray | float) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    flat = x.ravel()
    return np.broadcast_to(_call(f, flat), flat.shape).reshape(x.shape).astype(float)


# --------------------------------------------------------------------------------------------
# transit times Phi_k(s) = int_0^s dsigma / lambda_k(sigma) and their inverses
# --------------------------------------------------------------------------------------------


def _hermite(t: np.ndarray, y0: np.ndarray, y1: np.ndarray, d0: np.ndarray, d1: np.ndarray,
             h: np.ndarray | float) -> np.ndarray:
    t2 = t * t
    t3 = t2 * t
    return ((2 * t3 - 3 * t2 + 1) * y0 + (t3 - 2 * t2 + t) * h * d0
            + (-2 * t3 + 3 * t2) * y1 + (t3 - t2) * h * d1)


class _Transit:
    """Phi(s) = int_0^s 1/lambda on [0, 1]: table with exact derivatives, Hermite both ways."""

    def __init__(self, lam: Callable[..., object]) -> None:
        self.lam = lam
        K = _TABLE
        self.z = np.linspace(0.0, 1.0, K + 1)
        H = 1.0 / K
        pts = self.z[:-1, None] + 0.5 * H * (_X8[None, :] + 1.0)
        inc = 0.5 * H * (_W8[None, :] / _lam(lam, pts)).sum(axis=1)
        self.phi = np.concatenate([[0.0], np.cumsum(inc)])
        self.lam_tab = _lam(lam, self.z)
        self.total = float(self.phi[-1])

    def __call__(self, s: np.ndarray | float) -> np.ndarray:
        x = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
        K = _TABLE
        c = np.minimum((x * K).astype(np.intp), K - 1)
        t = x * K - c
        lt = self.lam_tab
        return _hermite(t, self.phi[c], self.phi[c + 1], 1.0 / lt[c], 1.0 / lt[c + 1], 1.0 / K)

    def inv(self, tau: np.ndarray | float) -> np.ndarray:
        tau = np.clip(np.asarray(tau, dtype=float), 0.0, self.total)
        c = np.clip(np.searchsorted(self.phi, tau, side="right") - 1, 0, _TABLE - 1)
        h = self.phi[c + 1] - self.phi[c]
        t = (tau - self.phi[c]) / h
        return np.clip(_hermite(t, self.z[c], self.z[c + 1], self.lam_tab[c], self.lam_tab[c + 1], h), 0.0, 1.0)

    def diff(self, a: np.ndarray, b: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """Phi(b) - Phi(a) for a <= b, relatively accurate also when b - a is tiny (pass the
        accurately known d = b - a when available)."""
        a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        shape = a.shape
        a, b = a.ravel(), b.ravel()
        out = self(b) - self(a)
        d = b - a if d is None else np.broadcast_to(np.asarray(d, dtype=float), shape).ravel()
        close = d < _SHORT
        if np.any(close):
            aa, dd = a[close], d[close]
            pts = aa[:, None] + 0.5 * dd[:, None] * (_X8[None, :] + 1.0)
            out[close] = 0.5 * dd * (_W8[None, :] / _lam(self.lam, pts)).sum(axis=1)
        return out.reshape(shape)


# --------------------------------------------------------------------------------------------
# the grid in s = sqrt(z): uniform per segment, a double node at every sqrt(breakpoint)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _SGrid:
    s: np.ndarray          # nodes (duplicated at sqrt(c): left copy, right copy)
    u: np.ndarray          # local coordinate of each node in its segment (s, or sqrt(s - start))
    z: np.ndarray          # s^2 (exactly c at the double nodes)
    z_forcing: np.ndarray  # where Gamma_reg is sampled for the node equation (one-sided at c)
    right_copy: np.ndarray  # node is the right copy of a double node
    seg_lo: np.ndarray     # first node of each segment
    seg_hi: np.ndarray     # last node of each segment
    seg_start: np.ndarray  # s at the start of each segment
    node_seg: np.ndarray   # segment of each node (by index: a double node belongs to both sides)
    sqrt_bp: np.ndarray    # interior segment ends sqrt(c), c in cuts
    cuts: np.ndarray       # segment ends in z: the breakpoints and the derived points
    bp: np.ndarray         # breakpoints b (jumps of Gamma_reg)


def _make_grid(n: int, bp: np.ndarray, cuts: np.ndarray) -> _SGrid:
    """Segment 0 = [0, sqrt(c_1)] uniform in s; segment t >= 1 (length L) starts at a cut, where v
    may behave like sqrt(s - s_t): uniform in the local coordinate u = sqrt(s - s_t), with
    max(2 L, sqrt(L)) n cells (the largest s-step stays about 1/n and the interpolation error in u,
    which involves (L/K^2)^2 v'', stays O(n^-4))."""
    edges = np.concatenate([[0.0], np.sqrt(cuts), [1.0]])
    lengths = np.diff(edges)
    # in u the interpolation error carries 12 v''(s) (u^2)'' terms: (L / K^2)^2 <= n^-4 needs K >= n sqrt(L)
    counts = [max(3, math.ceil(n * (length if t == 0 else max(2.0 * length, math.sqrt(length)))))
              for t, length in enumerate(lengths)]
    nodes, locs, lo, hi = [], [], [], []
    start = 0
    for t, c in enumerate(counts):
        if t == 0:
            u = np.linspace(0.0, edges[1], c + 1)
            seg = u
        else:
            u = np.linspace(0.0, math.sqrt(lengths[t]), c + 1)
            seg = edges[t] + u * u
            seg[-1] = edges[t + 1]
        nodes.append(seg)
        locs.append(u)
        lo.append(start)
        hi.append(start + c)
        start += c + 1
    s = np.concatenate(nodes)
    z = s * s
    z_forcing = z.copy()
    right = np.zeros(len(s), dtype=bool)
    for t, b in enumerate(cuts):
        z[hi[t]] = b
        z[lo[t + 1]] = b
        z_forcing[hi[t]] = np.nextafter(b, -np.inf)
        z_forcing[lo[t + 1]] = np.nextafter(b, np.inf)
        right[lo[t + 1]] = True
    z[0] = 0.0
    z[-1] = 1.0
    z_forcing[-1] = 1.0
    node_seg = np.concatenate([np.full(c + 1, t) for t, c in enumerate(counts)])
    return _SGrid(s=s, u=np.concatenate(locs), z=z, z_forcing=z_forcing, right_copy=right,
                  seg_lo=np.array(lo), seg_hi=np.array(hi), seg_start=edges[:-1], node_seg=node_seg,
                  sqrt_bp=np.sqrt(cuts), cuts=cuts, bp=bp)


def _stencil(g: _SGrid, x: np.ndarray, limit: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Local cubic Lagrange interpolation, in the local coordinate of the segment of x
    (right-continuous at the cuts; nodes are uniform in that coordinate).

    ``limit``: the highest node index allowed (the current node of the march; the march keeps
    limit >= segment start + 3, so four nodes are always available).  Returns node indices
    (..., 4) and weights (..., 4)."""
    x = np.asarray(x, dtype=float)
    seg = np.searchsorted(g.sqrt_bp, x, side="right")
    lo = g.seg_lo[seg]
    hi = g.seg_hi[seg]
    if limit is not None:
        hi = np.minimum(hi, limit)
    cell = np.clip(np.searchsorted(g.s, x, side="right") - 1, lo, hi - 1)
    start = np.clip(cell - 1, lo, hi - 3)
    idx = start[..., None] + np.arange(4)
    xl = np.where(seg == 0, x, np.sqrt(np.maximum(x - g.seg_start[seg], 0.0)))
    u0 = g.u[start]
    t = (xl - u0) / (g.u[start + 1] - u0)
    t1, t2, t3 = t - 1.0, t - 2.0, t - 3.0
    w = np.stack([-t1 * t2 * t3 / 6.0, 0.5 * t * t2 * t3, -0.5 * t * t1 * t3, t * t1 * t2 / 6.0], axis=-1)
    return idx, w


def _interp(g: _SGrid, values: np.ndarray, x: np.ndarray) -> np.ndarray:
    """values (N1, ...) interpolated at x (...) -> x.shape + values.shape[1:]."""
    idx, w = _stencil(g, x)
    vals = values[idx]  # x.shape + (4,) + trailing
    w = w.reshape(w.shape + (1,) * (values.ndim - 1))
    return (w * vals).sum(axis=x.ndim)


def _divide_by_s(g: _SGrid, values: np.ndarray, x: np.ndarray) -> np.ndarray:
    """f(x^2) for f(z) = values(sqrt z)/sqrt z, with the limit at x = 0 (+-inf if values(0) != 0)."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 0:
        return _divide_by_s(g, values, x.reshape(1))[0]
    pos = x > 0
    xs = np.where(pos, x, 1.0)
    out = _interp(g, values, xs)
    out = out / xs.reshape(xs.shape + (1,) * (values.ndim - 1))
    if not np.all(pos):
        # derivative of the interpolant at s = 0 (values(0) = 0) or the sign of the blow-up
        nodes = g.s[: min(4, g.seg_hi[0] + 1)]
        dw = np.zeros(len(nodes))
        for a in range(len(nodes)):
            for b in range(len(nodes)):
                if b == a:
                    continue
                term = 1.0 / (nodes[a] - nodes[b])
                for c in range(len(nodes)):
                    if c not in (a, b):
                        term *= (0.0 - nodes[c]) / (nodes[a] - nodes[c])
                dw[a] += term
        deriv = np.tensordot(dw, values[: len(nodes)], axes=(0, 0))
        v0 = values[0]
        limit = np.where(v0 != 0.0, np.copysign(np.inf, v0), deriv)
        out[~pos] = limit
    return out


# --------------------------------------------------------------------------------------------
# the Nystrom march
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Problem:
    m: int
    lam: tuple[Callable[..., object], ...]
    tr: tuple[_Transit, ...]
    lam0: np.ndarray
    gamma_reg: Callable[[np.ndarray], np.ndarray]
    gamma_sing: np.ndarray
    bp: np.ndarray
    cuts: np.ndarray

    def greg(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        flat = x.ravel()
        out = np.asarray(self.gamma_reg(flat), dtype=float)
        if out.shape != (flat.size, self.m, self.m):
            raise ValueError(f"gamma_reg must return shape (len(z), {self.m}, {self.m}), got {out.shape}")
        return out.reshape(x.shape + (self.m, self.m))


def _row_matrices(pb: _Problem, g: _SGrid, i: int, panels: int) -> np.ndarray:
    """A[kk, j, n, p]: the Nystrom weights of row i, k = i + kk, so that
    int_0^{s_n} 2 lambda_k(0) v_ik(sigma) Gamma_0,kj(zeta_k) / lambda_i(sigma^2) dsigma
    = sum_p A[kk, j, n, p] v_ik(s_p).

    sigma = s_n sin(theta) removes the (s_n - sigma)^{-1/2} of Gamma_sing zeta_k^{-1/2}; [0, pi/2]
    is split at the cuts theta_c = arcsin(sqrt(c)/s_n), and on every piece after a cut
    theta = theta_c + (theta_next - theta_c) t^2 removes the sqrt(sigma - sqrt(c)) behaviour of v;
    composite Gauss, panels also split where Gamma_reg,kj(zeta_k) jumps."""
    m = pb.m
    N1 = len(g.s)
    A = np.zeros((m - i, m, N1, N1))
    ns = np.nonzero((g.s > 0) & ~g.right_copy)[0]
    Nn = len(ns)
    S = g.s[ns]
    Zn = g.z[ns]
    xg, wg = gauss_legendre(_GAUSS)
    half_pi = 0.5 * np.pi
    # piece ends in theta, (Nn, n_pieces + 1)
    th_cut = np.arcsin(np.minimum(g.sqrt_bp[None, :] / S[:, None], 1.0))
    bounds = np.concatenate([np.zeros((Nn, 1)), th_cut, np.full((Nn, 1), half_pi)], axis=1)
    extent = np.diff(bounds, axis=1)
    tri = pb.tr[i]
    phiZ = tri(Zn)
    for kk, k in enumerate(range(i, m)):
        # theta where Gamma_reg,k.(zeta_k(z_n, sigma^2)) jumps (zeta_k = b), or NaN
        th_jump = []
        for b in g.bp:
            rest = phiZ - pb.tr[k](b)
            sig = np.sqrt(tri.inv(np.maximum(rest, 0.0)))
            th_jump.append(np.where(rest > 0, np.arcsin(np.minimum(sig / S, 1.0)), np.nan))
        th_all, w_all = [], []
        for a in range(extent.shape[1]):
            lo, span = bounds[:, a], extent[:, a]
            live = span > 0
            span_safe = np.where(live, span, 1.0)
            pa = max(2, math.ceil(panels * float(np.max(span)) / half_pi))
            splits = [np.broadcast_to(np.linspace(0.0, 1.0, pa + 1), (Nn, pa + 1))]
            for tj in th_jump:
                rel = np.clip((np.nan_to_num(tj, nan=-1.0) - lo) / span_safe, 0.0, 1.0)
                inside = np.isfinite(tj) & (rel > 0) & (rel < 1)
                splits.append(np.where(inside, np.sqrt(rel) if a > 0 else rel, 0.0)[:, None])
            edges = np.sort(np.concatenate(splits, axis=1), axis=1)
            hw = 0.5 * np.diff(edges, axis=1)
            mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
            t = (mid[:, :, None] + hw[:, :, None] * xg).reshape(Nn, -1)
            wt = (hw[:, :, None] * wg).reshape(Nn, -1)
            if a == 0:
                th = lo[:, None] + span[:, None] * t
                w = wt * span[:, None]
            else:
                th = lo[:, None] + span[:, None] * t * t
                w = wt * 2.0 * span[:, None] * t
            th_all.append(np.where(live[:, None], th, 0.0))  # dead pieces: harmless points
            w_all.append(np.where(live[:, None], w, 0.0))
        theta = np.concatenate(th_all, axis=1)
        wtheta = np.concatenate(w_all, axis=1)
        sigma = S[:, None] * np.sin(theta)
        cz = S[:, None] * np.cos(theta)  # sqrt(z_n - eta)
        eta = sigma * sigma
        D = tri.diff(eta, np.broadcast_to(Zn[:, None], eta.shape), cz * cz)
        zeta = pb.tr[k].inv(D)
        zeta = np.maximum(zeta, np.finfo(float).tiny)
        fac = wtheta * 2.0 * pb.lam0[k] / _lam(pb.lam[i], eta)
        G = pb.greg(zeta)[..., k, :]  # (Nn, L, m)
        W = fac[..., None] * (G * cz[..., None] + pb.gamma_sing[k, :] * (cz / np.sqrt(zeta))[..., None])
        # the first three steps of every segment are solved as one block with a cubic stencil
        sg = g.node_seg[ns]
        limit = np.minimum(g.seg_hi[sg], np.maximum(ns, g.seg_lo[sg] + 3))
        idx, lw = _stencil(g, sigma, limit=np.broadcast_to(limit[:, None], sigma.shape))
        flat = (ns[:, None, None] * N1 + idx).ravel()
        for j in range(m):
            A[kk, j] = np.bincount(flat, weights=(W[..., j][..., None] * lw).ravel(),
                                   minlength=N1 * N1).reshape(N1, N1)
    # the right copy of a double node has the same integral as the left copy (explicit in v)
    rc = np.nonzero(g.right_copy)[0]
    A[:, :, rc, :] = A[:, :, rc - 1, :]
    return A


def _blocks(g: _SGrid) -> list[list[int]]:
    """March order: the first three nodes after each segment start form one block."""
    out: list[list[int]] = []
    N1 = len(g.s)
    n = 1
    while n < N1:
        if g.right_copy[n]:
            out.append([n])
            n += 1
            continue
        lo = g.seg_lo[g.node_seg[n]]
        if n == lo + 1:
            last = min(lo + 3, g.seg_hi[g.node_seg[n]])
            out.append(list(range(n, last + 1)))
            n = last + 1
        else:
            out.append([n])
            n += 1
    return out


def _solve_core(pb: _Problem, n: int) -> tuple[_SGrid, np.ndarray, np.ndarray, float]:
    """March in s; returns grid, V (N1, m, m) = s q(s^2), Aout (N1, m, m) = s A0_check(s^2), residual."""
    g = _make_grid(n, pb.bp, pb.cuts)
    m = pb.m
    N1 = len(g.s)
    panels = max(3, -(-n // _PANEL_DIV))
    Gf = pb.greg(g.z_forcing)
    # s * Gamma_0(s^2) = s Gamma_reg + Gamma_sing
    F = g.s[:, None, None] * Gf + pb.gamma_sing[None, :, :]
    V = np.zeros((N1, m, m))
    Aout = np.zeros((N1, m, m))
    residual = 0.0
    for i in range(m):
        A = _row_matrices(pb, g, i, panels)
        r = m - i
        lam0 = pb.lam0[i:]
        v = np.zeros((r, N1))  # v[kk, n] = V[n, i, i + kk]
        v[:, 0] = -F[0, i, i:] / lam0
        Adiag = A[:, i:, np.arange(N1), np.arange(N1)]  # (kk, jj, n)
        M = np.zeros((N1, r, r))
        M[:] = np.diag(lam0)
        M -= g.s[:, None, None] * np.transpose(Adiag, (2, 1, 0))
        Minv = np.linalg.inv(M)
        for block in _blocks(g):
            b0 = block[0]
            if len(block) == 1:
                hist = np.einsum("kjp,kp->j", A[:, i:, b0, :b0], v[:, :b0])
                v[:, b0] = Minv[b0] @ (-F[b0, i, i:] + g.s[b0] * hist)
                continue
            bl = np.array(block)
            hist = np.einsum("kjnp,kp->nj", A[:, i:, bl, :b0], v[:, :b0])  # (b, r)
            rhs = (-F[bl, i, i:] + g.s[bl, None] * hist).ravel()
            # M[(n, jj), (p, kk)] = delta lam0_jj - s_n A[kk, i + jj, n, p]
            Ab = A[:, i:, bl][:, :, :, bl]  # (kk, jj, n, p)
            Mb = -g.s[bl, None, None, None] * np.transpose(Ab, (2, 1, 3, 0))
            Mb[np.arange(len(bl)), :, np.arange(len(bl)), :] += np.diag(lam0)
            sol = np.linalg.solve(Mb.reshape(len(bl) * r, len(bl) * r), rhs)
            v[:, bl] = sol.reshape(len(bl), r).T
        V[:, i, i:] = v.T
        full = np.einsum("kjnp,kp->nj", A, v)  # (N1, m)
        res = lam0[None, :] * v.T - (-F[:, i, i:] + g.s[:, None] * full[:, i:])
        residual = max(residual, float(np.max(np.abs(res))))
        if i > 0:
            Aout[:, i, :i] = F[:, i, :i] - g.s[:, None] * full[:, :i]
    return g, V, Aout, residual


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoundaryTrace:
    """Structure of Q(1, zeta), the kernel the control law (sfb2) integrates against.

    For j >= i: Q_ij(1, zeta) = 0 for zeta > zeta_star[i, j] = Phi_j^{-1}(Phi_i(1)) (= 1 for
    i = j) and, for zeta < zeta_star,

        Q_ij(1, zeta) = singular_coefficient[i, j] (zeta_star - zeta)^{-1/2} + bounded,

    singular_coefficient = -Gamma_sing_ij / sqrt(lambda_i(0) lambda_j(zeta_star)) (zero when
    Gamma_sing_ij = 0; then zeta_star < 1 is a finite jump).  ``jumps[i][j]``: every zeta in
    (0, 1) where Q_ij(1, .) is discontinuous or singular (zeta_star and the images
    Phi_j^{-1}(Phi_i(1) - Phi_i(b)) of the breakpoints b of Gamma_reg).  Entries i > j vanish
    (NaN in zeta_star).  ``regular(zeta)`` = Q(1, zeta) minus the singular terms (bounded).
    """

    zeta_star: np.ndarray
    singular_coefficient: np.ndarray
    jumps: tuple[tuple[tuple[float, ...], ...], ...]
    kernel: CascadeKernel = field(repr=False)

    def evaluate(self, zeta: np.ndarray | float) -> np.ndarray:
        return self.kernel.Q1(zeta)

    def regular(self, zeta: np.ndarray | float) -> np.ndarray:
        zeta = np.asarray(zeta, dtype=float)
        out = self.kernel.Q1(zeta)
        m = self.kernel.m
        for i in range(m):
            for j in range(i, m):
                c, zs = self.singular_coefficient[i, j], self.zeta_star[i, j]
                if c == 0.0:
                    continue
                below = zeta < zs
                gap = np.where(below, zs - zeta, 1.0)
                out[..., i, j] -= np.where(below, c / np.sqrt(gap), 0.0)
        return out


@dataclass(frozen=True)
class CascadeTransform:
    """The discretised transformation eps~ = eps - int_0^z Q(z, zeta) eps(zeta) dzeta on a grid.

    ``matrix`` (len(z) m x len(z) m, index n*m + i) is the integral operator applied to the
    piecewise-linear interpolant of eps (exact in that interpolant up to the kernel error).  The
    inverse solves (I - matrix) eps = eps~ by block forward substitution: the Nystrom form of the
    reciprocity relation Q_I(z, zeta) = Q(z, zeta) + int_zeta^z Q(z, s) Q_I(s, zeta) ds, without
    forming Q_I."""

    z: np.ndarray
    m: int
    matrix: np.ndarray = field(repr=False)

    def apply(self, eps: np.ndarray) -> np.ndarray:
        """eps (..., len(z), m) -> eps~ (..., len(z), m)."""
        eps = np.asarray(eps, dtype=float)
        flat = eps.reshape(eps.shape[:-2] + (-1,))
        return (flat - flat @ self.matrix.T).reshape(eps.shape)

    def inverse(self, eps_tilde: np.ndarray) -> np.ndarray:
        """eps~ (..., len(z), m) -> eps with eps - int_0^z Q eps = eps~ (discrete inverse)."""
        et = np.asarray(eps_tilde, dtype=float)
        Nz, m = len(self.z), self.m
        perm = (np.arange(Nz)[:, None] * m + (m - 1 - np.arange(m))[None, :]).ravel()
        L = np.eye(Nz * m)[np.ix_(perm, perm)] - self.matrix[np.ix_(perm, perm)]
        rhs = et.reshape(et.shape[:-2] + (Nz * m,))[..., perm]
        sol = solve_triangular(L, rhs.reshape(-1, Nz * m).T, lower=True, check_finite=False).T
        out = np.empty_like(sol)
        out[:, perm] = sol
        return out.reshape(et.shape)


@dataclass(frozen=True)
class CascadeKernel:
    """Solution of (app:k2).

    ``s``: nodes in s = sqrt(z) (uniform in s up to the first of the ``singular_points`` c, then
    per segment uniform in sqrt(s - sqrt(c)); double nodes at sqrt(c));
    ``v[n, i, j] = s_n q_ij(s_n^2)`` (the smooth, sqrt(z)-scaled traces q_ij = Q_ij(., 0), zero
    for i > j); ``a[n, i, j] = s_n A0_check_ij(s_n^2)`` (strictly lower).  Evaluate with
    :meth:`q`, :meth:`Q`, :meth:`Q1`, :meth:`A0_check`; :attr:`boundary_trace` describes the
    jumps and the (1 - zeta)^{-1/2} singularities of Q(1, .).  ``diagnostics.error_estimate``:
    Richardson estimate (from the N/2 and N/4 solves) of max_z sqrt(z) |q - q_exact| and of the
    same norm of A0_check.
    """

    m: int
    n: int
    s: np.ndarray = field(repr=False)
    v: np.ndarray = field(repr=False)
    a: np.ndarray = field(repr=False)
    lam_minus: tuple[Callable[..., object], ...] = field(repr=False)
    gamma_sing: np.ndarray = field(repr=False)
    breakpoints: tuple[float, ...]
    diagnostics: SolverDiagnostics
    _grid: _SGrid = field(repr=False)
    _tr: tuple[_Transit, ...] = field(repr=False)

    # ---- transit times ---------------------------------------------------------------------
    def transit(self, k: int, z: np.ndarray | float) -> np.ndarray:
        """Phi_k(z) = int_0^z dzeta / lambda_k(zeta) (k 0-based)."""
        return self._tr[k](z)

    def transit_inverse(self, k: int, tau: np.ndarray | float) -> np.ndarray:
        return self._tr[k].inv(tau)

    @property
    def singular_growth(self) -> np.ndarray:
        """g_i = b_i^2 Phi_i(1) for each row i whose weakly singular diagonal term makes its trace
        grow (0 for the others), b_i = Gamma_sing,ii (pi / lambda_i(0))^{1/2}.

        Why: on the diagonal the boundary condition of (app:k2) is the Abel-type convolution equation
        lambda(0) q - lambda(0) q * g = -g in tau = Phi(z); with g = gamma tau^{-1/2} its solution is
        q = -(b / lambda(0)) [1 / sqrt(pi tau) + b erfcx(-b sqrt(tau))], b = gamma sqrt(pi) (exact
        solutions of ``tests/kernels/test_cascade.py``), which grows like (2 b^2 / lambda(0))
        exp(b^2 tau) for b > 0 and stays bounded for b < 0.  The traces (so the gains) carry the
        factor exp(g_i): a design with a large g_i has large gains, however right they are
        (``docs/methods-observer.md`` section 8: the regular part of Gamma_0 shifts the size, the
        growth with b^2 Phi(1) is this one).  Q is triangular, so the diagonal sets the growth."""
        out = np.zeros(self.m)
        for i in range(self.m):
            lam0 = float(_lam(self.lam_minus[i], 0.0))
            b = float(self.gamma_sing[i, i]) * math.sqrt(math.pi / lam0)
            if b > 0.0:
                out[i] = b * b * float(self.transit(i, 1.0))
        return out

    @property
    def singular_points(self) -> tuple[float, ...]:
        """The z in (0, 1) where the traces q (and A0_check) may jump (the breakpoints) or have
        kinks or sqrt(z - c) behaviour (points derived from them); q is smooth in sqrt(z) between
        them.  Q_ij(z, .) inherits them along the curves Phi_i(eta) = Phi_i(z) - Phi_j(zeta), eta = c."""
        return tuple(float(c) for c in self._grid.cuts)

    # ---- evaluation ------------------------------------------------------------------------
    def q(self, z: np.ndarray | float) -> np.ndarray:
        """Traces q(z) = Q(z, 0), shape z.shape + (m, m); +-inf at z = 0 where Gamma_sing_ij != 0."""
        z = np.clip(np.asarray(z, dtype=float), 0.0, 1.0)
        return _divide_by_s(self._grid, self.v, np.sqrt(z))

    def A0_check(self, z: np.ndarray | float) -> np.ndarray:
        """The output A0_check(z) of (app:k2) (strictly lower triangular), shape z.shape + (m, m)."""
        z = np.clip(np.asarray(z, dtype=float), 0.0, 1.0)
        return _divide_by_s(self._grid, self.a, np.sqrt(z))

    def _qij(self, i: int, j: int, eta: np.ndarray) -> np.ndarray:
        return _divide_by_s(self._grid, self.v[:, i, j], np.sqrt(np.clip(eta, 0.0, 1.0)))

    def Q(self, z: np.ndarray | float, zeta: np.ndarray | float) -> np.ndarray:
        """Q(z, zeta), shape broadcast(z, zeta) + (m, m); NaN where zeta > z.

        On the line Phi_j(zeta) = Phi_i(z) (j > i) the value from below (zeta <= zeta*) is taken."""
        z, zeta = np.broadcast_arrays(np.asarray(z, dtype=float), np.asarray(zeta, dtype=float))
        if z.ndim == 0:
            return self.Q(z.reshape(1), zeta.reshape(1))[0]
        m = self.m
        out = np.zeros(z.shape + (m, m))
        zc = np.clip(z, 0.0, 1.0)
        ze = np.clip(np.minimum(zeta, z), 0.0, 1.0)
        for i in range(m):
            for j in range(i, m):
                if j == i:
                    D = self._tr[i].diff(ze, zc)
                    valid = np.ones(z.shape, dtype=bool)
                else:
                    D = self._tr[i](zc) - self._tr[j](ze)
                    valid = D >= 0
                eta = self._tr[i].inv(np.maximum(D, 0.0))
                qv = self._qij(i, j, eta)
                ratio = _lam(self.lam_minus[j], 0.0) / _lam(self.lam_minus[j], ze)
                out[..., i, j] = np.where(valid, ratio * np.where(valid, qv, 0.0), 0.0)
        out[zeta > z] = np.nan
        return out

    def Q1(self, zeta: np.ndarray | float) -> np.ndarray:
        """Q(1, zeta), the kernel of the feedback (sfb2)."""
        return self.Q(1.0, zeta)

    @property
    def boundary_trace(self) -> BoundaryTrace:
        m = self.m
        zs = np.full((m, m), np.nan)
        c = np.zeros((m, m))
        jumps: list[list[tuple[float, ...]]] = []
        lam0 = np.array([float(_lam(f, 0.0)) for f in self.lam_minus])
        for i in range(m):
            row: list[tuple[float, ...]] = []
            for j in range(m):
                if j < i:
                    row.append(())
                    continue
                star = 1.0 if j == i else float(self._tr[j].inv(self._tr[i].total))
                zs[i, j] = star
                c[i, j] = -self.gamma_sing[i, j] / math.sqrt(lam0[i] * float(_lam(self.lam_minus[j], star)))
                pts = [] if j == i else [star]
                for b in self.breakpoints:
                    pts.append(float(self._tr[j].inv(self._tr[i].total - self._tr[i](b))))
                row.append(tuple(sorted(p for p in pts if 0.0 < p < 1.0)))
            jumps.append(row)
        return BoundaryTrace(zeta_star=zs, singular_coefficient=c,
                             jumps=tuple(tuple(r) for r in jumps), kernel=self)

    # ---- the transformation (firstdecouplp) ------------------------------------------------
    def transform_operator(self, z: np.ndarray) -> CascadeTransform:
        """The operator eps -> eps~ on the grid z (increasing, z[0] = 0, z[-1] <= 1)."""
        return CascadeTransform(z=np.asarray(z, dtype=float).copy(), m=self.m, matrix=_transform_matrix(self, z))

    def transform(self, z: np.ndarray, eps: np.ndarray) -> np.ndarray:
        return self.transform_operator(z).apply(eps)

    def inverse_transform(self, z: np.ndarray, eps_tilde: np.ndarray) -> np.ndarray:
        return self.transform_operator(z).inverse(eps_tilde)


def cascade_transform(kernel: CascadeKernel, z: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """eps~ = eps - int_0^z Q(z, zeta) eps(zeta) dzeta (firstdecouplp) for eps (..., len(z), m)."""
    return kernel.transform(z, eps)


def inverse_cascade_transform(kernel: CascadeKernel, z: np.ndarray, eps_tilde: np.ndarray) -> np.ndarray:
    """eps from eps~ (inverse of (firstdecouplp), discrete reciprocity)."""
    return kernel.inverse_transform(z, eps_tilde)


def _transform_matrix(kern: CascadeKernel, z: np.ndarray) -> np.ndarray:
    """T[(n, i), (p, j)] with int_0^{z_n} Q_ij(z_n, .) eps_j = sum_p T eps_j(z_p), eps_j linear.

    Substitution zeta -> eta -> sigma = sqrt(eta):
    int_0^z Q_ij(z, zeta) eps_j(zeta) dzeta = 2 lambda_j(0) int_0^sqrt(z) v_ij(sigma)
    eps_j(zeta_j(z, sigma^2)) / lambda_i(sigma^2) dsigma, a smooth integrand; panels split at the
    images of the grid nodes (eps_j has kinks there) and at the cuts sqrt(c) (v is smooth between)."""
    z = np.asarray(z, dtype=float)
    if z.ndim != 1 or len(z) < 2 or z[0] != 0.0 or np.any(np.diff(z) <= 0) or z[-1] > 1.0:
        raise ValueError("z must be an increasing grid with z[0] = 0 and z[-1] <= 1")
    m, Nz = kern.m, len(z)
    g = kern._grid
    T = np.zeros((Nz * m, Nz * m))
    out_n = np.arange(1, Nz)
    zn = z[1:]
    rz = np.sqrt(zn)
    xg, wg = gauss_legendre(_GAUSS_T)
    lam0 = np.array([float(_lam(f, 0.0)) for f in kern.lam_minus])
    for i in range(m):
        tri = kern._tr[i]
        for j in range(i, m):
            trj = kern._tr[j]
            # sigma of the grid nodes: Phi_i(eta) = Phi_i(z_n) - Phi_j(z_p)
            rest = tri(zn)[:, None] - trj(z)[None, :]
            sig_nodes = np.where(rest >= 0, np.sqrt(tri.inv(np.maximum(rest, 0.0))), 0.0)
            sig_bp = np.minimum(g.sqrt_bp[None, :], rz[:, None])
            ends = np.stack([np.zeros_like(rz), rz], axis=1)
            edges = np.sort(np.concatenate([sig_nodes, sig_bp, ends], axis=1), axis=1)
            edges = np.minimum(edges, rz[:, None])
            half = 0.5 * np.diff(edges, axis=1)
            mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
            sigma = (mid[:, :, None] + half[:, :, None] * xg).reshape(len(zn), -1)
            w = (half[:, :, None] * wg).reshape(len(zn), -1)
            eta = sigma * sigma
            zb = np.broadcast_to(zn[:, None], eta.shape)
            zeta = np.minimum(trj.inv(tri.diff(eta, zb)), zb)
            vv = _interp(g, kern.v[:, i, j], sigma)
            wt = w * 2.0 * lam0[j] * vv / _lam(kern.lam_minus[i], eta)
            p = np.clip(np.searchsorted(z, zeta, side="right") - 1, 0, Nz - 2)
            th = (zeta - z[p]) / (z[p + 1] - z[p])
            rows = np.broadcast_to(out_n[:, None] * m + i, eta.shape)
            for col, weight in ((p, 1.0 - th), (p + 1, th)):
                flat = (rows * (Nz * m) + col * m + j).ravel()
                T += np.bincount(flat, weights=(wt * weight).ravel(), minlength=(Nz * m) ** 2).reshape(Nz * m, Nz * m)
    return T


# --------------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------------


def _cuts(tr: Sequence[_Transit], bp: np.ndarray) -> np.ndarray:
    """Segment ends: the breakpoints b and the first-generation derived points
    z = Phi_i^{-1}(Phi_i(b1) + Phi_k(b2)), k >= i, b1 in {0} u B, b2 in B, where the moving jump of
    Gamma_0,kj(zeta_k(z, .)) meets a jump (b1) or the sqrt-end (b1 = 0) of q_ik (kinks or
    sqrt-type behaviour of q there)."""
    if len(bp) == 0:
        return bp
    pts = list(bp)
    m = len(tr)
    for i in range(m):
        for k in range(i, m):
            for b1 in [0.0, *bp]:
                for b2 in bp:
                    t = float(tr[i](b1)) + float(tr[k](b2))
                    if t < tr[i].total:
                        pts.append(float(tr[i].inv(t)))
    arr = np.array(sorted(p for p in pts if 0.0 < p < 1.0))
    keep = np.concatenate([[True], np.diff(arr) > 1e-12]) if len(arr) else np.zeros(0, dtype=bool)
    return arr[keep]


def _validate_lambdas(lam: Sequence[Callable[..., object]]) -> None:
    zs = np.linspace(0.0, 1.0, 257)
    vals = np.stack([_lam(f, zs) for f in lam])
    if not np.all(np.isfinite(vals)) or np.any(vals <= 0):
        raise ValueError("lam_minus must be positive on [0, 1]")
    if np.any(np.diff(vals, axis=0) >= 0):
        raise ValueError("lam_minus must be strictly decreasing: lambda_1(z) > ... > lambda_m(z)")


def _compare(fine: tuple, coarse: tuple) -> float:
    """max over coarse cell midpoints of the difference of the sqrt(z)-scaled solutions."""
    gc = coarse[0]
    mids = 0.5 * (gc.s[1:] + gc.s[:-1])
    mids = mids[np.diff(gc.s) > 0]
    d = 0.0
    for k in (1, 2):
        d = max(d, float(np.max(np.abs(_interp(fine[0], fine[k], mids) - _interp(gc, coarse[k], mids)))))
    return d


def solve_cascade_kernel(
    *,
    lam_minus: Sequence[Callable[..., object]],
    gamma_reg: Callable[[np.ndarray], np.ndarray],
    gamma_sing: np.ndarray | None = None,
    breakpoints: Sequence[float] = (),
    n: int = 200,
    estimate_error: bool = True,
) -> CascadeKernel:
    """Solve the controller kernel equations (app:k2) for Q (and the output A0_check).

    ``lam_minus``: the m transport speeds lambda^-_1 > ... > lambda^-_m > 0, vectorised callables
    of z (positional or keyword ``z``).  ``gamma_reg``: z (1-D) -> (len(z), m, m), the regular
    part of Gamma_0, allowed to jump at ``breakpoints``; ``gamma_sing``: the constant m x m
    coefficient of z^{-1/2} (default 0).  ``n``: cells in s = sqrt(z).  ``estimate_error``: also
    solve with n/2 and n/4 for ``diagnostics.error_estimate`` (Richardson with the observed order).
    """
    lam = tuple(lam_minus)
    m = len(lam)
    if m < 1:
        raise ValueError("need at least one speed")
    if n < 4:
        raise ValueError("n must be at least 4")
    _validate_lambdas(lam)
    gs = np.zeros((m, m)) if gamma_sing is None else np.array(gamma_sing, dtype=float).reshape(m, m)
    bp = np.array(sorted(set(float(b) for b in breakpoints)), dtype=float)
    if np.any((bp < 0) | (bp > 1)) or not np.all(np.isfinite(bp)):
        raise ValueError("breakpoints must lie in [0, 1]")
    bp = bp[(bp > 0) & (bp < 1)]
    tr = tuple(_Transit(f) for f in lam)
    lam0 = np.array([float(_lam(f, 0.0)) for f in lam])
    pb = _Problem(m=m, lam=lam, tr=tr, lam0=lam0, gamma_reg=gamma_reg, gamma_sing=gs, bp=bp,
                  cuts=_cuts(tr, bp))
    fine = _solve_core(pb, n)
    g, V, Aout, residual = fine
    if not (np.all(np.isfinite(V)) and np.all(np.isfinite(Aout))):
        raise ConvergenceError("non-finite kernel values: check gamma_reg, gamma_sing and lam_minus")
    err = float("nan")
    if estimate_error and n >= 8:
        half = _solve_core(pb, n // 2)
        d1 = _compare(fine, half)
        if n >= 16:
            quarter = _solve_core(pb, n // 4)
            d2 = _compare(half, quarter)
            p = math.log2(d2 / d1) if d1 > 0 and d2 > 0 else 4.0
            p = min(max(p, 1.0), 4.0)
            err = d1 / (2.0**p - 1.0)
        else:
            err = d1
    for arr in (g.s, V, Aout):
        arr.setflags(write=False)
    diag = SolverDiagnostics(iterations=1, last_update=0.0, error_estimate=err, residual=residual)
    return CascadeKernel(m=m, n=n, s=g.s, v=V, a=Aout, lam_minus=lam, gamma_sing=gs,
                         breakpoints=tuple(float(b) for b in bp), diagnostics=diag, _grid=g, _tr=tr)


# --------------------------------------------------------------------------------------------
# the observer kernel (app:k2o) by reflection
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObserverCascadeKernel:
    """Solution of the observer kernel equations (app:k2o),

        Lambda^- Qb_z + (Qb(z) Lambda^-)_zeta = 0,                                   0 < zeta < z < 1
        Qb(1, zeta) + int_zeta^1 Gammab_0(s) Qb(s, zeta) ds = Gammab_0(zeta) - A0_hat(zeta)
        Qb(z, z) Lambda^-(z) - Lambda^-(z) Qb(z, z) = 0,

    A0_hat strictly upper triangular (its entries i >= j are the conditions), through the
    reflection (numerics.md section 3, checked in docs/methods-cascade.md)
    Qb(z, zeta) = Lambda^-(z) Y^T(1 - zeta, 1 - z) Lambda^-(zeta)^{-1}, where Y = ``mirror`` solves
    (app:k2) for lambda_k(1 - x) and Gamma_0(x) = -Lambda^-(1 - x) Gammab_0^T(1 - x); then
    A0_hat(zeta) = -A0_check_Y^T(1 - zeta) Lambda^-(zeta)^{-1} and the gain (obsg2a)
    ^-L~(z) = -Qb(z, 0) Lambda^-(0) = -Lambda^-(z) Y^T(1, 1 - z) (~ z^{-1/2} if Gammab_sing != 0;
    ``mirror.boundary_trace`` describes its singularities in the reflected variable)."""

    mirror: CascadeKernel
    lam_minus: tuple[Callable[..., object], ...] = field(repr=False)

    @property
    def diagnostics(self) -> SolverDiagnostics:
        return self.mirror.diagnostics

    @property
    def singular_growth(self) -> np.ndarray:
        """The mirror's :attr:`CascadeKernel.singular_growth` (rows of Y, i.e. columns of Qb)."""
        return self.mirror.singular_growth

    def _lam(self, x: np.ndarray) -> np.ndarray:
        return np.stack([_lam(f, x) for f in self.lam_minus], axis=-1)

    def Q(self, z: np.ndarray | float, zeta: np.ndarray | float) -> np.ndarray:
        """Qb(z, zeta), shape broadcast(z, zeta) + (m, m), lower triangular; NaN where zeta > z."""
        z, zeta = np.broadcast_arrays(np.asarray(z, dtype=float), np.asarray(zeta, dtype=float))
        Y = self.mirror.Q(1.0 - zeta, 1.0 - z)
        return self._lam(z)[..., :, None] * np.swapaxes(Y, -1, -2) / self._lam(zeta)[..., None, :]

    def A0_hat(self, zeta: np.ndarray | float) -> np.ndarray:
        """The output A0_hat(zeta) of (app:k2o) (strictly upper triangular)."""
        zeta = np.asarray(zeta, dtype=float)
        return -np.swapaxes(self.mirror.A0_check(1.0 - zeta), -1, -2) / self._lam(zeta)[..., None, :]

    def L_tilde(self, z: np.ndarray | float) -> np.ndarray:
        """^-L~(z) = -Qb(z, 0) Lambda^-(0) of (obsg2a)."""
        z = np.asarray(z, dtype=float)
        return -self._lam(z)[..., :, None] * np.swapaxes(self.mirror.Q1(1.0 - z), -1, -2)


def solve_observer_cascade_kernel(
    *,
    lam_minus: Sequence[Callable[..., object]],
    gamma_bar_reg: Callable[[np.ndarray], np.ndarray],
    gamma_bar_sing: np.ndarray | None = None,
    breakpoints: Sequence[float] = (),
    n: int = 200,
    estimate_error: bool = True,
) -> ObserverCascadeKernel:
    """Solve (app:k2o) with Gammab_0(zeta) = gamma_bar_reg(zeta) + gamma_bar_sing (1 - zeta)^{-1/2}
    (the observer's singularity sits at the sensor end zeta = 1), jumps of gamma_bar_reg at
    ``breakpoints``; see :class:`ObserverCascadeKernel`."""
    lam = tuple(lam_minus)
    m = len(lam)
    gs = np.zeros((m, m)) if gamma_bar_sing is None else np.array(gamma_bar_sing, dtype=float).reshape(m, m)
    lam1 = np.array([float(_lam(f, 1.0)) for f in lam])

    def lam_at(x: np.ndarray) -> np.ndarray:
        return np.stack([_lam(f, x) for f in lam], axis=-1)

    def mirror_reg(x: np.ndarray) -> np.ndarray:
        # -Lambda(1-x) Gb_reg^T(1-x) - (Lambda(1-x) - Lambda(1)) Gb_sing^T x^{-1/2} (bounded)
        x = np.asarray(x, dtype=float)
        L = lam_at(1.0 - x)
        out = -L[:, :, None] * np.swapaxes(np.asarray(gamma_bar_reg(1.0 - x), dtype=float), -1, -2)
        pos = x > 0
        dl = (L[pos] - lam1[None, :]) / np.sqrt(x[pos])[:, None]
        out[pos] -= dl[:, :, None] * gs.T[None]
        return out

    def reflect(f: Callable[..., object]) -> Callable[[np.ndarray], np.ndarray]:
        return lambda x: _lam(f, 1.0 - np.asarray(x, dtype=float))

    lam_mirror = tuple(reflect(f) for f in lam)
    mirror = solve_cascade_kernel(lam_minus=lam_mirror, gamma_reg=mirror_reg, gamma_sing=-lam1[:, None] * gs.T,
                                  breakpoints=[1.0 - b for b in breakpoints], n=n, estimate_error=estimate_error)
    return ObserverCascadeKernel(mirror=mirror, lam_minus=lam)
