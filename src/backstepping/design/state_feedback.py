"""The state feedback of Section III, built stage by stage.

Stage 1, the controller backstepping transformation (bcoord): the parabolic kernel P with F~0 and
the hyperbolic kernel K with A~0 of (app:k1), and their inverse kernels P_I, K_I from the
reciprocity relations.  Later stages (the decoupling equations (Ke:fs), the kernel Q of (app:k2),
the gains of (sff1), (sfb2)) build on the result.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from ..kernels.hyperbolic import HyperbolicKernel, solve_hyperbolic_kernel_for
from ..kernels.parabolic import ParabolicKernel, solve_parabolic_kernel_for
from ..kernels.volterra import VolterraResolvent, inverse_parabolic_kernel, volterra_resolvent
from ..plant import Plant, PlantError
from .target import mu_max

__all__ = ["ControllerKernels", "controller_kernels", "require_strict_feedback"]


def require_strict_feedback(plant: Plant) -> None:
    """Refuse a plant that is not in strict feedback form (Definition 1), naming the condition."""
    form = plant.strict_feedback()
    if not form.holds:
        raise PlantError(
            f"the state feedback needs strict feedback form (Definition 1); fails: {form.reason()}",
            key="coupling",
        )


@dataclass(frozen=True)
class ControllerKernels:
    """The kernels of (bcoord) and their inverses, with the predicted decay rate of Theorem 1."""

    plant: Plant
    mu_c: float
    n: int
    P: ParabolicKernel
    P_I: VolterraResolvent
    K: HyperbolicKernel
    mu_max: float
    grid: np.ndarray = field(repr=False)
    #: whether K has all n rows and K_I is available (``controller_kernels(inverse_hyperbolic=...)``)
    inverse_hyperbolic: bool = False

    @cached_property
    def K_I(self) -> VolterraResolvent | None:
        """The inverse kernel K_I of the reciprocity relation (None without ``inverse_hyperbolic``):
        computed when first asked for (the design itself does not need it; the design file does)."""
        if not self.inverse_hyperbolic:
            return None
        vals = np.where(np.isfinite(self.K_on_grid), self.K_on_grid, 0.0)
        return volterra_resolvent(vals, kernel_error=self.K.diagnostics.error_estimate)

    @cached_property
    def K_on_grid(self) -> np.ndarray:
        """K (its computed rows) on the design grid: (N+1, N+1, rows, n), NaN for zeta > z; on a jump
        line the value from below.  Sampled once for every consumer (the design, K_I, the design file)."""
        Z, S = np.meshgrid(self.grid, self.grid, indexing="ij")
        out = self.K.K(Z, S)
        out.setflags(write=False)
        return out

    @property
    def alpha_c(self) -> float:
        """alpha_c = mu_max - mu_c (Theorem 1)."""
        return self.mu_max - self.mu_c

    def sample_K(self) -> np.ndarray:
        """^-K (the rows of x_-) on the design grid: (N+1, N+1, n_-, n), NaN for zeta > z.

        On a jump line the node holds the value from below (``side="below"``)."""
        return np.where(self._lower_mask, self._K_samples, np.nan)

    @cached_property
    def _lower_mask(self) -> np.ndarray:
        k = np.arange(self.grid.size)
        return (k[None, :] <= k[:, None])[:, :, None, None]

    @cached_property
    def _K_samples(self) -> np.ndarray:
        """^-K on the design grid with zeros for zeta > z (evaluated once: the design needs it twice)."""
        out = np.nan_to_num(self.K_on_grid[:, :, : self.plant.n_minus])
        out.setflags(write=False)
        return out

    def sample_P(self) -> np.ndarray:
        """P on the design grid: (N+1, N+1, n_-, n_-), NaN for zeta > z."""
        z = self.grid
        Z, S = np.meshgrid(z, z, indexing="ij")
        return self.P.P(Z, S)


def controller_kernels(plant: Plant, *, mu_c: float, n: int = 200, inverse_hyperbolic: bool = True) -> ControllerKernels:
    """Solve (app:k1) for P, F~0, K, A~0 and the reciprocity relations for P_I, K_I.

    K is solved for all n rows where ``inverse_hyperbolic`` (the full K_I needs the x_+ rows too,
    with artificial data in their ++ block, ``docs/methods-hyperbolic.md``); the design itself needs
    only the rows of x_-.
    """
    require_strict_feedback(plant)
    if not np.isfinite(mu_c):
        raise PlantError("mu_c must be a finite number", key="--mu-c")
    mm = mu_max(plant)
    if mm - mu_c >= 0:
        raise PlantError(
            f"mu_c = {mu_c:g} gives alpha_c = mu_max - mu_c = {mm - mu_c:.4g} >= 0 (Theorem 1 needs alpha_c < 0; "
            f"mu_max = {mm:.6g})",
            key="--mu-c",
        )
    P = solve_parabolic_kernel_for(plant, mu_c=mu_c, n=n)
    P_I = inverse_parabolic_kernel(P, n=n)
    K = solve_hyperbolic_kernel_for(plant, n=n, rows="all" if inverse_hyperbolic else "minus")
    z = np.linspace(0.0, 1.0, n + 1)
    return ControllerKernels(plant=plant, mu_c=float(mu_c), n=n, P=P, P_I=P_I, K=K, mu_max=mm, grid=z,
                             inverse_hyperbolic=inverse_hyperbolic)


def design_variables(kernels: ControllerKernels, *, only: Collection[str] | None = None) -> dict[str, object]:
    """The variables of the design file (``cli-and-results.md``) that stage 1 provides (``only``:
    just those named, each sampled only if asked for)."""
    from ..results import DesignVariable

    z = kernels.grid
    Z, S = np.meshgrid(z, z, indexing="ij")
    lower = lambda a: np.moveaxis(np.asarray(a, dtype=float), (0, 1), (-2, -1))  # noqa: E731
    fn = lambda a: np.moveaxis(np.asarray(a, dtype=float), 0, -1)  # noqa: E731
    make: dict[str, Callable[[], object]] = {
        "P": lambda: DesignVariable(values=lower(kernels.P.P(Z, S)), args=("z", "zeta"), domain="lower",
                                    long_name="parabolic kernel P of (bcoord)"),
        "P_I": lambda: DesignVariable(values=lower(kernels.P_I(Z, S)), args=("z", "zeta"), domain="lower",
                                      long_name="inverse kernel P_I"),
        "F0_tilde": lambda: DesignVariable(values=fn(kernels.P.F0_tilde(z)), args=("z",), domain="square",
                                           long_name="F~0 of (plantt)"),
        "K": lambda: DesignVariable(values=lower(kernels.K_on_grid), args=("z", "zeta"), domain="lower",
                                    long_name="hyperbolic kernel K of (bcoord)"),
        "A0_tilde": lambda: DesignVariable(values=fn(kernels.K.A0_tilde(z)), args=("z",), domain="square",
                                           long_name="A~0 of (plantt)"),
    }
    if kernels.inverse_hyperbolic:
        make["K_I"] = lambda: DesignVariable(values=lower(kernels.K_I(Z, S)), args=("z", "zeta"),  # type: ignore[misc]
                                             domain="lower", long_name="inverse kernel K_I")
    return {k: f() for k, f in make.items() if only is None or k in only}


# ----------------------------------------------------------------------------- stage 2
def _grid_function(z: np.ndarray, values: np.ndarray):  # type: ignore[no-untyped-def]
    """Linear interpolation of (N+1, r, c) samples as a vectorised callable of z."""
    flat = values.reshape(values.shape[0], -1)

    def f(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        out = np.stack([np.interp(s.ravel(), z, flat[:, c]) for c in range(flat.shape[1])], axis=-1)
        return out.reshape(s.shape + values.shape[1:])

    return f


def _grid_kernel(z: np.ndarray, values: np.ndarray):  # type: ignore[no-untyped-def]
    """Bilinear interpolation of (N+1, N+1, r, c) samples as a vectorised callable of (z, zeta)."""
    from scipy.interpolate import RegularGridInterpolator

    rgi = RegularGridInterpolator((z, z), values, method="linear", bounds_error=False, fill_value=None)

    def f(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        pts = np.stack([np.clip(a.ravel(), 0, 1), np.clip(b.ravel(), 0, 1)], axis=-1)
        return rgi(pts).reshape(a.shape + values.shape[2:])

    return f


def _lagrange4(t: np.ndarray) -> np.ndarray:
    """Cubic Lagrange weights on the nodes 0, 1, 2, 3 at t: shape t.shape + (4,)."""
    return np.stack([-(t - 1) * (t - 2) * (t - 3) / 6, t * (t - 2) * (t - 3) / 2,
                     -t * (t - 1) * (t - 3) / 2, t * (t - 1) * (t - 2) / 6], axis=-1)


def _stencil4(x: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """First node and cubic Lagrange weights of the 4-point stencil around x on the grid k/N
    (centred on the cell of x, shifted inside at the ends)."""
    u = np.clip(x, 0.0, 1.0) * N
    i = np.clip(np.floor(u).astype(np.intp), 0, N - 1)
    i0 = np.clip(i - 1, 0, N - 3)
    return i0, _lagrange4(u - i0)


def _cubic_grid_function(z: np.ndarray, values: np.ndarray):  # type: ignore[no-untyped-def]
    """Local cubic Lagrange interpolation of (N+1, r, c) samples on the uniform grid z (O(h^4),
    derivative O(h^3): for data the decoupling solver differentiates)."""
    N = z.size - 1

    def f(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        i0, w = _stencil4(s.ravel(), N)
        out = np.einsum("pk,pk...->p...", w, values[i0[:, None] + np.arange(4)[None, :]])
        return out.reshape(s.shape + values.shape[1:])

    return f


def _lower_kernel(z: np.ndarray, values: np.ndarray, *, band: int = 4):  # type: ignore[no-untyped-def]
    """Local bicubic (4 x 4 Lagrange) interpolation of a kernel sampled on 0 <= zeta <= z.

    The samples are continued above the diagonal, ``band`` columns deep, by cubic extrapolation
    along each row (from the diagonal and the three samples before it), so that the interpolant is
    an O(h^4) approximation (value and derivatives) up to the diagonal from below, including the
    diagonal trace K(z, z) that the decoupling solver differentiates.  (A zero or constant
    continuation makes it O(h) in the diagonal cells, and the trace's derivative O(1) wrong.)
    Values far above the diagonal are meaningless.  Points on the diagonal (zeta == z) get the
    1-D cubic interpolant of the diagonal samples: near the origin the continuation can cross
    kink lines of the kernel, and the solver of (Ke:fs) differentiates the diagonal trace.
    Returns a vectorised callable of (z, zeta).
    """
    N = z.size - 1
    if N < 3 + band:
        raise ValueError(f"need at least {3 + band} grid cells, got {N}")
    E = values.copy()
    k = np.arange(N + 1)

    def lagrange(t: np.ndarray, x: float) -> list[float]:
        return [float(np.prod([(x - t[j]) / (t[i] - t[j]) for j in range(t.size) if j != i])) for i in range(t.size)]

    for o in range(1, band + 1):
        # rows k >= 3: along the row, from the columns k, k - 1, k - 2, k - 3
        sel = k[(k >= 3) & (k + o <= N)]
        w = lagrange(-np.arange(4.0), float(o))
        E[sel, sel + o] = sum(w[i] * values[sel, sel - i] for i in range(4))
        # rows k < 3 (too few columns): down the column k + o, from the rows k + o, ..., k + o + 3
        sel = k[k < 3]
        w = lagrange(np.arange(4.0), float(-o))
        E[sel, sel + o] = sum(w[i] * values[sel + o + i, sel + o] for i in range(4))
    r4 = np.arange(4)
    diagonal = _cubic_grid_function(z, values[k, k])

    def f(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        af, bf = a.ravel(), b.ravel()
        out = np.empty((af.size,) + values.shape[2:])
        chunk = 1 << 15
        for c0 in range(0, af.size, chunk):
            sl = slice(c0, c0 + chunk)
            ia, wa = _stencil4(af[sl], N)
            ib, wb = _stencil4(bf[sl], N)
            w16 = (wa[:, :, None] * wb[:, None, :]).reshape(-1, 16)  # tensor-product weights
            blk = E[(ia[:, None, None] + r4[None, :, None]), (ib[:, None, None] + r4[None, None, :])]  # (P, 4, 4, r, c)
            blk = blk.reshape((blk.shape[0], 16, -1))
            out[sl] = np.matmul(w16[:, None, :], blk)[:, 0].reshape((-1,) + values.shape[2:])
        on = af == bf
        if np.any(on):
            out[on] = diagonal(af[on])
        return out.reshape(a.shape + values.shape[2:])

    return f


def _integral_to_one(g: np.ndarray, K: np.ndarray) -> np.ndarray:
    """int_zeta^1 g(s) K(s, zeta) ds at the grid nodes zeta_l (trapezoid): g (N+1, r, q), K (N+1, N+1, q, c)."""
    from ..kernels.volterra import trapezoid_weights

    n = g.shape[0] - 1
    return np.einsum("ls,sij,sljk->lik", trapezoid_weights(n, upper=True) / n, g, K)


def inverse_parabolic_derivative_at_1(kernels: ControllerKernels) -> np.ndarray:
    """P_{I,z}(1, zeta) on the design grid, from the differentiated reciprocity relation

    P_{I,z}(1, zeta) = P_z(1, zeta) + P(1, 1) P_I(1, zeta) + int_zeta^1 P_z(1, s) P_I(s, zeta) ds.
    Needed by the w'(1) couplings (appendix: G~_1^2, G~_2^3) only.
    """
    z = kernels.grid
    Pz = kernels.P.P_z_at_1(z)  # (N+1, m, m)
    P11 = kernels.P.P_at_1(np.array([1.0]))[0]
    PI = np.nan_to_num(kernels.P_I.values)
    return Pz + np.einsum("ij,ljk->lik", P11, PI[-1]) + _integral_to_one(Pz, PI)


def plant_coupling_operator(plant: Plant, z: np.ndarray) -> tuple[object, object]:
    """G_1 (rows n) and G_2 (rows n_+) of (HGmat) as grid operators on w."""
    from .operators import GridOperator

    n1 = z.size
    Z, S = np.meshgrid(z, z, indexing="ij")
    m, p, n = plant.n_minus, plant.n_plus, plant.n
    low = (S <= Z)[:, :, None, None]
    G1 = GridOperator(
        c0=plant.block("G1_1")(z),
        d1=plant.block("G1_2")(z),
        c1=np.zeros((n1, n, m)),
        L=plant.block("G1_3")(z),
        V=plant.block("G1_4")(Z, S) * low,
        F=plant.block("G1_5")(Z, S),
    )
    G2 = GridOperator(
        c0=np.broadcast_to(plant.block("G2_1").value(), (n1, p, m)).copy(),
        d1=np.broadcast_to(plant.block("G2_2").value(), (n1, p, m)).copy(),
        c1=np.zeros((n1, p, m)),
        L=np.zeros((n1, p, m)),
        V=np.zeros((n1, n1, p, m)),
        F=np.broadcast_to(plant.block("G2_3")(z)[None], (n1, n1, p, m)).copy(),
    )
    return G1, G2


def kernel_jumps(kernels: ControllerKernels) -> list[object]:
    """The jump lines of ^-K as :class:`~backstepping.design.operators.KernelJump` on the design
    grid: at each level z_k the position zeta*(z_k) of the jump of K_{row,col}(z_k, .) and both
    one-sided limits (the node samples of :meth:`ControllerKernels.sample_K` are the values from
    below, as the operator algebra assumes)."""
    from .operators import KernelJump

    z = kernels.grid
    K = kernels.K
    out: list[object] = []
    for jl in K.jump_lines:
        if jl.row >= kernels.plant.n_minus or jl.row not in K.rows:
            continue
        a = K.rows.index(jl.row)
        s_star = np.clip(np.asarray(jl.zeta(z), dtype=float), 0.0, z)
        below = K.K(z, s_star, side="below")[:, a, jl.col]
        above = K.K(z, s_star, side="above")[:, a, jl.col]
        out.append(KernelJump(row=a, col=jl.col, s_star=s_star, below=below, above=above))
    return out


def transformed_couplings(kernels: ControllerKernels):  # type: ignore[no-untyped-def]
    """^-G~_1 of (plantt), by composing operators (not by transcribing the appendix):

    G~_1 = T_x o G_1 o T_w^{-1} + K(z, 0) Lambda_+(0) G_2 o T_w^{-1}   (derived; the appendix's
    Q_+ P_I(1, zeta) term in G~_2^3 does not belong here, docs/errata.md).
    Returns the grid operator of the x_- rows: c0 = ^-G~_1^1, d1 = ^-G~_1^2,
    c1 = ^-G~_1^2 P_I(1,1), L = ^-G_1^3, V = ^-G~_1^4, F = ^-G~_1^5.
    """
    plant = kernels.plant
    z = kernels.grid
    m, p = plant.n_minus, plant.n_plus
    PI = np.nan_to_num(kernels.P_I.values)
    G1, G2 = plant_coupling_operator(plant, z)
    needs_dz = bool(np.any(G1.d1) or np.any(G2.d1))  # type: ignore[attr-defined]
    PIz1 = inverse_parabolic_derivative_at_1(kernels) if needs_dz else None
    Km = kernels._K_samples  # (N+1, N+1, m, n), zero for zeta > z
    jumps = kernel_jumps(kernels)
    out = G1.compose_inverse_parabolic(PI, PIz1).apply_volterra_left(Km, keep=slice(0, m), jumps=jumps)  # type: ignore[attr-defined]
    if p:
        lam0 = plant.Lambda(np.array([0.0]))[0]
        K0Lp = Km[:, 0, :, m:] * lam0[None, None, m:]  # ^-K(z, 0) E_+ Lambda^+(0): (N+1, m, p)
        out = out + G2.compose_inverse_parabolic(PI, PIz1).left_multiply(K0Lp)  # type: ignore[attr-defined]
    return out


_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


def _positional(fs):  # type: ignore[no-untyped-def]
    """Plant coefficients (called as f(z=...)) as positional callables f(z)."""
    return [lambda s, f=f: f(z=np.asarray(s, dtype=float)) for f in fs]


def require_finite_gain(name: str, values: np.ndarray, abscissa: np.ndarray, *, arg: str) -> None:
    """Never hand out a NaN gain: raise, naming the first non-finite entry (values: (len, r, c))."""
    if not np.all(np.isfinite(values)):
        bad = np.argwhere(~np.isfinite(values))[0]
        raise FloatingPointError(f"the gain {name} is not finite at {arg} = {abscissa[bad[0]]:.12g} (entry "
                                 f"{bad[1] + 1}, {bad[2] + 1}): an internal quadrature error, please report the plant")


def _merge_close(b: np.ndarray, tol: float) -> np.ndarray:
    """Sorted points with each cluster closer than ``tol`` replaced by its last point."""
    return b[np.append(np.diff(b) > tol, True)] if b.size else b


def _rule_to_one(a: float, breaks: np.ndarray, *, panels: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights for int_a^1 g(s) ds where g may jump at ``breaks`` and, as s -> b- at a
    break b or at b = 1, behave like c (b - s)^{-1/2} or c0 + c1 sqrt(b - s) (Q(1, .): its end
    singularity, the interior singularities of upper entries of Gamma_sing, the sqrt(z) series of
    its traces).

    [a, 1] is cut at the breaks; each piece [lo, hi] is mapped by s = hi - (hi - lo) v^2
    (ds = 2 (hi - lo) v dv: those behaviours become smooth in v) and split into panels uniform in
    v, about ``panels`` in all in proportion to the lengths (at least 2 per piece), 8-point Gauss
    on each.  Breaks within 1e-12 (relative) of a or 1 are ignored (empty pieces), and so are all
    but the last of breaks closer than that to each other.
    """
    L = 1.0 - a
    if L <= 0:
        return np.zeros(0), np.zeros(0)
    b = np.unique(np.asarray(breaks, dtype=float))
    b = b[(b > a + 1e-12 * L) & (b < 1.0 - 1e-12 * L)]
    # one point met twice a rounding error apart (a jump level of ^-K at a break of Q(1, .)) is one
    # break, the last of the cluster: a piece of length ~1e-16 maps every node onto its end, where
    # Q(1, .) may be singular (NaN in the gain, "Factor is exactly singular" in the closed loop)
    b = _merge_close(b, 1e-12 * L)
    e = np.concatenate([[a], b, [1.0]])
    s_parts, w_parts = [], []
    for lo, hi in zip(e[:-1], e[1:], strict=True):
        P = max(2, int(np.ceil(panels * (hi - lo) / L)))
        edges = np.linspace(0.0, 1.0, P + 1)
        v = (0.5 * (edges[:-1] + edges[1:]))[:, None] + (0.5 * np.diff(edges))[:, None] * _GL_X[None, :]
        wv = (0.5 * np.diff(edges))[:, None] * _GL_W[None, :]
        v, wv = v.ravel(), wv.ravel()
        s_parts.append(hi - (hi - lo) * v**2)
        w_parts.append(2.0 * (hi - lo) * v * wv)
    return np.concatenate(s_parts), np.concatenate(w_parts)


@dataclass(frozen=True)
class StateFeedbackDesign:
    """Every kernel and gain of Section III and the predicted decay rate alpha_c (Theorem 1)."""

    kernels: ControllerKernels
    couplings: object  # GridOperator of ^-G~_1
    N: object  # DecouplingSolution of (Ke:fs)
    Q: object  # CascadeKernel of (app:k2)
    gamma_sing: np.ndarray
    k_w: object  # GainFunction
    k_x: object  # GainFunction
    verification: object = None  # SpectrumVerification of the closed loop (None: not verified)
    #: wall-clock seconds of each stage: kernels (app:k1), couplings (G~), decoupling (Ke:fs),
    #: cascade (app:k2), gains (sff1)/(sfb2), verification (``benchmarks/profile_design.py`` prints them)
    stage_seconds: dict[str, float] = field(default_factory=dict, compare=False)

    @property
    def refinements(self) -> tuple[tuple[int, float], ...]:
        """The kernel grids tried before this one and their verification errors, (N, relative_error)
        (a design whose check fails is redone on a grid twice as fine, ``refine`` times at most)."""
        return self.verification.refinements if self.verification is not None else ()  # type: ignore[attr-defined]

    @property
    def plant(self) -> Plant:
        return self.kernels.plant

    @property
    def mu_c(self) -> float:
        return self.kernels.mu_c

    @property
    def alpha_c(self) -> float:
        return self.kernels.alpha_c

    def k_x_on_grid(self) -> np.ndarray:
        """The bounded part of k_x at the design grid nodes, (N+1, n_-, n) (its value at zeta = 1 is
        the limit from below; the singular terms are ``k_x.singular``, ``k_x.singular_points``).

        ``k_x`` itself carries more abscissae than the grid (both sides of its jumps and graded
        points below them and below zeta = 1); a P1 gain on the grid alone (a design file's common
        grid) is O(h) in L1 at the jumps and O(h^1.5) at zeta -> 1."""
        from ..simulate.feedback import GainFunction

        kx = self.k_x
        return GainFunction(kx.zeta, kx.values)(self.kernels.grid)  # type: ignore[attr-defined]


def _coupling_jump(kernels: ControllerKernels):  # type: ignore[no-untyped-def]
    """The jump part J(z, zeta) of ^-G~_1^4 (a callable, (..., n_-, n_-)), or None.

    ^-G~_1^4 contains -^-K(z, zeta) G_1^3(zeta); across a jump line zeta = zeta*(z) of K_{a,c}
    it jumps by -[K_{a,c}](z) (G_1^3)_{c,.}(zeta), [K] = K(z, zeta*+) - K(z, zeta*-).  J is that
    step, zero below the line (and on it: the grid samples take the value from below).

    On the diagonal zeta = z (the moving line of (Ke:fs), where the solver reads the jump [R] of
    the source) J is the limit from inside the triangle: every jump line runs strictly below the
    diagonal for z > 0 (zeta*(z) < z), so that limit is the value above all lines, at z = 0 too.
    (Read there as the value on the line, J(0, 0) = 0 while J(0+, 0+) = -[K](0) G_1^3(0): the
    kink amplitude of the moving line jumped at z = 0, and its z-derivative, a finite difference,
    put an n-independent O(1) error into N at z = 0+: ``docs/methods-decoupling.md``, "The origin
    of the moving line".)  ``nodes=True`` gives the grid-sample convention instead (a node on a
    line, the origin included, holds the value from below).
    """
    plant = kernels.plant
    if not plant.has("G1_3"):
        return None
    m = plant.n_minus
    z = kernels.grid
    K = kernels.K
    G13 = plant.block("G1_3")
    parts = []
    for jl in K.jump_lines:
        if jl.row >= m or jl.row not in K.rows:
            continue
        a = K.rows.index(jl.row)
        s_star = np.clip(np.asarray(jl.zeta(z), dtype=float), 0.0, z)
        amp = K.K(z, s_star, side="above")[:, a, jl.col] - K.K(z, s_star, side="below")[:, a, jl.col]
        parts.append((a, jl.col, jl.zeta, _cubic_grid_function(z, amp)))
    if not parts:
        return None
    tol = 1e-9 / kernels.n

    def J(zz: np.ndarray, zeta: np.ndarray, *, nodes: bool = False) -> np.ndarray:
        zz, zeta = np.broadcast_arrays(np.asarray(zz, dtype=float), np.asarray(zeta, dtype=float))
        L = G13(np.clip(zeta, 0.0, 1.0))  # (..., n, m)
        out = np.zeros(zz.shape + (m, m))
        diagonal = np.zeros(zz.shape, dtype=bool) if nodes else zeta >= zz
        for a, col, pos, amp in parts:
            above = (zeta > np.asarray(pos(np.clip(zz, 0.0, 1.0))) + tol) | diagonal
            out[..., a, :] -= np.where(above, amp(zz), 0.0)[..., None] * L[..., col, :]
        return out

    return J


def decoupling_equations(kernels: ControllerKernels, couplings, *, n: int | None = None):  # type: ignore[no-untyped-def]
    """Solve the controller decoupling equations (Ke:fs) with the data of (plantt).

    Lambda^- N_z = (N Theta)_zz - mu_c N + R, R = -^-A~0 (H_3^1)^{-1} P_I(1, zeta)
    - ^-G_1^3 delta(zeta - z) - ^-G~_1^4 sigma(z - zeta) - ^-G~_1^5; (N Theta)_zeta(z, 0) =
    ^-G~_1^1 - int N F~0; N(z, 1) Theta(1) = ^-G~_1^2; N(0, zeta) = (H_3^1)^{-1} P_I(1, zeta).
    """
    from ..kernels.decoupling import solve_decoupling

    plant = kernels.plant
    m = plant.n_minus
    z = kernels.grid
    H31inv = np.linalg.inv(plant.block("H3_1").value())
    # P_I(1, .) gives the initial condition N(0, .), which the solver differentiates at both ends
    # (its corner layers): piecewise cubic, not the piecewise linear VolterraResolvent.at_1
    PI1 = _cubic_grid_function(z, np.nan_to_num(kernels.P_I.values[-1]))
    A0m = _grid_function(z, kernels.K.A0_tilde(z)[:, :m, :])
    # ^-G~_1^4 = V_c + J: J = -[K]_jump sigma(zeta - zeta*(z)) G_1^3(zeta) is the jump that the local
    # term -^-K(z, zeta) G_1^3(zeta) carries across the jump lines of ^-K (evaluated exactly);
    # V_c is continuous up to the diagonal and interpolated bicubically (``_lower_kernel``)
    J = _coupling_jump(kernels)
    Vc = couplings.V
    if J is not None:
        Zg, Sg = np.meshgrid(z, z, indexing="ij")
        Vc = Vc - J(Zg, Sg, nodes=True) * (Sg <= Zg)[:, :, None, None]
    Vfn = _lower_kernel(z, Vc)

    def V(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return Vfn(a, b) if J is None else Vfn(a, b) + J(a, b)

    F5 = couplings.F
    F5fn = _grid_kernel(z, F5) if np.any(F5) else None

    def R_full(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        out = -np.einsum("...ij,jk,...kl->...il", A0m(a), H31inv, PI1(b))
        if F5fn is not None:
            out = out - F5fn(a, b)
        return out

    G13 = plant.block("G1_3")
    return solve_decoupling(
        lam_minus=_positional(plant.lam[:m]),
        theta=_positional(plant.theta),
        mu_c=kernels.mu_c,
        F0=kernels.P.F0_tilde,
        B=_grid_function(z, couplings.c0),
        dirichlet=_cubic_grid_function(z, couplings.d1),
        N0=lambda s: np.einsum("ij,...jk->...ik", H31inv, PI1(s)),
        R_full=R_full,
        R_lower=(lambda a, b: -V(a, b)) if np.any(couplings.V) else None,
        delta_coefficient=(lambda s: -G13(s)[..., :m, :]) if plant.has("G1_3") else None,
        n=n or kernels.n,
    )


def refined(design: Callable[[int], Any], *, plant: Plant, n: int, verify: bool, refine: int) -> Any:
    """Run ``design(n)``; while its verification fails (and ``refine`` allows, and the next grid fits
    into the memory available: ``resources.py``), run it again on 2 n.  The result records the
    grids tried before it and their errors (``refinements``)."""
    import dataclasses

    from ..resources import available_memory, design_memory_bytes

    if refine < 0:
        raise ValueError(f"refine must be >= 0, got {refine}")
    out = design(n)
    tried: list[tuple[int, float]] = []
    while verify and refine > 0 and out.verification is not None and not out.verification.passed:
        if design_memory_bytes(n_minus=plant.n_minus, n=plant.n, n_grid=2 * n) > available_memory().bytes:
            break
        tried.append((n, float(out.verification.relative_error)))
        n, refine = 2 * n, refine - 1
        out = design(n)
    if out.verification is None:
        return out
    v = dataclasses.replace(out.verification, kernel_grid=n, refinements=tuple(tried))
    return dataclasses.replace(out, verification=v)


def design_state_feedback(
    plant: Plant, *, mu_c: float, n: int = 200, inverse_hyperbolic: bool = False, verify: bool = True,
    refine: int = 0,
) -> StateFeedbackDesign:
    """The whole state feedback of Section III: (app:k1), (Ke:fs), (app:k2), then (sff1), (sfb2).

    With ``verify`` the design checks itself: the rightmost eigenvalues of the closed loop with
    these gains, on the simulator's discretisation, against the target spectrum of Theorem 1
    (:func:`~backstepping.design.verification.verify_state_feedback`; ``design.verification``).
    Where the check fails, the design is redone on a kernel grid twice as fine, up to ``refine``
    times (:func:`refined`; ``design.refinements`` lists the grids tried before).  The command
    line designs on the grid it is given (``--n``) and does not refine: a failed check exits with
    status 3 and its summary says what a finer grid may do.  A check that still fails is reported
    there, not raised: the design can be inspected."""
    return refined(lambda nn: _design_state_feedback(plant, mu_c=mu_c, n=nn, inverse_hyperbolic=inverse_hyperbolic,
                                                     verify=verify),
                   plant=plant, n=n, verify=verify, refine=refine)


def _design_state_feedback(
    plant: Plant, *, mu_c: float, n: int, inverse_hyperbolic: bool, verify: bool
) -> StateFeedbackDesign:
    """One design on the kernel grid n (:func:`design_state_feedback`)."""
    from ..kernels.cascade import solve_cascade_kernel
    from .verification import verify_state_feedback

    clock = _StageClock()
    kernels = controller_kernels(plant, mu_c=mu_c, n=n, inverse_hyperbolic=inverse_hyperbolic)
    clock.lap("kernels")
    couplings = transformed_couplings(kernels)
    clock.lap("couplings")
    N = decoupling_equations(kernels, couplings)
    clock.lap("decoupling")
    m = plant.n_minus
    z = kernels.grid
    H31 = plant.block("H3_1").value()
    P11 = kernels.P_I.at_1(np.array([1.0]))[0]
    G2t = _grid_function(z, couplings.d1)

    A0m = _grid_function(z, kernels.K.A0_tilde(z)[:, :m, :])

    # Gamma_0 = ^-A~0 + ((N Theta)_zeta(z, 1) + ^-G~_1^2 P_I(1, 1)) H_3^1   (app:k2)
    def gamma_reg(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        return A0m(s) + (N.flux_regular(s) + G2t(s) @ P11) @ H31

    gamma_sing = N.flux_singular_coefficient @ H31
    Q = solve_cascade_kernel(lam_minus=_positional(plant.lam[:m]), gamma_reg=gamma_reg, gamma_sing=gamma_sing, n=n)
    clock.lap("cascade")
    k_w, k_x = feedback_gains(kernels, N, Q)
    clock.lap("gains")
    verification = (verify_state_feedback(plant, mu_c=mu_c, k_w=k_w, k_x=k_x, singular_growth=Q.singular_growth)
                    if verify else None)
    if verify:
        clock.lap("verification")
    return StateFeedbackDesign(
        kernels=kernels, couplings=couplings, N=N, Q=Q, gamma_sing=gamma_sing, k_w=k_w, k_x=k_x,
        verification=verification, stage_seconds=clock.seconds,
    )


class _StageClock:
    """Wall-clock seconds per stage of a design (diagnostics, like a solver's iteration count)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.seconds[stage] = now - self._last
        self._last = now


def feedback_gains(kernels: ControllerKernels, N, Q, *, panels: int = 64, extra_panels: int = 16):  # type: ignore[no-untyped-def]
    """The gains of (sff1), (sfb2) in original coordinates:

    g^(zeta) = N(1, zeta) - int_0^1 Q(1, s) N(s, zeta) ds,
    k_w(zeta) = g^(zeta) - int_zeta^1 g^(s) P(s, zeta) ds,
    k_x(zeta) = ^-K(1, zeta) + Q(1, zeta) E_-^T - int_zeta^1 Q(1, s) ^-K(s, zeta) ds,
    so that u = int k_w w + int k_x x - G_3[w] - Q_- x_+(1).
    Returns two :class:`~backstepping.simulate.feedback.GainFunction`: k_w on the design grid, k_x
    on the design grid plus both sides of its jumps and graded abscissae below them and below
    zeta = 1 (the (1 - zeta)^{-1/2} part of Q(1, .) kept apart).  Every integral is split where
    its integrand jumps (Q(1, .) at its ``boundary_trace.jumps``, ^-K(., zeta) across its jump
    lines) and mapped by s = b - L v^2 toward the points b where Q(1, .) is singular or behaves like
    sqrt(b - s): O(h^2) in L1 for both gains (``tests/design/test_gains.py``).  ``panels``: 8-point
    Gauss panels per unit length of the rule of g^ (N is cheap to evaluate; 16 instead of 64 would
    move k_w by 3e-6 in relative L1 whatever N, 2 % of its error at N = 200); ``extra_panels``: those
    of the rules at the abscissae of k_x off the design grid (each K evaluated at its points): 16
    changes k_x by at most 1.3e-7 (examples, N = 30..200) and 6e-7 (ten random plants, n_- <= 4,
    N = 60) in relative L1 against 64, under 1e-3 of its discretisation error at those N (in max
    norm 1.4e-5 beside the jump of example 1 at N = 100, where that error is 6e-4), at a quarter of
    the kernel evaluations (``docs/performance.md``).
    """
    from ..simulate.feedback import GainFunction

    plant = kernels.plant
    m, n = plant.n_minus, plant.n
    z = kernels.grid
    bt = Q.boundary_trace
    breaks = np.array(sorted({float(b) for row in bt.jumps for col in row for b in col}))
    Q1 = Q.Q1
    # g^ on the grid
    # geometric breaks toward s = 0: N(s, zeta) has its sqrt(s)-wide layer at zeta -> 1 there (a
    # rule graded only toward the breaks and s = 1 left an n-independent 5e-4 in g^ near zeta = 1)
    s, w = _rule_to_one(0.0, np.union1d(breaks, 2.0 ** -np.arange(1.0, 25.0)), panels=panels)
    Qs = Q1(s)  # (S, m, m)
    Ns = N(s[:, None], z[None, :])  # (S, Z, m, m)
    ghat = N.at_end(z) - np.einsum("s,sij,szjk->zik", w, Qs, Ns)
    # k_w = g^ - int_zeta^1 g^(s) P(s, zeta) ds   (trapezoid on the design grid)
    Zg, Sg = np.meshgrid(z, z, indexing="ij")
    Pv = np.nan_to_num(kernels.P.P(Zg, Sg))  # P[s, zeta]
    kw = ghat - _integral_to_one(ghat, Pv)
    # k_x = ^-K(1, .) + Q(1, .) E_-^T - int Q(1, s) ^-K(s, .) ds on the design grid plus
    # * two abscissae at each point b where ^-K(1, .) or Q(1, .) jumps (b with the value from below,
    #   the next float with the value from above), so that the P1 gain is exact there;
    # * geometrically graded abscissae b - h 2^-j (j = 1.._GRADE) below each such b and below
    #   zeta = 1: the bounded part of Q(1, .) behaves like c0 + c1 sqrt(b - zeta) there (the traces
    #   q = Q(., 0) are series in sqrt(z)), which a uniform P1 gain resolves only to O(sqrt h) in
    #   the last cell (and the closed loop is sensitive to the gain at zeta -> 1);
    # * at zeta = 1 the limit of the bounded part (its singular term is kept apart).
    K = kernels.K
    h = 1.0 / kernels.n
    # the jumps of the rows k_x uses (^-K): with inverse_hyperbolic, K has its x_+ rows too, whose
    # jumps would add abscissae (and change k_x by up to 1e-4 between the two ways of designing)
    kjumps = np.array(sorted({float(jl.zeta_at_1) for jl in K.jump_lines
                              if jl.row < m and 0.0 < jl.zeta_at_1 < 1.0}))
    steps = np.union1d(kjumps, breaks[(breaks > 0.0) & (breaks < 1.0)])
    if steps.size:  # the same point from K and from Q (a rounding error apart) is one step
        steps = steps[np.concatenate([[True], np.diff(steps) > 1e-9])]
        near = np.abs(steps * kernels.n - np.round(steps * kernels.n)) < 1e-9 * kernels.n
        steps = np.where(near, np.round(steps * kernels.n) / kernels.n, steps)
    ends = np.append(steps, 1.0)
    # plus a quadratic grading over a width max(4h, 0.02) below each: the sqrt layer of Q(1, .) below
    # a jump is ~0.01 wide whatever h (example 1: Q_12(1, zeta* - d) from -0.031 at d = 1e-2 to -0.059)
    offsets = np.concatenate([h * 2.0 ** -np.arange(1.0, _GRADE + 1.0),
                              max(4.0 * h, 0.02) * (np.arange(1.0, 33.0) / 32.0) ** 2])
    graded = (ends[:, None] - offsets[None, :]).ravel()
    base = np.union1d(np.union1d(z, steps), graded[graded > 0.0])
    left = np.searchsorted(base, steps)  # the abscissa of b itself (value from below)
    zeta = np.insert(base, left + 1, np.nextafter(steps, 2.0))
    left = left + np.arange(steps.size)  # positions after the insertions
    right = left + 1
    below = np.ones(zeta.size, dtype=bool)
    below[right] = False
    K1 = np.empty((zeta.size, m, n))
    K1[below] = K.K(np.ones(int(below.sum())), zeta[below], side="below")[:, :m]
    K1[right] = K.K(np.ones(steps.size), steps, side="above")[:, :m]
    reg = bt.regular(zeta)  # Q(1, zeta) without its singular terms
    one_sided = np.concatenate([left, right, [zeta.size - 1]])
    sign = np.concatenate([-np.ones(steps.size), np.ones(steps.size), [-1.0]])
    reg[one_sided] = _one_sided_limit(bt.regular, np.concatenate([steps, steps, [1.0]]), sign)
    kx = K1.copy()
    kx[:, :, :m] += reg
    # int_zeta^1 Q(1, s) ^-K(s, zeta) ds: on the design grid by product integration of Q(1, .) against
    # the P1 interpolant in s of the node samples of K, split at the jumps of K(., zeta); at the
    # other abscissae by Gauss rules with K evaluated there; 0 at zeta = 1
    lines = [jl for jl in K.jump_lines if jl.row < m and jl.row in K.rows]
    is_node = np.zeros(zeta.size, dtype=bool)
    is_node[np.searchsorted(zeta, z)] = True
    I = np.zeros((zeta.size, m, n))
    I[np.searchsorted(zeta, z[:-1])] = _qk_integral(kernels, Q1, breaks, lines)
    extra = np.nonzero(~is_node & (zeta < 1.0))[0]
    if extra.size:
        rules = []
        levels = [_jump_level(jl, zeta[extra]) for jl in lines]
        for r, q in enumerate(extra):
            zl = float(zeta[q])
            bq = np.concatenate([breaks] + [lv[r:r + 1] for lv in levels])
            rules.append(_rule_to_one(zl, bq[(bq > zl) & (bq < 1.0)], panels=max(8, int(extra_panels * (1 - zl)) + 1)))
        sq = np.concatenate([r[0] for r in rules])
        wq = np.concatenate([r[1] for r in rules])
        zq = np.concatenate([np.full(r[0].size, zeta[q]) for r, q in zip(rules, extra, strict=True)])
        terms = np.einsum("s,sij,sjk->sik", wq, Q1(sq), np.nan_to_num(K.K(sq, zq)[:, :m]))
        I[extra] = np.add.reduceat(terms, np.cumsum([0] + [r[0].size for r in rules[:-1]]), axis=0)
    kx -= I
    singular_points: list[tuple[float, np.ndarray]] = []
    sing1 = np.zeros((m, n))
    for i in range(m):
        for j in range(i, m):
            c = bt.singular_coefficient[i, j]
            if c == 0.0:
                continue
            if bt.zeta_star[i, j] >= 1.0 - 1e-14:
                sing1[i, j] += c
            else:
                cc = np.zeros((m, n))
                cc[i, j] = c
                singular_points.append((float(bt.zeta_star[i, j]), cc))
    zeta, kx = _sqrt_graded(kernels, bt, zeta, kx, below, I, breaks)
    require_finite_gain("k_w", kw, z, arg="zeta")
    require_finite_gain("k_x", kx, zeta, arg="zeta")
    k_w = GainFunction(z, kw)
    k_x = GainFunction(zeta, kx, singular=sing1, singular_points=tuple(singular_points))
    return k_w, k_x


#: graded abscissae of k_x below its jumps and below zeta = 1 (offsets h 2^-j, j = 1.._GRADE)
_GRADE = 12
#: abscissae of k_x per cell of the design grid in the grading over [b - 1, b] below each point b
#: where Q(1, .) behaves like c0 + c1 sqrt(b - zeta) (``_sqrt_graded``)
SQRT_GRADE = 2


def _sqrt_graded(kernels: ControllerKernels, bt, zeta: np.ndarray, kx: np.ndarray, below: np.ndarray,  # type: ignore[no-untyped-def]
                 I: np.ndarray, breaks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """k_x with abscissae added below each jump or singular point b of Q(1, .) and below
    zeta = 1, graded quadratically over [b - 1, b]: b - (k / K)^2, k = 1..K, K = SQRT_GRADE n
    (spacing h at distance 1, finer toward b).

    Why: the bounded part of Q(1, .) is c0 + c1 sqrt(b - zeta) + ... on the whole interval below
    b, not in a thin layer, and its P1 representation on the design grid (graded over
    max(4h, 0.02) only) erred by ~h^1.5 in L1: the 3x2 plant of tests/design/test_commutation.py
    closed its actuated line at order 1.3 (1.09e-4, 4.5e-5, 2.0e-5 for n = 50, 100, 200), with
    these abscissae at order 2.3, 2.1 (1.02e-4, 2.05e-5, 4.9e-6).  K(1, .) and Q(1, .) are
    evaluated at them; the integral int_zeta^1 Q(1, s) ^-K(s, zeta) ds, smooth there up to
    (b - zeta)^{1/2} terms of its own, is interpolated linearly from the abscissae it was computed
    at (a Gauss rule at each new abscissa made the gains stage 2-5x slower for the same order)."""
    K = kernels.K
    m = kernels.plant.n_minus
    ends = np.append(breaks[(breaks > 0.0) & (breaks < 1.0)], 1.0)
    count = SQRT_GRADE * kernels.n
    new = (ends[:, None] - (np.arange(1.0, count + 1.0) / count)[None, :] ** 2).ravel()
    new = np.setdiff1d(new[(new > 0.0) & (new < 1.0)], zeta)
    if new.size == 0:
        return zeta, kx
    zb = zeta[below]
    Ib = I[below].reshape(zb.size, -1)
    I_new = np.stack([np.interp(new, zb, Ib[:, c]) for c in range(Ib.shape[1])], axis=-1).reshape((new.size,) + I.shape[1:])
    k_new = K.K(np.ones(new.size), new, side="below")[:, :m]
    k_new[:, :, :m] += bt.regular(new)
    k_new -= I_new
    allz = np.concatenate([zeta, new])
    order = np.argsort(allz, kind="stable")
    return allz[order], np.concatenate([kx, k_new])[order]


def _one_sided_limit(f, b: np.ndarray, sign: np.ndarray, delta: float = 1e-10) -> np.ndarray:  # type: ignore[no-untyped-def]
    """lim f(b + sign 0) of f(x) = f0 + c sqrt(|x - b|) + O(|x - b|), by 2 f(b + sign d) - f(b + sign 4 d)."""
    x1 = np.clip(b + sign * delta, 0.0, 1.0)
    x4 = np.clip(b + sign * 4.0 * delta, 0.0, 1.0)
    return 2.0 * f(x1) - f(x4)


def _moments(Q1, a: np.ndarray, b: np.ndarray, breaks: np.ndarray, singular: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """int_a^b Q1(s) [1 - t, t] ds, t = (s - a) / (b - a), for intervals (a_i, b_i): (I, 2, m, m).

    Each interval is split at the ``breaks`` inside it; a part that ends at one of the points
    ``singular`` (where Q1 may blow up like (p - s)^{-1/2} or behave like sqrt(p - s)) is
    integrated after s = p - L v^2, the others by plain Gauss (8 points)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    lo_all, hi_all, owner = [], [], []
    for i, (ai, bi) in enumerate(zip(a, b, strict=True)):
        inner = _merge_close(np.sort(breaks[(breaks > ai + 1e-14) & (breaks < bi - 1e-14)]), 1e-13)
        e = np.concatenate([[ai], inner, [bi]])
        lo_all.append(e[:-1])
        hi_all.append(e[1:])
        owner.append(np.full(e.size - 1, i))
    lo, hi, own = np.concatenate(lo_all), np.concatenate(hi_all), np.concatenate(owner)
    L = hi - lo
    sub = np.isclose(hi[:, None], singular[None, :], rtol=0.0, atol=1e-13).any(axis=1)
    v = 0.5 * (_GL_X + 1.0)
    wv = 0.5 * _GL_W
    s_plain = lo[:, None] + L[:, None] * v[None, :]
    w_plain = L[:, None] * wv[None, :]
    s_sub = hi[:, None] - L[:, None] * v[None, :] ** 2
    w_sub = 2.0 * L[:, None] * v[None, :] * wv[None, :]
    s = np.where(sub[:, None], s_sub, s_plain)
    w = np.where(sub[:, None], w_sub, w_plain)
    t = (s - a[own][:, None]) / (b - a)[own][:, None]
    Qs = Q1(s.ravel())
    Qs = Qs.reshape(s.shape + Qs.shape[1:])  # (P, 8, m, m)
    part = np.stack([np.einsum("pg,pgij->pij", w * (1.0 - t), Qs), np.einsum("pg,pgij->pij", w * t, Qs)], axis=1)
    out = np.zeros((a.size,) + part.shape[1:])
    np.add.at(out, own, part)
    return out


def _qk_integral(kernels: ControllerKernels, Q1, breaks: np.ndarray, lines) -> np.ndarray:  # type: ignore[no-untyped-def]
    """I(zeta_l) = int_zeta_l^1 Q(1, s) ^-K(s, zeta_l) ds for l = 0..N-1: (N, n_-, n).

    K(., zeta_l) is replaced by the P1 interpolant of its node samples (O(h^2)), cut at the jump
    s*(zeta_l) of each jump line (one-sided values there: the samples at s < s* are from above
    the line, those at s > s* and on it from below); Q(1, .) is integrated exactly against the hat
    functions (``_moments``), with its jumps and its end singularity at s = 1.  O(N^2) work.
    """
    z = kernels.grid
    N = z.size - 1
    Km = kernels._K_samples  # (N+1, N+1, m, n): Km[k, l] = K(s_k, zeta_l)
    singular = np.concatenate([breaks, [1.0]])
    mom = _moments(Q1, z[:-1], z[1:], breaks, singular)  # (N, 2, m, m): cell c against 1 - t, t
    c = np.arange(N)
    use = (c[:, None] >= c[None, :]).astype(float)  # cell c is in [zeta_l, 1] for c >= l
    I = np.einsum("cl,cij,cljk->lik", use, mom[:, 0], Km[:-1, :-1]) + np.einsum("cl,cij,cljk->lik", use, mom[:, 1], Km[1:, :-1])
    for jl in lines:
        a = kernels.K.rows.index(jl.row)
        col = jl.col
        s_star = _jump_level(jl, z[:-1])  # (N,), inf where the line does not reach zeta_l
        ls = np.nonzero((s_star > z[:-1]) & (s_star < 1.0 - 1e-12))[0]
        if ls.size == 0:
            continue
        ss = s_star[ls]
        u = ss * N
        cell = np.clip(np.floor(u + 1e-9).astype(np.intp), 0, N - 1)
        theta = np.clip(u - cell, 0.0, 1.0)
        theta[theta < 1e-9] = 0.0
        kL = kernels.K.K(ss, z[ls], side="above")[:, a, col]  # s -> s*-: (s, zeta_l) above the line
        kR = kernels.K.K(ss, z[ls], side="below")[:, a, col]
        on = theta == 0.0
        # s* on a node: the node sample is the value from below (s -> s*+); the cell to its left
        # needs the value from above at its right end
        lo_on = ls[on]
        cl = cell[on] - 1
        ok = cl >= lo_on
        if np.any(ok):
            I[lo_on[ok], :, col] += mom[cl[ok], 1][:, :, a] * (kL[on][ok] - Km[cell[on][ok], lo_on[ok], a, col])[:, None]
        # s* inside a cell: that cell is integrated as two pieces
        cut = ~on
        if np.any(cut):
            lc, cc, sc = ls[cut], cell[cut], ss[cut]
            left = _moments(Q1, z[cc], sc, breaks, singular)
            right = _moments(Q1, sc, z[cc + 1], breaks, singular)
            k0 = Km[cc, lc, a, col]
            k1 = Km[cc + 1, lc, a, col]
            exact = left[:, 0, :, a] * k0[:, None] + left[:, 1, :, a] * kL[cut][:, None] \
                + right[:, 0, :, a] * kR[cut][:, None] + right[:, 1, :, a] * k1[:, None]
            p1 = mom[cc, 0][:, :, a] * k0[:, None] + mom[cc, 1][:, :, a] * k1[:, None]
            I[lc, :, col] += exact - p1
    return I


def _jump_level(jl, zeta: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The level s with jl.zeta(s) = zeta (the jump of K(., zeta) in its first argument): the
    characteristic |Phi_row(s)| = |Phi_col(zeta)| inverted directly; inf where the line does not
    reach zeta."""
    zeta = np.asarray(zeta, dtype=float)
    out = np.full(zeta.shape, np.inf)
    ok = zeta <= float(jl.zeta_at_1)
    out[ok] = np.maximum(jl.level(zeta[ok]), zeta[ok])  # zeta*(s) <= s: the level is >= zeta
    return out
