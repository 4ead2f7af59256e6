"""The parabolic kernel P of the controller kernel equations (app:k1), lines 1-4.

On 0 <= zeta <= z <= 1 the kernel P(z, zeta) in R^{m x m} (m = n_-) of the transformation
(bcoord), w~ = w - int_0^z P(z, zeta) w(zeta) dzeta, satisfies (paper, (app:k1))

    Theta(z) P_zz - (P(z) Theta)_{zeta zeta}(zeta) = P (F(zeta) + mu_c I)            (app:k1), 1
    (P(z) Theta)_zeta(0) = P(z, 0) Theta(0) Q_0 - F~_0(z)                            (app:k1), 2
    Theta P'(z, z) + Theta P_z(z, z) + (P(z) Theta)_zeta(z) = -(F(z) + mu_c I)      (app:k1), 3
    P(z, z) Theta(z) - Theta(z) P(z, z) = 0,   P(0, 0) = Q_0                         (app:k1), 4

and maps w_t = Theta w'' + F w, w'(0) = Q_0 w(0) into the target (plantt),
w~_t = Theta w~'' - mu_c w~ + F~_0(z) w~(0), w~'(0) = 0, with F~_0 strictly lower triangular.
F~_0 is an *output* of the solver.

Method (docs/methods-parabolic.md): the equations decouple by rows; entry (i, j) is a wave
equation in the characteristic coordinates x = phi_i(z), y = phi_j(zeta),
phi_k(s) = int_0^s theta_k^{-1/2}.  With P_ij = theta_i(z)^{1/4} theta_j(zeta)^{-3/4} G,

    G_xx - G_yy = c(x, y) G + s(x, y),
    c = gamma_j(zeta) - gamma_i(z) + F_jj(zeta) + mu_c,
    s = theta_i(z)^{-1/4} theta_j(zeta)^{3/4} sum_{k != j} P_ik(z, zeta) F_kj(zeta),
    gamma_k = theta_k''/4 - 3 theta_k'^2/(16 theta_k).

The Riemann variables A = G_x - G_y and B = G_x + G_y obey dA/dx = c G + s along the lines
y - x = const, dB/dx = c G + s along y + x = const, and dG/dx = A along y + x = const.  They are
integrated with the trapezoidal rule on a grid with dx = dy = h (characteristics through the
nodes), starting exactly on the curved diagonal, and the whole is iterated by successive
approximations (Picard sweeps) until the update is below ``tol``.  Second order in h.

Artificial data: for i > j the diagonal data do not reach the sub-triangle next to
(z, zeta) = (1, 0) bounded by the characteristic through (1, 1).  There F~_0,ij(z) is continued
*constantly* from the value it has at the foot z*_ij of that characteristic,
F~_0,ij(z) = F~_0,ij(z*_ij) for z > z*_ij (docs/methods-parabolic.md, section 3).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.polynomial import Chebyshev
from scipy.interpolate import CubicSpline

from ._base import ConvergenceError, SolverDiagnostics
from ._base import as_scalar_function as _as_scalar_fn
from ._base import chebfun as _chebfun

if TYPE_CHECKING:  # pragma: no cover
    from ..plant import Plant

__all__ = [
    "EntryGrid",
    "ParabolicKernel",
    "ObserverParabolicKernel",
    "solve_observer_parabolic_kernel",
    "solve_observer_parabolic_kernel_for",
    "solve_parabolic_kernel",
    "solve_parabolic_kernel_for",
]

ScalarFn = Callable[[np.ndarray], np.ndarray]
MatrixFn = Callable[[np.ndarray], np.ndarray]


# ----------------------------------------------------------------------------- 1-D helpers
def _as_matrix_fn(F: Callable[[np.ndarray], np.ndarray] | np.ndarray, m: int) -> MatrixFn:
    if callable(F):

        def g(z: np.ndarray) -> np.ndarray:
            z = np.asarray(z, dtype=float)
            return np.broadcast_to(np.asarray(F(z), dtype=float), z.shape + (m, m)).copy()

        return g
    a = np.asarray(F, dtype=float).reshape(m, m)
    return lambda z: np.broadcast_to(a, np.shape(z) + (m, m)).copy()


def _invert_increasing(fun: Callable[[np.ndarray], np.ndarray], dfun: Callable[[np.ndarray], np.ndarray],
                       target: np.ndarray) -> np.ndarray:
    """Solve fun(z) = target for z in [0, 1], fun strictly increasing (Newton from a table)."""
    target = np.asarray(target, dtype=float)
    zt = np.linspace(0.0, 1.0, 129)
    ft = fun(zt)
    z = np.interp(target, ft, zt)
    for _ in range(30):
        step = (fun(z) - target) / dfun(z)
        z = np.clip(z - step, 0.0, 1.0)
        if float(np.max(np.abs(step), initial=0.0)) <= 1e-14:
            break
    return z


def _inverse(fun: Callable[[np.ndarray], np.ndarray], dfun: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
    """The inverse of a smooth strictly increasing function on [0, 1], as a Chebyshev interpolant
    on [fun(0), fun(1)] (values clipped to [0, 1])."""
    a, b = float(fun(np.array(0.0))), float(fun(np.array(1.0)))
    cheb = _chebfun(lambda x: _invert_increasing(fun, dfun, x), domain=(a, b), max_degree=512)

    def inv(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return np.clip(cheb(np.clip(x, a, b)), 0.0, 1.0)

    return inv


@dataclass(frozen=True)
class _Component:
    """One diffusion coefficient theta_k with what the characteristic coordinates need."""

    theta: ScalarFn
    cheb: Chebyshev  # theta
    d1: Chebyshev  # theta'
    d2: Chebyshev  # theta''
    phi: Chebyshev  # int_0^z theta^{-1/2}
    length: float  # phi(1)
    inverse: Callable[[np.ndarray], np.ndarray]  # phi^{-1}

    @staticmethod
    def build(theta: ScalarFn) -> _Component:
        cheb = _chebfun(theta)
        inv_sqrt = _chebfun(lambda z: 1.0 / np.sqrt(theta(z)))
        phi = inv_sqrt.integ(lbnd=0.0)
        slope = lambda z: 1.0 / np.sqrt(theta(z))
        return _Component(theta, cheb, cheb.deriv(1), cheb.deriv(2), phi, float(phi(1.0)), _inverse(phi, slope))

    def slope(self, z: np.ndarray) -> np.ndarray:
        """phi'(z) = theta(z)^{-1/2}."""
        return 1.0 / np.sqrt(self.theta(z))

    def phi_inv(self, x: np.ndarray) -> np.ndarray:
        return self.inverse(x)

    def gamma(self, z: np.ndarray) -> np.ndarray:
        """gamma = theta''/4 - 3 theta'^2 / (16 theta): the Liouville potential."""
        th = self.theta(z)
        return self.d2(z) / 4.0 - 3.0 * self.d1(z) ** 2 / (16.0 * th)


# ------------------------------------------------------------------ integration along lines
@dataclass(frozen=True)
class _Lines:
    """A family of characteristic lines through the valid nodes, stored ragged.

    ``order`` lists flat node indices line after line, each line in its direction of integration;
    ``starts`` is the offset of each line's first node.  ``d0`` is the distance (in x) from the
    line's starting point to its first node (a partial first step), ``z0`` the z of the starting
    point on the diagonal (NaN where the line starts at a node of zeta = 0).
    """

    order: np.ndarray
    starts: np.ndarray
    line_of: np.ndarray
    first_of: np.ndarray
    d0: np.ndarray
    key: np.ndarray  # sigma = k + l (B family) or c = k - l (A family), per line

    @staticmethod
    def make(flat: np.ndarray, key: np.ndarray, k: np.ndarray, *, reverse: bool = False) -> _Lines:
        sort = np.lexsort((-k if reverse else k, key))
        order = flat[sort]
        skey = key[sort]
        uniq, starts = np.unique(skey, return_index=True)
        lengths = np.diff(np.append(starts, len(order)))
        line_of = np.repeat(np.arange(len(starts)), lengths)
        return _Lines(order, starts, line_of, starts[line_of], np.zeros(len(starts)), uniq)

    def with_d0(self, d0: np.ndarray) -> _Lines:
        return _Lines(self.order, self.starts, self.line_of, self.first_of, d0, self.key)

    def integrate(self, v: np.ndarray, h: float, y0: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """y along each line with dy/dt = v, y(start) = y0; trapezoidal rule, step h.

        ``v`` is given per node in line order; ``v0`` is v at the (off-grid) starting point, used
        for the partial first step of length d0.
        """
        cs = np.cumsum(v)
        vf = v[self.first_of]
        local = cs - (cs[self.first_of] - vf)
        t = h * (local - 0.5 * vf - 0.5 * v)
        start = y0 + 0.5 * self.d0 * (v0 + v[self.starts])
        return t + start[self.line_of]


# ------------------------------------------------------------------------- one kernel entry
def _empty() -> np.ndarray:
    return np.zeros(0)


@dataclass
class _Entry:
    """Work data of the entry P_ij on its characteristic grid (x_k, y_l) = (k h, l h)."""

    i: int
    j: int
    L: int
    zeta: np.ndarray  # (L+1,)
    y: np.ndarray  # (L+1,)
    mask: np.ndarray  # (n+1, L+1) bool: zeta_l <= z_k
    last: np.ndarray  # (n+1,) last valid l per row
    psi: np.ndarray  # (n+1,) y of the diagonal at x_k, phi_j(z_k)
    c: np.ndarray  # (n+1, L+1) coefficient of G
    gam_G: np.ndarray  # (n+1,) G on the diagonal at z_k
    gam_Gy: np.ndarray  # (n+1,) G_y on the diagonal at z_k (i != j; for i == j it is computed)
    blines: _Lines
    b_start: dict[str, np.ndarray]  # diagonal data at the B-lines' starting points
    a_gamma: _Lines | None  # A-lines starting (or, for j < i, ending) on the diagonal
    a_gamma_start: dict[str, np.ndarray]
    a_gamma_sign: float
    a_refl: _Lines | None  # A-lines starting at zeta = 0 (reflection)
    refl_nodes: np.ndarray  # k of the starting nodes of a_refl lines (flat index = k*(L+1))
    r: float  # Robin coefficient of the reflection, in G units
    refl_f_scale: np.ndarray  # (n+1,) theta_i(z_k)^{-1/4} theta_j(0)^{1/4}: F~0 -> G units
    x_star: float  # j < i: foot of the characteristic through (1, 1); else nan
    type1_nodes: np.ndarray  # j < i: k of the zeta = 0 nodes reached from the diagonal
    kink_corr: np.ndarray | None = None  # j > i: correction of G for the jump of A on x = y
    sources: list[tuple[int, np.ndarray, np.ndarray]] = field(default_factory=list)
    n_ghost: int = 3
    G: np.ndarray = field(default_factory=_empty)  # (n+1, L+1+n_ghost): G with ghost values
    A: np.ndarray = field(default_factory=_empty)  # (n+1, L+1), filled at the end
    B: np.ndarray = field(default_factory=_empty)
    F0: np.ndarray = field(default_factory=_empty)  # (n+1,) F~_0,ij(z_k)
    F0_star: float = 0.0  # j < i: F~_0,ij(z*), the artificial value
    # sweep state on the valid nodes in B-line order, and index maps (see _RowSolver._prepare)
    GB: np.ndarray = field(default_factory=_empty)
    AB: np.ndarray = field(default_factory=_empty)
    BB: np.ndarray = field(default_factory=_empty)
    RB: np.ndarray = field(default_factory=_empty)
    g2d: np.ndarray = field(default_factory=_empty)
    cB: np.ndarray = field(default_factory=_empty)
    refl_pos: np.ndarray = field(default_factory=_empty)
    t1_pos: np.ndarray = field(default_factory=_empty)
    inv: np.ndarray = field(default_factory=_empty)
    ag_pos: np.ndarray | None = None
    ar_pos: np.ndarray | None = None
    diag_pos: np.ndarray | None = None
    src_b: list[tuple[int, list[np.ndarray], list[np.ndarray]]] = field(default_factory=list)
    sep: dict[str, np.ndarray] | None = None  # j < i: the characteristic through the corner
    kink_cross: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None  # B-lines crossing a kink


@dataclass(frozen=True, kw_only=True)
class EntryGrid:
    """The solution of one entry P_ij on its characteristic grid.

    Nodes are (z[k], zeta[l]) with x = phi_i(z) = k h and y = phi_j(zeta) = l h; ``valid`` marks
    zeta <= z.  ``P``, ``P_z`` and ``PTheta_zeta`` (= d/dzeta (theta_j(zeta) P_ij)) are NaN at
    invalid nodes (at the nodes of the kink line of an entry j > i, P_z and PTheta_zeta are the
    mean of both sides).  ``z_star`` is, for i > j, the z where the characteristic through (1, 1)
    meets zeta = 0 (the artificial region is below that characteristic), NaN otherwise.
    """

    i: int
    j: int
    h: float
    z: np.ndarray
    zeta: np.ndarray
    valid: np.ndarray
    P: np.ndarray
    P_z: np.ndarray
    PTheta_zeta: np.ndarray
    z_star: float


def _inner(mask: np.ndarray, arr: np.ndarray) -> np.ndarray:
    return np.where(mask, arr, 0.0)


def _p1(G: np.ndarray, h: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Piecewise linear interpolation of node values G[k, l] at (x, y) = (k h, l h).

    Each cell is split along its (1, 1) diagonal, so the kink line x = y of the entries j > i
    (a line of nodes) is an edge of the triangulation: second order on both of its sides.
    """
    n = G.shape[0] - 1
    u = np.clip(x / h, 0.0, n)
    k = np.minimum(np.floor(u).astype(int), n - 1)
    fu = u - k
    W = G.shape[1]
    v = np.clip(y / h, 0.0, W - 1)
    l = np.minimum(np.floor(v).astype(int), W - 2)
    fv = v - l
    g00, g10, g11, g01 = G[k, l], G[k + 1, l], G[k + 1, l + 1], G[k, l + 1]
    return np.where(fu >= fv, g00 + fu * (g10 - g00) + fv * (g11 - g10), g00 + fv * (g01 - g00) + fu * (g11 - g01))


def _refine(Gc: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The piecewise linear interpolant (:func:`_p1`) of coarse node values at the nodes of the grid
    with half the spacing: ``out[2a + s, 2b + t]`` for s, t in {0, 1}; shape ``shape``."""
    nr, nc = shape
    ar, ac = (nr + 2) // 2, (nc + 2) // 2
    C = np.zeros((ar + 1, ac + 1))
    r, c = min(ar + 1, Gc.shape[0]), min(ac + 1, Gc.shape[1])
    C[:r, :c] = Gc[:r, :c]
    out = np.empty((2 * ar, 2 * ac))
    out[0::2, 0::2] = C[:ar, :ac]
    out[1::2, 0::2] = 0.5 * (C[:ar, :ac] + C[1 : ar + 1, :ac])
    out[0::2, 1::2] = 0.5 * (C[:ar, :ac] + C[:ar, 1 : ac + 1])
    out[1::2, 1::2] = 0.5 * (C[:ar, :ac] + C[1 : ar + 1, 1 : ac + 1])
    return out[:nr, :nc]


def _fill_ghosts(G: np.ndarray, *, Gy: np.ndarray, last: np.ndarray, psi: np.ndarray, y: np.ndarray, h: float,
                 gam_G: np.ndarray, n_ghost: int) -> None:
    """Ghost values of G beyond the diagonal curve, row by row (in place).

    G(y) = G_Gamma + G_y,Gamma (y - psi) + c2 (y - psi)^2 with c2 fitted to a node at least h/2
    inside; G_Gamma and G_y,Gamma (``Gy``) are diagonal data (for i == j, G_y = (B - A)/2 at the
    diagonal node).  Third order, used for interpolation next to the curve only.
    """
    n = G.shape[0] - 1
    L = len(y) - 1
    rows = np.arange(n + 1)
    lref = last.copy()
    close = psi - y[np.minimum(lref, L)] < 0.5 * h
    lref = np.where(close, lref - 1, lref)
    ok = lref >= 0
    lref = np.maximum(lref, 0)
    dref = y[lref] - psi
    gref = G[rows, lref]
    neg = dref < 0
    c2 = np.where(ok & neg, (gref - gam_G - Gy * dref) / np.where(neg, dref, 1.0) ** 2, 0.0)
    for g in range(1, n_ghost + 1):
        ll = last + g
        dy = ll * h - psi
        G[rows, ll] = gam_G + Gy * dy + c2 * dy**2


class _RowSolver:
    """Row i of P: the entries P_i1 ... P_im, coupled through sum_k P_ik F_kj."""

    def __init__(self, i: int, comps: Sequence[_Component], F: MatrixFn, q: np.ndarray,
                 mu: float, diag: Sequence[Chebyshev], n: int, cache: dict | None = None) -> None:
        self.i = i
        self.cache = {} if cache is None else cache
        self.m = m = len(comps)
        self.comps = comps
        self.n = n
        ci = comps[i]
        self.h = h = ci.length / n
        self.x = h * np.arange(n + 1)
        z = ci.phi_inv(self.x)
        z[0], z[-1] = 0.0, 1.0
        self.z = z
        th_i = ci.theta(z)
        self.th_i = th_i
        self.gam_i = ci.gamma(z)
        self.F = F
        self.mu = mu
        self.q = q
        self.diag = diag
        Fz = F(z)
        p_i = diag[i](z) / np.sqrt(th_i)  # P_ii(z, z)
        self.p_i = p_i
        self.entries = [self._make_entry(j, Fz, p_i) for j in range(m)]
        for e in self.entries:
            self._make_sources(e)
        for e in self.entries:
            self._prepare(e)

    def _pair_inverse(self, kind: str, a: int, b: int) -> Callable[[np.ndarray], np.ndarray]:
        """Inverse of phi_a + phi_b (``sum``) or phi_a - phi_b (``diff``, increasing: theta_a < theta_b)."""
        key = (kind, a, b)
        if key not in self.cache:
            ca, cb = self.comps[a], self.comps[b]
            if kind == "sum":
                self.cache[key] = _inverse(lambda s: ca.phi(s) + cb.phi(s), lambda s: ca.slope(s) + cb.slope(s))
            else:
                self.cache[key] = _inverse(lambda s: ca.phi(s) - cb.phi(s), lambda s: ca.slope(s) - cb.slope(s))
        return self.cache[key]

    # ------------------------------------------------------------------ geometry of (i, j)
    def _diag_data(self, j: int, zs: np.ndarray) -> dict[str, np.ndarray]:
        """G, A, B and R = c G + s on the diagonal zeta = z (the curve Gamma) at the points zs."""
        i = self.i
        ci, cj = self.comps[i], self.comps[j]
        zs = np.asarray(zs, dtype=float)
        Fz = self.F(zs)
        thi, thj = ci.theta(zs), cj.theta(zs)
        if i == j:
            G = self.diag[i](zs)
            Bv = -(Fz[..., i, i] + self.mu) / 2.0
            R = (Fz[..., i, i] + self.mu) * G
            return {"G": G, "B": Bv, "R": R, "A": np.full(zs.shape, np.nan), "Gy": np.full(zs.shape, np.nan)}
        g = Fz[..., i, j] / (thi - thj)
        Gx = -g * thi**0.25 * thj**0.75
        Gy = g * thi**-0.25 * thj**1.25
        p_i = self.diag[i](zs) / np.sqrt(thi)
        R = thi**-0.25 * thj**0.75 * p_i * Fz[..., i, j]
        return {"G": np.zeros(zs.shape), "A": Gx - Gy, "B": Gx + Gy, "R": R, "Gy": Gy}

    def _make_entry(self, j: int, Fz_row: np.ndarray, p_i: np.ndarray) -> _Entry:
        i, n, h = self.i, self.n, self.h
        ci, cj = self.comps[i], self.comps[j]
        z = self.z
        L = int(np.floor(cj.length / h * (1 + 1e-13)))
        y = h * np.arange(L + 1)
        if i == j:
            zeta = z[: L + 1].copy()
        else:
            zeta = cj.phi_inv(y)
            zeta[0] = 0.0
            if abs(L * h - cj.length) <= 1e-12 * cj.length:
                zeta[-1] = 1.0
        if i == j:
            gk, gl = np.meshgrid(np.arange(n + 1), np.arange(L + 1), indexing="ij")
            mask = gl <= gk
        else:
            mask = zeta[None, :] <= z[:, None] * (1 + 1e-14) + 1e-15
        mask[0, 0] = True
        last = mask.sum(axis=1) - 1
        psi = cj.phi(z)
        psi[0] = 0.0
        if i == j:
            psi = self.x.copy()
        Fzeta = self.F(zeta)
        c = cj.gamma(zeta)[None, :] - self.gam_i[:, None] + Fzeta[None, :, j, j] + self.mu
        d = self._diag_data(j, z)
        gam_G = d["G"]
        gam_Gy = d["Gy"]
        kk, ll = np.nonzero(mask)
        flat = kk * (L + 1) + ll

        # B-lines: x + y = sigma h, from the diagonal towards zeta = 0 / z = 1 (increasing x)
        bl = _Lines.make(flat, kk + ll, kk)
        sig = bl.key.astype(float)
        k_first = bl.order[bl.starts] // (L + 1)
        if i == j:
            zs = ci.phi_inv(sig * h / 2.0)
        else:
            zs = self._pair_inverse("sum", i, j)(sig * h)
        zs[sig == 0] = 0.0
        xs = ci.phi(zs)
        xs[sig == 0] = 0.0
        if i == j:
            xs = sig * h / 2.0
        d0 = np.clip(self.x[k_first] - xs, 0.0, h)
        bl = bl.with_d0(d0)
        b_start = self._diag_data(j, zs)

        # A-lines: x - y = c h
        cc = kk - ll
        r = float(self.q[j] * np.sqrt(cj.theta(np.array(0.0))) - cj.d1(0.0) / (4.0 * np.sqrt(cj.theta(np.array(0.0)))))
        refl_f_scale = self.th_i**-0.25 * float(cj.theta(np.array(0.0))) ** 0.25
        x_star = np.nan
        type1_nodes = np.zeros(0, dtype=int)
        a_gamma = None
        a_gamma_start: dict[str, np.ndarray] = {}
        a_gamma_sign = 1.0
        kink_jump = 0.0
        kink_cross = None
        if j > i:
            sel_g = cc <= 0  # lines starting on the diagonal (c = 0: the kink line, see below)
            sel_r = cc > 0
            a_gamma = _Lines.make(flat[sel_g], cc[sel_g], kk[sel_g])
            cg = a_gamma.key.astype(float)
            k_first = a_gamma.order[a_gamma.starts] // (L + 1)
            zs = self._pair_inverse("diff", j, i)(-cg * h)
            zs[cg == 0] = 0.0
            xs = ci.phi(zs)
            xs[cg == 0] = 0.0
            a_gamma = a_gamma.with_d0(np.clip(self.x[k_first] - xs, 0.0, h))
            a_gamma_start = self._diag_data(j, zs)
            # the line through the origin carries the jump of A: store the mean of both sides
            # (the reflection gives A = B - 2 r G = B at the origin, since G(0, 0) = 0)
            k0 = cg == 0
            a_gamma_start["A"] = a_gamma_start["A"].copy()
            kink_jump = float(a_gamma_start["A"][k0][0] - a_gamma_start["B"][k0][0])
            a_gamma_start["A"][k0] = 0.5 * (a_gamma_start["A"][k0] + a_gamma_start["B"][k0])
        elif j == i:
            sel_r = cc >= 0
        else:
            x_star = ci.length - cj.length
            sel_g = cc * h <= x_star * (1 + 1e-12)
            sel_r = ~sel_g
            a_gamma = _Lines.make(flat[sel_g], cc[sel_g], kk[sel_g], reverse=True)
            cg = a_gamma.key.astype(float)
            k_last = a_gamma.order[a_gamma.starts] // (L + 1)
            ze = self._pair_inverse("diff", i, j)(cg * h)
            ze[cg == 0] = 0.0
            xe = ci.phi(ze)
            xe[cg == 0] = 0.0
            a_gamma = a_gamma.with_d0(np.clip(xe - self.x[k_last], 0.0, h))
            a_gamma_start = self._diag_data(j, ze)
            a_gamma_sign = -1.0
            type1_nodes = np.nonzero(np.arange(n + 1) * h <= x_star * (1 + 1e-12))[0]
        sep = None
        if j < i and len(type1_nodes) and type1_nodes[-1] < n:
            ks = np.arange(type1_nodes[-1] + 1, n + 1)
            ysep = self.x[ks] - x_star
            l0 = np.clip(np.floor(ysep / h + 1e-12).astype(int), 0, L)
            t = ysep / h - l0
            next_ok = (l0 + 1 <= L) & mask[ks, np.minimum(l0 + 1, L)]
            dpsi = psi[ks] - l0 * h
            tg = np.where(next_ok, 0.0, (ysep - l0 * h) / np.where(dpsi > 0, dpsi, 1.0))
            dg = self._diag_data(j, z[ks])
            corner = self._diag_data(j, np.array([1.0]))
            zstar = float(ci.phi_inv(np.array([x_star]))[0])
            sep = {
                "k": ks, "l0": l0, "t": t, "next_ok": next_ok, "tg": np.clip(tg, 0.0, 1.0), "R_gamma": dg["R"],
                "R_corner": float(corner["R"][0]), "A_corner": float(corner["A"][0]),
                "d": float(self.x[ks[0]] - x_star),
                "f_scale": float(ci.theta(np.array(zstar)) ** -0.25 * cj.theta(np.array(0.0)) ** 0.25),
            }
        a_refl = None
        refl_nodes = np.zeros(0, dtype=int)
        if np.any(sel_r):
            a_refl = _Lines.make(flat[sel_r], cc[sel_r], kk[sel_r])
            refl_nodes = a_refl.key.astype(int)  # the line c starts at the node (c, 0)
        kink_corr = None
        if kink_jump != 0.0:
            # A jumps by kink_jump across the line x = y through the origin (nodes (k, k)).  The
            # trapezoidal sums along B-lines use the mean there, which is right for a full step on
            # either side; a B-line that ends on such a node needs the upper value, and one whose
            # (partial) first step of length d0 ends there needs d0 instead of h.
            kink_corr = np.zeros(len(flat))
            kd = np.arange(1, min(n, L) + 1)
            on_kink = np.zeros((n + 1) * (L + 1), dtype=bool)
            on_kink[kd * (L + 1) + kd] = True
            elem_on = on_kink[bl.order]
            first = np.zeros(len(bl.order), dtype=bool)
            first[bl.starts] = True
            corr = np.zeros(len(bl.order))
            corr[elem_on & ~first] = 0.25 * h * kink_jump
            lines_first = np.nonzero(elem_on[bl.starts])[0]
            for ln in lines_first:
                a = bl.starts[ln]
                b = bl.starts[ln + 1] if ln + 1 < len(bl.starts) else len(bl.order)
                corr[a] = 0.25 * bl.d0[ln] * kink_jump
                corr[a + 1 : b] = 0.25 * (bl.d0[ln] - h) * kink_jump
            # a B-line whose partial first step [x_s, x_first] contains the crossing x_c = sigma h / 2
            # (only near the origin): the trapezoid there misses J/2 (2 x_c - x_s - x_first)
            xf = self.x[bl.order[bl.starts] // (L + 1)]
            xsl = xf - bl.d0
            xc = 0.5 * bl.key * h
            inside = (xc > xsl + 1e-14 * h) & (xc < xf - 1e-14 * h)
            for ln in np.nonzero(inside)[0]:
                a = bl.starts[ln]
                b = bl.starts[ln + 1] if ln + 1 < len(bl.starts) else len(bl.order)
                corr[a:b] += 0.5 * kink_jump * (2.0 * xc[ln] - xsl[ln] - xf[ln])
            # odd B-lines cross x = y in the middle of a step: the integrands have a kink there
            # (R) or a jump plus a kink (A); the jump is harmless at the midpoint, the kink costs
            # [f'] h^2 / 8, corrected with one-sided differences on either side
            ends = np.append(bl.starts[1:], len(bl.order))
            kel = bl.order // (L + 1)
            cross_p, cross_line = [], []
            for ln in np.nonzero(bl.key % 2 == 1)[0]:
                kc = (bl.key[ln] - 1) // 2
                a, b = bl.starts[ln], ends[ln]
                hit = np.nonzero(kel[a:b] == kc)[0]
                if len(hit) and a + hit[0] - 1 >= a and a + hit[0] + 2 < b:
                    cross_p.append(a + hit[0])
                    cross_line.append(ln)
            if cross_p:
                cp = np.array(cross_p)
                after = np.zeros(len(bl.order), dtype=bool)
                line_p = np.full(len(bl.starts), len(bl.order) + 1)
                line_p[np.array(cross_line)] = cp
                after = np.arange(len(bl.order)) > line_p[bl.line_of]
                kink_cross = (cp, np.array(cross_line), after, np.full(len(cp), 0.5))
            kink_full = np.zeros((n + 1) * (L + 1))
            kink_full[bl.order] = corr
            kink_corr = kink_full
        slope_max = float(np.max(np.sqrt(ci.theta(np.linspace(0, 1, 257)) / cj.theta(np.linspace(0, 1, 257)))))
        e = _Entry(
            i=i, j=j, L=L, zeta=zeta, y=y, mask=mask, last=last, psi=psi, c=c, gam_G=gam_G, gam_Gy=gam_Gy,
            blines=bl, b_start=b_start, a_gamma=a_gamma, a_gamma_start=a_gamma_start, a_gamma_sign=a_gamma_sign,
            a_refl=a_refl, refl_nodes=refl_nodes, r=r, refl_f_scale=refl_f_scale, x_star=x_star,
            type1_nodes=type1_nodes, n_ghost=int(np.ceil(slope_max)) + 3,
            kink_corr=kink_corr, sep=sep, kink_cross=kink_cross,
        )
        e.G = np.zeros((n + 1, L + 1 + e.n_ghost))
        e.A = np.zeros((n + 1, L + 1))
        e.B = np.zeros((n + 1, L + 1))
        e.F0 = np.zeros(n + 1)
        return e

    def _make_sources(self, e: _Entry) -> None:
        """Interpolation of P_ik (k != j) at the nodes of P_ij, same z, and its weights."""
        j = e.j
        th_j = self.comps[j].theta(e.zeta)
        Fzeta = self.F(e.zeta)
        for k in range(self.m):
            if k == j:
                continue
            ck = self.comps[k]
            yk = ck.phi(e.zeta) / self.h  # position on the y-grid of P_ik
            yk[0] = 0.0
            top = self.entries[k].L + self.entries[k].n_ghost - 1
            w = th_j**0.75 * ck.theta(e.zeta) ** -0.75 * Fzeta[:, k, j]
            if not np.any(w != 0.0):
                continue
            # linear interpolation in y: the kink line of an entry k > i lies on nodes of every row
            # (y = x), so no interpolation interval straddles it (a cubic stencil would)
            l0 = np.clip(np.floor(yk).astype(int), 0, top - 1)
            t = yk - l0
            idx = np.stack([l0, l0 + 1])
            wts = np.stack([1.0 - t, t])
            e.sources.append((k, idx, wts * w[None, :]))

    # ------------------------------------------------------------------------------ sweeps
    def _prepare(self, e: _Entry) -> None:
        """Index maps of the sweep: everything is stored on the valid nodes in B-line order."""
        n, L = self.n, e.L
        bo = e.blines.order
        M = len(bo)
        W = L + 1 + e.n_ghost
        kk, ll = bo // (L + 1), bo % (L + 1)
        inv = np.full((n + 1) * (L + 1), -1)
        inv[bo] = np.arange(M)
        e.g2d = kk * W + ll
        e.cB = e.c.ravel()[bo]
        e.ag_pos = inv[e.a_gamma.order] if e.a_gamma is not None else None
        e.ar_pos = inv[e.a_refl.order] if e.a_refl is not None else None
        e.refl_pos = inv[e.refl_nodes * (L + 1)]
        kd = np.arange(min(n, L) + 1)
        e.diag_pos = inv[kd * (L + 1) + kd] if e.i == e.j else None
        e.t1_pos = inv[e.type1_nodes * (L + 1)]
        e.src_b = []
        for k, idx, wts in e.sources:
            Wk = self.entries[k].L + 1 + self.entries[k].n_ghost
            e.src_b.append((k, [kk * Wk + idx[q][ll] for q in range(idx.shape[0])],
                            [wts[q][ll] for q in range(idx.shape[0])]))
        if e.kink_corr is not None:
            e.kink_corr = e.kink_corr[bo]
        if e.sep is not None:
            sp = e.sep
            sp["p0"] = inv[sp["k"] * (L + 1) + sp["l0"]]
            sp["p1"] = np.where(sp["next_ok"], inv[sp["k"] * (L + 1) + np.minimum(sp["l0"] + 1, L)], 0)
        e.inv = inv
        e.GB = np.zeros(M)
        e.AB = np.zeros(M)
        e.BB = np.zeros(M)
        e.RB = np.zeros(M)

    def _ghosts(self, e: _Entry) -> None:
        """Values of G beyond the diagonal (quadratic extrapolation along y from the curve)."""
        Gy = 0.5 * (e.BB[e.diag_pos] - e.AB[e.diag_pos]) if e.i == e.j else e.gam_Gy
        _fill_ghosts(e.G, Gy=Gy, last=e.last, psi=e.psi, y=e.y, h=self.h, gam_G=e.gam_G, n_ghost=e.n_ghost)

    def set_initial(self, coarse: Sequence[_EntryData]) -> None:
        """Start the sweeps from the solution on the grid with half the nodes (interpolated)."""
        for e, c in zip(self.entries, coarse):
            shape = (self.n + 1, e.L + 1)
            bo = e.blines.order
            e.GB = _refine(c.G, shape).ravel()[bo]
            e.AB = _refine(c.A, shape).ravel()[bo]
            e.BB = _refine(c.B, shape).ravel()[bo]
            e.G.ravel()[e.g2d] = e.GB

    def _sweep(self) -> float:
        h = self.h
        for e in self.entries:
            self._ghosts(e)
        news = []
        for e in self.entries:
            R = e.cB * e.GB
            for k, src, wts in e.src_b:
                Gk = self.entries[k].G.ravel()
                for sq, wq in zip(src, wts):
                    R = R + wq * Gk[sq]
            bl = e.blines
            # B along x + y = const, from the diagonal
            B = bl.integrate(R, h, e.b_start["B"], e.b_start["R"])
            if e.kink_cross is not None:
                B += self._cross_correction(e, R)
            A = np.zeros(len(R))
            # A-lines from (or, for j < i, to) the diagonal
            if e.a_gamma is not None:
                sg = e.a_gamma_sign
                A[e.ag_pos] = e.a_gamma.integrate(sg * R[e.ag_pos], h, e.a_gamma_start["A"], sg * e.a_gamma_start["R"])
            # A-lines reflected at zeta = 0: A = B - 2 (r G - f)
            if e.a_refl is not None:
                f = 0.0
                if e.j < e.i:
                    f = e.refl_f_scale[e.refl_nodes] * self._f0_star(e, A, B, e.GB, R)
                y0 = B[e.refl_pos] - 2.0 * (e.r * e.GB[e.refl_pos] - f)
                A[e.ar_pos] = e.a_refl.integrate(R[e.ar_pos], h, y0, np.zeros(len(e.refl_pos)))
            # G along x + y = const, from the diagonal
            a0 = e.b_start["A"]
            if e.i == e.j:
                adiag = A[e.diag_pos]
                sig = bl.key
                top = len(adiag) - 1
                a0 = 0.5 * (adiag[np.minimum(sig // 2, top)] + adiag[np.minimum((sig + 1) // 2, top)])
            Gn = bl.integrate(A, h, e.b_start["G"], a0)
            if e.kink_cross is not None:
                Gn += self._cross_correction(e, A)
            if e.kink_corr is not None:
                Gn += e.kink_corr
            news.append((e, Gn, A, B, R))
        change = 0.0
        for e, Gn, A, B, R in news:
            scale = 1.0 + float(np.max(np.abs(Gn)))
            change = max(change, float(np.max(np.abs(Gn - e.GB))) / scale)
            e.GB, e.AB, e.BB, e.RB = Gn, A, B, R
            e.G.ravel()[e.g2d] = Gn
        return change

    def _cross_correction(self, e: _Entry, f: np.ndarray) -> np.ndarray:
        """-[f'] h^2 t (1 - t) / 2 after a kink of f at the fraction t of a step (f in B-line order).

        [f'] from one-sided differences on either side of the step that holds the kink.
        """
        assert e.kink_cross is not None
        cp, cl, after, frac = e.kink_cross
        jump = (f[cp + 2] - f[cp + 1]) - (f[cp] - f[cp - 1])
        per_line = np.zeros(len(e.blines.starts))
        per_line[cl] = -jump * self.h * frac * (1.0 - frac) / 2.0
        return np.where(after, per_line[e.blines.line_of], 0.0)

    def _f0_star(self, e: _Entry, A: np.ndarray, B: np.ndarray, G: np.ndarray, R: np.ndarray) -> float:
        """F~_0,ij at the foot x* of the characteristic through the corner (1, 1) (entries j < i).

        A(x*, 0) by the trapezoidal rule along that characteristic from the corner, where A is
        diagonal data (A has a large curvature in x near x* when theta varies fast near z = 1, so
        it is not extrapolated); G and B at (x*, 0), smooth on the side x < x*, by quadratic
        extrapolation along zeta = 0.  Arrays in B-line order.
        """
        sp = e.sep
        h = self.h
        k1 = e.type1_nodes
        if sp is None or len(k1) < 3:
            f0 = self._f0_trace(e, A, B, G)
            return float(f0[k1[-1]]) if len(k1) else 0.0
        t = sp["t"]
        Rl = np.where(sp["next_ok"], (1 - t) * R[sp["p0"]] + t * R[sp["p1"]],
                      (1 - sp["tg"]) * R[sp["p0"]] + sp["tg"] * sp["R_gamma"])
        Rl[-1] = sp["R_corner"]
        kl = k1[-1]
        w = (e.x_star - kl * h) / h
        p_kl, p_next = e.inv[kl * (e.L + 1)], e.inv[(kl + 1) * (e.L + 1)]
        r0 = (1 - w) * R[p_kl] + w * R[p_next]
        integral = 0.5 * sp["d"] * (r0 + Rl[0]) + h * (np.sum(Rl) - 0.5 * (Rl[0] + Rl[-1]))
        a_star = sp["A_corner"] - integral
        pa, pb, pc = e.t1_pos[-3], e.t1_pos[-2], e.t1_pos[-1]
        tt = (e.x_star - kl * h) / h

        def quad(v: np.ndarray) -> float:
            fa, fb, fc = v[pa], v[pb], v[pc]
            return float(fc + tt * (1.5 * fc - 2.0 * fb + 0.5 * fa) + 0.5 * tt * tt * (fc - 2.0 * fb + fa))

        return (e.r * quad(G) - 0.5 * (quad(B) - a_star)) / sp["f_scale"]

    def _f0_trace(self, e: _Entry, A: np.ndarray, B: np.ndarray, G: np.ndarray) -> np.ndarray:
        """F~_0,ij(z_k) = theta_i^{1/4} theta_j(0)^{-1/4} (r G - G_y) at zeta = 0, on type-1 nodes."""
        k1 = e.type1_nodes
        out = np.zeros(self.n + 1)
        p = e.t1_pos
        out[k1] = (e.r * G[p] - 0.5 * (B[p] - A[p])) / e.refl_f_scale[k1]
        return out

    def solve(self, *, tol: float, max_sweeps: int) -> tuple[int, float]:
        change = np.inf
        for it in range(1, max_sweeps + 1):
            change = self._sweep()
            if not np.isfinite(change):
                raise ConvergenceError(f"row {self.i + 1} of P: the successive approximations diverged")
            if change <= tol:
                self._finish()
                return it, change
        raise ConvergenceError(
            f"row {self.i + 1} of P: no convergence in {max_sweeps} sweeps (last update {change:.3e} > tol {tol:.1e})"
        )

    def _finish(self) -> None:
        for e in self.entries:
            self._ghosts(e)
            size = (self.n + 1) * (e.L + 1)
            for name, arr in (("A", e.AB), ("B", e.BB)):
                full = np.zeros(size)
                full[e.blines.order] = arr
                setattr(e, name, full.reshape(self.n + 1, e.L + 1))
            if e.j < e.i:
                f0 = self._f0_trace(e, e.AB, e.BB, e.GB)
                fstar = self._f0_star(e, e.AB, e.BB, e.GB, e.RB)
                k = np.arange(self.n + 1)
                e.F0 = np.where(k * self.h <= e.x_star * (1 + 1e-12), f0, fstar)
                e.F0_star = fstar
            else:
                e.F0 = np.zeros(self.n + 1)


# ------------------------------------------------------------------------------ the result
@dataclass(frozen=True, kw_only=True)
class _EntryData:
    i: int
    j: int
    h: float
    L: int
    n_ghost: int
    x: np.ndarray
    z: np.ndarray
    zeta: np.ndarray
    psi: np.ndarray
    last: np.ndarray
    mask: np.ndarray
    G: np.ndarray  # (n+1, L+1+n_ghost), ghosts included
    A: np.ndarray
    B: np.ndarray
    F0: np.ndarray
    x_star: float
    y: np.ndarray
    corner: tuple[float, float, float]  # G, A, B at (z, zeta) = (1, 1)
    gam_G: np.ndarray
    gam_Gy: np.ndarray
    F0_star: float


@dataclass(frozen=True, kw_only=True)
class ParabolicKernel:
    """The solution P of (app:k1), lines 1-4, with F~_0, evaluable on 0 <= zeta <= z <= 1.

    ``P(z, zeta)`` returns an array of shape ``broadcast(z, zeta).shape + (m, m)`` (NaN where
    zeta > z); values between nodes are piecewise linear in the characteristic coordinates
    (second order), exact on the diagonal.
    ``P_at_1(zeta)``, ``P_z_at_1(zeta)`` and ``PTheta_zeta_at_1(zeta)`` give P(1, zeta),
    dP/dz(1, zeta) and d/dzeta (P(1, zeta) Theta(zeta)) from the last grid row (z = 1 is a node
    of every entry).  ``P_diagonal(z)`` is P(z, z) from its exact ODE (diagonal).  ``F0_tilde(z)``
    is the strictly lower triangular F~_0(z) of (plantt).  ``entry(i, j)`` gives the grid solution.
    ``z_star[i][j]`` is, for i > j, the z where the artificial region of P_ij starts (NaN else).
    ``extrapolated``: whether the values are Richardson-extrapolated (``extrapolate=True``).
    Derivatives at the kink node of P_ij(1, .), j > i, are the mean of both sides.
    """

    m: int
    n: int
    mu_c: float
    Q0: np.ndarray
    extrapolated: bool
    diagnostics: SolverDiagnostics
    _entries: tuple[tuple[_EntryData, ...], ...] = field(repr=False)
    _comps: tuple[_Component, ...] = field(repr=False)
    _diag: tuple[Chebyshev, ...] = field(repr=False)

    # --------------------------------------------------------------------- evaluation
    @property
    def z_star(self) -> np.ndarray:
        out = np.full((self.m, self.m), np.nan)
        for i in range(self.m):
            for j in range(i):
                e = self._entries[i][j]
                out[i, j] = float(self._comps[i].phi_inv(np.array([e.x_star]))[0])
        return out

    def entry(self, i: int, j: int) -> EntryGrid:
        """Grid solution of P_ij (0-based indices) with P, P_z and (theta_j P)_zeta at the nodes."""
        e = self._entries[i][j]
        G = e.G[:, : e.L + 1]
        P, Pz, Pt = self._from_riemann(e, G, e.A, e.B, e.z[:, None], e.zeta[None, :])
        nanm = ~e.mask
        P, Pz, Pt = (np.where(nanm, np.nan, v) for v in (P, Pz, Pt))
        zs = float(self._comps[i].phi_inv(np.array([e.x_star]))[0]) if i > j else float("nan")
        return EntryGrid(i=i, j=j, h=e.h, z=e.z, zeta=e.zeta, valid=e.mask, P=P, P_z=Pz, PTheta_zeta=Pt, z_star=zs)

    def _from_riemann(self, e: _EntryData, G: np.ndarray, A: np.ndarray, B: np.ndarray, z: np.ndarray,
                      zeta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ci, cj = self._comps[e.i], self._comps[e.j]
        thi, thj = ci.theta(z), cj.theta(zeta)
        alpha = thi**0.25
        beta = thj**-0.75
        Gx = 0.5 * (A + B)
        Gy = 0.5 * (B - A)
        P = alpha * beta * G
        Pz = alpha * beta * (ci.d1(z) / (4.0 * np.sqrt(thi)) * G + Gx) / np.sqrt(thi)
        Pt = alpha * thj**-0.25 * (cj.d1(zeta) / (4.0 * np.sqrt(thj)) * G + Gy)
        return P, Pz, Pt

    def _interp(self, e: _EntryData, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """G of entry e at (x, y), piecewise linear (:func:`_p1`), ghost values beyond the curve."""
        return _p1(e.G, e.h, x, y)

    def P(self, z: np.ndarray | float, zeta: np.ndarray | float) -> np.ndarray:
        """P(z, zeta), shape ``broadcast(z, zeta).shape + (m, m)``; NaN where zeta > z."""
        z0, s0 = np.asarray(z, dtype=float), np.asarray(zeta, dtype=float)
        z, zeta = np.broadcast_arrays(z0, s0)
        shape = z.shape
        out = np.empty(shape + (self.m, self.m))
        inside = (zeta <= z * (1 + 1e-14) + 1e-15) & (zeta >= 0) & (z <= 1)
        # the functions of one variable on the unbroadcast inputs (a tensor grid z x zeta costs
        # Z + S evaluations of the Chebyshev series, not Z S); zeta -> min(zeta, z) where zeta
        # exceeds z by a rounding error (their values at z); the points outside are masked below
        zc = np.where(np.isfinite(z0), np.clip(z0, 0.0, 1.0), 0.0)
        sc = np.where(np.isfinite(s0), np.clip(s0, 0.0, 1.0), 0.0)
        swap = inside & (zeta > z)

        def on_zeta(f: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
            v = np.broadcast_to(f(sc), shape)
            if np.any(swap):
                v = v.copy()
                v[swap] = np.broadcast_to(f(zc), shape)[swap]
            return v

        for i in range(self.m):
            x = np.broadcast_to(self._comps[i].phi(zc), shape)
            thi = np.broadcast_to(self._comps[i].theta(zc), shape)
            for j in range(self.m):
                e = self._entries[i][j]
                y = on_zeta(self._comps[j].phi)
                G = self._interp(e, x, y)
                val = thi**0.25 * on_zeta(self._comps[j].theta) ** -0.75 * G
                out[..., i, j] = np.where(inside, val, np.nan)
        # on the diagonal the exact data of (app:k1), lines 3-4
        on = inside & (np.abs(z - zeta) <= 1e-14)
        if np.any(on):
            out[on] = self.P_diagonal(z[on])
        return out

    def _row1(self, e: _EntryData, zeta: np.ndarray, what: str) -> np.ndarray:
        """Linear interpolation along the grid row z = 1 of entry e, in y = phi_j(zeta)."""
        cj = self._comps[e.j]
        n = len(e.x) - 1
        la = int(e.last[n])
        ygrid = np.append(e.y[: la + 1], cj.length)
        y = cj.phi(zeta)
        g1, a1, b1 = e.corner
        Gr = np.interp(y, ygrid, np.append(e.G[n, : la + 1], g1))
        if what == "P":
            zero = np.zeros_like(Gr)
            return self._from_riemann(e, Gr, zero, zero, np.array(1.0), zeta)[0]
        Ar = np.interp(y, ygrid, np.append(e.A[n, : la + 1], a1))
        Br = np.interp(y, ygrid, np.append(e.B[n, : la + 1], b1))
        _, Pz, Pt = self._from_riemann(e, Gr, Ar, Br, np.array(1.0), zeta)
        return Pz if what == "Pz" else Pt

    def _rows_at_1(self, zeta: np.ndarray | float, what: str) -> np.ndarray:
        zeta = np.asarray(zeta, dtype=float)
        out = np.empty(zeta.shape + (self.m, self.m))
        zc = np.clip(zeta, 0.0, 1.0)
        for i in range(self.m):
            for j in range(self.m):
                out[..., i, j] = self._row1(self._entries[i][j], zc, what)
        return np.where(((zeta >= 0) & (zeta <= 1))[..., None, None], out, np.nan)

    def P_at_1(self, zeta: np.ndarray | float) -> np.ndarray:
        """P(1, zeta), shape ``zeta.shape + (m, m)`` (the kernel of the control law)."""
        return self._rows_at_1(zeta, "P")

    def P_z_at_1(self, zeta: np.ndarray | float) -> np.ndarray:
        """dP/dz (1, zeta), shape ``zeta.shape + (m, m)``."""
        return self._rows_at_1(zeta, "Pz")

    def PTheta_zeta_at_1(self, zeta: np.ndarray | float) -> np.ndarray:
        """d/dzeta (P(1, zeta) Theta(zeta)), shape ``zeta.shape + (m, m)``."""
        return self._rows_at_1(zeta, "Pt")

    def P_diagonal(self, z: np.ndarray | float) -> np.ndarray:
        """P(z, z) = diag(p_i(z)), (sqrt(theta_i) p_i)' = -(F_ii + mu_c)/(2 sqrt(theta_i)), p_i(0) = q_i."""
        z = np.asarray(z, dtype=float)
        out = np.zeros(z.shape + (self.m, self.m))
        for i in range(self.m):
            out[..., i, i] = self._diag[i](z) / np.sqrt(self._comps[i].theta(z))
        return out

    def F0_tilde(self, z: np.ndarray | float) -> np.ndarray:
        """F~_0(z) of (plantt), strictly lower triangular, shape ``z.shape + (m, m)``.

        F~_0,ij for i > j is the zeta = 0 trace of (app:k1), line 2, on z <= z*_ij (cubic spline
        through the node values and F~_0,ij(z*_ij)), and the constant F~_0,ij(z*_ij) beyond
        (the artificial choice, docs/methods-parabolic.md).
        """
        z = np.asarray(z, dtype=float)
        out = np.zeros(z.shape + (self.m, self.m))
        for i in range(self.m):
            x = self._comps[i].phi(np.clip(z, 0.0, 1.0))
            for j in range(i):
                e = self._entries[i][j]
                k1 = e.x < e.x_star * (1 - 1e-12)
                xs = np.append(e.x[k1], e.x_star)
                fs = np.append(e.F0[k1], e.F0_star)
                if len(xs) >= 4:
                    # F~_0 is smooth on [0, z*] but may curve strongly: cubic spline in x
                    val = CubicSpline(xs, fs)(np.clip(x, 0.0, e.x_star))
                else:
                    val = np.interp(x, xs, fs)
                out[..., i, j] = np.where(x <= e.x_star, val, e.F0_star)
        return out


# ------------------------------------------------------------------------------- solving
def _solve_raw(comps: Sequence[_Component], F: MatrixFn, q: np.ndarray, mu: float, diag: Sequence[Chebyshev],
               n: int, tol: float, max_sweeps: int, init: Sequence[Sequence[_EntryData]] | None = None,
               cache: dict | None = None) -> tuple[list[list[_EntryData]], int, float]:
    m = len(comps)
    rows: list[list[_EntryData]] = []
    iters, last = 0, 0.0
    for i in range(m):
        rs = _RowSolver(i, comps, F, q, mu, diag, n, cache)
        if init is not None:
            rs.set_initial(init[i])
        it, ch = rs.solve(tol=tol, max_sweeps=max_sweeps)
        iters, last = max(iters, it), max(last, ch)
        row = []
        for e in rs.entries:
            d1 = rs._diag_data(e.j, np.array([1.0]))
            if e.i == e.j:
                corner = (float(d1["G"][0]), float(e.A[n, n]), float(d1["B"][0]))
            else:
                corner = (0.0, float(d1["A"][0]), float(d1["B"][0]))
            row.append(_EntryData(
                i=e.i, j=e.j, h=rs.h, L=e.L, n_ghost=e.n_ghost, x=rs.x, z=rs.z, zeta=e.zeta, psi=e.psi,
                last=e.last, mask=e.mask, G=e.G.copy(), A=e.A.copy(), B=e.B.copy(), F0=e.F0.copy(),
                x_star=e.x_star, y=e.y, corner=corner, gam_G=e.gam_G, gam_Gy=e.gam_Gy, F0_star=e.F0_star,
            ))
        rows.append(row)
    return rows, iters, last


def _correction_field(fine: np.ndarray, coarse: np.ndarray, c: _EntryData, *, zero_on_curve: bool) -> np.ndarray:
    """(X_n - X_{n/2}) / 3 on the coarse nodes, with ghost values beyond the curve.

    The ghosts continue the correction linearly to zero on the curve where the diagonal data are
    exact there (``zero_on_curve``), else constantly.
    """
    nc = c.G.shape[0] - 1
    Lc = c.L
    corr = np.zeros((nc + 1, Lc + 1 + c.n_ghost))
    corr[:, : Lc + 1] = np.where(c.mask, (fine[::2, : 2 * Lc + 1 : 2] - coarse[:, : Lc + 1]) / 3.0, 0.0)
    rows = np.arange(nc + 1)
    lref = c.last.copy()
    close = c.psi - c.y[lref] < 0.25 * c.h
    lref = np.where(close & (lref > 0), lref - 1, lref)
    dref = c.y[lref] - c.psi
    cref = corr[rows, lref]
    slope = np.where(dref < 0, cref / np.where(dref < 0, dref, 1.0), 0.0)
    for g in range(1, c.n_ghost + 1):
        ll = c.last + g
        corr[rows, ll] = slope * (ll * c.h - c.psi) if zero_on_curve else corr[rows, c.last]
    return corr


def _extrapolate(f: _EntryData, c: _EntryData) -> _EntryData:
    """Richardson extrapolation (4 X_n - X_{n/2}) / 3 of G, A, B and F~_0, on the fine grid.

    The correction (X_n - X_{n/2}) / 3, known on the coarse nodes, is interpolated piecewise
    linearly (it is O(h^2) and smooth away from the kink lines, so the interpolation costs O(h^4)).
    """
    out = {}
    for name in ("G", "A", "B"):
        fa, ca = getattr(f, name), getattr(c, name)
        # diagonal data are exact for G (all entries), for A, B where i != j, for B where i == j
        exact = name == "G" or f.i != f.j or name == "B"
        corr = _correction_field(fa, ca, c, zero_on_curve=exact)
        new = fa.copy()
        new[:, : f.L + 1] = np.where(f.mask, fa[:, : f.L + 1] + _refine(corr, (len(f.x), f.L + 1)), 0.0)
        out[name] = new
    G = out["G"]
    rows = np.arange(len(f.x))
    Gy = 0.5 * (out["B"][rows, rows] - out["A"][rows, rows]) if f.i == f.j else f.gam_Gy
    _fill_ghosts(G, Gy=Gy, last=f.last, psi=f.psi, y=f.y, h=f.h, gam_G=f.gam_G, n_ghost=f.n_ghost)
    F0, F0_star = f.F0.copy(), f.F0_star
    if f.j < f.i:
        F0_star = f.F0_star + (f.F0_star - c.F0_star) / 3.0
        t1c = c.x <= c.x_star * (1 + 1e-12)
        xc = np.append(c.x[t1c], c.x_star)
        cc = np.append((f.F0[::2][t1c] - c.F0[t1c]) / 3.0, (f.F0_star - c.F0_star) / 3.0)
        t1f = f.x <= f.x_star * (1 + 1e-12)
        F0 = np.where(t1f, f.F0 + np.interp(f.x, xc, cc), F0_star)
    n = len(f.x) - 1
    corner = f.corner if f.i != f.j else (f.corner[0], float(out["A"][n, n]), f.corner[2])
    return _EntryData(
        i=f.i, j=f.j, h=f.h, L=f.L, n_ghost=f.n_ghost, x=f.x, z=f.z, zeta=f.zeta, psi=f.psi, last=f.last,
        mask=f.mask, G=G, A=out["A"], B=out["B"], F0=F0, x_star=f.x_star, y=f.y, corner=corner,
        gam_G=f.gam_G, gam_Gy=f.gam_Gy, F0_star=F0_star,
    )


def solve_parabolic_kernel(
    *,
    theta: Sequence[Callable[[np.ndarray], np.ndarray] | float],
    F: Callable[[np.ndarray], np.ndarray] | np.ndarray,
    Q0: Sequence[float] | np.ndarray,
    mu_c: float,
    n: int = 200,
    tol: float = 1e-10,
    max_sweeps: int = 200,
    error_estimate: bool = True,
    extrapolate: bool = False,
) -> ParabolicKernel:
    """Solve (app:k1), lines 1-4, for P and F~_0 (Section III.A, transformation (bcoord)).

    ``theta``: the diagonal of Theta, vectorised callables theta_k(z) (strictly ordered,
    theta_1 > ... > theta_m > 0, C^2); ``F``: callable z -> array (len(z), m, m) (or a constant
    matrix); ``Q0``: the diagonal of Q_0; ``mu_c``: the design parameter of (plantt).  ``n``: grid
    intervals per row in the characteristic coordinate x = phi_i(z).  Sweeps stop when the relative
    max-norm update is below ``tol``; :class:`ConvergenceError` after ``max_sweeps``.
    With ``error_estimate`` (n even) the kernel is first solved with n // 2, which also gives the
    initial guess of the sweeps, and the diagnostics carry max |P_n - P_{n/2}| / 3 over the common
    nodes (the Richardson estimate of the error of P_n, second order).  ``extrapolate`` returns
    the Richardson extrapolation (4 P_n - P_{n/2}) / 3 (the correction interpolated to all nodes):
    third order where the kernel is smooth, but not better than P_n next to the kink line of the
    entries j > i and in the artificial region of the entries j < i (docs/methods-parabolic.md);
    the error estimate stays that of P_n.  For odd n neither is done (estimate NaN).
    Diagnostics: ``iterations`` = sweeps of the slowest row, ``last_update`` its last relative
    update.
    """
    q = np.asarray(Q0, dtype=float).reshape(-1)
    m = len(theta)
    if m < 1 or q.shape != (m,):
        raise ValueError(f"Q0 must have {m} entries (one per theta), has {q.size}")
    if n < 4:
        raise ValueError("n must be at least 4")
    mu = float(mu_c)
    th = [_as_scalar_fn(f) for f in theta]
    Ff = _as_matrix_fn(F, m)
    zc = np.linspace(0.0, 1.0, 513)
    vals = np.stack([f(zc) for f in th])
    if not np.all(np.isfinite(vals)) or np.any(vals <= 0):
        raise ValueError("theta must be finite and positive on [0, 1]")
    if m > 1 and np.any(np.diff(vals, axis=0) >= 0):
        raise ValueError("theta must be strictly decreasing in its index: theta_1 > ... > theta_m on [0, 1]")
    comps = tuple(_Component.build(f) for f in th)
    diag = []
    for i in range(m):
        def integrand_fn(z: np.ndarray, i: int = i) -> np.ndarray:
            return (Ff(z)[..., i, i] + mu) / (2.0 * np.sqrt(th[i](z)))

        integrand = _chebfun(integrand_fn)
        diag.append(np.sqrt(float(th[i](np.array(0.0)))) * q[i] - integrand.integ(lbnd=0.0))
    est = float("nan")
    extrapolated = False
    cache: dict = {}
    if (error_estimate or extrapolate) and n >= 8 and n % 2 == 0:
        coarse, _, _ = _solve_raw(comps, Ff, q, mu, diag, n // 2, tol, max_sweeps, cache=cache)
        rows, iters, last = _solve_raw(comps, Ff, q, mu, diag, n, tol, max_sweeps, init=coarse, cache=cache)
        diffs = []
        for i in range(m):
            for j in range(m):
                ef, ec = rows[i][j], coarse[i][j]
                Lc = ec.L
                dG = ef.G[::2, : 2 * Lc + 1 : 2] - ec.G[:, : Lc + 1]
                scale = comps[i].theta(ec.z)[:, None] ** 0.25 * comps[j].theta(ec.zeta)[None, :] ** -0.75
                diffs.append(float(np.max(np.abs(np.where(ec.mask, dG * scale, 0.0)))))
        est = max(diffs) / 3.0
        if extrapolate:
            rows = [[_extrapolate(rows[i][j], coarse[i][j]) for j in range(m)] for i in range(m)]
            extrapolated = True
    else:
        rows, iters, last = _solve_raw(comps, Ff, q, mu, diag, n, tol, max_sweeps)
    return ParabolicKernel(
        m=m, n=n, mu_c=mu, Q0=q, extrapolated=extrapolated,
        diagnostics=SolverDiagnostics(iterations=iters, last_update=last, error_estimate=est),
        _entries=tuple(tuple(r) for r in rows), _comps=comps, _diag=tuple(diag),
    )


def solve_parabolic_kernel_for(plant: Plant, *, mu_c: float, n: int = 200, tol: float = 1e-10,
                               max_sweeps: int = 200, error_estimate: bool = True,
                               extrapolate: bool = False) -> ParabolicKernel:
    """:func:`solve_parabolic_kernel` with Theta, F and Q_0 of ``plant`` (Section II)."""
    theta = [(lambda z, f=f: f(z=z)) for f in plant.theta]
    return solve_parabolic_kernel(theta=theta, F=plant.F, Q0=plant.Q0, mu_c=mu_c, n=n, tol=tol,
                                  max_sweeps=max_sweeps, error_estimate=error_estimate, extrapolate=extrapolate)


# --------------------------------------------------------------------------------------------
# the observer kernel P-bar of (app:k1o), by duality with the controller kernel
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObserverParabolicKernel:
    """The observer kernel P-bar of (app:k1o), lines 1-4, on 0 <= z <= zeta <= 1, and F-bar_0.

    It is the image of the controller kernel Y = ``dual`` (:class:`ParabolicKernel` of (app:k1)
    for Theta, F_check = Theta F^T Theta^{-1}, Q_0 and mu = mu_o) under the map (derived in
    ``docs/methods-observer.md``, checked against the equations in ``tests/kernels``)

        P-bar(z, zeta) = Theta(z) Y^T(zeta, z) Theta^{-1}(zeta),
        F-bar_0(zeta) = F~_0,Y^T(zeta) Theta^{-1}(zeta)   (strictly upper triangular),

    so that P-bar(z, 1) Theta(1) = Theta(z) Y^T(1, z), (P-bar Theta)_zeta(z, 1) = Theta(z) Y_z^T(1, z)
    and P-bar(1, 1) = Y^T(1, 1).  The inverse kernel of e~_w = e_w + int_z^1 P-bar_I e_w follows
    from Y's: P-bar_I(z, zeta) = Theta(z) Y_I^T(zeta, z) Theta^{-1}(zeta).
    """

    dual: ParabolicKernel
    theta: tuple[ScalarFn, ...] = field(repr=False)

    @property
    def m(self) -> int:
        return self.dual.m

    @property
    def diagnostics(self) -> SolverDiagnostics:
        return self.dual.diagnostics

    def _th(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        return np.stack([np.broadcast_to(f(s), s.shape) for f in self.theta], axis=-1)

    def map(self, Y: np.ndarray, z: np.ndarray, zeta: np.ndarray) -> np.ndarray:
        """Theta(z) Y^T Theta^{-1}(zeta) for an array Y (..., m, m) of dual values at (zeta, z)."""
        return self._th(z)[..., :, None] * np.swapaxes(Y, -1, -2) / self._th(zeta)[..., None, :]

    def P_bar(self, z: np.ndarray | float, zeta: np.ndarray | float) -> np.ndarray:
        """P-bar(z, zeta), shape ``broadcast(z, zeta).shape + (m, m)``; NaN where zeta < z."""
        z, zeta = np.broadcast_arrays(np.asarray(z, dtype=float), np.asarray(zeta, dtype=float))
        return self.map(self.dual.P(zeta, z), z, zeta)

    def P_bar_at_1(self, z: np.ndarray | float) -> np.ndarray:
        """P-bar(z, 1) Theta(1) = Theta(z) Y^T(1, z): the kernel of M_w in (obsgain1b)."""
        z = np.asarray(z, dtype=float)
        return self._th(z)[..., :, None] * np.swapaxes(self.dual.P_at_1(z), -1, -2)

    def PTheta_zeta_at_1(self, z: np.ndarray | float) -> np.ndarray:
        """(P-bar(z) Theta)_zeta(1) = Theta(z) Y_z^T(1, z): the kernel of the e~_w(1) term of H-bar_1."""
        z = np.asarray(z, dtype=float)
        return self._th(z)[..., :, None] * np.swapaxes(self.dual.P_z_at_1(z), -1, -2)

    @property
    def P_bar_11(self) -> np.ndarray:
        """P-bar(1, 1) = Y^T(1, 1) (diagonal), the factor of e~_w(1) in (hyprfref3ot)."""
        return np.swapaxes(self.dual.P_diagonal(np.array([1.0]))[0], -1, -2)

    def F0_bar(self, zeta: np.ndarray | float) -> np.ndarray:
        """F-bar_0(zeta) of (obset2), strictly upper triangular."""
        zeta = np.asarray(zeta, dtype=float)
        return np.swapaxes(self.dual.F0_tilde(zeta), -1, -2) / self._th(zeta)[..., None, :]


def solve_observer_parabolic_kernel(
    *,
    theta: Sequence[Callable[[np.ndarray], np.ndarray] | float],
    F: Callable[[np.ndarray], np.ndarray] | np.ndarray,
    Q0: Sequence[float] | np.ndarray,
    mu_o: float,
    n: int = 200,
    tol: float = 1e-10,
    max_sweeps: int = 200,
    error_estimate: bool = True,
) -> ObserverParabolicKernel:
    """Solve the parabolic observer kernel equations (app:k1o), lines 1-4,

        Theta P-bar_zz - (P-bar(z) Theta)_{zeta zeta}(zeta) = -(F(z) + mu_o I) P-bar       (app:o1)
        P-bar_z(0, zeta) = Q_0 P-bar(0, zeta) - F-bar_0(zeta)                              (app:k1o), 2
        Theta P-bar'(z, z) + Theta P-bar_z(z, z) + (P-bar(z) Theta)_zeta(z) = -(F(z) + mu_o I)
        P-bar(z, z) Theta(z) - Theta(z) P-bar(z, z) = 0,  P-bar(0, 0) = Q_0                (app:o2)

    on 0 <= z <= zeta <= 1, by solving the controller equations (app:k1) for F_check =
    Theta F^T Theta^{-1} with :func:`solve_parabolic_kernel` and mapping (see
    :class:`ObserverParabolicKernel`).  Parameters as for :func:`solve_parabolic_kernel`.
    """
    th = [_as_scalar_fn(f) for f in theta]
    m = len(th)
    Ff = _as_matrix_fn(F, m)

    def F_check(z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        t = np.stack([np.broadcast_to(f(z), z.shape) for f in th], axis=-1)
        return t[..., :, None] * np.swapaxes(np.asarray(Ff(z), dtype=float), -1, -2) / t[..., None, :]

    Y = solve_parabolic_kernel(theta=th, F=F_check, Q0=Q0, mu_c=mu_o, n=n, tol=tol, max_sweeps=max_sweeps,
                               error_estimate=error_estimate)
    return ObserverParabolicKernel(dual=Y, theta=tuple(th))


def solve_observer_parabolic_kernel_for(plant: Plant, *, mu_o: float, n: int = 200, tol: float = 1e-10,
                                        max_sweeps: int = 200, error_estimate: bool = True) -> ObserverParabolicKernel:
    """:func:`solve_observer_parabolic_kernel` with Theta, F and Q_0 of ``plant``."""
    theta = [(lambda z, f=f: f(z=z)) for f in plant.theta]
    return solve_observer_parabolic_kernel(theta=theta, F=plant.F, Q0=plant.Q0, mu_o=mu_o, n=n, tol=tol,
                                           max_sweeps=max_sweeps, error_estimate=error_estimate)
