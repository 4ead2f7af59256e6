"""The controller decoupling equations (Ke:fs) (and, through Lemma 2's duality map, (Ke:fso)).

For N(z, zeta) in R^{m x m} (m = n_-) on (z, zeta) in [0, 1]^2, z playing the role of time,

    Lambda^-(z) N_z = (N(z) Theta)_{zeta zeta}(zeta) - mu_c N + R(z, zeta)           (Ke:fs), (feqpde)
    (N(z) Theta)_zeta(0) = B(z) - int_0^1 N(z, zeta) F~_0(zeta) dzeta                (Ke:fs), (feqrb1)
    N(z, 1) Theta(1) = D(z)                                                          (Ke:fs), (feqrb2)
    N(0, zeta) = N_0(zeta)                                                           (Ke:fs), (feqic)

with Lambda^- = diag(lambda_i) > 0, Theta = diag(theta_j) > 0, F~_0 strictly lower triangular and

    R(z, zeta) = R_full(z, zeta) + sigma(z - zeta) R_lower(z, zeta) + C(z) delta(zeta - z).

In the paper B = ^-G~_1^1, D = ^-G~_1^2, N_0 = (H_3^1)^{-1} P_I(1, .) and
^-R = -^-A~_0 (H_3^1)^{-1} P_I(1, zeta) - ^-G_1^3(z) delta(zeta - z) - ^-G~_1^4 sigma(z - zeta)
- ^-G~_1^5, i.e. C = -^-G_1^3, R_lower = -^-G~_1^4.  The observer's (Ke:fso), mapped by the duality
of Lemma 2's proof, has its moving line at zeta = 1 - z: with ``source_line="antidiagonal"``,
R = R_full + sigma(z + zeta - 1) R_lower + C(z) delta(zeta - 1 + z).

Method (docs/methods-decoupling.md).  Entry (i, j), M = N_ij theta_j, tau = Phi_i(z) = int_0^z
1/lambda_i, solves theta_j^{-1} M_tau = M_zeta zeta - mu_c theta_j^{-1} M + R_ij (Lemma 1's proof,
(cfredcompt)-(cfredcompt3)).  Columns are solved right to left (F~_0 strictly lower: the Neumann
datum of column j involves only the columns k > j, already known).  M is split as

    M = M^D + M^N + M^R + M^delta + M^r,

* M^D = -kappa A e^{-nu tau} erfc(y / (2 sqrt(tau))), y = int_zeta^1 theta_j^{-1/2},
  A = (theta_j / theta_j(1))^{1/4}: the layer of the inconsistent corner (0, 1) (Remark 1),
  kappa = theta_j(1) N_0,ij(1) - D_ij(0+).  Exact for constant coefficients; otherwise it leaves a
  bounded defect that vanishes at zeta = 1.  It carries the whole z^{-1/2} part of the flux.
* M^N = delta_N A e^{-nu tau} 2 sqrt(tau) ierfc(y / (2 sqrt(tau))), y = int_0^zeta theta_j^{-1/2}:
  the same for the (milder) Neumann-corner mismatch at (0, 0).
* M^R = beta A e^{-nu tau} 4 tau i^2erfc(y / (2 sqrt(tau))) (y, A as for M^D): the first-order
  incompatibility at (0, 1) (the tau-derivative of the Dirichlet datum against the equation there).
* M^delta = a1 |zeta - p| + a2 (zeta - p)|zeta - p|, p = z (or 1 - z), a1 = -C/2: removes the
  delta (the jump -C of M_zeta) and the jump of M_zeta zeta across the moving line.
* M^r: P1 finite elements in zeta with lumped theta_j^{-1} mass, Neumann end natural, Dirichlet value
  lifted by a constant; exact ("discrete modal") integration in tau through the symmetric
  tridiagonal eigenproblem of each column, every load linear in tau on each step.  The z-grid
  contains every node crossing of the moving line and is graded (z_k = (k / n_z)^2) near z = 0.

The boundary flux (N(z) Theta)_zeta(z, 1) is the exact flux of the layers plus the consistent
(variational) flux of M^r; its singular part is returned separately:
flux(z) = c z^{-1/2} + regular(z), c = -kappa sqrt(lambda_i(0) / (pi theta_j(1))).
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.linalg as sla
from numpy.polynomial import Chebyshev
from scipy.interpolate import CubicSpline
from scipy.special import erfc

from ._base import SolverDiagnostics
from ._base import as_scalar_function as _scalar
from ._base import chebfun as _chebfun

try:  # the matrices are small: BLAS threads only cost here
    from threadpoolctl import threadpool_limits as _threadpool_limits  # type: ignore[import-not-found, unused-ignore]
except ImportError:  # pragma: no cover
    _threadpool_limits = None

__all__ = ["DecouplingSolution", "discrete_residual", "solve_decoupling"]

ScalarFn = Callable[[np.ndarray], np.ndarray]
MatrixFn = Callable[[np.ndarray], np.ndarray]
KernelFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

_Q = 2  # Gauss-Legendre points per element (and per part of a split element)
_GX, _GW = np.polynomial.legendre.leggauss(_Q)
_GU = 0.5 * (_GX + 1.0)  # local coordinates in [0, 1]
_GW = 0.5 * _GW


# ----------------------------------------------------------------------------- small helpers
def _matrix(f: MatrixFn | None, m: int) -> MatrixFn | None:
    if f is None:
        return None

    def g(z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        return np.broadcast_to(np.asarray(f(z), dtype=float), z.shape + (m, m))

    return g


def _kernel(f: KernelFn | None, m: int) -> KernelFn | None:
    if f is None:
        return None

    def g(z: np.ndarray, zeta: np.ndarray) -> np.ndarray:
        z, zeta = np.broadcast_arrays(np.asarray(z, dtype=float), np.asarray(zeta, dtype=float))
        return np.broadcast_to(np.asarray(f(z, zeta), dtype=float), z.shape + (m, m))

    return g


def _phis(x: np.ndarray, *, third: bool = False) -> tuple[np.ndarray, ...]:
    """e^x, phi_1, phi_2 (and phi_3), phi_k(x) = int_0^1 e^{(1-u) x} u^{k-1} / (k-1)! du, stably.

    phi_{k+1} = (phi_k - 1/k!) / x where |x| >= 0.05, Taylor series (error < 1e-17) elsewhere.
    """
    small = np.abs(x) < 0.05
    xs = np.where(small, 1.0, x)
    ex = np.exp(x)
    p1 = np.expm1(xs) / xs
    p2 = (p1 - 1.0) / xs
    out = [ex, p1, p2]
    if third:
        out.append((p2 - 0.5) / xs)
    if np.any(small):
        y = x[small]
        f = 1.0 / np.cumprod(np.concatenate([[1.0], np.arange(1.0, 16.0)]))  # 1/k!
        for k in range(1, len(out)):
            s = np.zeros_like(y)
            for q in range(9, -1, -1):
                s = s * y + f[q + k]
            out[k][small] = s
    return tuple(out)


def _ddz(f: Callable[[np.ndarray], np.ndarray], z: np.ndarray, delta: float = 2e-3) -> np.ndarray:
    """f'(z) for z in [0, 1] by fourth-order differences of the callable, never leaving [0, 1].

    Error ~ delta^4 f^(5) / 5 + eps f / delta: below 1e-7 for data like sin(2 pi z).
    """
    z = np.asarray(z, dtype=float)
    k = np.arange(-2, 3)
    lo, hi = z < 2 * delta, z > 1 - 2 * delta
    shift = np.where(lo, 2, np.where(hi, -2, 0))  # centre of the stencil, in steps, relative to z
    pts = np.clip(z[:, None] + (k[None, :] + shift[:, None]) * delta, 0.0, 1.0)
    vals = np.asarray(f(pts.ravel()))  # point t, stencil k at row 5 t + k
    vals = vals.reshape(pts.shape + vals.shape[1:])
    central = np.array([1.0, -8.0, 0.0, 8.0, -1.0]) / 12.0
    forward = np.array([-25.0, 48.0, -36.0, 16.0, -3.0]) / 12.0  # at the first point of the stencil
    w = np.where(lo[:, None], forward[None, :], np.where(hi[:, None], -forward[::-1][None, :], central[None, :]))
    return np.einsum("tk,tk...->t...", w, vals) / delta


def _snap(p: np.ndarray, n: int) -> np.ndarray:
    """Positions within 1e-10 h of a node are put on it."""
    k = np.round(p * n)
    return np.where(np.abs(p * n - k) < 1e-10, k / n, p)


# ----------------------------------------------------------------------------- corner layers
def _layer_shape(kind: str, tau: np.ndarray, y: np.ndarray, *, derivatives: bool = False) -> tuple[np.ndarray, ...]:
    """G (and G_y, G_tau) of the similarity solutions of G_tau = G_yy (broadcast), 0 at tau = 0.

    kind "D": G = erfc(y / (2 sqrt(tau))) (G = 1 at y = 0: a unit Dirichlet step),
    kind "D1": G = 4 tau i^2erfc(y / (2 sqrt(tau))) (G = tau at y = 0: a unit Dirichlet ramp),
    kind "N": G = 2 sqrt(tau) ierfc(y / (2 sqrt(tau))) (G_y = -1 at y = 0: a unit Neumann step).
    """
    tau = np.asarray(tau, dtype=float)
    on = tau > 0.0
    ts = np.where(on, tau, 1.0)
    rt = np.sqrt(ts)
    x = np.asarray(y, dtype=float) / (2.0 * rt)
    ec = erfc(x)
    e = np.exp(-(x * x)) if (kind != "D" or derivatives) else ec  # (e unused for "D" without derivatives)
    if kind == "D":
        G = ec
    elif kind == "N":
        G = (2.0 * rt) * (e / np.sqrt(np.pi) - x * ec)
    else:
        G = ts * ((1.0 + 2.0 * x * x) * ec - (2.0 / np.sqrt(np.pi)) * x * e)
    G = G * on
    if not derivatives:
        return (G,)
    if kind == "D":
        Gy, Gt = -e / np.sqrt(np.pi * ts), x * e / (ts * np.sqrt(np.pi))
    elif kind == "N":
        Gy, Gt = -ec, e / np.sqrt(np.pi * ts)
    else:
        Gy, Gt = -2.0 * rt * (e / np.sqrt(np.pi) - x * ec), ec
    return G, Gy * on, Gt * on


def _edge_shape(kind: str, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """G, G_y, G_tau at the layer's own edge y = 0 (limits tau -> 0+ included).

    For "D" the singular G_y = -1/sqrt(pi tau) is left out: it is the flux's z^{-1/2} part, returned
    analytically.
    """
    if kind == "D":
        return np.ones_like(tau), np.zeros_like(tau), np.zeros_like(tau)
    if kind == "D1":
        return tau.copy(), -2.0 * np.sqrt(tau / np.pi), np.ones_like(tau)
    return 2.0 * np.sqrt(tau / np.pi), -np.ones_like(tau), np.zeros_like(tau)  # G_tau unused


@dataclass(frozen=True)
class _Layer:
    """A corner layer amp * A(zeta) e^{-nu tau} G(tau, y(zeta)) of column j (see the module docstring).

    ``A`` solves the Liouville condition 2 A' = A theta'/(2 theta) (no G_y term in the defect), so
    L[A e^{-nu tau} G] = e^{-nu tau} (-A'' + (mu_c - nu) A / theta) G with
    L = theta^{-1} d_tau - d_zeta zeta + mu_c theta^{-1}; nu makes the defect vanish at the edge.
    ``ydash`` = dy/dzeta / theta^{-1/2} = -1 (Dirichlet corner at zeta = 1) or +1 (Neumann corner).
    """

    kind: str
    A: Chebyshev
    dA: Chebyshev
    d2A: Chebyshev
    y: Chebyshev
    ydash: float
    nu: float

    @staticmethod
    def build(kind: str, theta: ScalarFn, mu_c: float) -> _Layer:
        edge = 1.0 if kind == "D" else 0.0
        te = float(theta(np.array([edge]))[0])
        scale = 1.0 if kind == "D" else np.sqrt(te)  # M^N_zeta(0) = -amp at tau = 0+
        A = _chebfun(lambda s: scale * (theta(s) / te) ** 0.25)
        prim = _chebfun(lambda s: 1.0 / np.sqrt(theta(s))).integ(lbnd=0.0)
        y = (float(prim(1.0)) - prim) if kind == "D" else prim
        d2A = A.deriv(2)
        nu = float(mu_c - te * d2A(edge) / A(edge))
        return _Layer(kind, A, A.deriv(1), d2A, y, -1.0 if kind == "D" else 1.0, nu)

    def shape(self, tau: np.ndarray, zeta: np.ndarray) -> np.ndarray:
        """A(zeta) e^{-nu tau} G(tau, y(zeta)), broadcast (y > 0 off the edge)."""
        return self.shape_from(tau, self.A(zeta), self.y(zeta))

    def shape_from(self, tau: np.ndarray, A: np.ndarray, y: np.ndarray) -> np.ndarray:
        """:meth:`shape` with A(zeta), y(zeta) given (evaluated once for several layers and rows)."""
        (G,) = _layer_shape(self.kind, tau, y)
        return A * np.exp(-self.nu * tau) * G


@dataclass(frozen=True)
class _Column:
    """theta_j as a Chebyshev interpolant, theta_j(0), theta_j(1) and the three corner layers."""

    theta: Chebyshev
    theta0: float
    theta1: float
    dirichlet: _Layer
    neumann: _Layer
    ramp: _Layer

    @staticmethod
    def build(theta: ScalarFn, mu_c: float) -> _Column:
        d = _Layer.build("D", theta, mu_c)
        return _Column(_chebfun(theta), float(theta(np.array([0.0]))[0]), float(theta(np.array([1.0]))[0]),
                       d, _Layer.build("N", theta, mu_c), dataclasses.replace(d, kind="D1"))


# ----------------------------------------------------------------------------- the solution
@dataclass(frozen=True, kw_only=True)
class DecouplingSolution:
    """The solution N of (Ke:fs) on the grid, evaluable anywhere, and its boundary flux.

    ``z`` (T,) and ``zeta`` (n+1,) are the grids; ``values[t, l]`` = N(z_t, zeta_l), (T, n+1, m, m),
    with N_0 in row t = 0 and the Dirichlet value in column l = n for t > 0.
    ``flux_singular_coefficient`` c (m, m) and ``flux_regular_values`` (T, m, m) split the flux
    (N(z) Theta)_zeta(z, 1) = c z^{-1/2} + regular(z) entrywise, regular continuous on [0, 1]
    (limits z -> 0+ and z -> 1- at the ends).  ``corner_jump`` kappa = N_0(1) Theta(1) - D(0+) is the
    inconsistency of Remark 1, ``neumann_jump`` the mismatch of (feqrb1) with N_0 at (0, 0) (the delta
    leaving that corner included), ``corner_ramp`` the first-order incompatibility at (0, 1) (the
    mismatch of d/dtau of the Dirichlet datum).  The diagnostics' ``error_estimate`` is max |N_n - N_{n/2}| / 3
    over the common nodes, ``flux_error_estimate`` the same for the regular part of the flux, and
    ``residual`` the relative residual of the discrete equations (:func:`discrete_residual`).
    """

    z: np.ndarray
    zeta: np.ndarray
    values: np.ndarray
    flux_singular_coefficient: np.ndarray
    flux_regular_values: np.ndarray
    corner_jump: np.ndarray
    neumann_jump: np.ndarray
    corner_ramp: np.ndarray
    diagnostics: SolverDiagnostics
    flux_error_estimate: float = float("nan")
    source_line: str = "diagonal"
    _remainder: np.ndarray = field(repr=False)  # M^r at the nodes, (T, n+1, m, m)
    _kink: np.ndarray = field(repr=False)  # (T, 2, m, m): a1, a2 of M^delta
    _columns: tuple[_Column, ...] = field(repr=False)
    _Phi: tuple[Chebyshev, ...] = field(repr=False)
    _lam0: np.ndarray = field(repr=False)  # lambda_i(0)
    _spline: CubicSpline = field(repr=False)  # regular flux minus its analytic part, in s = sqrt(z)
    _steps: dict = field(repr=False, default_factory=dict)  # step data for discrete_residual

    @property
    def m(self) -> int:
        return self.values.shape[-1]

    @property
    def n(self) -> int:
        return self.zeta.size - 1

    @property
    def end_values(self) -> np.ndarray:
        """N(1, zeta_l) at the nodes, (n+1, m, m): what the control law (sff1), (sfb2) needs."""
        return self.values[-1]

    def at_end(self, zeta: np.ndarray) -> np.ndarray:
        """N(1, zeta), (len(zeta), m, m)."""
        zeta = np.asarray(zeta, dtype=float).ravel()
        return self(np.ones_like(zeta), zeta)

    def __call__(self, z: np.ndarray, zeta: np.ndarray) -> np.ndarray:
        """N(z, zeta) for broadcastable z, zeta in [0, 1]: shape (..., m, m).

        M^r is interpolated bilinearly (P1 in zeta, linear in z between levels); the corner layers
        and the kink are evaluated exactly, so the initial layer at (0, 1) is resolved.
        """
        with np.errstate(under="ignore"):
            return self._evaluate(z, zeta)

    def _evaluate(self, z: np.ndarray, zeta: np.ndarray) -> np.ndarray:
        z0, zeta0 = np.asarray(z, dtype=float), np.asarray(zeta, dtype=float)
        z, zeta = np.broadcast_arrays(z0, zeta0)
        shape = z.shape

        # functions of one variable are evaluated on the inputs before broadcasting (a tensor grid
        # s x zeta costs S + Z evaluations of the Chebyshev series, not S Z)
        def of_zeta(f: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
            return np.broadcast_to(f(np.clip(zeta0, 0.0, 1.0)), shape).ravel()

        def of_z(f: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
            return np.broadcast_to(f(np.clip(z0, 0.0, 1.0)), shape).ravel()
        zf, sf = np.clip(z.ravel(), 0.0, 1.0), np.clip(zeta.ravel(), 0.0, 1.0)
        n, m = self.n, self.m
        ke = np.minimum(np.floor(sf * n).astype(int), n - 1)
        us = (sf * n - ke)[:, None, None]
        kt = np.clip(np.searchsorted(self.z, zf, side="right") - 1, 0, self.z.size - 2)
        ut = ((zf - self.z[kt]) / (self.z[kt + 1] - self.z[kt]))[:, None, None]
        Mr = self._remainder
        val = (1 - ut) * ((1 - us) * Mr[kt, ke] + us * Mr[kt, ke + 1]) + ut * ((1 - us) * Mr[kt + 1, ke] + us * Mr[kt + 1, ke + 1])
        al = (1 - ut)[:, None] * self._kink[kt] + ut[:, None] * self._kink[kt + 1]
        d = (sf - (zf if self.source_line == "diagonal" else 1.0 - zf))[:, None, None]
        val = val + np.abs(d) * (al[:, 0] + al[:, 1] * d)
        out = np.empty((zf.size, m, m))
        taus = [np.where(zf > 0.0, of_z(self._Phi[i]), 0.0) for i in range(m)]
        for j, col in enumerate(self._columns):
            layers = []  # (amplitudes, layer, A(zeta), y(zeta)): the ramp shares A, y with the step
            ay_d = (of_zeta(col.dirichlet.A), of_zeta(col.dirichlet.y)) if np.any(self.corner_jump[:, j]) or np.any(self.corner_ramp[:, j]) else None
            if ay_d is not None and np.any(self.corner_jump[:, j]):
                layers.append((-self.corner_jump[:, j], col.dirichlet, *ay_d))
            if np.any(self.neumann_jump[:, j]):
                layers.append((self.neumann_jump[:, j], col.neumann, of_zeta(col.neumann.A), of_zeta(col.neumann.y)))
            if ay_d is not None and np.any(self.corner_ramp[:, j]):
                layers.append((self.corner_ramp[:, j], col.ramp, *ay_d))
            inv_theta = 1.0 / of_zeta(col.theta)
            for i in range(m):
                v = val[:, i, j]
                for amp, lay, Az, yz in layers:
                    if amp[i] != 0.0:
                        v = v + amp[i] * lay.shape_from(taus[i], Az, yz)
                out[:, i, j] = v * inv_theta
        at0 = zf == 0.0  # the initial condition itself (the layers have zero width there)
        if np.any(at0):
            out[at0] = (1 - us[at0]) * self.values[0, ke[at0]] + us[at0] * self.values[0, ke[at0] + 1]
        return out.reshape(shape + (m, m))

    def flux_regular(self, z: np.ndarray) -> np.ndarray:
        """regular(z) = (N(z) Theta)_zeta(z, 1) - c z^{-1/2}, continuous on [0, 1]: (len(z), m, m)."""
        z = np.clip(np.asarray(z, dtype=float).ravel(), 0.0, 1.0)
        with np.errstate(under="ignore"):
            return self._spline(np.sqrt(z)).reshape(z.shape + (self.m, self.m)) + self._analytic_part(z)

    def flux(self, z: np.ndarray) -> np.ndarray:
        """(N(z) Theta)_zeta(z, 1) for z in (0, 1], singular part included: (len(z), m, m)."""
        z = np.asarray(z, dtype=float).ravel()
        if np.any(z <= 0.0):
            raise ValueError("the flux is singular at z = 0: use flux_regular and flux_singular_coefficient")
        return self.flux_regular(z) + self.flux_singular_coefficient / np.sqrt(z)[:, None, None]

    def _analytic_part(self, z: np.ndarray) -> np.ndarray:
        """-kappa [e^{-nu tau} (pi theta_j(1) tau)^{-1/2} - (lambda_i(0) / (pi theta_j(1) z))^{1/2}], tau = Phi_i(z).

        The Dirichlet layer's flux minus c z^{-1/2}: O(sqrt(z)), 0 at z = 0, without cancellation.
        """
        out = np.zeros(z.shape + (self.m, self.m))
        pos = z > 0.0
        zp = np.where(pos, z, 1.0)
        for i in range(self.m):
            ph = self._Phi[i](zp)
            zl = zp / self._lam0[i]
            diff = (zl - ph) / (np.sqrt(ph * zl) * (np.sqrt(ph) + np.sqrt(zl)))  # ph^{-1/2} - zl^{-1/2}
            for j, col in enumerate(self._columns):
                d = diff + np.expm1(-col.dirichlet.nu * ph) / np.sqrt(ph)
                out[:, i, j] = np.where(pos, -self.corner_jump[i, j] * d / np.sqrt(np.pi * col.theta1), 0.0)
        return out


def discrete_residual(solution: DecouplingSolution) -> np.ndarray:
    """Relative residual of the discrete equations of each entry, (m, m).

    The discrete equations are the lumped P1 system D M' + K M = b(tau) for M = M^r - g^r (zero at
    the Dirichlet node), b linear in tau on each step.  Integrated over a step:
    D (M_{t+1} - M_t) + K int M dtau - (b_t + b_{t+1}) dtau / 2 = 0.  D and K are assembled afresh,
    M_t are the stored nodal values and int M dtau the exact step integrals of the modal solution,
    so this checks the eigen-decomposition, the modal recurrence and the back-transformation.
    """
    st = solution._steps
    n, m = solution.n, solution.m
    h = 1.0 / n
    out = np.zeros((m, m))
    for (i, j), (b, integ, dtau, gr) in st["entries"].items():
        Dd = st["mass"][j][:n]
        M = solution._remainder[:, :n, i, j] - gr[:, None]
        v = integ  # K v: stiffness (Neumann row 0, Dirichlet neighbour of row n-1 eliminated) + mu D
        Sv = np.concatenate([v[:, :1] - v[:, 1:2], 2 * v[:, 1:-1] - v[:, :-2] - v[:, 2:], 2 * v[:, -1:] - v[:, -2:-1]], axis=1)
        lhs1 = Dd * (M[1:] - M[:-1])
        lhs2 = Sv / h + st["mu"] * Dd * v
        rhs = 0.5 * dtau[:, None] * (b[1:, :n] + b[:-1, :n])
        scale = np.max(np.abs(lhs1)) + np.max(np.abs(lhs2)) + np.max(np.abs(rhs)) + 1e-300
        out[i, j] = float(np.max(np.abs(lhs1 + lhs2 - rhs)) / scale)
    return out


# ----------------------------------------------------------------------------- the solver
def solve_decoupling(
    *,
    lam_minus: Sequence[Callable[[np.ndarray], np.ndarray] | float],
    theta: Sequence[Callable[[np.ndarray], np.ndarray] | float],
    mu_c: float,
    F0: MatrixFn | None,
    B: MatrixFn | None,
    dirichlet: MatrixFn | None,
    N0: MatrixFn,
    R_full: KernelFn | None,
    R_lower: KernelFn | None,
    delta_coefficient: MatrixFn | None,
    n: int = 200,
    n_z: int | None = None,
    source_line: Literal["diagonal", "antidiagonal"] = "diagonal",
    estimate_error: bool = True,
    grade: bool = True,
) -> DecouplingSolution:
    """Solve the decoupling equations (Ke:fs) of the paper (equations in the module docstring).

    Data, all vectorised: ``lam_minus[i](z)``, ``theta[j](zeta)`` (shape of the argument, or
    numbers); ``F0(zeta)``, ``B(z)``, ``dirichlet(z)`` (= N(z, 1) Theta(1); its z = 0 value is the
    limit 0+), ``N0(zeta)``, ``delta_coefficient(z)`` (C of C(z) delta(zeta - z)): (len, m, m);
    ``R_full(z, zeta)``, ``R_lower(z, zeta)`` broadcast to (..., m, m); None means zero.  ``F0`` must
    be strictly lower triangular.  ``n`` elements in zeta; the z-grid has ``n_z`` (default n) uniform
    cells, united with the node crossings of the moving line zeta = z (or 1 - z for
    ``source_line="antidiagonal"``) when a delta or R_lower is present and, if ``grade``, with the
    graded levels (k / n_z)^2 < 1/4.  ``estimate_error`` adds a solve at n/2 for the diagnostics.
    """
    # Underflow (exponentially small layer tails, strongly damped modes) is flushed to zero: benign.
    limits = _threadpool_limits(limits=1) if _threadpool_limits is not None else contextlib.nullcontext()
    with limits, np.errstate(under="ignore"):
        return _solve(lam_minus=lam_minus, theta=theta, mu_c=mu_c, F0=F0, B=B, dirichlet=dirichlet, N0=N0,
                      R_full=R_full, R_lower=R_lower, delta_coefficient=delta_coefficient, n=n, n_z=n_z,
                      source_line=source_line, estimate_error=estimate_error, grade=grade)


def _solve(*, lam_minus, theta, mu_c, F0, B, dirichlet, N0, R_full, R_lower, delta_coefficient,
           n, n_z, source_line, estimate_error, grade) -> DecouplingSolution:
    m = len(lam_minus)
    if len(theta) != m:
        raise ValueError(f"lam_minus has {m} entries but theta has {len(theta)}")
    if n < 4:
        raise ValueError(f"need n >= 4 elements, got {n}")
    if source_line not in ("diagonal", "antidiagonal"):
        raise ValueError(f"source_line must be 'diagonal' or 'antidiagonal', got {source_line!r}")
    n_z = n if n_z is None else int(n_z)
    if n_z < 1:
        raise ValueError(f"n_z must be >= 1, got {n_z}")
    lam = [_scalar(f) for f in lam_minus]
    th = [_scalar(f) for f in theta]
    F0f, Bf, Df, N0f = _matrix(F0, m), _matrix(B, m), _matrix(dirichlet, m), _matrix(N0, m)
    Rf, Rl, Cf = _kernel(R_full, m), _kernel(R_lower, m), _matrix(delta_coefficient, m)
    if N0f is None:
        raise ValueError("N0 is required")
    mu_c = float(mu_c)

    h = 1.0 / n
    zeta = np.linspace(0.0, 1.0, n + 1)
    probe = np.linspace(0.0, 1.0, 101)
    for k in range(m):
        if np.any(lam[k](probe) <= 0.0):
            raise ValueError(f"lam_minus[{k}] must be positive on [0, 1]")
        if np.any(th[k](probe) <= 0.0):
            raise ValueError(f"theta[{k}] must be positive on [0, 1]")
    if F0f is not None and np.any(np.triu(F0f(probe)) != 0.0):
        raise ValueError("F0 must be strictly lower triangular")

    # ---- z-grid: uniform, plus the node crossings of the moving line, plus a graded start
    moving = Cf is not None or Rl is not None
    zg = np.linspace(0.0, 1.0, n_z + 1)
    if moving:
        zg = np.union1d(zg, zeta)
    if grade:
        zg = np.union1d(zg, (np.arange(1, (n_z + 1) // 2) / n_z) ** 2)
    zg = zg[np.concatenate([[True], np.diff(zg) > 1e-12])]
    zg[-1] = 1.0
    T = zg.size
    tt = np.arange(T)
    dp = 1.0 if source_line == "diagonal" else -1.0  # d pos / dz
    pos = _snap(zg if source_line == "diagonal" else 1.0 - zg, n)  # the moving line zeta = pos(z)
    e_t = np.minimum(np.floor(pos * n + 1e-9).astype(int), n - 1)  # its element
    u_t = np.clip(pos * n - e_t, 0.0, 1.0)

    # ---- quadrature: Gauss points (n, Q) of every element; element e_t split at pos_t (T, 2Q)
    zq = zeta[:-1, None] + h * _GU[None, :]
    wq = h * _GW
    lw, rw = wq * (1 - _GU), wq * _GU
    zs = np.concatenate([zeta[e_t, None] + u_t[:, None] * h * _GU, pos[:, None] + (1 - u_t)[:, None] * h * _GU], axis=1)
    ws = np.concatenate([u_t[:, None] * h * _GW, (1 - u_t)[:, None] * h * _GW], axis=1)
    us = (zs - zeta[e_t, None]) / h
    el = np.arange(n)
    keep = (el[None, :] != e_t[:, None]).astype(float)[:, :, None]  # (T, n, 1)
    sgn_std = np.broadcast_to(np.sign(el[None, :] - e_t[:, None]).astype(float)[:, :, None], (T, n, _Q))
    sgn_split = np.broadcast_to(np.concatenate([-np.ones(_Q), np.ones(_Q)]), (T, 2 * _Q))
    d_std, d_split = zq[None] - pos[:, None, None], zs - pos[:, None]  # zeta - pos

    def ex(a: np.ndarray, ndim: int) -> np.ndarray:
        return a.reshape(a.shape + (1,) * (ndim - a.ndim))

    def assemble(vals: np.ndarray) -> np.ndarray:
        """int f phi_l dzeta, f at the Gauss points (T, n, Q, ...) -> (T, n+1, ...)."""
        out = np.zeros((vals.shape[0], n + 1) + vals.shape[3:])
        for q in range(_Q):
            v = vals[:, :, q]
            out[:, :n] += lw[q] * v
            out[:, 1:] += rw[q] * v
        return out

    def assemble_pw(std: np.ndarray, split: np.ndarray) -> np.ndarray:
        """int f phi_l for f smooth on either side of pos_t, given at (T, n, Q, ...) and (T, 2Q, ...)."""
        out = assemble(std * ex(keep, std.ndim))
        out[tt, e_t] += np.sum(split * ex(ws * (1 - us), split.ndim), axis=1)
        out[tt, e_t + 1] += np.sum(split * ex(ws * us, split.ndim), axis=1)
        return out

    def integrate_pw(wstd: np.ndarray, g_std: np.ndarray, wsplit: np.ndarray, g_split: np.ndarray) -> np.ndarray:
        """int w g dzeta, w piecewise smooth (T, n, Q) and (T, 2Q), g smooth (n, Q, ...) / (T, 2Q, ...)."""
        W = (wstd * keep * wq).reshape(T, n * _Q)
        return (W @ g_std.reshape(n * _Q, -1)).reshape((T,) + g_std.shape[2:]) \
            + np.sum(g_split * ex(wsplit * ws, g_split.ndim), axis=1)

    # ---- data on the grid
    b_common = np.zeros((T, n + 1, m, m))  # int (R_full + sigma R_lower) phi_l
    if Rf is not None:
        b_common += assemble(Rf(zg[:, None, None], zq[None]))
    if Rl is not None:
        if source_line == "diagonal":  # sigma(z - zeta): active where zeta < pos
            act_std, act_split = sgn_std < 0, sgn_split < 0
        else:  # sigma(z + zeta - 1): active where zeta > pos
            act_std, act_split = sgn_std > 0, sgn_split > 0
        b_common += assemble_pw(Rl(zg[:, None, None], zq[None]) * ex(act_std, 5), Rl(zg[:, None], zs) * ex(act_split, 4))
    Bz = Bf(zg) if Bf is not None else np.zeros((T, m, m))
    Dz = Df(zg) if Df is not None else np.zeros((T, m, m))
    dDz = _ddz(Df, zg) if Df is not None else np.zeros((T, m, m))
    N0n = N0f(zeta)
    eps = 1e-4 * h  # d/dzeta (theta_j N0_ij) at 0+ (one-sided, second order: error ~ eps^2)
    sp = np.array([0.0, eps, 2 * eps])
    tN = N0f(sp) * np.array([th[j](sp) for j in range(m)]).T[:, None, :]
    dM0 = (-3 * tN[0] + 4 * tN[1] - tN[2]) / (2 * eps)
    eps2 = 1e-3  # d^2/dzeta^2 (theta_j N0_ij) at 1- (one-sided, fourth order: error ~ eps2^4)
    sp = 1.0 - eps2 * np.arange(6.0)
    tN = N0f(sp) * np.array([th[j](sp) for j in range(m)]).T[:, None, :]
    ddM1 = np.tensordot(np.array([45.0, -154.0, 214.0, -156.0, 61.0, -10.0]) / 12.0, tN, axes=1) / eps2**2
    R01 = Rf(np.zeros(1), np.ones(1))[0] if Rf is not None else np.zeros((m, m))  # R at (0, 1-)

    def reciprocal(f: ScalarFn) -> ScalarFn:
        return lambda s: 1.0 / f(s)

    Phi = tuple(_chebfun(reciprocal(f)).integ(lbnd=0.0) for f in lam)  # Phi_i(z) = int_0^z 1/lambda_i
    tau = np.array([Phi[i](zg) for i in range(m)])  # (m, T)
    tau[:, 0] = 0.0
    dtau = np.diff(tau, axis=1)
    if np.any(dtau <= 0.0):
        raise ValueError("the time map Phi_i(z) = int_0^z 1/lambda_i is not increasing on the grid")
    lamz = np.array([lam[i](zg) for i in range(m)])  # (m, T)
    lam0 = lamz[:, 0].copy()
    cols = tuple(_Column.build(th[j], mu_c) for j in range(m))
    thn = np.array([th[j](zeta) for j in range(m)])  # (m, n+1)
    thq = np.array([th[j](zq) for j in range(m)])  # (m, n, Q)
    ths = np.array([th[j](zs) for j in range(m)])  # (m, T, 2Q)
    kappa = thn[None, :, -1] * N0n[-1] - Dz[0]  # theta_j(1) N0_ij(1) - D_ij(0+)

    # kink M^delta = a1 |zeta - pos| + a2 (zeta - pos)|zeta - pos|: a1 = -C/2 removes C delta,
    # 4 a2 = [M_zeta zeta] = lambda_i pos' C / theta_j(pos) - [R] removes the jump of M_zeta zeta
    # kink M^delta = a1 k1 + a2 k2, k1 = |zeta - p|, k2 = (zeta - p) k1: [M_zeta] = 2 a1 = -C removes
    # C delta, and [M_zeta zeta] = 4 a2 = -2 a1 pdot / theta_j(p) - [R] (the jump of (Ke:fs) across the
    # line, pdot = lambda_i p') removes the jump of M_zeta zeta: the remainder M^r is C^2 across the line.
    sj = -1.0 if source_line == "diagonal" else 1.0  # [R] = sj R_lower(z, p)

    def kink12(z: np.ndarray) -> np.ndarray:
        p = z if source_line == "diagonal" else 1.0 - z
        C = Cf(z) if Cf is not None else np.zeros(z.shape + (m, m))
        lz = np.array([lam[i](z) for i in range(m)]).T[:, :, None]  # (len z, m, 1)
        tp = np.array([th[j](p) for j in range(m)]).T[:, None, :]  # (len z, 1, m)
        jR = sj * Rl(z, p) if Rl is not None else 0.0
        return np.stack([-0.5 * C, 0.25 * (lz * dp * C / tp - jR)], axis=1)

    if moving:
        amp = kink12(zg)
        damp = _ddz(kink12, zg)
    else:
        amp = damp = np.zeros((T, 2, m, m))
    a1, a2 = amp[:, 0], amp[:, 1]
    da1, da2 = damp[:, 0], damp[:, 1]

    wn = np.full(n + 1, h)
    wn[0] = wn[-1] = 0.5 * h
    mass = wn[None, :] / thn  # lumped theta^{-1} mass (m, n+1)

    if F0f is not None:  # int phi_l F0_kj / theta_k, and the kink functions against F0_kj / theta_k
        F0q = F0f(zq) / np.moveaxis(thq, 0, -1)[..., :, None]  # (n, Q, m, m), row k divided by theta_k
        cF = assemble(F0q[None])[0]
        if moving:
            F0s = F0f(zs) / np.moveaxis(ths, 0, -1)[..., :, None]  # (T, 2Q, m, m)
            k1F = integrate_pw(np.abs(d_std), F0q, np.abs(d_split), F0s)
            k2F = integrate_pw(np.abs(d_std) * d_std, F0q, np.abs(d_split) * d_split, F0s)

    Mr = np.zeros((T, n + 1, m, m))  # M^r at the nodes
    Mfix = np.zeros((T, n + 1, m, m))  # M^D + M^N + M^delta at the nodes
    flux_r = np.zeros((T, m, m))  # regular flux minus the analytic part
    layer_q: dict[tuple[int, int], np.ndarray] = {}  # M^D + M^N at the Gauss points
    delta_N = np.zeros((m, m))
    ramp = np.zeros((m, m))
    steps: dict = {"entries": {}, "mass": mass, "mu": mu_c}

    for j in range(m - 1, -1, -1):
        col = cols[j]
        Dd = mass[j, :n]
        off = np.full(n - 1, -1.0 / h) / np.sqrt(Dd[:-1] * Dd[1:])
        diag = np.full(n, 2.0 / h)
        diag[0] = 1.0 / h
        ev, U = sla.eigh_tridiagonal(diag / Dd, off)
        Lam = ev + mu_c
        V = U / np.sqrt(Dd)[:, None]  # D-orthonormal: M = V c, V^T D V = I
        if moving:  # shape loads of k1 = |zeta - pos|, k2 = (zeta - pos) k1, sign(zeta - pos)
            P1 = assemble_pw(np.abs(d_std) / thq[j][None], np.abs(d_split) / ths[j])
            P2 = assemble_pw(np.abs(d_std) * d_std / thq[j][None], np.abs(d_split) * d_split / ths[j])
            Ps = assemble_pw(sgn_std / thq[j][None], sgn_split / ths[j])
            Pu = assemble_pw(sgn_std, sgn_split)
        layer_data = {}
        for key, lay in (("D", col.dirichlet), ("N", col.neumann), ("D1", col.ramp)):
            layer_data[key] = (lay.A(zq), lay.y(zq), -lay.d2A(zq) + (mu_c - lay.nu) * lay.A(zq) / thq[j],
                               lay.A(zeta), lay.y(zeta))
        for i in range(m):
            b = b_common[:, :, i, j].copy()
            A1, A2 = a1[:, i, j], a2[:, i, j]
            # M^delta: its load -L(M^delta) (the delta term -2 a1 delta cancels C delta), traces, values
            nd0, nd1, gd, dgd = (np.zeros(T) for _ in range(4))
            if moving:
                ld = lamz[i] * dp
                c1 = lamz[i] * da1[:, i, j] + mu_c * A1 - 2 * ld * A2
                c2 = lamz[i] * da2[:, i, j] + mu_c * A2
                cs = -ld * A1
                b += -(c1[:, None] * P1 + c2[:, None] * P2 + cs[:, None] * Ps) + 2 * A2[:, None] * Pu
                dz = zeta[None, :] - pos[:, None]
                Mfix[:, :, i, j] = np.abs(dz) * (A1[:, None] + A2[:, None] * dz)
                q = 1 - pos
                nd0 = -A1 + 2 * A2 * pos  # M^delta_zeta(z, 0) (limit z -> 0+ where pos = 0)
                nd1 = A1 + 2 * A2 * q  # M^delta_zeta(z, 1) (limit z -> 1- where pos = 1)
                gd = A1 * q + A2 * q**2
                dgd = da1[:, i, j] * q + da2[:, i, j] * q**2 - (A1 + 2 * A2 * q) * dp
            # Neumann datum B - int N F0 over the known columns k > j
            g0 = Bz[:, i, j].copy()
            if F0f is not None:
                for k in range(j + 1, m):
                    g0 -= Mr[:, :, i, k] @ cF[:, k, j]
                    if (i, k) in layer_q:
                        g0 -= layer_q[(i, k)].reshape(T, n * _Q) @ (wq * F0q[:, :, k, j]).ravel()
                    if moving:
                        g0 -= a1[:, i, k] * k1F[:, k, j] + a2[:, i, k] * k2F[:, k, j]
            # corner layers: amplitudes -kappa (Dirichlet step at (0, 1)), delta_N (Neumann step at
            # (0, 0)), beta (Dirichlet ramp at (0, 1): the first-order incompatibility there)
            M0 = thn[j] * N0n[:, i, j] - Mfix[0, :, i, j]  # initial value of M - M^delta
            acc = {"tr0": np.zeros(T), "val1": np.zeros(T), "dval1": np.zeros(T), "tr1": np.zeros(T),
                   "lq": np.zeros((T, n, _Q))}

            def add_layer(lay: _Layer, amp: float, tau_i: np.ndarray = tau[i], b: np.ndarray = b,
                          acc: dict = acc, col: _Column = col, data: dict = layer_data, ij: tuple = (i, j)) -> None:
                """Subtract amp * A e^{-nu tau} G: its load -L(.), nodal values, traces and Gauss values."""
                Aq, yq, defq, An, yn = data[lay.kind]
                decay = np.exp(-lay.nu * tau_i)
                (Gq,) = _layer_shape(lay.kind, tau_i[:, None, None], yq[None])
                Gq = decay[:, None, None] * Gq
                acc["lq"] += amp * Aq[None] * Gq
                b -= amp * assemble(defq[None] * Gq)
                (Gn,) = _layer_shape(lay.kind, tau_i[:, None], yn[None])
                Mfix[:, :, ij[0], ij[1]] += amp * decay[:, None] * An[None] * Gn
                if lay.kind == "N":
                    G0, Gy0, _ = _edge_shape("N", tau_i)
                    G1, Gy1, Gt1 = _layer_shape("N", tau_i, np.full(T, float(yn[-1])), derivatives=True)
                else:
                    G0, Gy0, _ = _layer_shape(lay.kind, tau_i, np.full(T, float(yn[0])), derivatives=True)
                    G1, Gy1, Gt1 = _edge_shape(lay.kind, tau_i)
                A0, dA0, Ae, dAe = (float(lay.A(0.0)), float(lay.dA(0.0)), float(lay.A(1.0)), float(lay.dA(1.0)))
                acc["tr0"] += amp * decay * (dA0 * G0 + A0 * Gy0 * lay.ydash / np.sqrt(col.theta0))
                acc["val1"] += amp * decay * Ae * G1
                acc["dval1"] += amp * decay * Ae * (Gt1 - lay.nu * G1)
                acc["tr1"] += amp * decay * (dAe * G1 + Ae * Gy1 * lay.ydash / np.sqrt(col.theta1))

            if kappa[i, j] != 0.0:
                add_layer(col.dirichlet, -float(kappa[i, j]))
            # Neumann mismatch: slope of M - M^delta at (0, 0+) minus the Neumann datum of M - M^delta
            slope = float(dM0[i, j]) - (A1[0] * (1.0 if pos[0] == 0.0 else -1.0) + 2 * A2[0] * pos[0])
            dN = slope - (g0[0] - nd0[0])
            if abs(dN) > 1e-10 * (1.0 + abs(slope) + abs(g0[0])):
                add_layer(col.neumann, dN)
                delta_N[i, j] = dN
            # first-order mismatch at (0, 1): d/dtau of the Dirichlet value of M^r minus what the
            # equation gives there, M_tau = theta (M_zeta zeta + R) - mu M, at tau = 0
            gr = Dz[:, i, j] - gd - acc["val1"]
            dgr = lamz[i] * (dDz[:, i, j] - dgd) - acc["dval1"]
            sg = 1.0 if pos[0] < 1.0 else -1.0  # side of zeta = 1- relative to the line at z = 0
            d1 = 1.0 - pos[0]
            kink_src = 0.0
            Mpp = float(ddM1[i, j])
            if moving:  # the kink's load density and second derivative at (0, 1-)
                kink_src = -(c1[0] * d1 + c2[0] * d1**2 + cs[0] * sg) / col.theta1 + 2 * A2[0] * sg
                Mpp -= 2 * A2[0] * sg
            beta = dgr[0] - col.theta1 * (Mpp + float(R01[i, j]) + kink_src) + mu_c * gr[0]
            if abs(beta) > 1e-10 * (1.0 + abs(dgr[0]) + abs(gr[0])):
                add_layer(col.ramp, float(beta))
                ramp[i, j] = beta
                gr = Dz[:, i, j] - gd - acc["val1"]
                dgr = lamz[i] * (dDz[:, i, j] - dgd) - acc["dval1"]
            if np.any(acc["lq"]):
                layer_q[(i, j)] = acc["lq"]
            tr0, tr1 = acc["tr0"], acc["tr1"]
            # remainder M^r: Neumann datum, Dirichlet value g^r (and d/dtau) lifted by a constant
            g0r = g0 - nd0 - tr0
            bn = b[:, n].copy()  # load of the Dirichlet node, for the flux
            b[:, 0] -= g0r
            b[:, :n] -= Dd[None, :] * (dgr + mu_c * gr)[:, None]
            # modal exponential integration, loads linear in tau on each step
            fh = b[:, :n] @ V
            c = np.empty((T, n))
            c[0] = ((M0[:n] - gr[0]) * Dd) @ V
            dt = dtau[i][:, None]
            e, p1, p2, p3 = _phis(-Lam[None, :] * dt, third=True)
            G = dt * ((p1 - p2) * fh[:-1] + p2 * fh[1:])
            with np.errstate(under="ignore"):
                for t in range(T - 1):
                    c[t + 1] = e[t] * c[t] + G[t]
                integ = dt * (p1 * c[:-1] + dt * ((p2 - p3) * fh[:-1] + p3 * fh[1:]))
            Mr[:, :n, i, j] = c @ V.T + gr[:, None]
            Mr[:, n, i, j] = gr
            steps["entries"][(i, j)] = (b, integ @ V.T, dtau[i], gr)
            # consistent (variational) flux of M^r: the equation of the Dirichlet node
            fr = mass[j, n] * (dgr + mu_c * gr) + (gr - Mr[:, n - 1, i, j]) / h - bn
            fr[0] = (3 * gr[0] - 4 * Mr[0, n - 1, i, j] + Mr[0, n - 2, i, j]) / (2 * h)  # z -> 0+
            flux_r[:, i, j] = fr + nd1 + tr1

    values = (Mr + Mfix) / thn.T[None, :, None, :]
    values[0] = N0n
    csing = -kappa * np.sqrt(lam0[:, None] / (np.pi * np.array([c.theta1 for c in cols])[None, :]))
    sol = DecouplingSolution(
        z=zg, zeta=zeta, values=values, flux_singular_coefficient=csing,
        flux_regular_values=np.zeros((T, m, m)), corner_jump=kappa, neumann_jump=delta_N, corner_ramp=ramp,
        diagnostics=SolverDiagnostics(iterations=T - 1, last_update=0.0), source_line=source_line,
        _remainder=Mr, _kink=amp, _columns=cols, _Phi=Phi, _lam0=lam0,
        _spline=CubicSpline(np.sqrt(zg), flux_r.reshape(T, m * m), axis=0), _steps=steps,
    )
    flux_reg = flux_r + sol._analytic_part(zg)
    residual = float(np.max(discrete_residual(sol)))

    err = ferr = float("nan")
    if estimate_error and n >= 8 and n % 2 == 0:
        coarse = solve_decoupling(
            lam_minus=lam_minus, theta=theta, mu_c=mu_c, F0=F0, B=B, dirichlet=dirichlet, N0=N0,
            R_full=R_full, R_lower=R_lower, delta_coefficient=delta_coefficient, n=n // 2,
            n_z=max(n_z // 2, 1), source_line=source_line, estimate_error=False, grade=grade,
        )
        idx = np.clip(np.searchsorted(zg, coarse.z - 1e-12), 0, T - 1)
        hit = np.abs(zg[idx] - coarse.z) < 1e-12
        err = float(np.max(np.abs(values[idx[hit]][:, ::2] - coarse.values[hit]))) / 3.0
        ferr = float(np.max(np.abs(flux_reg[idx[hit]] - coarse.flux_regular_values[hit]))) / 3.0

    object.__setattr__(sol, "flux_regular_values", flux_reg)
    object.__setattr__(sol, "diagnostics", SolverDiagnostics(iterations=T - 1, last_update=0.0, error_estimate=err, residual=residual))
    object.__setattr__(sol, "flux_error_estimate", ferr)
    return sol
