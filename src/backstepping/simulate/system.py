"""The semi-discretised plant (plant) as one linear DAE  M X' = A X + B u + b(t).

Unknowns: the nodal values of w_1..w_{n_-} on the parabolic grid (P1 FEM, see
:mod:`.parabolic`), then those of x_1..x_n on the hyperbolic grid (upwind-biased FD, see
:mod:`.hyperbolic`), boundary nodes included.  The Dirichlet node w(1), the inflow nodes
x_+(0) and x_-(1) are algebraic: their rows hold the boundary conditions (parasys3), (Bcp),
(hyprfref3) at the same time level as everything else.  Every coupling block of (HGmat) acts
through a matrix: point values w(0), x_-(0), x_+(1) are nodes, w'(1) is the consistent FEM flux
(which carries a mass term, hence the non-diagonal M), local terms interpolate between the grids,
Volterra and Fredholm terms are trapezoidal quadratures.

A feedback law or an observer enters later as extra rows/columns of the same matrices
(:meth:`DiscretePlant.close_loop`), never by touching the discretisation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from ..grids import UniformGrid
from ..plant import Plant
from .hyperbolic import upwind_derivative
from .parabolic import diffusion_matrix

__all__ = ["DiscretePlant", "Forcing", "discretise"]


@dataclass(frozen=True, kw_only=True)
class Forcing:
    """Inhomogeneities for verification (manufactured solutions): each a callable of t.

    ``f_w(t)`` -> (n_-, n_w+1) source in (parasys) at the parabolic nodes, ``f_x(t)`` -> (n, n_x+1)
    source in (hypsys) at the hyperbolic nodes, ``g0(t)``, ``g1(t)`` -> (n_-,) added to the right
    sides of w'(0) = ... and w(1) = ..., ``g_plus(t)`` -> (n_+,) added to (Bcp); ``g1_dot`` is the
    time derivative of ``g1`` (the consistent flux w'(1) needs w_t(1)).  (The right side
    of (hyprfref3) is the input u itself.)
    """

    f_w: Callable[[float], np.ndarray] | None = None
    f_x: Callable[[float], np.ndarray] | None = None
    g0: Callable[[float], np.ndarray] | None = None
    g1: Callable[[float], np.ndarray] | None = None
    g_plus: Callable[[float], np.ndarray] | None = None
    g1_dot: Callable[[float], np.ndarray] | None = None


class _Builder:
    """Accumulates COO triplets of a sparse matrix."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self.r: list[np.ndarray] = []
        self.c: list[np.ndarray] = []
        self.v: list[np.ndarray] = []

    def add(self, rows: np.ndarray, cols: np.ndarray, block: np.ndarray | sp.spmatrix, scale: float = 1.0) -> None:
        """Add ``scale * block`` at the cross product of ``rows`` and ``cols``."""
        rows = np.asarray(rows)
        cols = np.asarray(cols)
        if sp.issparse(block):
            b = sp.coo_matrix(block)
            self.r.append(rows[b.row])
            self.c.append(cols[b.col])
            self.v.append(scale * b.data)
            return
        b = np.asarray(block, dtype=float)
        b = np.broadcast_to(b, (rows.size, cols.size))
        nz = np.nonzero(b)
        self.r.append(rows[nz[0]])
        self.c.append(cols[nz[1]])
        self.v.append(scale * b[nz])

    def tocsr(self) -> sp.csr_matrix:
        if not self.r:
            return sp.csr_matrix(self.shape)
        return sp.csr_matrix(
            (np.concatenate(self.v), (np.concatenate(self.r), np.concatenate(self.c))), shape=self.shape
        )


@dataclass(frozen=True)
class DiscretePlant:
    """The linear DAE M X' = A X + B u + b(t) of a plant on a pair of grids."""

    plant: Plant
    grid_w: UniformGrid
    grid_x: UniformGrid
    M: sp.csr_matrix
    A: sp.csr_matrix
    B: sp.csr_matrix
    #: w'(1) = flux_X X + flux_M X' + flux_f * (f_w(1) - g1'): rows per parabolic component
    flux_X: sp.csr_matrix
    flux_M: sp.csr_matrix
    flux_f: np.ndarray
    #: how each row uses w'(1) (N x n_-), for forcing terms
    flux_users: sp.csr_matrix
    algebraic: np.ndarray = field(repr=False)

    # ----------------------------------------------------------------- layout
    @property
    def m(self) -> int:
        return self.plant.n_minus

    @property
    def n(self) -> int:
        return self.plant.n

    @property
    def size(self) -> int:
        return self.A.shape[0]

    def w_index(self, i: int) -> np.ndarray:
        """Indices of the nodes of w_i (0-based i)."""
        s = self.grid_w.size
        return np.arange(i * s, (i + 1) * s)

    def x_index(self, j: int) -> np.ndarray:
        """Indices of the nodes of x_j (0-based j)."""
        s = self.grid_x.size
        off = self.m * self.grid_w.size
        return np.arange(off + j * s, off + (j + 1) * s)

    def split(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(w, x) of a state vector (or of an array of them along the first axis)."""
        X = np.asarray(X)
        nw = self.m * self.grid_w.size
        w = X[..., :nw].reshape(X.shape[:-1] + (self.m, self.grid_w.size))
        x = X[..., nw:].reshape(X.shape[:-1] + (self.n, self.grid_x.size))
        return w, x

    def join(self, w: np.ndarray, x: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(w, float).reshape(-1), np.asarray(x, float).reshape(-1)])

    @cached_property
    def norm_weights(self) -> np.ndarray:
        """Diagonal weights with ||X||^2 = sum weights * X^2: ||w||_w^2 + ||x||_n^2 (Theorem 1)."""
        th = self.plant.Theta(self.grid_w.nodes)  # (Nw+1, m)
        ww = (self.grid_w.weights[:, None] / th).T.reshape(-1)
        wx = np.tile(self.grid_x.weights, self.n)
        return np.concatenate([ww, wx])

    def norm(self, X: np.ndarray) -> np.ndarray:
        """The norm (||w||_w^2 + ||x||_n^2)^{1/2} of state vectors (last axis)."""
        with np.errstate(under="ignore"):  # tiny states underflow harmlessly
            return np.sqrt(np.asarray(X) ** 2 @ self.norm_weights)

    def initial_state(self) -> np.ndarray:
        """The plant's initial state at the nodes (algebraic nodes made consistent)."""
        X = self.join(self.plant.initial_w(self.grid_w.nodes), self.plant.initial_x(self.grid_x.nodes))
        return X

    def load(self, t: float, forcing: Forcing | None) -> np.ndarray:
        """The vector b(t) of the forcing."""
        b = np.zeros(self.size)
        if forcing is None:
            return b
        p = self.plant
        m, n = self.m, self.n
        th0 = p.Theta(np.array([0.0]))[0]
        h = self.grid_w.h
        if forcing.f_w is not None:
            fw = np.asarray(forcing.f_w(t), dtype=float).reshape(m, self.grid_w.size)
            for i in range(m):
                idx = self.w_index(i)
                b[idx[:-1]] += fw[i, :-1]
            b += self.flux_users @ (self.flux_f * fw[:, -1])
        if forcing.g1_dot is not None:
            b -= self.flux_users @ (self.flux_f * np.asarray(forcing.g1_dot(t), dtype=float).reshape(m))
        if forcing.f_x is not None:
            fx = np.asarray(forcing.f_x(t), dtype=float).reshape(n, self.grid_x.size)
            for j in range(n):
                idx = self.x_index(j)
                keep = idx[:-1] if j < m else idx[1:]
                b[keep] += fx[j, :-1] if j < m else fx[j, 1:]
        if forcing.g0 is not None:
            g0 = np.asarray(forcing.g0(t), dtype=float).reshape(m)
            phi0 = p.Phi_diagonal(np.array([0.0]))[0]  # advection Phi w'(0) = Phi (q w(0) + g0)
            for i in range(m):
                b[self.w_index(i)[0]] += -2.0 * th0[i] / h * g0[i] + phi0[i] * g0[i]
        if forcing.g1 is not None:
            g1 = np.asarray(forcing.g1(t), dtype=float).reshape(m)
            for i in range(m):
                b[self.w_index(i)[-1]] += g1[i]
        if forcing.g_plus is not None and p.n_plus:
            gp = np.asarray(forcing.g_plus(t), dtype=float).reshape(p.n_plus)
            for k in range(p.n_plus):
                b[self.x_index(m + k)[0]] += gp[k]
        return b

    def input_matrix(self) -> sp.csr_matrix:
        """U with u = U X for a state satisfying (hyprfref3): u = x_-(1) - Q_- x_+(1) - G_3[w].

        The w'(1) part of G_3 uses the flux without its mass term (a closed loop cancels G_3
        exactly, so this only reports the input that acts)."""
        m = self.m
        xm1 = np.array([self.x_index(j)[-1] for j in range(m)])
        # rows of (hyprfref3) in A: -x_-(1) + Q_- x_+(1) + G_3[w] (+ G_3^2 flux); u = -(that)
        return -sp.csr_matrix(self.A[xm1])

    def output_matrix(self) -> sp.csr_matrix:
        """C with y = C X = x_-(0) (hypout)."""
        rows = np.arange(self.m)
        cols = np.array([self.x_index(j)[0] for j in range(self.m)])
        return sp.csr_matrix((np.ones(self.m), (rows, cols)), shape=(self.m, self.size))


def discretise(plant: Plant, *, n_w: int, n_x: int) -> DiscretePlant:
    """Assemble the DAE of ``plant`` on a uniform parabolic grid (n_w cells) and hyperbolic grid (n_x cells)."""
    gw, gx = UniformGrid(n_w), UniformGrid(n_x)
    m, p_, n = plant.n_minus, plant.n_plus, plant.n
    zw, zx = gw.nodes, gx.nodes
    sw, sx = gw.size, gx.size
    N = m * sw + n * sx
    widx = [np.arange(i * sw, (i + 1) * sw) for i in range(m)]
    xidx = [m * sw + np.arange(j * sx, (j + 1) * sx) for j in range(n)]
    w0 = np.array([ix[0] for ix in widx])  # nodes w_i(0)
    w1 = np.array([ix[-1] for ix in widx])  # nodes w_i(1)
    xm0 = np.array([xidx[j][0] for j in range(m)])  # x_-(0): outflow of x_-
    xm1 = np.array([xidx[j][-1] for j in range(m)])  # x_-(1): inflow of x_-
    xp0 = np.array([xidx[m + k][0] for k in range(p_)], dtype=int)  # x_+(0): inflow of x_+
    xp1 = np.array([xidx[m + k][-1] for k in range(p_)], dtype=int)  # x_+(1): outflow of x_+
    all_w = np.concatenate(widx)
    all_x = np.concatenate(xidx)
    hw = gw.h

    # ---------------------------------------------------- operators on the state
    # Each "functional" below is a dense/sparse matrix over all unknowns (rows = points or components).
    def w_at(points: np.ndarray) -> list[sp.csr_matrix]:
        E = gw.interpolation(points)
        out = []
        for i in range(m):
            Z = sp.lil_matrix((points.size, N))
            Z[:, widx[i]] = E
            out.append(Z.tocsr())
        return out

    def x_at(points: np.ndarray) -> list[sp.csr_matrix]:
        E = gx.interpolation(points)
        out = []
        for j in range(n):
            Z = sp.lil_matrix((points.size, N))
            Z[:, xidx[j]] = E
            out.append(Z.tocsr())
        return out

    # H-couplings into the parabolic rows: a (points x N) operator per parabolic component
    def H1_operator(points: np.ndarray) -> list[sp.csr_matrix]:
        """Rows of H_1[x](z) at ``points`` for each parabolic component."""
        bld = [_Builder((points.size, N)) for _ in range(m)]
        rowsP = np.arange(points.size)
        if plant.has("H1_1"):
            H = plant.block("H1_1")(points)  # (P, m, m)
            for i in range(m):
                for j in range(m):
                    bld[i].add(rowsP, np.array([xm0[j]]), H[:, i, j][:, None])
        if plant.has("H1_2"):
            H = plant.block("H1_2")(points)
            for i in range(m):
                for k in range(p_):
                    bld[i].add(rowsP, np.array([xp1[k]]), H[:, i, k][:, None])
        if plant.has("H1_3"):
            H = plant.block("H1_3")(points)
            E = gx.interpolation(points).toarray()
            for i in range(m):
                for j in range(n):
                    bld[i].add(rowsP, xidx[j], H[:, i, j][:, None] * E)
        for name, volterra in (("H1_4", True), ("H1_5", False)):
            if plant.has(name):
                K = plant.block(name)(points[:, None], zx[None, :])  # (P, Nx+1, m, n)
                for i in range(m):
                    for j in range(n):
                        if volterra:
                            W = gx.volterra(points, K[:, :, i, j])
                        else:
                            W = K[:, :, i, j] * gx.weights[None, :]
                        bld[i].add(rowsP, xidx[j], W)
        return [b.tocsr() for b in bld]

    def boundary_x_functional(prefix: str) -> sp.csr_matrix:
        """H_2[x] or H_3[x]: (m x N)."""
        bld = _Builder((m, N))
        rows = np.arange(m)
        if plant.has(f"{prefix}_1"):
            bld.add(rows, xm0, plant.block(f"{prefix}_1").value())
        if p_ and plant.has(f"{prefix}_2"):
            bld.add(rows, xp1, plant.block(f"{prefix}_2").value())
        if plant.has(f"{prefix}_3"):
            H = plant.block(f"{prefix}_3")(zx)  # (Nx+1, m, n)
            for j in range(n):
                W = (H[:, :, j] * gx.weights[:, None]).T  # (m, Nx+1): trapezoid rule
                if j < m:
                    # the inflow node x_j(1) of an x_- component is algebraic (hyprfref3): in the
                    # trapezoid rule it would close an instantaneous loop x_-(1) -> H_3[x] = w(1)
                    # -> w'(1) -> x_-(1) through G_3^2 (a spurious discrete mode ~ +1/(h_w h_x)).
                    # Its weight goes onto the quadratic extrapolation 3 x_{N-1} - 3 x_{N-2} + x_{N-3}
                    # (local error O(h^4)), so the functional sees only differential nodes.
                    last = W[:, -1].copy()
                    W[:, -1] = 0.0
                    W[:, -2] += 3.0 * last
                    W[:, -3] -= 3.0 * last
                    W[:, -4] += last
                bld.add(rows, xidx[j], W)
        return bld.tocsr()

    Mb = _Builder((N, N))
    Ab = _Builder((N, N))

    # ------------------------------------------------------------ parabolic rows
    th = plant.Theta(zw)  # (Nw+1, m)
    Fw = plant.F(zw)  # (Nw+1, m, m)
    H1w = H1_operator(zw)
    H2 = boundary_x_functional("H2")
    H3 = boundary_x_functional("H3")
    # coupling part (F w + H_1[x])_i at the nodes, as a (Nw+1 x N) operator per component
    reaction: list[sp.csr_matrix] = []
    phi = plant.Phi_diagonal(zw)  # (Nw+1, m): the advection Phi_i w_i' of (parasys) (issue 12)
    for i in range(m):
        R = _Builder((sw, N))
        for j in range(m):
            R.add(np.arange(sw), widx[j], sp.diags(Fw[:, i, j]))
        if np.any(phi[:, i]):
            # Phi_i w_i': central differences inside (O(h^2)); at z = 0 the Robin value
            # w'(0) = q w(0) + H_2[x]; the row of z = 1 is the flux's (below)
            k = np.arange(1, sw - 1)
            R.add(k, widx[i][k + 1], sp.diags(phi[k, i] / (2.0 * hw)))
            R.add(k, widx[i][k - 1], sp.diags(-phi[k, i] / (2.0 * hw)))
            R.add(np.array([0]), np.array([w0[i]]), np.array([[phi[0, i] * float(plant.Q0[i])]]))
            R.add(np.array([0]), np.arange(N), H2[i : i + 1], scale=phi[0, i])
        reaction.append((R.tocsr() + H1w[i]).tocsr())
    for i in range(m):
        rows = widx[i]
        diff = diffusion_matrix(th[:, i], float(plant.Q0[i]), hw)
        Ab.add(rows, rows, diff)
        Ab.add(rows[:-1], np.arange(N), reaction[i][:-1])
        # Robin data H_2[x] at z = 0: w'(0) = q w(0) + g0 enters as -2 theta(0) g0 / h
        Ab.add(rows[:1], np.arange(N), H2[i : i + 1], scale=-2.0 * th[0, i] / hw)
        Mb.add(rows[:-1], rows[:-1], sp.identity(sw - 1))
        # Dirichlet node: 0 = -w_i(1) + H_3[x]_i
        Ab.add(rows[-1:], rows[-1:], np.array([[-1.0]]))
        Ab.add(rows[-1:], np.arange(N), H3[i : i + 1])

    # consistent flux w'(1) per component
    fX = _Builder((m, N))
    fM = _Builder((m, N))
    flux_f = np.zeros(m)
    for i in range(m):
        c = 0.5 * hw / th[-1, i]
        # with advection, w'(1) (1 + c Phi_i(1)) = (w_n - w_{n-1})/h + c (w_n' - (F w + H_1[x])_i(1))
        g = 1.0 / (1.0 + c * phi[-1, i])
        fX.add(np.array([i]), np.array([w1[i], widx[i][-2]]), np.array([[g / hw, -g / hw]]))
        fX.add(np.array([i]), np.arange(N), reaction[i][-1:], scale=-c * g)
        # w_n' = d/dt (H_3[x] + g1): written through the hyperbolic unknowns, so that no algebraic
        # unknown is differentiated (which would raise the DAE index and reduce the order)
        fM.add(np.array([i]), np.arange(N), H3[i : i + 1], scale=c * g)
        flux_f[i] = -c * g
    flux_X, flux_M = fX.tocsr(), fM.tocsr()

    # ----------------------------------------------------------- hyperbolic rows
    lam = plant.Lambda(zx)  # (Nx+1, n)
    Ax = plant.A(zx)  # (Nx+1, n, n)
    users = _Builder((N, m))  # how rows use w'(1)
    for j in range(n):
        rows = xidx[j]
        D = upwind_derivative(n_x, gx.h, inflow_at_one=j < m)
        Ab.add(rows, rows, sp.diags(lam[:, j]) @ D)
        keep = np.ones(sx)
        keep[-1 if j < m else 0] = 0.0  # the inflow node carries its boundary condition
        for l in range(n):
            if l != j or np.any(Ax[:, j, j]):  # a_jj != 0 is allowed (issue 12)
                Ab.add(rows, xidx[l], sp.diags(keep * Ax[:, j, l]))
        diff_rows = rows[:-1] if j < m else rows[1:]
        Mb.add(diff_rows, diff_rows, sp.identity(sx - 1))

    # G_1[w](z) at the hyperbolic nodes
    G1 = _Builder((N, N))
    grows = all_x
    if plant.has("G1_1"):
        G = plant.block("G1_1")(zx)
        for j in range(n):
            for i in range(m):
                G1.add(xidx[j], np.array([w0[i]]), G[:, j, i][:, None])
    if plant.has("G1_3"):
        G = plant.block("G1_3")(zx)
        E = gw.interpolation(zx).toarray()
        for j in range(n):
            for i in range(m):
                G1.add(xidx[j], widx[i], G[:, j, i][:, None] * E)
    for name, volterra in (("G1_4", True), ("G1_5", False)):
        if plant.has(name):
            K = plant.block(name)(zx[:, None], zw[None, :])  # (Nx+1, Nw+1, n, m)
            for j in range(n):
                for i in range(m):
                    W = gw.volterra(zx, K[:, :, j, i]) if volterra else K[:, :, j, i] * gw.weights[None, :]
                    G1.add(xidx[j], widx[i], W)
    G1m = G1.tocsr()
    # only differential rows of x carry the in-domain coupling
    diff_mask = np.zeros(N, dtype=bool)
    for j in range(n):
        diff_mask[xidx[j][:-1] if j < m else xidx[j][1:]] = True
    G1m = sp.diags(diff_mask.astype(float)) @ G1m
    Ab.add(np.arange(N), np.arange(N), G1m)
    if plant.has("G1_2"):
        G = plant.block("G1_2")(zx)
        for j in range(n):
            r = xidx[j][:-1] if j < m else xidx[j][1:]
            sel = slice(0, -1) if j < m else slice(1, None)
            users.add(r, np.arange(m), G[sel, j, :])

    # ------------------------------------------------------ boundary conditions
    def boundary_w_functional(prefix: str, rows_count: int) -> sp.csr_matrix:
        """G_2[w] or G_3[w] without the w'(1) part: (rows x N)."""
        bld = _Builder((rows_count, N))
        r = np.arange(rows_count)
        if plant.has(f"{prefix}_1"):
            bld.add(r, w0, plant.block(f"{prefix}_1").value())
        if plant.has(f"{prefix}_3"):
            G = plant.block(f"{prefix}_3")(zw)  # (Nw+1, rows, m)
            for i in range(m):
                bld.add(r, widx[i], (G[:, :, i] * gw.weights[:, None]).T)
        return bld.tocsr()

    B = _Builder((N, m))
    # (hyprfref3): 0 = -x_-(1) + Q_- x_+(1) + u + G_3[w]
    Ab.add(xm1, xm1, -np.eye(m))
    if p_:
        Ab.add(xm1, xp1, plant.Qminus)
    Ab.add(xm1, np.arange(N), boundary_w_functional("G3", m))
    B.add(xm1, np.arange(m), np.eye(m))
    if plant.has("G3_2"):
        users.add(xm1, np.arange(m), plant.block("G3_2").value())
    # (Bcp): 0 = -x_+(0) + Q_+ x_-(0) + G_2[w]
    if p_:
        Ab.add(xp0, xp0, -np.eye(p_))
        Ab.add(xp0, xm0, plant.Qplus)
        Ab.add(xp0, np.arange(N), boundary_w_functional("G2", p_))
        if plant.has("G2_2"):
            users.add(xp0, np.arange(m), plant.block("G2_2").value())

    U = users.tocsr()
    A = (Ab.tocsr() + U @ flux_X).tocsr()
    M = (Mb.tocsr() - U @ flux_M).tocsr()
    algebraic = np.asarray(abs(Mb.tocsr()).sum(axis=1)).ravel() == 0
    del grows, all_w
    return DiscretePlant(
        plant=plant,
        grid_w=gw,
        grid_x=gx,
        M=M,
        A=A,
        B=B.tocsr(),
        flux_X=flux_X,
        flux_M=flux_M,
        flux_f=flux_f,
        flux_users=U,
        algebraic=algebraic,
    )
