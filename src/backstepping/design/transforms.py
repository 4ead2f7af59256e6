"""The transformations of Section III applied to states sampled on grids.

A state of the closed loop (from the simulator, or any other source) is given by its nodal values
on increasing grids with z[0] = 0 and z[-1] = 1 and is read as the piecewise-linear (P1)
interpolant of those values, the same reading the simulator's feedback uses.  Every integral
below is a *product integration*: the kernel is evaluated at Gauss points of panels that are cut
at the grid nodes (the P1 interpolant has kinks there) and at the lines where the kernel jumps,
kinks or has a layer, and the hat functions are integrated exactly against it.  The transforms
are linear maps built once per grid and applied to any number of states (time samples).

Layout: states are arrays (..., components, len(z)) -- the layout of
:class:`~backstepping.simulate.SimulationResult` (``res.w``, ``res.x``) -- and so are the results.

* :func:`parabolic_transform`:  w~ = w - int_0^z P(z, zeta) w(zeta) dzeta = T_w[w]   (bcoord)
* :func:`hyperbolic_transform`: x~ = x - int_0^z K(z, zeta) x(zeta) dzeta = T_x[x]   (sftrafx),
  for the rows of x that the kernel was solved for (``K.rows``; the design needs ^-K only)
* :func:`decoupling_transform`: eps_- = x~_- - int_0^1 N(z, zeta) w~(zeta) dzeta   (firstdecouplp)
* :func:`cascade_transform`:    eps~_- = eps_- - int_0^z Q(z, zeta) eps_-(zeta) dzeta (firstdecouplp);
  Q_ii ~ (z - zeta)^{-1/2} along the diagonal (``docs/errata.md`` D7): the product integration of
  :meth:`~backstepping.kernels.cascade.CascadeKernel.transform_operator` (substitution removing
  the singularity) is used.
* :func:`target_transforms` / :func:`target_coordinates`: the chain above for a
  :class:`~backstepping.design.state_feedback.StateFeedbackDesign`, mapping (w, x) of (plant)
  into (w~, x~_-, eps_-, eps~_-); in these coordinates the closed loop is the target system
  (plantttf): eps~_- vanishes for t >= D_- and w~ obeys (parasysttf)-(parasys3ttf).

The observer of Section IV (states: the error e_w = w - w_hat, e = x - x_hat of (obse)):

* :func:`observer_parabolic_transform`: e~_w = e_w + int_z^1 P-bar_I(z, zeta) e_w(zeta) dzeta = T-bar_w[e_w]
  (bcoordobs), P-bar_I from the design's grid values
* :func:`observer_hyperbolic_transform`: e~ = T-bar_x[e], all n rows, the P1 collocation solution of
  e~ - int_0^z K-bar e~ = e (the jump lines of K-bar respected; K-bar_I is not formed)
* :func:`observer_decoupling_transform`: eps_w = e~_w - int_0^1 N-bar(z, zeta) e~_-(zeta) dzeta (obsfinaltraf)
* :func:`observer_cascade_transform`: e~_- = e-bar_- - int_0^z Q-bar(z, zeta) e-bar_-(zeta) dzeta
  (obsfinaltraf), Q-bar_ii ~ (z - zeta)^{-1/2}; its discrete inverse gives e-bar_-
* :func:`observer_target_transforms`: the chain for an
  :class:`~backstepping.design.observer.ObserverDesign`, mapping (e_w, e) into (e~, e~_w, eps_w,
  e-bar_-); in these coordinates the error system is the target (obset3).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as sla

from ..grids import gauss_legendre

if TYPE_CHECKING:  # pragma: no cover
    from ..kernels.cascade import CascadeKernel
    from ..kernels.decoupling import DecouplingSolution
    from ..kernels.hyperbolic import HyperbolicKernel
    from ..kernels.parabolic import ParabolicKernel
    from .state_feedback import StateFeedbackDesign

__all__ = [
    "CascadeGridTransform",
    "DecouplingTransform",
    "GridIntegralOperator",
    "GridTransform",
    "ObserverCascadeTransform",
    "ObserverDecouplingTransform",
    "ObserverHyperbolicTransform",
    "ObserverParabolicTransform",
    "ObserverTargetCoordinates",
    "ObserverTargetTransforms",
    "TargetCoordinates",
    "TargetTransforms",
    "cascade_transform",
    "decoupling_transform",
    "hyperbolic_transform",
    "observer_cascade_transform",
    "observer_decoupling_transform",
    "observer_hyperbolic_transform",
    "observer_parabolic_transform",
    "observer_target_transforms",
    "parabolic_transform",
    "product_integration",
    "target_coordinates",
    "target_transforms",
]

KernelFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _check_grid(z: np.ndarray, name: str) -> np.ndarray:
    z = np.asarray(z, dtype=float)
    if z.ndim != 1 or z.size < 2 or z[0] != 0.0 or z[-1] != 1.0 or np.any(np.diff(z) <= 0):
        raise ValueError(f"{name} must be an increasing grid from 0 to 1")
    return z


# --------------------------------------------------------------------------------------------
# product integration against the P1 interpolant
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GridIntegralOperator:
    """f -> (I f)(z_k) = int_0^{b_k} Kern(z_k, zeta) f(zeta) dzeta, f the P1 interpolant on ``z_in``.

    ``matrix[k, l, r, c]`` = int_0^{b_k} Kern_rc(z_out_k, zeta) hat_l(zeta) dzeta (b_k = z_out_k
    for a Volterra operator, 1 for a Fredholm operator).
    """

    z_out: np.ndarray
    z_in: np.ndarray
    matrix: np.ndarray = field(repr=False)

    def apply(self, f: np.ndarray) -> np.ndarray:
        """f (..., c, len(z_in)) -> (..., r, len(z_out))."""
        return np.einsum("klrc,...cl->...rk", self.matrix, np.asarray(f, dtype=float))


def _panel_points(edges: np.ndarray, gauss: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = gauss_legendre(gauss)
    lo, hi = edges[:-1], edges[1:]
    keep = hi > lo
    lo, hi = lo[keep], hi[keep]
    half = 0.5 * (hi - lo)
    pts = (0.5 * (lo + hi))[:, None] + half[:, None] * x[None, :]
    return pts.ravel(), (half[:, None] * w[None, :]).ravel()


def product_integration(
    kernel: KernelFn,
    z_out: np.ndarray,
    z_in: np.ndarray,
    *,
    volterra: bool,
    breaks: Callable[[int, float], Sequence[float] | np.ndarray] | None = None,
    panels: int = 0,
    gauss: int = 3,
) -> GridIntegralOperator:
    """Build the :class:`GridIntegralOperator` of ``kernel`` (callable (zq, sq) -> (Q, r, c)).

    The panels on [0, b_k] are cut at the nodes of ``z_in``, at ``breaks(k, z_k)`` (jump, kink and
    layer positions of the kernel at that level) and at ``panels`` uniform points on [0, 1] (to
    resolve the kernel's own grid); ``gauss`` Gauss-Legendre points per panel.
    """
    z_out = np.asarray(z_out, dtype=float)
    z_in = _check_grid(z_in, "z_in")
    uni = np.linspace(0.0, 1.0, panels + 1) if panels > 0 else np.zeros(0)
    Z, S, W, Kidx = [], [], [], []
    for k, zk in enumerate(z_out):
        b = zk if volterra else 1.0
        if b <= 0.0:
            continue
        extra = np.asarray(breaks(k, float(zk)) if breaks is not None else (), dtype=float).ravel()
        cand = np.concatenate([[0.0, b], z_in, uni, extra])
        cand = cand[np.isfinite(cand) & (cand >= 0.0) & (cand <= b)]
        edges = np.unique(cand)
        s, w = _panel_points(edges, gauss)
        Z.append(np.full(s.size, zk))
        S.append(s)
        W.append(w)
        Kidx.append(np.full(s.size, k))
    nz_in = z_in.size
    if not S:
        probe = np.asarray(kernel(np.array([0.0]), np.array([0.0])))
        return GridIntegralOperator(z_out, z_in, np.zeros((z_out.size, nz_in) + probe.shape[1:]))
    zq, sq, wq, kq = (np.concatenate(a) for a in (Z, S, W, Kidx))
    with np.errstate(under="ignore"):
        Kv = np.asarray(kernel(zq, sq), dtype=float)  # (Q, r, c)
    if not np.all(np.isfinite(Kv)):
        raise ValueError("the kernel is not finite at a quadrature point")
    r, c = Kv.shape[1:]
    p = np.clip(np.searchsorted(z_in, sq, side="right") - 1, 0, nz_in - 2)
    th = (sq - z_in[p]) / (z_in[p + 1] - z_in[p])
    M = np.zeros((z_out.size * nz_in, r, c))
    size = z_out.size * nz_in
    for col, hat in ((p, 1.0 - th), (p + 1, th)):
        flat = kq * nz_in + col
        wt = wq * hat
        for i in range(r):
            for j in range(c):
                M[:, i, j] += np.bincount(flat, weights=wt * Kv[:, i, j], minlength=size)
    return GridIntegralOperator(z_out, z_in, M.reshape(z_out.size, nz_in, r, c))


@dataclass(frozen=True)
class GridTransform:
    """A transformation f -> keep(f) - I[f] on grids (I a :class:`GridIntegralOperator`).

    ``rows``: the components of f kept in the result (the rows of the kernel)."""

    integral: GridIntegralOperator
    rows: tuple[int, ...]

    @property
    def z(self) -> np.ndarray:
        return self.integral.z_out

    def apply(self, f: np.ndarray) -> np.ndarray:
        """f (..., c, len(z)) -> (..., len(rows), len(z))."""
        f = np.asarray(f, dtype=float)
        return f[..., list(self.rows), :] - self.integral.apply(f)


# --------------------------------------------------------------------------------------------
# the four transformations
# --------------------------------------------------------------------------------------------


def parabolic_transform(P: ParabolicKernel, z: np.ndarray, *, gauss: int = 3, panels: int | None = None) -> GridTransform:
    """T_w of (bcoord): w~ = w - int_0^z P(z, zeta) w(zeta) dzeta on the grid ``z``.

    P is piecewise C^2 (kinks where its artificial region starts, ``P.z_star``); the panels are
    cut at the nodes of z and at 2 P.n uniform points (the kernel's own grid)."""
    z = _check_grid(z, "z")
    npan = 2 * P.n if panels is None else panels
    op = product_integration(P.P, z, z, volterra=True, panels=npan, gauss=gauss)
    return GridTransform(op, tuple(range(P.m)))


def hyperbolic_transform(K: HyperbolicKernel, z: np.ndarray, *, gauss: int = 3, panels: int | None = None) -> GridTransform:
    """T_x of (sftrafx): x~ = x - int_0^z K(z, zeta) x(zeta) dzeta, rows ``K.rows`` of x~.

    The input is the whole x (all n components, (..., n, len(z))); the panels are cut at the
    nodes of z, at the jump lines zeta*(z_k) of K (``K.jump_lines``: the characteristics through
    the origin, across which K_ij jumps and its row kinks) and at K.N uniform points."""
    z = _check_grid(z, "z")
    lines = [jl for jl in K.jump_lines if jl.row in K.rows]
    stars = np.stack([np.asarray(jl.zeta(z), dtype=float) for jl in lines], axis=1) if lines else np.zeros((z.size, 0))
    npan = K.N if panels is None else panels
    op = product_integration(K.K, z, z, volterra=True, breaks=lambda k, zk: stars[k], panels=npan, gauss=gauss)
    return GridTransform(op, tuple(K.rows))


def _layer_points(zk: float, levels: int = 14) -> np.ndarray:
    """Geometrically graded points at both ends of [0, 1] on the scale sqrt(z_k) of the corner
    layers of N (Dirichlet layer at zeta = 1, Neumann layer at zeta = 0)."""
    L = min(0.5, 4.0 * np.sqrt(zk))
    g = L * 0.5 ** np.arange(levels)
    return np.concatenate([g, 1.0 - g])


@dataclass(frozen=True)
class DecouplingTransform:
    """eps_- = x~_- - int_0^1 N(z, zeta) w~(zeta) dzeta of (firstdecouplp) (x~_- on ``z``, w~ on ``z_w``)."""

    integral: GridIntegralOperator

    @property
    def z(self) -> np.ndarray:
        return self.integral.z_out

    def apply(self, x_tilde_minus: np.ndarray, w_tilde: np.ndarray) -> np.ndarray:
        """x~_- (..., n_-, len(z)), w~ (..., n_-, len(z_w)) -> eps_- (..., n_-, len(z))."""
        return np.asarray(x_tilde_minus, dtype=float) - self.integral.apply(w_tilde)


def decoupling_transform(N: DecouplingSolution, z: np.ndarray, z_w: np.ndarray, *, gauss: int = 3,
                         panels: int | None = None) -> DecouplingTransform:
    """The decoupling of (firstdecouplp): eps_- = x~_- - int_0^1 N(z, zeta) w~(zeta) dzeta.

    N(z, .) has a kink at zeta = z (the delta in R of (Ke:fs)) and, for small z, corner layers of
    width ~ sqrt(z) at zeta = 1 (the inconsistent Dirichlet datum, Remark 1) and zeta = 0; the
    panels are cut at the nodes of z_w, at zeta = z_k (or 1 - z_k, ``N.source_line``), at graded
    points in both layers and at 4 N.n uniform points."""
    z = _check_grid(z, "z")
    z_w = _check_grid(z_w, "z_w")
    npan = 4 * N.n if panels is None else panels
    anti = getattr(N, "source_line", "diagonal") != "diagonal"

    def breaks(k: int, zk: float) -> np.ndarray:
        return np.concatenate([[1.0 - zk if anti else zk], _layer_points(zk)])

    op = product_integration(N, z, z_w, volterra=False, breaks=breaks, panels=npan, gauss=gauss)
    return DecouplingTransform(op)


@dataclass(frozen=True)
class CascadeGridTransform:
    """eps~_- = eps_- - int_0^z Q(z, zeta) eps_-(zeta) dzeta of (firstdecouplp) on ``z``
    (wraps :class:`~backstepping.kernels.cascade.CascadeTransform`, in the (..., m, len(z)) layout)."""

    operator: object  # CascadeTransform

    @property
    def z(self) -> np.ndarray:
        return self.operator.z  # type: ignore[attr-defined]

    def apply(self, eps: np.ndarray) -> np.ndarray:
        """eps_- (..., n_-, len(z)) -> eps~_- (..., n_-, len(z))."""
        e = np.swapaxes(np.asarray(eps, dtype=float), -1, -2)
        return np.swapaxes(self.operator.apply(e), -1, -2)  # type: ignore[attr-defined]

    def inverse(self, eps_tilde: np.ndarray) -> np.ndarray:
        """eps~_- -> eps_- (discrete reciprocity relation)."""
        e = np.swapaxes(np.asarray(eps_tilde, dtype=float), -1, -2)
        return np.swapaxes(self.operator.inverse(e), -1, -2)  # type: ignore[attr-defined]


def cascade_transform(Q: CascadeKernel, z: np.ndarray) -> CascadeGridTransform:
    """The backstepping part of (firstdecouplp): eps~_- = eps_- - int_0^z Q(z, zeta) eps_-(zeta) dzeta.

    Q_ii(z, zeta) ~ (z - zeta)^{-1/2} (integrable): integrated by
    :meth:`~backstepping.kernels.cascade.CascadeKernel.transform_operator` (product integration
    of the P1 interpolant after the substitution zeta -> eta -> sqrt(eta), which makes the
    integrand smooth), never by sampling Q at nodes."""
    z = _check_grid(z, "z")
    return CascadeGridTransform(Q.transform_operator(z))


# --------------------------------------------------------------------------------------------
# the whole chain
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetCoordinates:
    """A state in the coordinates of the target system (plantttf); arrays (..., components, len(z)).

    ``w_tilde`` on ``z_w``; ``x_tilde_minus``, ``eps`` (eps_-) and ``eps_tilde`` (eps~_-) on ``z_x``."""

    z_w: np.ndarray
    z_x: np.ndarray
    w_tilde: np.ndarray
    x_tilde_minus: np.ndarray
    eps: np.ndarray
    eps_tilde: np.ndarray


@dataclass(frozen=True)
class TargetTransforms:
    """The chain (bcoord) -> (firstdecouplp) of a state feedback design on the grids z_w, z_x."""

    T_w: GridTransform
    T_x: GridTransform
    decoupling: DecouplingTransform
    cascade: CascadeGridTransform
    n_minus: int

    def apply(self, w: np.ndarray, x: np.ndarray) -> TargetCoordinates:
        """w (..., n_-, len(z_w)), x (..., n, len(z_x)) of (plant) -> :class:`TargetCoordinates`."""
        wt = self.T_w.apply(w)
        xt = self.T_x.apply(x)
        m = self.n_minus
        rows = list(self.T_x.rows)
        xtm = xt[..., [rows.index(i) for i in range(m)], :]
        eps = self.decoupling.apply(xtm, wt)
        return TargetCoordinates(z_w=self.T_w.z, z_x=self.T_x.z, w_tilde=wt, x_tilde_minus=xtm, eps=eps,
                                 eps_tilde=self.cascade.apply(eps))


def target_transforms(design: StateFeedbackDesign, z_w: np.ndarray, z_x: np.ndarray, *, gauss: int = 3) -> TargetTransforms:
    """Build T_w (bcoord) on z_w, T_x (sftrafx), the decoupling and the Q-transformation of
    (firstdecouplp) on z_x for ``design`` (:func:`~backstepping.design.state_feedback.design_state_feedback`)."""
    kern = design.kernels
    m = design.plant.n_minus
    if not set(range(m)) <= set(kern.K.rows):
        raise ValueError("the hyperbolic kernel lacks rows of x_-")
    return TargetTransforms(
        T_w=parabolic_transform(kern.P, z_w, gauss=gauss),
        T_x=hyperbolic_transform(kern.K, z_x, gauss=gauss),
        decoupling=decoupling_transform(design.N, z_x, z_w, gauss=gauss),  # type: ignore[arg-type]
        cascade=cascade_transform(design.Q, z_x),  # type: ignore[arg-type]
        n_minus=m,
    )


def target_coordinates(design: StateFeedbackDesign, z_w: np.ndarray, w: np.ndarray, z_x: np.ndarray,
                       x: np.ndarray) -> TargetCoordinates:
    """(w, x) of (plant) on the grids z_w, z_x (e.g. ``res.w``, ``res.x`` of a simulation, with a
    leading time axis) -> (w~, x~_-, eps_-, eps~_-) of (bcoord), (firstdecouplp)."""
    return target_transforms(design, z_w, z_x).apply(w, x)


# --------------------------------------------------------------------------------------------
# the observer of Section IV: (bcoordobs), (obsfinaltraf)
# --------------------------------------------------------------------------------------------


def _fredholm_upper(kernel: KernelFn) -> KernelFn:
    """The kernel of int_z^1 as a Fredholm kernel (zero for zeta < z; the panels are cut at z_k)."""

    def k(zq: np.ndarray, sq: np.ndarray) -> np.ndarray:
        v = np.asarray(kernel(zq, np.maximum(sq, zq)), dtype=float)
        return np.where((sq >= zq)[:, None, None], np.nan_to_num(v), 0.0)

    return k


def _triangle_p1(values: np.ndarray, *, upper: bool) -> KernelFn:
    """Piecewise linear interpolant on the triangles of the uniform grid (cells split along the
    diagonal, so that zeta = z is an edge) of grid values [k, l] of a kernel on its triangle."""
    from ..kernels._base import SolverDiagnostics
    from ..kernels.volterra import VolterraResolvent

    n = values.shape[0] - 1
    z = np.linspace(0.0, 1.0, n + 1)
    Z, S = np.meshgrid(z, z, indexing="ij")
    tri = (S >= Z) if upper else (S <= Z)
    vals = np.where(tri[..., None, None], np.nan_to_num(np.asarray(values, dtype=float)), np.nan)
    res = VolterraResolvent(z=z, values=vals, upper=upper, diagnostics=SolverDiagnostics(iterations=0, last_update=0.0))
    return lambda zq, sq: res(zq, sq)


def _triangle_breaks(n: int, *, upper: bool) -> Callable[[int, float], np.ndarray]:
    """Where the triangle-P1 interpolant of a uniform-grid kernel kinks along the row z = z_k:
    the grid nodes zeta = l/n and the cell diagonals zeta - z_k = j/n."""
    nodes = np.linspace(0.0, 1.0, n + 1)

    def breaks(k: int, zk: float) -> np.ndarray:
        return np.concatenate([nodes, zk + nodes, zk - nodes, [zk]])

    return breaks


@dataclass(frozen=True)
class ObserverParabolicTransform:
    """e~_w = T-bar_w[e_w] = e_w + int_z^1 P-bar_I(z, zeta) e_w(zeta) dzeta of (bcoordobs) on a grid."""

    integral: GridIntegralOperator

    @property
    def z(self) -> np.ndarray:
        return self.integral.z_out

    def apply(self, e_w: np.ndarray) -> np.ndarray:
        """e_w (..., n_-, len(z)) -> e~_w (..., n_-, len(z))."""
        e_w = np.asarray(e_w, dtype=float)
        return e_w + self.integral.apply(e_w)


def observer_parabolic_transform(kernels: object, z: np.ndarray, *, gauss: int = 3) -> ObserverParabolicTransform:
    """T-bar_w of (bcoordobs) for :class:`~backstepping.design.observer.ObserverKernels` on the grid z:
    P-bar_I from its values on the design grid (``P_bar_I_values``, the resolvent of P-bar), read as
    the P1 interpolant on the grid's triangles, product-integrated against the P1 e_w exactly
    (panels cut at the nodes of z, the design grid and the cell diagonals)."""
    z = _check_grid(z, "z")
    vals = kernels.P_bar_I_values  # type: ignore[attr-defined]
    n = vals.shape[0] - 1
    op = product_integration(_fredholm_upper(_triangle_p1(vals, upper=True)), z, z, volterra=False,
                             breaks=_triangle_breaks(n, upper=True), gauss=gauss)
    return ObserverParabolicTransform(op)


@dataclass(frozen=True)
class ObserverHyperbolicTransform:
    """e~ = T-bar_x[e] of (bcoordobs) on a grid, all n rows, as the solution of the Volterra
    equation of the second kind e~ - int_0^z K-bar(z, zeta) e~(zeta) dzeta = e (T-bar_x^{-1}[e~] = e):
    P1 collocation at the nodes, the integral product-integrated with the panels cut at the jump
    lines of K-bar.  This is the discrete reciprocity relation (K-bar_I never formed); with
    ``method="resolvent"`` of :func:`observer_hyperbolic_transform` instead e~ = e + int K-bar_I e."""

    integral: GridIntegralOperator
    method: str
    _lu: tuple | None = field(default=None, repr=False)

    @property
    def z(self) -> np.ndarray:
        return self.integral.z_out

    def inverse(self, e_tilde: np.ndarray) -> np.ndarray:
        """T-bar_x^{-1}[e~] = e~ - int_0^z K-bar e~ (collocation) (..., n, len(z)) -> (..., n, len(z))."""
        if self.method != "collocation":
            raise ValueError("inverse() needs method='collocation'")
        e_tilde = np.asarray(e_tilde, dtype=float)
        return e_tilde - self.integral.apply(e_tilde)

    def apply(self, e: np.ndarray) -> np.ndarray:
        """e (..., n, len(z)) -> e~ (..., n, len(z))."""
        e = np.asarray(e, dtype=float)
        if self.method == "resolvent":
            return e + self.integral.apply(e)
        nz, n = self.z.size, e.shape[-2]
        rhs = np.swapaxes(e, -1, -2).reshape(-1, nz * n).T  # index k n + i
        sol = sla.lu_solve(self._lu, rhs, check_finite=False)  # type: ignore[arg-type]
        return np.swapaxes(sol.T.reshape(e.shape[:-2] + (nz, n)), -1, -2)


def observer_hyperbolic_transform(K: object, z: np.ndarray, *, method: str = "collocation", gauss: int = 2,
                                  panels: int = 0) -> ObserverHyperbolicTransform:
    """T-bar_x of (bcoordobs), e~ = e + int_0^z K-bar_I(z, zeta) e(zeta) dzeta, on the grid z, for an
    :class:`~backstepping.kernels.hyperbolic.ObserverHyperbolicKernel` solved for all columns
    (``columns="all"``: the rows e~_+ need every column of K-bar).

    ``method="collocation"`` (default): solve e~ - int_0^z K-bar e~ = e for the P1 e~ (see
    :class:`ObserverHyperbolicTransform`); the panels are cut at the nodes of z and at the jump lines
    of K-bar (``K.jump_lines``), plus ``panels`` uniform points (K-bar is C^1 between its jump lines
    and its interpolant kinks only at O(h_K) gradient jumps: cutting at its grid changes e~ of
    example 2 by < 2e-7 relative, 2 Gauss points per panel by < 3e-7 against 4).  ``method="resolvent"``: K-bar_I from
    :func:`~backstepping.kernels.volterra.volterra_resolvent` of K-bar sampled on the uniform grid
    of K.N intervals (Nystrom trapezoid, as ``controller_kernels`` computes K_I), read as the P1
    interpolant on the grid's triangles; the jump lines of K-bar fall inside cells there, so this
    route is first order only (kept for comparison)."""
    z = _check_grid(z, "z")
    ntot = K.n  # type: ignore[attr-defined]
    if len(K.columns) != ntot:  # type: ignore[attr-defined]
        raise ValueError("T-bar_x needs K-bar with all columns (columns='all')")
    if method == "collocation":
        lines = list(K.jump_lines)  # type: ignore[attr-defined]
        stars = (np.stack([np.asarray(jl.zeta(z), dtype=float) for jl in lines], axis=1) if lines
                 else np.zeros((z.size, 0)))
        op = product_integration(K.K_bar, z, z, volterra=True, breaks=lambda k, zk: stars[k], panels=panels,  # type: ignore[attr-defined]
                                 gauss=gauss)
        nz = z.size
        A = np.eye(nz * ntot) - op.matrix.transpose(0, 2, 1, 3).reshape(nz * ntot, nz * ntot)
        return ObserverHyperbolicTransform(op, "collocation", sla.lu_factor(A, check_finite=False))
    if method == "resolvent":
        from ..kernels.volterra import volterra_resolvent

        nn = K.N  # type: ignore[attr-defined]
        g = np.linspace(0.0, 1.0, nn + 1)
        Zg, Sg = np.meshgrid(g, g, indexing="ij")
        vals = np.nan_to_num(K.K_bar(Zg, Sg))  # type: ignore[attr-defined]
        KI = volterra_resolvent(vals, error_estimate=False)
        op = product_integration(lambda zq, sq: KI(zq, sq), z, z, volterra=True,
                                 breaks=_triangle_breaks(nn, upper=False), gauss=gauss)
        return ObserverHyperbolicTransform(op, "resolvent")
    raise ValueError("method must be 'collocation' or 'resolvent'")


def _graded_end(levels: int = 40) -> np.ndarray:
    """1 - 2^-j, j = 1..levels: panels graded into the corner layer of N-bar at zeta = 1, whose
    width at level z is ~ min(z, 1 - z)^2 (the erfc layer of N~ in Lemma 2's coordinates)."""
    return 1.0 - 0.5 ** np.arange(1.0, levels + 1.0)


#: eps_w = e~_w - int_0^1 N-bar(z, zeta) e~_-(zeta) dzeta of (obsfinaltraf) has the form of the
#: controller's decoupling (a function minus a Fredholm operator on the other grid): one class serves
#: both, with apply(e~_w, e~_-).
ObserverDecouplingTransform = DecouplingTransform


def observer_decoupling_transform(design: object, z: np.ndarray, z_x: np.ndarray, *, gauss: int = 3,
                                  panels: int | None = None) -> ObserverDecouplingTransform:
    """The decoupling of (obsfinaltraf), N-bar = ``design.N_bar`` (an
    :class:`~backstepping.design.observer.ObserverDesign`).  N-bar(z, zeta) = Theta(z) N~^T(1 - zeta, z)
    Lambda^-(zeta)^{-1} is bilinear between the levels of N~, i.e. in zeta between 1 - N~.z; it has
    a kink at zeta = z (the delta of a local H_1^3 term) and its corner layer at (1, 1).  Panels cut
    at the nodes of z_x, at 1 - N~.z, at zeta = z_k, at 1 - 2^-j (j <= 40) and at 2 N~.n uniform points."""
    z = _check_grid(z, "z")
    z_x = _check_grid(z_x, "z_x")
    Nt = design.N_tilde  # type: ignore[attr-defined]
    npan = 2 * Nt.n if panels is None else panels
    fixed = np.concatenate([1.0 - np.asarray(Nt.z, dtype=float), _graded_end()])

    def breaks(k: int, zk: float) -> np.ndarray:
        return np.concatenate([[zk], fixed])

    op = product_integration(design.N_bar, z, z_x, volterra=False, breaks=breaks, panels=npan, gauss=gauss)  # type: ignore[attr-defined]
    return ObserverDecouplingTransform(op)


def _assemble(kernel: KernelFn, zq: np.ndarray, sq: np.ndarray, wq: np.ndarray, kq: np.ndarray, z_out: np.ndarray,
              z_in: np.ndarray) -> GridIntegralOperator:
    """The :class:`GridIntegralOperator` of quadrature points (zq, sq) with weights wq for the
    output rows kq: the hat functions of z_in integrated against the kernel (as in
    :func:`product_integration`)."""
    with np.errstate(under="ignore"):
        Kv = np.asarray(kernel(zq, sq), dtype=float)
    if not np.all(np.isfinite(Kv)):
        raise ValueError("the kernel is not finite at a quadrature point")
    r, c = Kv.shape[1:]
    nz_in = z_in.size
    p = np.clip(np.searchsorted(z_in, sq, side="right") - 1, 0, nz_in - 2)
    th = (sq - z_in[p]) / (z_in[p + 1] - z_in[p])
    size = z_out.size * nz_in
    M = np.zeros((size, r, c))
    for col, hat in ((p, 1.0 - th), (p + 1, th)):
        flat = kq * nz_in + col
        wt = wq * hat
        for i in range(r):
            for j in range(c):
                M[:, i, j] += np.bincount(flat, weights=wt * Kv[:, i, j], minlength=size)
    return GridIntegralOperator(z_out, z_in, M.reshape(z_out.size, nz_in, r, c))


def _sqrt_end_integration(kernel: KernelFn, z: np.ndarray, breaks: Callable[[int, float], np.ndarray], *,
                          gauss: int = 4) -> GridIntegralOperator:
    """Product integration of int_0^{z_k} Kern(z_k, zeta) f(zeta) dzeta for a kernel with a
    (z_k - zeta)^{-1/2} singularity at the diagonal: substitution zeta = z_k - u^2 (the integrand
    2u Kern f is smooth in u), panels in u at the images of the nodes of z and of ``breaks``."""
    x, w = gauss_legendre(gauss)
    Z, S, W, Kidx = [], [], [], []
    for k in range(1, z.size):
        b = float(z[k])
        cand = np.concatenate([[0.0, b], z[:k], np.asarray(breaks(k, b), dtype=float).ravel()])
        cand = cand[np.isfinite(cand) & (cand >= 0.0) & (cand <= b)]
        u = np.unique(np.sqrt(np.maximum(b - cand, 0.0)))
        lo, hi = u[:-1], u[1:]
        half = 0.5 * (hi - lo)
        uq = ((0.5 * (lo + hi))[:, None] + half[:, None] * x[None, :]).ravel()
        wq = (half[:, None] * w[None, :]).ravel() * 2.0 * uq
        Z.append(np.full(uq.size, b))
        S.append(b - uq * uq)
        W.append(wq)
        Kidx.append(np.full(uq.size, k))
    zq, sq, wq, kq = (np.concatenate(a) for a in (Z, S, W, Kidx))
    return _assemble(kernel, zq, sq, wq, kq, z, z)


@dataclass(frozen=True)
class ObserverCascadeTransform:
    """e~_- = e-bar_- - int_0^z Q-bar(z, zeta) e-bar_-(zeta) dzeta of (obsfinaltraf) on a grid
    (``apply``), and its discrete inverse e~_- -> e-bar_- (``inverse``: P1 collocation of the
    Volterra equation, the reciprocity relation of Q-bar without forming Q-bar_I)."""

    integral: GridIntegralOperator
    _lu: tuple = field(repr=False)

    @property
    def z(self) -> np.ndarray:
        return self.integral.z_out

    def apply(self, e_bar: np.ndarray) -> np.ndarray:
        """e-bar_- (..., n_-, len(z)) -> e~_- (..., n_-, len(z))."""
        e_bar = np.asarray(e_bar, dtype=float)
        return e_bar - self.integral.apply(e_bar)

    def inverse(self, e_tilde_minus: np.ndarray) -> np.ndarray:
        """e~_- (..., n_-, len(z)) -> e-bar_- (..., n_-, len(z))."""
        et = np.asarray(e_tilde_minus, dtype=float)
        nz, m = self.z.size, et.shape[-2]
        rhs = np.swapaxes(et, -1, -2).reshape(-1, nz * m).T
        sol = sla.lu_solve(self._lu, rhs, check_finite=False)
        return np.swapaxes(sol.T.reshape(et.shape[:-2] + (nz, m)), -1, -2)


def observer_cascade_transform(Q: object, z: np.ndarray, *, gauss: int = 4) -> ObserverCascadeTransform:
    """The backstepping part of (obsfinaltraf) for an
    :class:`~backstepping.kernels.cascade.ObserverCascadeKernel` on the grid z.

    Q-bar(z, zeta) = Lambda^-(z) Y^T(1 - zeta, 1 - z) Lambda^-(zeta)^{-1} (Y = ``Q.mirror``): its
    diagonal entries are ~ (z - zeta)^{-1/2} at zeta = z (the z^{-1/2} traces of Y), so the
    substitution zeta = z_k - u^2 is used (:func:`_sqrt_end_integration`); the panels are cut at the
    nodes of z, at the lines where an entry Q-bar_ji (j > i) starts (Phi_i(1 - zeta) = Phi_j(1 - z),
    Phi the mirror's transit times) and at the images of the cuts of Y's traces."""
    z = _check_grid(z, "z")
    Y = Q.mirror  # type: ignore[attr-defined]
    m = Y.m
    cuts = np.asarray(Y.singular_points, dtype=float)

    def breaks(k: int, zk: float) -> np.ndarray:
        out = []
        xi = 1.0 - zk
        for i in range(m):
            for j in range(i, m):
                base = float(Y.transit(j, xi))
                for c in ([0.0] if j > i else []) + list(cuts):
                    tot = base + (float(Y.transit(i, c)) if c > 0 else 0.0)
                    if tot <= float(Y.transit(i, 1.0)):
                        out.append(1.0 - float(Y.transit_inverse(i, tot)))
        return np.asarray(out, dtype=float)

    op = _sqrt_end_integration(Q.Q, z, breaks, gauss=gauss)  # type: ignore[attr-defined]
    nz = z.size
    A = np.eye(nz * m) - op.matrix.transpose(0, 2, 1, 3).reshape(nz * m, nz * m)
    return ObserverCascadeTransform(op, sla.lu_factor(A, check_finite=False))


@dataclass(frozen=True)
class ObserverTargetCoordinates:
    """An observer error e_w = w - w_hat, e = x - x_hat in the coordinates of (obset2), (obset3);
    arrays (..., components, len(z)).

    ``e_tilde`` (all n rows of e~ = T-bar_x[e]) and ``e_bar_minus`` (e-bar_- of (obsfinaltraf)) on
    ``z_x``; ``e_tilde_w`` (T-bar_w[e_w]) and ``eps_w`` on ``z_w``.  In these coordinates the error
    system is the target (obset3): e~_+ vanishes for t >= D_+, eps_w obeys (parasysoet3)-(obsprb),
    e-bar_- the transport equations (hypsysot3), (obsfinendrb)."""

    z_w: np.ndarray
    z_x: np.ndarray
    e_tilde: np.ndarray
    e_tilde_w: np.ndarray
    eps_w: np.ndarray
    e_bar_minus: np.ndarray
    n_minus: int

    @property
    def e_tilde_minus(self) -> np.ndarray:
        return self.e_tilde[..., : self.n_minus, :]

    @property
    def e_tilde_plus(self) -> np.ndarray:
        return self.e_tilde[..., self.n_minus:, :]


@dataclass(frozen=True)
class ObserverTargetTransforms:
    """The chain (bcoordobs) -> (obsfinaltraf) of an observer design on the grids z_w, z_x."""

    T_w: ObserverParabolicTransform
    T_x: ObserverHyperbolicTransform
    decoupling: ObserverDecouplingTransform
    cascade: ObserverCascadeTransform
    n_minus: int

    def apply(self, e_w: np.ndarray, e: np.ndarray) -> ObserverTargetCoordinates:
        """e_w (..., n_-, len(z_w)), e (..., n, len(z_x)) of (obse) -> :class:`ObserverTargetCoordinates`."""
        et = self.T_x.apply(e)
        etw = self.T_w.apply(e_w)
        etm = et[..., : self.n_minus, :]
        return ObserverTargetCoordinates(z_w=self.T_w.z, z_x=self.T_x.z, e_tilde=et, e_tilde_w=etw,
                                         eps_w=self.decoupling.apply(etw, etm), e_bar_minus=self.cascade.inverse(etm),
                                         n_minus=self.n_minus)


def observer_target_transforms(design: object, z_w: np.ndarray, z_x: np.ndarray, *, K_full: object = None,
                               method: str = "collocation") -> ObserverTargetTransforms:
    """T-bar_w, T-bar_x of (bcoordobs) and both transformations of (obsfinaltraf) for an
    :class:`~backstepping.design.observer.ObserverDesign` on the simulation grids z_w, z_x.

    T-bar_x needs K-bar with all columns, which the design does not keep (its gains need K-bar_-
    only): pass ``K_full`` (:func:`~backstepping.kernels.hyperbolic.solve_observer_hyperbolic_kernel_for`
    with ``columns="all"``) or it is solved here on the design's n.  ``method``: of
    :func:`observer_hyperbolic_transform`."""
    plant = design.plant  # type: ignore[attr-defined]
    if K_full is None:
        from ..kernels.hyperbolic import solve_observer_hyperbolic_kernel_for

        K_full = solve_observer_hyperbolic_kernel_for(plant, n=design.kernels.n, columns="all")  # type: ignore[attr-defined]
    return ObserverTargetTransforms(
        T_w=observer_parabolic_transform(design.kernels, z_w),  # type: ignore[attr-defined]
        T_x=observer_hyperbolic_transform(K_full, z_x, method=method),
        decoupling=observer_decoupling_transform(design, z_w, z_x),
        cascade=observer_cascade_transform(design.Q, z_x),  # type: ignore[attr-defined]
        n_minus=plant.n_minus,
    )
