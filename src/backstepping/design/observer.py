"""The observer of Section IV, built stage by stage, every kernel by duality with the controller's.

Stage 1, the observer backstepping transformation (bcoordobs): P-bar and F-bar_0 (app:k1o, lines
1-4) through the dual controller kernel of :func:`~backstepping.kernels.parabolic.
solve_observer_parabolic_kernel`, K-bar and A-bar_0 (app:k1o, lines 5-7) through
:func:`~backstepping.kernels.hyperbolic.solve_observer_hyperbolic_kernel`; M_w of (obsgain1b).

Stage 2, the operators H-bar_i of (obset2) restricted to e~_- (the columns the decoupling needs), by
composing the plant's operators with the transformations (not by transcribing the appendix, whose
H-bar_1^5 and R-bar carry slips, ``docs/errata.md``):

    H-bar_1[e~] = T-bar_w H_1 T-bar_x^{-1}[e~] - T-bar_w[(P-bar Theta)_zeta(., 1)] H-bar_3[e~],
    H-bar_2[e~] = H_2[T-bar_x^{-1} e~] - H_2^1 e~_-(0),   H-bar_3[e~] = H_3[T-bar_x^{-1} e~] - H_3^1 e~_-(0).

Stage 3, the observer decoupling equations (Ke:fso) for N-bar, solved by the controller's solver
through the map of Lemma 2's proof, N~(z, zeta) = Lambda^-(1 - z) N-bar^T(zeta, 1 - z) Theta^{-1}(zeta),
and the kernel Q-bar of (app:k2o) (reflection of (app:k2)).

Stage 4, the gains in the paper's backward order (Section VI): ^-L~ (obsg2a) -> L~_w (obsg2b) ->
L_w, L (obsgain1a), (obsgain1b); L_0 = H_2^1, L_1 = H_3^1.

Derivations: ``docs/methods-observer.md``.  Grid integrals use the one trapezoid rule of the package
(:func:`~backstepping.kernels.volterra.trapezoid_weights`); integrals against the z^{-1/2}-singular
^-L~ use graded Gauss rules split at its jumps and at the jump lines of K-bar.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..grids import gauss_legendre
from ..kernels.hyperbolic import ObserverHyperbolicKernel, solve_observer_hyperbolic_kernel_for
from ..kernels.parabolic import ObserverParabolicKernel, solve_observer_parabolic_kernel_for
from ..kernels.volterra import inverse_parabolic_kernel, trapezoid_weights, volterra_apply
from ..plant import Plant, PlantError
from ..simulate.observer import require_strict_feedforward
from .operators import _matmul_blocks, trapezoid_compose
from .target import mu_max

__all__ = [
    "ObserverDesign",
    "ObserverKernels",
    "design_observer",
    "observer_kernels",
    "require_strict_feedforward",
]


# ----------------------------------------------------------------------------- grid helpers
def _interp_fn(z: np.ndarray, values: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Piecewise cubic (4-point Lagrange) interpolation of (N+1, r, c) grid samples as a callable."""
    from .state_feedback import _cubic_grid_function

    return _cubic_grid_function(z, values)  # type: ignore[no-any-return]


def _smoothstep_rule(lo: float, hi: float, panels: int, order: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Gauss rule on [lo, hi] after s = lo + (hi - lo)(3t^2 - 2t^3): exact enough for integrands
    with (s - lo)^{-1/2} or (hi - s)^{-1/2} ends (the Jacobian 6t(1-t) cancels them)."""
    gx, gw = gauss_legendre(order)
    edges = np.linspace(0.0, 1.0, panels + 1)
    t = (0.5 * (gx[None, :] + 1.0) * np.diff(edges)[:, None] + edges[:-1, None]).ravel()
    wt = (0.5 * gw[None, :] * np.diff(edges)[:, None]).ravel()
    s = lo + (hi - lo) * (3 * t**2 - 2 * t**3)
    return s, wt * (hi - lo) * 6 * t * (1 - t)


def _rule(lo: float, hi: float, breaks: np.ndarray, panels: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_smoothstep_rule` on each piece of [lo, hi] cut at ``breaks``; breaks a rounding
    error apart (a jump level of K-bar at a singular point of ^-L~) are one, the last of them: a
    piece ~1e-14 long puts its nodes onto its ends, where ^-L~ may be singular (NaN in L)."""
    from .state_feedback import _merge_close

    inner = _merge_close(np.unique(breaks[(breaks > lo) & (breaks < hi)]), 1e-12 * max(hi - lo, 1e-300))
    pts = np.unique(np.concatenate([[lo, hi], inner]))
    ss, ws = [], []
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        if b - a <= 1e-14:
            continue
        k = max(2, int(np.ceil(panels * (b - a))))
        s, w = _smoothstep_rule(float(a), float(b), k)
        ss.append(s)
        ws.append(w)
    if not ss:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(ss), np.concatenate(ws)


# ----------------------------------------------------------------------------- stage 1
@dataclass(frozen=True)
class ObserverKernels:
    """The kernels of (bcoordobs) with the grid samples the later stages use.

    ``P_bar_values[k, l]`` = P-bar(z_k, z_l) for l >= k (0 below), ``P_bar_I_values`` likewise
    for the inverse kernel; ``K_bar_minus[k, l]`` = K-bar(z_k, z_l) E_- for l <= k (n x n_-, 0 above);
    ``M_w`` (N+1, n_-, n_-) of (obsgain1b).
    """

    plant: Plant
    mu_o: float
    n: int
    P: ObserverParabolicKernel
    K: ObserverHyperbolicKernel
    mu_max: float
    grid: np.ndarray = field(repr=False)
    P_bar_values: np.ndarray = field(repr=False)
    P_bar_I_values: np.ndarray = field(repr=False)
    M_w: np.ndarray = field(repr=False)

    @cached_property
    def A_bar0_minus(self) -> Callable[[np.ndarray], np.ndarray]:
        """A-bar_{0,-}(zeta) as a piecewise cubic through its grid values (it is continuous: the jump
        lines of K-bar meet z = 1 only at zeta = 1); evaluating the kernel trace point by point is the
        costliest part of the sources of (Ke:fso) and (app:k2o)."""
        return _interp_fn(self.grid, np.asarray(self.K.A_bar0(self.grid), dtype=float))

    @cached_property
    def K_bar_minus(self) -> np.ndarray:
        """K-bar(z_k, z_l) E_- on the grid for l <= k, 0 above (evaluated once, when a coupling needs it)."""
        z = self.grid
        Zg, Sg = np.meshgrid(z, z, indexing="ij")
        Kv = np.nan_to_num(self.K.K_bar(Zg, Sg))  # (N+1, N+1, n, m)
        out = np.where((Sg <= Zg)[:, :, None, None], Kv, 0.0)
        out.setflags(write=False)
        return out

    @cached_property
    def jumps(self) -> tuple[_KbarJump, ...]:
        """The jump lines of K-bar_- with their steps (:class:`_KbarJump`)."""
        m = self.plant.n_minus
        return tuple(_KbarJump.build(self.K, jl, self.n) for jl in self.K.jump_lines if jl.row < m and jl.col < m)

    @cached_property
    def column_rules(self) -> _ColumnRules:
        """The jump-aware rules of int_zeta^1 f(s) K-bar_-(s, zeta) ds at the grid columns (built once)."""
        return _ColumnRules.build(self)

    @property
    def alpha_o(self) -> float:
        """alpha_o = mu-bar_max - mu_o (Theorem 2); mu-bar_max = mu_max (same spectrum, target.py)."""
        return self.mu_max - self.mu_o

    def T_w(self, f: np.ndarray) -> np.ndarray:
        """T-bar_w[f] = f + int_z^1 P-bar_I(z, s) f(s) ds on the grid, f (N+1, m, c)."""
        return f + volterra_apply(self.P_bar_I_values, f, upper=True)

    def T_w_inverse(self, f: np.ndarray) -> np.ndarray:
        """T-bar_w^{-1}[f] = f - int_z^1 P-bar(z, s) f(s) ds on the grid, f (N+1, m, c)."""
        return f - volterra_apply(self.P_bar_values, f, upper=True)


def observer_kernels(plant: Plant, *, mu_o: float, n: int = 200) -> ObserverKernels:
    """Solve (app:k1o) for P-bar, F-bar_0, K-bar, A-bar_0 by duality, P-bar_I by reciprocity, and
    M_w(z) = -T-bar_w[P-bar(., 1) Theta(1)](z) of (obsgain1b)."""
    require_strict_feedforward(plant)
    if not np.isfinite(mu_o):
        raise PlantError("mu_o must be a finite number", key="--mu-o")
    mm = mu_max(plant)
    if mm - mu_o >= 0:
        raise PlantError(
            f"mu_o = {mu_o:g} gives alpha_o = mu_max - mu_o = {mm - mu_o:.4g} >= 0 (Theorem 2 needs alpha_o < 0; "
            f"mu_max = {mm:.6g})",
            key="--mu-o",
        )
    z = np.linspace(0.0, 1.0, n + 1)
    P = solve_observer_parabolic_kernel_for(plant, mu_o=mu_o, n=n)
    K = solve_observer_hyperbolic_kernel_for(plant, n=n, columns="minus")
    # P-bar and P-bar_I on the grid from the dual kernel Y and its resolvent Y_I (lower, [a, b] = (z_a, z_b))
    Y_I = inverse_parabolic_kernel(P.dual, n=n)
    Zg, Sg = np.meshgrid(z, z, indexing="ij")
    Yv = P.dual.P(Zg, Sg)
    Yv[-1] = P.dual.P_at_1(z)
    Yv[np.arange(n + 1), np.arange(n + 1)] = P.dual.P_diagonal(z)
    Yv = np.nan_to_num(Yv)
    # P-bar(z_k, z_l) = Theta(z_k) Y^T(z_l, z_k) Theta^{-1}(z_l): index [k, l] <- Y[l, k]
    Pb = P.map(np.swapaxes(Yv, 0, 1), Zg, Sg)
    PbI = P.map(np.swapaxes(np.nan_to_num(Y_I.values), 0, 1), Zg, Sg)
    f = P.P_bar_at_1(z)
    M_w = -(f + volterra_apply(PbI, f, upper=True))
    return ObserverKernels(plant=plant, mu_o=float(mu_o), n=n, P=P, K=K, mu_max=mm, grid=z,
                           P_bar_values=Pb, P_bar_I_values=PbI, M_w=M_w)


# ----------------------------------------------------------------------------- stage 2
@dataclass(frozen=True)
class ObserverCouplings:
    """H-bar_1, H-bar_2, H-bar_3 of (obset2) acting on e~_- (columns n_-), on the design grid.

    H-bar_1[E_- e~_-](z) = c0(z) e~_-(0) + L(z) e~_-(z) + int_0^z V(z, s) e~_-(s) ds
    + int_z^1 U(z, s) e~_-(s) ds + int_0^1 F(z, s) e~_-(s) ds;  H-bar_{2,-}, H-bar_{3,-} are the
    kernels (N+1, n_-, n_-) of int_0^1 H-bar_{i,-}(s) e~_-(s) ds.  ``V``, ``U`` are zero outside
    their triangles.  All zero for a plant without H couplings but H_3^1 (the paper's example 2).
    """

    c0: np.ndarray
    L: np.ndarray
    V: np.ndarray
    U: np.ndarray
    F: np.ndarray
    H2: np.ndarray
    H3: np.ndarray
    #: the jump part J(z, zeta) of V (a callable, or None): V - J is continuous across the jump
    #: lines of K-bar; see :func:`_coupling_jump`
    V_jump: Callable[..., np.ndarray] | None = field(default=None, repr=False, compare=False)


def _coupling_jump(kernels: ObserverKernels) -> Callable[..., np.ndarray] | None:
    """The jump part J(z, zeta) of V (obset2), (..., n_-, n_-), or None.

    V contains -H_1^3(z) K-bar_-(z, zeta); across a jump line zeta = zeta*(z) of K-bar_{r,c}
    (:class:`_KbarJump`) it steps by -H_1^3(z)_{., r} [K](z) from the side of (1, 0) ("below",
    zeta < zeta*(z)) to the diagonal's.  J = H_1^3(z)_{., r} [K](z) e_c^T on the side below the
    line, 0 above it: V - J is continuous (kinked), J vanishes on the diagonal zeta = z, the moving
    line of (Ke:fso) after Lemma 2's map, so the diagonal trace that the solver differentiates is
    that of the continuous part, the corner (1, 1), where every line ends, included (there the
    limit along the diagonal, the "above" value).  ``nodes=True`` gives the grid-sample convention
    (a node on a line holds the value from below: K-bar_minus is sampled with side="below")."""
    plant = kernels.plant
    if not plant.has("H1_3") or not kernels.jumps:
        return None
    H13 = plant.block("H1_3")
    m = plant.n_minus
    tol = 1e-9 / kernels.n
    jumps = kernels.jumps

    def J(zz: np.ndarray, zeta: np.ndarray, *, nodes: bool = False) -> np.ndarray:
        zz, zeta = np.broadcast_arrays(np.asarray(zz, dtype=float), np.asarray(zeta, dtype=float))
        H = np.asarray(H13(np.clip(zz, 0.0, 1.0)), dtype=float)  # (..., m, n)
        out = np.zeros(zz.shape + (m, m))
        for jp in jumps:
            star = jp.star(zz)
            below = (zeta <= star + tol) if nodes else (zeta < star) & (zeta < zz)
            out[..., :, jp.col] += np.where(below & (zz >= jp.z_at_0), jp.amp(np.clip(zz, jp.z_at_0, 1.0)), 0.0)[..., None] * H[..., :, jp.row]
        return out

    return J


def _compose_jump_correction(kernels: ObserverKernels, A: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """What the trapezoid rule of ``trapezoid_compose`` misses of int_zeta^z A(z, s) K-bar_-(s, zeta) ds
    at the jumps of K-bar_-(., zeta): (N+1, N+1, r, n_-), to be added.

    Along the column zeta_b, K-bar_{r,c}(s, zeta_b) steps by -[K](s*) at the jump level s* = s*(zeta_b)
    (from the diagonal's side, s < s*, to the side of (1, 0)).  The step is the integral of
    -A(z, s)_{., r} [K](s) e_c^T over s > s*, which the trapezoid rule on the samples takes as the
    sum over the nodes s >= s*: O(h) off, with a sign depending on where s* falls in its cell (the
    README's old limit: the Volterra composition of H_1^4 was O(h) across K-bar's jump lines).
    Corrected in the cell of s* (:func:`_cell_jump_correction`) for the rows z_a >= z_{k+1}."""
    n = kernels.n
    z = kernels.grid
    h = 1.0 / n
    m = kernels.plant.n_minus
    out = None
    for jp in kernels.jumps:
        s, k, d = _jump_cells(jp, n)
        ok = k >= 0
        nxt = z[np.clip(k + 1, 0, n)]
        g_star = np.asarray(A(z[:, None], s[None, :]), dtype=float)[..., jp.row] * jp.amp(s)[None, :, None]  # (a, b, r)
        g_next = np.asarray(A(z[:, None], nxt[None, :]), dtype=float)[..., jp.row] * jp.amp(nxt)[None, :, None]
        corr = _cell_jump_correction(g_star, g_next, d[None, :], h)
        rows = (z[:, None] >= nxt[None, :] - 1e-12) & ok[None, :]
        if out is None:
            out = np.zeros((n + 1, n + 1, corr.shape[-1], m))
        out[..., jp.col] -= np.where(rows[..., None], corr, 0.0)
    return np.zeros((n + 1, n + 1, 1, m)) if out is None else out


def _T_w_jump_correction(kernels: ObserverKernels) -> np.ndarray | None:
    """What the trapezoid rule misses of W(z_a, zeta_b) = int_{max(z_a, zeta_b)}^1 P-bar_I(z_a, s) V~(s, zeta_b) ds
    at the jumps of the local term -H_1^3(s) K-bar_-(s, zeta_b) (:func:`_compose_jump_correction`
    for the other integral): V~ steps by +H_1^3(s)_{., r} [K](s) e_c^T into s > s*(zeta_b).
    P-bar_I(z_a, s*) by linear interpolation between the nodes of the cell (smooth in s).
    (N+1, N+1, n_-, n_-), or None without H_1^3."""
    plant = kernels.plant
    if not plant.has("H1_3") or not kernels.jumps:
        return None
    n = kernels.n
    z = kernels.grid
    h = 1.0 / n
    m = plant.n_minus
    H13 = plant.block("H1_3")
    PbI = kernels.P_bar_I_values  # [a, s]
    out = np.zeros((n + 1, n + 1, m, m))
    for jp in kernels.jumps:
        s, k, d = _jump_cells(jp, n)
        ok = k >= 0
        kc = np.clip(k, 0, n - 1)
        t = ((s - z[kc]) * n)[None, :, None, None]
        P_star = (1 - t) * PbI[:, kc] + t * PbI[:, kc + 1]  # (a, b, m, m)
        P_next = PbI[:, kc + 1]
        hs = np.asarray(H13(s), dtype=float)[:, :, jp.row] * jp.amp(s)[:, None]  # (b, m)
        hn = np.asarray(H13(z[kc + 1]), dtype=float)[:, :, jp.row] * jp.amp(z[kc + 1])[:, None]
        g_star = np.einsum("abij,bj->abi", P_star, hs)
        g_next = np.einsum("abij,bj->abi", P_next, hn)
        corr = _cell_jump_correction(g_star, g_next, d[None, :], h)
        rows = (z[:, None] <= z[kc][None, :] + 1e-12) & ok[None, :]
        out[..., jp.col] += np.where(rows[..., None], corr, 0.0)
    return out


@dataclass(frozen=True)
class _KbarJump:
    """One jump line of K-bar_- (entry (row, col) of the x_- block, row > col), as the couplings see it.

    The line zeta = zeta*(z) runs from (z_at_0, 0) to the corner (1, 1); ``level(zeta)`` is its
    inverse s*(zeta), the z at which it crosses the column zeta (s*(zeta) >= zeta).  ``amp(z)`` is
    the step [K](z) = K-bar_{row,col}(z, zeta*+) - K-bar_{row,col}(z, zeta*-) ("above", the
    diagonal's side, minus "below", the side of (1, 0)), transported smoothly along the line and
    tabulated on N + 1 uniform levels of [z_at_0, 1] (piecewise cubic); at the corner it is the limit
    along the line, the diagonal value minus 0-side value."""

    row: int
    col: int
    z_at_0: float
    zeta: Callable[[np.ndarray], np.ndarray]
    amp: Callable[[np.ndarray], np.ndarray]

    @staticmethod
    def build(K: ObserverHyperbolicKernel, jl, n: int) -> _KbarJump:  # type: ignore[no-untyped-def]
        z0 = float(jl.z_at_0)
        t = np.linspace(0.0, 1.0, n + 1)
        zt = z0 + (1.0 - z0) * t
        st = np.clip(np.nan_to_num(np.asarray(jl.zeta(zt), dtype=float), nan=0.0), 0.0, zt)
        st[-1] = 1.0
        st[0] = 0.0
        a = (K.K_bar(zt, st, side="above") - K.K_bar(zt, st, side="below"))[:, jl.row, jl.col]
        tab = _interp_fn(t, np.nan_to_num(a)[:, None, None])

        def amp(s: np.ndarray) -> np.ndarray:
            s = np.asarray(s, dtype=float)
            return tab((s - z0) / (1.0 - z0))[..., 0, 0]

        return _KbarJump(row=jl.row, col=jl.col, z_at_0=z0, zeta=jl.zeta, amp=amp)

    def star(self, z: np.ndarray) -> np.ndarray:
        """zeta*(z) for z >= z_at_0, -1 below (no line at that level: the whole row is "above")."""
        z = np.asarray(z, dtype=float)
        v = np.asarray(self.zeta(np.clip(z, self.z_at_0, 1.0)), dtype=float)
        return np.where(z >= self.z_at_0, np.nan_to_num(v, nan=-1.0), -1.0)

    def level(self, zeta: np.ndarray) -> np.ndarray:
        """s*(zeta): the z where the line crosses the column zeta (bisection on the monotone zeta*)."""
        zeta = np.asarray(zeta, dtype=float)
        lo = np.full(zeta.shape, self.z_at_0)
        hi = np.ones(zeta.shape)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            below = self.star(mid) < zeta
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        return np.where(zeta <= 0.0, self.z_at_0, np.where(zeta >= 1.0, 1.0, 0.5 * (lo + hi)))


def _jump_cells(jump: _KbarJump, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every grid column zeta_b: the level s*_b of the line and the cell k_b, z_k < s*_b <= z_{k+1}
    (the node z_{k+1} = s*_b on the line counts as "below", the grid samples' side), and
    d_b = z_{k+1} - s*_b.  The column zeta = 1 (the corner) gets k = -1 (no cell)."""
    z = np.linspace(0.0, 1.0, n + 1)
    s = jump.level(z)
    k = np.clip(np.ceil(s * n - 1e-9).astype(int) - 1, -1, n - 1)
    k[-1] = -1
    return s, k, z[np.clip(k + 1, 0, n)] - s


def _cell_jump_correction(g_star: np.ndarray, g_next: np.ndarray, d: np.ndarray, h: float) -> np.ndarray:
    """int_{s*}^{z_{k+1}} g - (h/2) g(z_{k+1}): what the trapezoid rule on the grid samples misses of
    int g [s > s*] in the cell of s* (g linear there; O(h^3) per cell)."""
    return (0.5 * d)[..., None] * (g_star + g_next) - 0.5 * h * g_next


@dataclass(frozen=True)
class _ColumnRules:
    """Gauss rules for int_zeta^1 f(s) K-bar_-(s, zeta) ds at every grid column zeta, split where the
    column crosses a jump line of K-bar (the trapezoid rule across those jumps is O(h), with a sign
    that depends on where the line falls between nodes): nodes s, weights w times K-bar_-(s, zeta)
    (``wK``, (S, n, m)) and the column each node belongs to (``owner``)."""

    s: np.ndarray
    wK: np.ndarray
    owner: np.ndarray
    columns: int

    @staticmethod
    def build(kernels: ObserverKernels) -> _ColumnRules:
        z = kernels.grid
        K = kernels.K
        levels = np.array([j.level(z) for j in kernels.jumps]).reshape(-1, z.size)
        rules = [_rule(float(zl), 1.0, levels[:, b], panels=16) if zl < 1.0 else (np.zeros(0), np.zeros(0))
                 for b, zl in enumerate(z)]
        sq = np.concatenate([r[0] for r in rules])
        wq = np.concatenate([r[1] for r in rules])
        col = np.concatenate([np.full(r[0].size, zl) for r, zl in zip(rules, z, strict=True)])
        owner = np.concatenate([np.full(r[0].size, k) for k, r in enumerate(rules)])
        return _ColumnRules(s=sq, wK=wq[:, None, None] * np.nan_to_num(K.K_bar(sq, col)), owner=owner, columns=z.size)

    @cached_property
    def grid_moments(self) -> np.ndarray:
        """M[l, column] = sum over the column's nodes of W_l(s) wK[node]: the rules applied to the
        local cubic Lagrange basis W_l of the design grid ((N+1, N+1, n, m); ``integrate_grid``)."""
        from .state_feedback import _stencil4

        n1 = self.columns
        i0, w = _stencil4(self.s, n1 - 1)  # (S,), (S, 4)
        out = np.zeros((n1, n1) + self.wK.shape[1:])
        for k in range(4):
            np.add.at(out, (i0 + k, self.owner), w[:, k, None, None] * self.wK)
        return out

    def integrate_grid(self, H: np.ndarray) -> np.ndarray:
        """:meth:`integrate` of H(z_a, s) from its samples on the design grid H[a, l] = H(z_a, z_l)
        ((N+1, N+1, r, n)), interpolated in s by local cubic Lagrange (O(h^4) for a smooth H, so
        below the rules' own error): sum_l H[a, l] M[l, column], one matrix product (BLAS,
        ``operators._matmul_blocks``) instead of H at every node of every column (N^2 x 80
        evaluations of a plant's kernel)."""
        return _matmul_blocks(H, self.grid_moments)

    def integrate(self, Hs: np.ndarray, columns: int) -> np.ndarray:
        """sum over the nodes of column l of Hs[..., node, :, :] wK[node]: (..., columns, m, m)."""
        terms = np.einsum("...sij,sjk->...sik", Hs, self.wK)
        out = np.zeros(Hs.shape[:-3] + (columns,) + terms.shape[-2:])
        cols = np.unique(self.owner)  # the nodes are grouped by column, in order
        starts = np.searchsorted(self.owner, cols)
        out[..., cols, :, :] = np.add.reduceat(terms, starts, axis=-3)
        return out


def observer_couplings(kernels: ObserverKernels) -> ObserverCouplings:
    """The e~_- columns of H-bar_1, H-bar_2, H-bar_3 (obset2), by composition (see module docstring).

    With e = E_- e~_- - int_0^z K-bar_-(z, s) e~_-(s) ds and e_+(1) = -int_0^1 ^+K-bar_-(1, s) e~_-(s) ds:
    H_1 T-bar_x^{-1} = H_1^1 delta(0) + H_1^3 E_- delta(. - z) + sigma V~ + F~ with
    V~ = H_1^4 E_- - H_1^3 K-bar_- - int_zeta^z H_1^4 K-bar_-,
    F~ = H_1^5 E_- - int_zeta^1 H_1^5 K-bar_- - H_1^2 ^+K-bar_-(1, zeta);
    then T-bar_w = I + int_z^1 P-bar_I acts from the left (the local term becomes the upper kernel
    P-bar_I(z, zeta) H_1^3(zeta) E_-), and -T-bar_w[(P-bar Theta)_zeta(., 1)] H-bar_{3,-} is added.
    """
    plant = kernels.plant
    z = kernels.grid
    n1 = z.size
    m = plant.n_minus
    Zg, Sg = np.meshgrid(z, z, indexing="ij")
    # the K-bar samples on the whole grid only for the local and Volterra terms; its trace at z = 1
    # for the x_+(1) terms
    needs_K = plant.has("H1_3") or plant.has("H1_4")
    Kb = kernels.K_bar_minus if needs_K else None  # (N+1, N+1, n, m)
    Kb1_plus = np.nan_to_num(kernels.K.K_bar(np.ones_like(z), z))[:, m:, :]  # ^+K-bar_-(1, zeta): (N+1, p, m)
    rules = kernels.column_rules

    def integral_block(name: str, point: str) -> np.ndarray:
        """H-bar_{i,-}(zeta) of H_i^3 (integral) and H_i^2 (x_+(1)) after T-bar_x^{-1}."""
        out = np.zeros((n1, m, m))
        if plant.has(f"{name}_3"):
            h3fn = plant.block(f"{name}_3")
            out += h3fn(z)[:, :, :m] - rules.integrate(np.asarray(h3fn(rules.s), dtype=float), n1)
        if plant.has(point):
            out -= np.einsum("ij,bjk->bik", plant.block(point).value(), Kb1_plus)
        return out

    H2 = integral_block("H2", "H2_2")
    H3 = integral_block("H3", "H3_2")
    c0 = np.zeros((n1, m, m))
    L = np.zeros((n1, m, m))
    Vt = np.zeros((n1, n1, m, m))
    Ft = np.zeros((n1, n1, m, m))
    if plant.has("H1_1"):
        c0 = kernels.T_w(plant.block("H1_1")(z))
    if plant.has("H1_3"):
        h13 = plant.block("H1_3")(z)  # (N+1, m, n)
        L = h13[:, :, :m].copy()
        Vt -= np.einsum("aij,abjk->abik", h13, Kb)
    if plant.has("H1_4"):
        h14 = plant.block("H1_4")(Zg, Sg) * (Sg <= Zg)[:, :, None, None]
        X = trapezoid_compose(h14, Kb, lower="zeta", upper="z")  # int_zeta^z H_1^4(z, s) K-bar(s, zeta) ds
        if kernels.jumps:
            X = X + _compose_jump_correction(kernels, lambda a, b: plant.block("H1_4")(a, b))
        Vt += h14[:, :, :, :m] - X
    if plant.has("H1_5"):
        h15 = plant.block("H1_5")(Zg, Sg)
        Ft += h15[:, :, :, :m] - rules.integrate_grid(h15)
    if plant.has("H1_2"):
        Ft -= np.einsum("aij,bjk->abik", plant.block("H1_2")(z), Kb1_plus)
    low = (Sg <= Zg)[:, :, None, None]
    Vt = Vt * low
    PbI = kernels.P_bar_I_values
    # T-bar_w from the left: the lower kernel gains W = int_{max(z, zeta)}^1 P-bar_I(z, s) V~(s, zeta) ds
    # (continuous; put into F), the Fredholm kernel gains int_z^1 P-bar_I F~, the local term the
    # upper kernel P-bar_I(z, zeta) L(zeta)
    n = n1 - 1
    C = trapezoid_weights(n, upper=True) / n  # [start, s]: the trapezoid weights of [z_start, 1]
    Ft_total = Ft + _matmul_blocks(C[:, :, None, None] * PbI, Ft) if np.any(Ft) else Ft
    if np.any(Vt):
        # W(z_a, z_b) = int_{max(z_a, z_b)}^1 P-bar_I(z_a, s) V~(s, z_b) ds: the trapezoid weights of
        # [z_b, 1] where b > a, of [z_a, 1] where b <= a
        above = _matmul_blocks(PbI, C.T[:, :, None, None] * Vt)  # sum_s C[b, s] P-bar_I(a, s) V~(s, b)
        below = _matmul_blocks(C[:, :, None, None] * PbI, Vt)  # sum_s C[a, s] P-bar_I(a, s) V~(s, b)
        Ft_total = Ft_total + np.where((Sg > Zg)[:, :, None, None], above, below)
        corr = _T_w_jump_correction(kernels)
        if corr is not None:
            Ft_total = Ft_total + corr
    U = np.zeros((n1, n1, m, m))
    if plant.has("H1_3"):
        U = np.einsum("abij,bjk->abik", PbI, L) * (Sg >= Zg)[:, :, None, None]
    if np.any(H3):
        g = kernels.T_w(kernels.P.PTheta_zeta_at_1(z))  # (N+1, m, m)
        Ft_total = Ft_total - np.einsum("aij,bjk->abik", g, H3)
    return ObserverCouplings(c0=c0, L=L, V=Vt, U=U, F=Ft_total, H2=H2, H3=H3, V_jump=_coupling_jump(kernels))


# ----------------------------------------------------------------------------- stage 3
def observer_decoupling_equations(kernels: ObserverKernels, couplings: ObserverCouplings, *, n: int | None = None):  # type: ignore[no-untyped-def]
    """Solve the observer decoupling equations (Ke:fso),

        (N-bar(z) Lambda^-)_zeta(zeta) = -Theta N-bar_zz + mu_o N-bar + R-bar_-(z, zeta)       (feqpdeo)
        N-bar_z(0, zeta) = -int_0^1 F-bar_0(s) N-bar(s, zeta) ds + H-bar_{2,-}(zeta)            (feqrb1o)
        N-bar(1, zeta) = H-bar_{3,-}(zeta)                                                     (feqrb2o)
        N-bar(z, 1) Lambda^-(1) = -M_w(z) (G_3^2)^{-1}                                          (feqico)

    with R-bar_- = -H-bar_{1,-} + M_w(z) (G_3^2)^{-1} (A-bar_{0,-}(zeta) - G_3^2 P-bar(1, 1) H-bar_{3,-}(zeta))
    (the sign of the last term derived: errata), through Lemma 2's map
    N~(z, zeta) = Lambda^-(1 - z) N-bar^T(zeta, 1 - z) Theta^{-1}(zeta), which turns them into (Ke:fs)
    for Lambda^-(1 - z), F~_0 -> Theta F-bar_0^T = F~_0 of the dual parabolic kernel, B(z) =
    Lambda^-(1 - z) H-bar_{2,-}^T(1 - z), Dirichlet data Lambda^-(1 - z) H-bar_{3,-}^T(1 - z),
    N~(0, zeta) = -(G_3^2)^{-T} M_w^T(zeta) Theta^{-1}(zeta) and the source
    -Lambda^-(1 - z) R-bar_-^T(zeta, 1 - z) Theta^{-1}(zeta) (moving line zeta = 1 - z).
    Returns the :class:`~backstepping.kernels.decoupling.DecouplingSolution` of N~.
    """
    from ..kernels.decoupling import solve_decoupling
    from .state_feedback import _grid_kernel, _lower_kernel, _positional

    plant = kernels.plant
    m = plant.n_minus
    z = kernels.grid
    G32 = plant.block("G3_2").value()
    G32inv = np.linalg.inv(G32)
    lam = plant.lam[:m]

    def th_at(s: np.ndarray) -> np.ndarray:
        return np.asarray(plant.Theta(s), dtype=float)

    Mw = _interp_fn(z, kernels.M_w)
    A0m = kernels.A_bar0_minus  # (..., m, m), strictly upper
    P11 = kernels.P.P_bar_11
    H3fn = _interp_fn(z, couplings.H3) if np.any(couplings.H3) else None
    H2fn = _interp_fn(z, couplings.H2) if np.any(couplings.H2) else None
    # H-bar_1's kernel is V below the diagonal, U above it, plus the continuous F.  Written as
    # (F + U_ext) + sigma(z - zeta)(V - U_ext), U_ext continuous across the diagonal (U(z, zeta)
    # above it, its diagonal trace U(z, z) below); V and U are interpolated up to the diagonal from
    # their own side (``_lower_kernel``: the solver differentiates the jump's trace along the line)
    Ffn = _grid_kernel(z, couplings.F) if np.any(couplings.F) else None
    # V = V_c + J: the jump part J (``_coupling_jump``) evaluated exactly, V_c continuous up to the
    # diagonal and interpolated bicubically (bicubic interpolation across the jumps of K-bar is O(1)
    # wrong in an O(h) band around each line, with a sign that depends on where the line falls)
    Vfn = None
    if np.any(couplings.V):
        J = couplings.V_jump
        if J is None:
            Vfn = _lower_kernel(z, couplings.V)
        else:
            Zg, Sg = np.meshgrid(z, z, indexing="ij")
            Vcfn = _lower_kernel(z, couplings.V - J(Zg, Sg, nodes=True) * (Sg <= Zg)[:, :, None, None])

            def Vfn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
                return Vcfn(a, b) + J(a, b)
    Ufn = None
    if np.any(couplings.U):
        Ur = _lower_kernel(z, couplings.U[::-1, ::-1])  # U(a, b), b >= a, reflected onto the lower triangle

        def Ufn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
            return Ur(1.0 - a, 1.0 - np.maximum(a, b))

    def Ffull(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        out = None
        if Ffn is not None:
            out = Ffn(a, b)
        if Ufn is not None:
            out = Ufn(a, b) if out is None else out + Ufn(a, b)
        return out

    def jump(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        out = Vfn(a, b) if Vfn is not None else 0.0
        return out - Ufn(a, b) if Ufn is not None else out

    def bar_source(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """R-bar_-(a, b) without the local term, with the upper kernel on both sides of the diagonal."""
        a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        inner = np.asarray(A0m(b), dtype=float)
        if H3fn is not None:
            inner = inner - np.einsum("ij,jk,...kl->...il", G32, P11, H3fn(b))
        out = np.einsum("...ij,jk,...kl->...il", Mw(a), G32inv, inner)
        f = Ffull(a, b)
        return out if f is None else out - f

    def mapped(fun: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        # -Lambda^-(1 - z) f^T(zeta, 1 - z) Theta^{-1}(zeta)
        def g(zz: np.ndarray, ss: np.ndarray) -> np.ndarray:
            zz, ss = np.broadcast_arrays(np.asarray(zz, dtype=float), np.asarray(ss, dtype=float))
            v = np.swapaxes(fun(ss, 1.0 - zz), -1, -2)
            return -_lam_minus(plant, 1.0 - zz)[..., :, None] * v / th_at(ss)[..., None, :]
        return g

    R_full = mapped(bar_source)
    R_lower = None
    if Vfn is not None or Ufn is not None:
        R_lower = mapped(lambda a, b: -jump(a, b))
    delta = None
    if np.any(couplings.L):
        Lfn = _interp_fn(z, couplings.L)

        def delta(s: np.ndarray) -> np.ndarray:  # C(z) of C(z) delta(zeta - 1 + z): +Lambda(1-z) L^T(1-z) Theta^{-1}(1-z)
            s = np.asarray(s, dtype=float)
            return _lam_minus(plant, 1.0 - s)[..., :, None] * np.swapaxes(Lfn(1.0 - s), -1, -2) / th_at(1.0 - s)[..., None, :]

    def N0(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        return -np.einsum("ji,...kj->...ik", G32inv, Mw(s)) / th_at(s)[..., None, :]

    def boundary(fn: Callable[[np.ndarray], np.ndarray] | None) -> Callable[[np.ndarray], np.ndarray] | None:
        if fn is None:
            return None
        return lambda s: _lam_minus(plant, 1.0 - np.asarray(s, dtype=float))[..., :, None] * np.swapaxes(fn(1.0 - np.asarray(s, dtype=float)), -1, -2)

    lam_check = [(lambda s, f=f: f(z=1.0 - np.asarray(s, dtype=float))) for f in lam]
    return solve_decoupling(
        lam_minus=lam_check,
        theta=_positional(plant.theta),
        mu_c=kernels.mu_o,
        F0=kernels.P.dual.F0_tilde,
        B=boundary(H2fn),
        dirichlet=boundary(H3fn),
        N0=N0,
        R_full=R_full,
        R_lower=R_lower,
        delta_coefficient=delta,
        n=n or kernels.n,
        source_line="antidiagonal",
    )


@dataclass(frozen=True)
class ObserverDesign:
    """Every kernel and gain of Section IV and the predicted decay rate alpha_o (Theorem 2)."""

    kernels: ObserverKernels
    couplings: ObserverCouplings
    N_tilde: object  # DecouplingSolution of the mapped (Ke:fso)
    Q: object  # ObserverCascadeKernel of (app:k2o)
    gamma_sing: np.ndarray
    gains: object  # ObserverGains
    L_tilde_w: np.ndarray = field(repr=False)  # (N+1, m, m) on the grid
    verification: object = None  # SpectrumVerification of the error system (None: not verified)
    #: wall-clock seconds of each stage: kernels (app:k1o), couplings (H-bar), decoupling (Ke:fso),
    #: cascade (app:k2o), gains (obsgain1)/(obsgain2), verification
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
    def mu_o(self) -> float:
        return self.kernels.mu_o

    @property
    def alpha_o(self) -> float:
        return self.kernels.alpha_o

    def N_bar(self, z: np.ndarray | float, zeta: np.ndarray | float) -> np.ndarray:
        """N-bar(z, zeta) = Theta(z) N~^T(1 - zeta, z) Lambda^-(zeta)^{-1} (Lemma 2's map inverted)."""
        z, zeta = np.broadcast_arrays(np.asarray(z, dtype=float), np.asarray(zeta, dtype=float))
        plant = self.plant
        m = plant.n_minus
        Nt = self.N_tilde(1.0 - zeta, z)  # type: ignore[operator]
        th = np.asarray(plant.Theta(z), dtype=float)
        lam = np.asarray(plant.Lambda(zeta), dtype=float)[..., :m]
        return th[..., :, None] * np.swapaxes(Nt, -1, -2) / lam[..., None, :]


def _lam_minus(plant: Plant, s: np.ndarray) -> np.ndarray:
    return np.asarray(plant.Lambda(np.asarray(s, dtype=float)), dtype=float)[..., : plant.n_minus]


#: graded abscissae of L above z = 0 and above its steps (offsets h 2^-j, j = 1.._GRADE)
_GRADE = 12
#: the quadratic grading of L above z = 0 and above each of its steps b: over [b, b + SQRT_WIDTH],
#: with spacing 2 h / SQRT_GRADE at its far end (``_sqrt_offsets``)
SQRT_GRADE = 2
SQRT_WIDTH = 0.25


def _sqrt_offsets(n: int) -> np.ndarray:
    """Offsets w (k / K)^2, k = 1..K, K = SQRT_GRADE n w, w = SQRT_WIDTH, of the abscissae of L
    above z = 0 and above each step b (spacing 2 w / K = h at the far end for SQRT_GRADE = 2).

    Why (the observer's counterpart of ``state_feedback._sqrt_graded``): the bounded part of L is
    b0 + b1 sqrt(z - b) + ... above each such b (the traces of Q-bar are series in sqrt), and its
    P1 representation with a grading over max(4h, 0.02) only erred by ~h^1.5, which the error
    system of an ill-conditioned observer amplifies (docs/methods-observer.md section 9: random
    seed 1031, 4x2, 3.3e-2 -> 1.7e-2 at N = 200; width 1 gave the same, width 0.1 2.6e-2).  L is
    computed at each of them as at the grid's nodes (its integral term by its own Gauss rule: a
    linear interpolation of that term made the check worse, 1.09e-1 against 8.0e-2 at N = 100)."""
    count = max(4, int(np.ceil(SQRT_GRADE * n * SQRT_WIDTH)))
    return SQRT_WIDTH * (np.arange(1.0, count + 1.0) / count) ** 2


def design_observer(plant: Plant, *, mu_o: float, n: int = 200, verify: bool = True, refine: int = 0) -> ObserverDesign:
    """The whole observer of Section IV: (app:k1o), (Ke:fso), (app:k2o), then (obsgain2), (obsgain1).

    With ``verify`` the design checks itself: the rightmost eigenvalues of the error system (obse)
    with these gains, on the simulator's discretisation, against the target spectrum of Theorem 2
    (:func:`~backstepping.design.verification.verify_observer`; ``design.verification``).  Where
    the check fails, the design is redone on a grid twice as fine, up to ``refine`` times
    (:func:`~backstepping.design.state_feedback.refined`; the command line does not refine:
    ``design_state_feedback``)."""
    from .state_feedback import refined

    return refined(lambda nn: _design_observer(plant, mu_o=mu_o, n=nn, verify=verify), plant=plant, n=n,
                   verify=verify, refine=refine)


def _design_observer(plant: Plant, *, mu_o: float, n: int, verify: bool) -> ObserverDesign:
    """One observer design on the kernel grid n (:func:`design_observer`)."""
    from ..kernels.cascade import solve_observer_cascade_kernel
    from ..simulate.feedback import GainFunction
    from ..simulate.observer import ObserverGains
    from .state_feedback import _one_sided_limit, _positional, _StageClock, require_finite_gain

    clock = _StageClock()
    kernels = observer_kernels(plant, mu_o=mu_o, n=n)
    clock.lap("kernels")
    couplings = observer_couplings(kernels)
    clock.lap("couplings")
    Nt = observer_decoupling_equations(kernels, couplings)
    clock.lap("decoupling")
    m, ntot = plant.n_minus, plant.n
    z = kernels.grid
    G32 = plant.block("G3_2").value()
    P11 = kernels.P.P_bar_11
    lam1 = _lam_minus(plant, np.array([1.0]))[0]
    H3fn = _interp_fn(z, couplings.H3) if np.any(couplings.H3) else None
    # Gamma-bar_0 = A-bar_{0,-} - G_3^2 P-bar(1,1) H-bar_{3,-} - G_3^2 N-bar_z(1, zeta)   (app:k2o)
    # N-bar_z(1, zeta) = [flux(1 - zeta)]^T Lambda^-(zeta)^{-1}, flux = c z^{-1/2} + regular(z)
    c = Nt.flux_singular_coefficient  # (m, m)
    A0_bar = kernels.A_bar0_minus
    gamma_sing = -G32 @ c.T / lam1[None, :]

    def gamma_reg(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        lam = _lam_minus(plant, s)
        out = np.asarray(A0_bar(s), dtype=float).copy()
        if H3fn is not None:
            out -= np.einsum("ij,jk,...kl->...il", G32, P11, H3fn(s))
        reg = np.swapaxes(Nt.flux_regular(1.0 - s), -1, -2) / lam[..., None, :]
        out -= np.einsum("ij,...jk->...ik", G32, reg)
        # the z^{-1/2} term with Lambda^-(zeta) instead of Lambda^-(1): bounded remainder
        gap = np.clip(1.0 - s, 0.0, None)
        with np.errstate(divide="ignore", invalid="ignore"):
            fac = np.where(gap[..., None] > 0, (1.0 / lam - 1.0 / lam1) / np.sqrt(np.where(gap > 0, gap, 1.0))[..., None], 0.0)
        out -= np.einsum("ij,...jk->...ik", G32, c.T * fac[..., None, :])
        return out

    Q = solve_observer_cascade_kernel(lam_minus=_positional(plant.lam[:m]),
                                      gamma_bar_reg=gamma_reg, gamma_bar_sing=gamma_sing, n=n)
    clock.lap("cascade")
    # ^-L~(z) = -Q-bar(z, 0) Lambda^-(0) (obsg2a) = -Lambda^-(z) Y^T(1, 1 - z): singular part
    # c_L z^{-1/2}, c_L[i, j] = -lambda_i(0) c_Y[j, i] for the diagonal-type entries of the mirror
    bt = Q.mirror.boundary_trace  # type: ignore[attr-defined]
    lam0 = _lam_minus(plant, np.array([0.0]))[0]
    cL = np.zeros((m, m))
    interior: list[tuple[int, int, float, float]] = []  # (i, j, b, c_Y[j, i]): c (z - b)^{-1/2}, z > b
    for i in range(m):
        for j in range(m):
            cy = bt.singular_coefficient[j, i] if np.isfinite(bt.singular_coefficient[j, i]) else 0.0
            if cy == 0.0:
                continue
            if bt.zeta_star[j, i] >= 1.0 - 1e-14:
                cL[i, j] = -lam0[i] * cy
            else:
                interior.append((i, j, 1.0 - float(bt.zeta_star[j, i]), float(cy)))
    jumps_Lt = np.array(sorted({1.0 - float(b) for row in bt.jumps for col in row for b in col}))
    jumps_Lt = jumps_Lt[(jumps_Lt > 0) & (jumps_Lt < 1)]
    # the interior singular terms of ^-L~: c_b (z - b)^{-1/2} for z > b, c_b[i, j] = -lambda_i(b) c_Y[j, i]
    sing_points: list[tuple[float, np.ndarray]] = []
    for i, j, b, cy in interior:
        cb = np.zeros((m, m))
        cb[i, j] = -float(_lam_minus(plant, np.array([b]))[0, i]) * cy
        sing_points.append((b, cb))

    def _sing_part(s: np.ndarray) -> np.ndarray:
        """The singular terms of ^-L~ at s (s > 0): c_L s^{-1/2} + sum_b c_b (s - b)^{-1/2} [s > b]."""
        out = cL * (s ** -0.5)[..., None, None]
        for b, cb in sing_points:
            gap = s - b
            with np.errstate(divide="ignore", invalid="ignore"):
                out = out + cb * np.where(gap > 0, np.abs(gap) ** -0.5, 0.0)[..., None, None]
        return out

    def Lt_bounded(s: np.ndarray) -> np.ndarray:
        """^-L~(s) minus its singular terms (bounded)."""
        s = np.asarray(s, dtype=float)
        lam = _lam_minus(plant, s)
        reg = np.swapaxes(bt.regular(1.0 - s), -1, -2)
        out = -lam[..., :, None] * reg
        with np.errstate(divide="ignore", invalid="ignore"):
            fac = np.where(s[..., None] > 0, (lam - lam0) / np.sqrt(np.where(s > 0, s, 1.0))[..., None], 0.0)
            # -Lambda(s) c_Y^T s^{-1/2} = c_L s^{-1/2} - (Lambda(s) - Lambda(0)) c_Y^T s^{-1/2}
            out += fac[..., :, None] * (cL / lam0[:, None])
            for i, j, b, cy in interior:
                gap = s - b
                li = _lam_minus(plant, s)[..., i]
                lb = float(_lam_minus(plant, np.array([b]))[0, i])
                out[..., i, j] -= np.where(gap > 0, (li - lb) * cy / np.sqrt(np.where(gap > 0, gap, 1.0)), 0.0)
        return out

    def Lt(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        return Lt_bounded(s) + _sing_part(s)

    # L~_w(z) = H-bar_{1,-}^1(z) + N-bar(z, 0) Lambda^-(0) + int_0^1 N-bar(z, s) ^-L~(s) ds   (obsg2b)
    # N-bar(z, 0) Lambda^-(0) = Theta(z) N~^T(1, z); N-bar(z, s) = Theta(z) N~^T(1 - s, z) Lambda^-(s)^{-1}
    th = np.asarray(plant.Theta(z), dtype=float)
    Nend = Nt.at_end(z)  # (N+1, m, m): N~(1, z)
    Ltw = couplings.c0 + th[:, :, None] * np.swapaxes(Nend, -1, -2)
    s, w = _rule(0.0, 1.0, jumps_Lt, panels=48)
    Ls = Lt(s) / _lam_minus(plant, s)[..., :, None]  # Lambda^-(s)^{-1} ^-L~(s)
    Nts = Nt(1.0 - s[:, None] * np.ones((1, z.size)), np.ones((s.size, 1)) * z[None, :])  # (S, Z, m, m): N~(1 - s, z)
    Ltw = Ltw + th[:, :, None] * np.einsum("s,szji,sjk->zik", w, Nts, Ls)
    # L_w = T-bar_w^{-1}[L~_w] (obsgain1b)
    Lw = kernels.T_w_inverse(Ltw)
    # L(z) = T-bar_x^{-1}[L~](z) - K-bar(z, 0) Lambda_-(0) (obsgain1a), L~ = E_- ^-L~:
    # L = E_- ^-L~(z) - int_0^z K-bar_-(z, s) ^-L~(s) ds - K-bar(z, 0) E_- Lambda^-(0)
    K = kernels.K
    kjumps = K.jumps_at_0()
    steps = np.union1d(kjumps[(kjumps > 0) & (kjumps < 1)], jumps_Lt)
    if steps.size:
        steps = steps[np.concatenate([[True], np.diff(steps) > 1e-9])]
    # graded abscissae h 2^-j above z = 0 and above each step: the bounded part of L behaves like
    # b0 + b1 sqrt(z - b) there (the traces of Q-bar are series in sqrt), which a uniform P1 gain
    # resolves to O(sqrt h) only in the first cell, and the error system is sensitive to it
    h = 1.0 / kernels.n
    starts = np.concatenate([[0.0], steps])
    # geometric offsets h 2^-j inside the first cell, and a quadratic grading over a width max(4h, 0.02)
    # (the sqrt-type layer of the bounded part is a few cells wide: its P1 error peaked at ~1.5 h)
    offsets = np.concatenate([h * 2.0 ** -np.arange(1.0, _GRADE + 1.0), max(4.0 * h, 0.02) * (np.arange(1.0, 33.0) / 32.0) ** 2,
                              _sqrt_offsets(kernels.n)])
    graded = (starts[:, None] + offsets[None, :]).ravel()
    abscissa = np.union1d(np.union1d(z, steps), graded[graded < 1.0])
    left = np.searchsorted(abscissa, steps)  # b itself: the value from below (z -> b-)
    absc = np.insert(abscissa, left + 1, np.nextafter(steps, 2.0))
    at_left = left + np.arange(steps.size)
    at_right = at_left + 1
    Lb = np.zeros((absc.size, ntot, m))
    Lb[:, :m, :] = Lt_bounded(absc)
    # one-sided limits where the bounded part has a sqrt-type end: z = 0 and both sides of each step
    ends = np.concatenate([[0.0], steps, steps])
    sign = np.concatenate([[1.0], -np.ones(steps.size), np.ones(steps.size)])
    Lb[np.concatenate([[0], at_left, at_right]), :m, :] = _one_sided_limit(Lt_bounded, ends, sign)
    # K-bar(z, 0) Lambda_-(0): at a jump z* of K-bar(., 0) the side z -> z*- is the diagonal's ("above")
    Lb -= K.K_bar_at_0(absc)
    if steps.size:
        Lb[at_left] += K.K_bar_at_0(absc[at_left]) - K.K_bar_at_0(absc[at_left], side="above")
        Lb[at_right] += K.K_bar_at_0(absc[at_right]) - K.K_bar_at_0(steps, side="below")
    # int_0^z K-bar_-(z, s) ^-L~(s) ds, split at the jump lines of K-bar at level z and the jumps of ^-L~
    rules = []
    for zq in absc:
        zq = float(min(zq, 1.0))
        if zq <= 0.0:
            rules.append((np.zeros(0), np.zeros(0)))
            continue
        br = [jumps_Lt]
        for jl in K.jump_lines:
            v = np.asarray(jl.zeta(np.array([zq])), dtype=float)
            br.append(v[np.isfinite(v)])
        rules.append(_rule(0.0, zq, np.concatenate(br), panels=12))
    sq = np.concatenate([r[0] for r in rules])
    wq = np.concatenate([r[1] for r in rules])
    zq_all = np.concatenate([np.full(r[0].size, min(float(a), 1.0)) for r, a in zip(rules, absc, strict=True)])
    terms = np.einsum("s,sij,sjk->sik", wq, np.nan_to_num(K.K_bar(zq_all, sq)), Lt(sq))
    owner = np.concatenate([np.full(r[0].size, q) for q, r in enumerate(rules)])
    np.subtract.at(Lb, owner, terms)
    require_finite_gain("L_w", Lw, z, arg="z")
    require_finite_gain("L", Lb, absc, arg="z")
    L_sing = np.zeros((ntot, m))
    L_sing[:m] = cL
    L_points = []
    for b, cb in sing_points:
        full = np.zeros((ntot, m))
        full[:m] = cb
        L_points.append((b, full))
    gains = ObserverGains(
        L_w=GainFunction(z, Lw),
        L_0=plant.block("H2_1").value() if plant.has("H2_1") else np.zeros((m, m)),
        L_1=plant.block("H3_1").value(),
        L=GainFunction(absc, Lb),
        L_singular=L_sing if np.any(L_sing) else None,
        L_singular_points=tuple(L_points),
    )
    from .verification import verify_observer

    clock.lap("gains")
    verification = verify_observer(plant, mu_o=mu_o, gains=gains, singular_growth=Q.singular_growth) if verify else None
    if verify:
        clock.lap("verification")
    return ObserverDesign(kernels=kernels, couplings=couplings, N_tilde=Nt, Q=Q, gamma_sing=gamma_sing,
                          gains=gains, L_tilde_w=Ltw, verification=verification, stage_seconds=clock.seconds)
