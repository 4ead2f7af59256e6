"""Simulation by exact transport along characteristics (the ``scheme = "characteristics"`` option).

The hyperbolic part (hypsys) is written along its characteristics: with the travel time from the
inflow boundary s_j(z) = int 1/|lambda_j| (from z = 1 for x_-, from z = 0 for x_+; the paper's
Phi_j up to the orientation), x_j(z_j(s + dt), t + dt) = x_j(z_j(s), t) + int_t^{t+dt} (A x + G_1[w])_j
along the characteristic.  Every component has its own grid s = 0, dt, 2 dt, ... (plus the outflow
point s = T_j = |Phi_j(1)|), so one step of the transport is an exact shift by one node; only the
outflow node is fed by linear interpolation at the foot s = T_j - dt.  The couplings and sources
are integrated by the trapezoidal rule along the characteristic (second order; the other
components enter by linear interpolation at the node), the inflow nodes carry the boundary
conditions (Bcp), (hyprfref3) (or the closed loop (sff1), (sfb2)) at the new time level.

The parabolic part (parasys)-(parasys3) is the P1 FEM of :mod:`.parabolic` (lumped mass, Robin
row at z = 0, Dirichlet node at z = 1) on a uniform grid, integrated by BDF2 (first step BDF1):
L-stable, so the jumps that the hyperbolic traces feed into w(1) = H_3[x] cause no oscillation.
Both parts are solved at the same time level: the parabolic solution is affine in its boundary
data beta = (H_3[x], H_2[x]) (2 n_- numbers), so each step solves the parabolic and the
hyperbolic system once with beta = 0 and then adds the precomputed responses to beta, found from
a 2 n_- x 2 n_- system (block elimination, exact).

Supported: every block of (HGmat) except the distributed H_1 couplings (x in the parabolic
interior) and the w'(1) couplings G1_2, G2_2, G3_2 (G3_2 is allowed in closed loop, where the
state feedback cancels G_3), and Phi = 0; others raise :class:`NotImplementedError`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..grids import UniformGrid
from ..plant import Plant
from .feedback import GainFunction, hat_moments
from .loop import SimulationResult
from .parabolic import diffusion_matrix

__all__ = [
    "CharacteristicGrid",
    "CharacteristicRun",
    "CharacteristicSystem",
    "characteristic_grid",
    "characteristic_system",
    "hat_moments_on_nodes",
    "nodal_interpolation",
    "require_supported",
    "simulate_characteristics",
    "simulation_result",
]

_GX2 = np.array([-1.0, 1.0]) / np.sqrt(3.0)


@dataclass(frozen=True, kw_only=True)
class CharacteristicGrid:
    """The nodes of one hyperbolic component on its characteristic grid.

    ``s``: travel times from the inflow boundary, 0, dt, ..., K dt and the outflow time T (the last
    node; it coincides with K dt when T is a multiple of dt); ``z``: the positions z_j(s);
    ``foot``: (index, weight) of the linear interpolation at s = T - dt that feeds the outflow node
    (None when the outflow node is a regular one); ``inflow_at_one``: True for x_- (lambda > 0).
    """

    s: np.ndarray
    z: np.ndarray
    foot: tuple[int, float] | None
    inflow_at_one: bool

    @property
    def size(self) -> int:
        return self.s.size

    @property
    def weights(self) -> np.ndarray:
        """Trapezoidal weights of int_0^1 . dz on the (non-uniform) nodes."""
        dz = np.abs(np.diff(self.z))
        w = np.zeros(self.size)
        w[:-1] += 0.5 * dz
        w[1:] += 0.5 * dz
        return w


def travel_time(speed: Callable[[np.ndarray], np.ndarray], *, inflow_at_one: bool, n_fine: int = 20000
                ) -> tuple[np.ndarray, np.ndarray]:
    """(z, s) on a fine grid: s(z) = int 1/|lambda| from the inflow boundary (the characteristic
    coordinate Phi of the paper, oriented along the flow; composite Simpson, exact to ~1e-14)."""
    z = np.linspace(0.0, 1.0, 2 * n_fine + 1)
    g = 1.0 / np.abs(speed(z))
    if inflow_at_one:
        z, g = z[::-1], g[::-1]
    h = 1.0 / (2 * n_fine)
    # Simpson on each pair of cells, the midpoint by the quadratic through the three values
    a, b, c = g[:-2:2], g[1:-1:2], g[2::2]
    s_even = np.concatenate([[0.0], np.cumsum(h / 3.0 * (a + 4.0 * b + c))])
    s_mid = s_even[:-1] + h / 12.0 * (5.0 * a + 8.0 * b - c)
    s = np.empty(z.size)
    s[::2] = s_even
    s[1::2] = s_mid
    return z, s


def characteristic_grid(speed: Callable[[np.ndarray], np.ndarray], *, inflow_at_one: bool, dt: float
                        ) -> CharacteristicGrid:
    """The grid s_k = k dt (k = 0..K) plus the outflow s = T of one component of (hypsys)."""
    zf, sf = travel_time(speed, inflow_at_one=inflow_at_one)
    T = float(sf[-1])
    if not dt < T:
        raise ValueError(f"the time step {dt:g} must be below the transit time {T:g} of every component")
    K = int(np.floor(T / dt + 1e-9))
    s = dt * np.arange(K + 1)
    foot: tuple[int, float] | None = None
    if T - K * dt > 1e-9 * dt:
        s = np.concatenate([s, [T]])
        sf_ = T - dt  # in [(K - 1) dt, K dt)
        theta = (sf_ - (K - 1) * dt) / dt
        foot = (K - 1, float(theta))
    else:
        s[-1] = T
    z = np.interp(s, sf, zf)  # sf increases along the flow whatever the orientation
    return CharacteristicGrid(s=s, z=z, foot=foot, inflow_at_one=inflow_at_one)


def nodal_interpolation(nodes: np.ndarray, points: np.ndarray) -> sp.csr_matrix:
    """Sparse E with (E v)(p) = piecewise-linear interpolant of the values v at ``nodes`` (any
    monotone order), evaluated at ``points`` (clipped to the nodes' range)."""
    nodes = np.asarray(nodes, dtype=float)
    order = np.argsort(nodes, kind="stable")
    zs = nodes[order]
    p = np.clip(np.asarray(points, dtype=float), zs[0], zs[-1])
    k = np.clip(np.searchsorted(zs, p, side="right") - 1, 0, zs.size - 2)
    s = (p - zs[k]) / (zs[k + 1] - zs[k])
    rows = np.repeat(np.arange(p.size), 2)
    cols = np.stack([order[k], order[k + 1]], axis=1).ravel()
    vals = np.stack([1.0 - s, s], axis=1).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(p.size, nodes.size))


def hat_moments_on_nodes(gain: GainFunction, nodes: np.ndarray) -> np.ndarray:
    """W[l] = int_0^1 k(zeta) l_l(zeta) dzeta for the hat functions l_l of ``nodes`` (any monotone
    order): (len(nodes), rows, cols).  The integrals of the state feedback (sff1), exact for the P1
    gain (2-point Gauss on the merged breakpoints) and its (b - zeta)^{-1/2} terms (zeta = b - s^2);
    the non-uniform version of :func:`.feedback.hat_moments`."""
    zs = np.sort(np.asarray(nodes, dtype=float))
    br = np.union1d(gain.zeta, zs)
    br = br[(br >= 0.0) & (br <= 1.0)]
    a, b = br[:-1], br[1:]
    mid, half = 0.5 * (a + b), 0.5 * (b - a)
    pts = (mid[:, None] + half[:, None] * _GX2[None, :]).ravel()
    wts = np.repeat(half, 2)
    regular = GainFunction(gain.zeta, gain.values)(pts)
    E = nodal_interpolation(nodes, pts)
    W = np.einsum("pl,prc->lrc", E.multiply(wts[:, None]).toarray(), regular)
    for bk, c in gain.terms():
        nd = np.union1d(zs[zs <= bk], [bk])
        sa, sb = np.sqrt(bk - nd[1:]), np.sqrt(bk - nd[:-1])
        smid, shalf = 0.5 * (sa + sb), 0.5 * (sb - sa)
        sp_ = (smid[:, None] + shalf[:, None] * _GX2[None, :]).ravel()
        sw = np.repeat(2.0 * shalf, 2)
        Es = nodal_interpolation(nodes, bk - sp_**2)
        W = W + np.asarray(Es.multiply(sw[:, None]).sum(axis=0)).ravel()[:, None, None] * c[None]
    return W


@dataclass(frozen=True, kw_only=True)
class _Coupling:
    """Precomputed responses of one time-step variant (BDF1 first step or BDF2) to beta."""

    lu_w: Callable[[np.ndarray], np.ndarray]
    c: float  # BDF factor: (M - c dt L) w^{n+1} = history + c dt B beta
    Sw: np.ndarray  # (Nw_tot, nb): parabolic response to unit beta
    GSw: np.ndarray  # (Nx_tot, nb): G_1[Sw] at the nodes
    XS: np.ndarray  # (Nx_tot, nb): hyperbolic response to Sw
    Minv: np.ndarray  # (nb, nb): (I - Hb XS)^{-1}


@dataclass(frozen=True, kw_only=True)
class CharacteristicSystem:
    """The discrete operators of one simulation by characteristics (see the module docstring)."""

    plant: Plant
    dt: float
    grid_w: UniformGrid
    grids: tuple[CharacteristicGrid, ...]
    offsets: np.ndarray  # start of each component in the stacked hyperbolic vector
    Mw: sp.csr_matrix  # lumped parabolic mass (0 on the Dirichlet rows)
    Lw: sp.csr_matrix  # parabolic operator (diffusion, F, Robin; -1 on the Dirichlet rows)
    Bw: sp.csr_matrix  # (Nw_tot, nb): how beta enters the parabolic rows
    Amat: sp.csr_matrix  # (Nx, Nx): (A x)_j at the nodes of every component
    Gmat: np.ndarray  # (n (Nw+1), m (Nw+1)): G_1[w] at the parabolic nodes
    Eg: sp.csr_matrix  # (Nx, n (Nw+1)): interpolation of G_1[w] to the hyperbolic nodes
    differential: np.ndarray  # (Nx,): 1 on the nodes fed along a characteristic, 0 on the inflow nodes
    shift: sp.csr_matrix  # (Nx, Nx): node k-1 -> k, the foot interpolation -> outflow (0 on inflow rows)
    Hx: sp.csr_matrix  # (Nx, Nx): the step's matrix (I - dt/2 A on differential rows, BCs on inflow rows)
    #: closed loop: (n_-, Nx) weights of int k_x x; the rows x_-(1) of the step's matrix are then
    #: Hx - E_in feedback_x (the dense part is eliminated by blocks: :meth:`solver`)
    Cw: sp.csr_matrix  # (Nx, m (Nw+1)): w^{n+1} in the inflow rows (G_2, G_3 or the feedback int k_w w)
    Bu: sp.csr_matrix  # (Nx, n_-): u in the inflow rows of x_-
    Hb: sp.csr_matrix  # (nb, Nx): beta = (H_3[x], H_2[x])
    weights_w: np.ndarray
    weights_x: np.ndarray
    inflow_minus: np.ndarray  # indices of the inflow nodes x_-(1)
    outflow_minus: np.ndarray  # indices of x_-(0)
    input_rows: sp.csr_matrix | None  # closed loop: u = U (w, x) (the plant's input that acts)
    feedback_x: np.ndarray | None = None

    def step_matrix(self) -> sp.csr_matrix:
        """The full matrix of one hyperbolic step (the dense feedback rows included)."""
        if self.feedback_x is None:
            return self.Hx
        E = sp.csr_matrix((np.ones(self.inflow_minus.size), (self.inflow_minus, np.arange(self.inflow_minus.size))),
                          shape=(self.n_x_total, self.inflow_minus.size))
        return sp.csr_matrix(self.Hx - E @ sp.csr_matrix(self.feedback_x))

    def solver(self) -> Callable[[np.ndarray], np.ndarray]:
        """Solve the step's system (full matrix): one sparse LU of ``Hx``; with the feedback rows
        x_-(1) = Wx X + r the rank-n_- correction X = Y + Z c, c = (I - Wx Z)^{-1} Wx Y, Z = Hx^{-1} E_in."""
        lu = spla.splu(sp.csc_matrix(self.Hx), permc_spec="COLAMD")
        if self.feedback_x is None:
            return lu.solve
        Wx = self.feedback_x
        k = self.inflow_minus.size
        E = np.zeros((self.n_x_total, k))
        E[self.inflow_minus, np.arange(k)] = 1.0
        with np.errstate(under="ignore"):  # far-away responses decay below the normal range harmlessly
            Z = lu.solve(E)
            C = np.linalg.inv(np.eye(k) - Wx @ Z)

        def solve(b: np.ndarray) -> np.ndarray:
            y = lu.solve(b)
            return y + Z @ (C @ (Wx @ y))

        return solve

    @property
    def n_w_total(self) -> int:
        return self.Mw.shape[0]

    @property
    def n_x_total(self) -> int:
        return self.Amat.shape[0]

    def component(self, X: np.ndarray, j: int) -> np.ndarray:
        """Values of x_j on its grid (last axis of the stacked vector X)."""
        return X[..., self.offsets[j]: self.offsets[j + 1]]

    def norm(self, w: np.ndarray, X: np.ndarray) -> np.ndarray:
        """(||w||_w^2 + ||x||_n^2)^{1/2} of Theorem 1 (trapezoidal rule on every grid)."""
        with np.errstate(under="ignore"):
            return np.sqrt(w**2 @ self.weights_w + X**2 @ self.weights_x)


def require_supported(plant: Plant, *, closed_loop: bool) -> None:
    """Raise :class:`NotImplementedError` naming the blocks of (plant) the characteristic scheme
    does not discretise (see the module docstring); nothing if it can simulate the plant."""
    bad = [b for b in ("H1_1", "H1_2", "H1_3", "H1_4", "H1_5", "G1_2", "G2_2") if plant.has(b)]
    if plant.has("G3_2") and not closed_loop:
        bad.append("G3_2")
    if plant.has_advection():
        bad.append("Phi")
    if bad:
        raise NotImplementedError(f"scheme 'characteristics' does not support {', '.join(bad)}; use scheme 'fd'")


def characteristic_system(
    plant: Plant, *, dt: float, n_w: int, k_w: GainFunction | None = None, k_x: GainFunction | None = None
) -> CharacteristicSystem:
    """Assemble the operators of (plant) for one step dt: characteristic grids for (hypsys), P1 FEM
    on n_w cells for (parasys); with ``k_w``, ``k_x`` the actuated boundary condition (hyprfref3) is
    closed by the state feedback (sff1), (sfb2): x_-(1) = int k_w w + int k_x x + u."""
    closed = k_w is not None
    if closed != (k_x is not None):
        raise ValueError("give both k_w and k_x, or neither")
    require_supported(plant, closed_loop=closed)
    m, p_, n = plant.n_minus, plant.n_plus, plant.n
    gw = UniformGrid(n_w)
    zw = gw.nodes
    sw = gw.size
    hw = gw.h
    Nw = m * sw

    grids = tuple(
        characteristic_grid(lambda z, j=j: plant.Lambda(z)[..., j], inflow_at_one=j < m, dt=dt) for j in range(n)
    )
    offsets = np.concatenate([[0], np.cumsum([g.size for g in grids])])
    Nx = int(offsets[-1])
    inflow = np.array([offsets[j] for j in range(n)])  # node s = 0
    outflow = np.array([offsets[j + 1] - 1 for j in range(n)])  # node s = T
    diff_mask = np.ones(Nx)
    diff_mask[inflow] = 0.0
    D = sp.diags(diff_mask)

    # ------------------------------------------------------------ parabolic (parasys)
    th = plant.Theta(zw)
    Fw = plant.F(zw)
    rows_L, cols_L, vals_L = [], [], []
    for i in range(m):
        L = sp.lil_matrix(diffusion_matrix(th[:, i], float(plant.Q0[i]), hw))
        L[sw - 1, sw - 1] = -1.0  # Dirichlet node: 0 = -w(1) + beta
        Lc = sp.coo_matrix(L)
        rows_L.append(i * sw + Lc.row)
        cols_L.append(i * sw + Lc.col)
        vals_L.append(Lc.data)
        for j in range(m):
            k = np.arange(sw - 1)
            rows_L.append(i * sw + k)
            cols_L.append(j * sw + k)
            vals_L.append(Fw[:-1, i, j])
    Lw = sp.csr_matrix((np.concatenate(vals_L), (np.concatenate(rows_L), np.concatenate(cols_L))), shape=(Nw, Nw))
    mass = np.ones(Nw)
    mass[[i * sw + sw - 1 for i in range(m)]] = 0.0
    Mw = sp.diags(mass).tocsr()
    nb = 2 * m
    Bw = sp.lil_matrix((Nw, nb))
    th0 = th[0]
    for i in range(m):
        Bw[i * sw + sw - 1, i] = 1.0  # w_i(1) = beta_i = H_3[x]_i
        Bw[i * sw, m + i] = -2.0 * th0[i] / hw  # w_i'(0) = q w_i(0) + beta_{m+i} (H_2[x])
    Bw = Bw.tocsr()

    # ------------------------------------------------------------ hyperbolic (hypsys)
    z_all = np.concatenate([g.z for g in grids])
    comp = np.concatenate([np.full(g.size, j) for j, g in enumerate(grids)])
    Az = plant.A(z_all)  # (Nx, n, n)
    blocks = []
    for l in range(n):
        El = nodal_interpolation(grids[l].z, z_all)  # (Nx, size_l)
        coef = Az[np.arange(Nx), comp, l]
        blocks.append(sp.diags(coef) @ El)
    Amat = sp.hstack(blocks).tocsr()
    Amat.eliminate_zeros()

    # G_1[w] on the parabolic nodes, then interpolated to the hyperbolic nodes
    Gmat = np.zeros((n * sw, Nw))
    if plant.has("G1_1"):
        G = plant.block("G1_1")(zw)
        for j in range(n):
            for i in range(m):
                Gmat[j * sw:(j + 1) * sw, i * sw] += G[:, j, i]
    if plant.has("G1_3"):
        G = plant.block("G1_3")(zw)
        for j in range(n):
            for i in range(m):
                Gmat[j * sw:(j + 1) * sw, i * sw:(i + 1) * sw] += np.diag(G[:, j, i])
    for name, volterra in (("G1_4", True), ("G1_5", False)):
        if plant.has(name):
            Kz = plant.block(name)(zw[:, None], zw[None, :])
            for j in range(n):
                for i in range(m):
                    W = gw.volterra(zw, Kz[:, :, j, i]) if volterra else Kz[:, :, j, i] * gw.weights[None, :]
                    Gmat[j * sw:(j + 1) * sw, i * sw:(i + 1) * sw] += W
    Eg_rows = []
    for j, g in enumerate(grids):
        E = gw.interpolation(g.z).tocoo()
        Eg_rows.append((offsets[j] + E.row, j * sw + E.col, E.data))
    Eg = sp.csr_matrix(
        (np.concatenate([r[2] for r in Eg_rows]), (np.concatenate([r[0] for r in Eg_rows]),
                                                   np.concatenate([r[1] for r in Eg_rows]))),
        shape=(Nx, n * sw),
    )
    # shift along the characteristics
    rs, cs, vs = [], [], []
    for j, g in enumerate(grids):
        o = offsets[j]
        last_regular = g.size - 1 if g.foot is None else g.size - 2
        k = np.arange(1, last_regular + 1)
        rs.append(o + k)
        cs.append(o + k - 1)
        vs.append(np.ones(k.size))
        if g.foot is not None:
            kf, th_f = g.foot
            rs.append(np.array([o + g.size - 1] * 2))
            cs.append(np.array([o + kf, o + kf + 1]))
            vs.append(np.array([1.0 - th_f, th_f]))
    shift = sp.csr_matrix((np.concatenate(vs), (np.concatenate(rs), np.concatenate(cs))), shape=(Nx, Nx))

    # ------------------------------------------------------------ boundary conditions
    xm0 = outflow[:m]  # x_-(0)
    xp1 = outflow[m:]  # x_+(1)
    xm1 = inflow[:m]
    xp0 = inflow[m:]
    Hx = sp.lil_matrix(sp.identity(Nx) - 0.5 * dt * (D @ Amat))
    Cw = sp.lil_matrix((Nx, Nw))
    Bu = sp.lil_matrix((Nx, m))

    def w_functional(prefix: str, rows: int) -> np.ndarray:
        """G_2[w] or G_3[w] without w'(1): (rows, Nw), trapezoidal rule."""
        out = np.zeros((rows, Nw))
        if plant.has(f"{prefix}_1"):
            V = plant.block(f"{prefix}_1").value()
            for i in range(m):
                out[:, i * sw] += V[:, i]
        if plant.has(f"{prefix}_3"):
            G = plant.block(f"{prefix}_3")(zw)
            for i in range(m):
                out[:, i * sw:(i + 1) * sw] += (G[:, :, i] * gw.weights[:, None]).T
        return out

    if p_:  # (Bcp): x_+(0) = Q_+ x_-(0) + G_2[w]
        for k in range(p_):
            for i in range(m):
                Hx[xp0[k], xm0[i]] = -plant.Qplus[k, i]
        Cw[xp0, :] = w_functional("G2", p_)
    weights_x = np.concatenate([g.weights for g in grids])
    input_rows = None
    feedback_x: np.ndarray | None = None
    if not closed:  # (hyprfref3): x_-(1) = Q_- x_+(1) + u + G_3[w]
        for i in range(m):
            for k in range(p_):
                Hx[xm1[i], xp1[k]] = -plant.Qminus[i, k]
        Cw[xm1, :] = w_functional("G3", m)
    else:  # (sff1), (sfb2): x_-(1) = int k_w w + int k_x x + u
        assert k_w is not None and k_x is not None
        Wx = np.zeros((m, Nx))
        for j, g in enumerate(grids):
            Wx[:, offsets[j]:offsets[j + 1]] = hat_moments_on_nodes(k_x, g.z)[:, :, j].T
        Ww = np.zeros((m, Nw))
        Wk = hat_moments(k_w, gw)
        for i in range(m):
            Ww[:, i * sw:(i + 1) * sw] = Wk[:, :, i].T
        feedback_x = Wx  # the rows x_-(1) - Wx X: identity in Hx, the dense part by block elimination
        Cw[xm1, :] = Ww
        # the plant's input u = x_-(1) - Q_- x_+(1) - G_3[w] (hyprfref3), as rows on (w, x)
        U = np.zeros((m, Nw + Nx))
        U[:, Nw:][np.arange(m), xm1] = 1.0
        for i in range(m):
            for k in range(p_):
                U[i, Nw + xp1[k]] -= plant.Qminus[i, k]
        U[:, :Nw] -= w_functional("G3", m)
        if plant.has("G3_2"):  # w'(1) by the one-sided second-order difference (reported input only)
            G32 = plant.block("G3_2").value()
            for i in range(m):
                e = i * sw + sw - 1
                U[:, [e, e - 1, e - 2]] -= G32[:, i][:, None] * (np.array([3.0, -4.0, 1.0]) / (2.0 * hw))[None, :]
        input_rows = sp.csr_matrix(U)
    for i in range(m):
        Bu[xm1[i], i] = 1.0

    # beta = (H_3[x], H_2[x]): the data of w(1) and of the Robin condition
    Hb = np.zeros((nb, Nx))
    for col0, prefix in ((0, "H3"), (m, "H2")):
        if plant.has(f"{prefix}_1"):
            V = plant.block(f"{prefix}_1").value()
            for i in range(m):
                Hb[col0:col0 + m, xm0[i]] += V[:, i]
        if p_ and plant.has(f"{prefix}_2"):
            V = plant.block(f"{prefix}_2").value()
            for k in range(p_):
                Hb[col0:col0 + m, xp1[k]] += V[:, k]
        if plant.has(f"{prefix}_3"):
            for j, g in enumerate(grids):
                H = plant.block(f"{prefix}_3")(g.z)  # (size, m, n)
                Hb[col0:col0 + m, offsets[j]:offsets[j + 1]] += (H[:, :, j] * g.weights[:, None]).T

    th_w = (gw.weights[:, None] / th).T.reshape(-1)
    return CharacteristicSystem(
        plant=plant, dt=dt, grid_w=gw, grids=grids, offsets=offsets, Mw=Mw, Lw=Lw, Bw=Bw, Amat=Amat,
        Gmat=Gmat, Eg=Eg, differential=diff_mask, shift=shift, Hx=sp.csr_matrix(Hx), Cw=sp.csr_matrix(Cw), Bu=sp.csr_matrix(Bu),
        Hb=sp.csr_matrix(Hb), weights_w=th_w, weights_x=weights_x, inflow_minus=xm1, outflow_minus=xm0,
        input_rows=input_rows, feedback_x=feedback_x,
    )


@dataclass(frozen=True, kw_only=True)
class CharacteristicRun:
    """Output of :func:`simulate_characteristics`: states on the native grids at the output times."""

    system: CharacteristicSystem
    t: np.ndarray
    w: np.ndarray  # (nt, m (Nw+1))
    X: np.ndarray  # (nt, Nx): stacked hyperbolic nodes
    u: np.ndarray  # (nt, m)
    norm: np.ndarray
    dt: float
    steps: int


def _coupling(sys_: CharacteristicSystem, lu_x: Callable[[np.ndarray], np.ndarray], c: float) -> _Coupling:
    """Responses to the parabolic boundary data beta of one BDF variant (factor ``c``)."""
    dt = sys_.dt
    Sw_mat = sp.csc_matrix(sys_.Mw - c * dt * sys_.Lw)
    lu_w = spla.splu(Sw_mat, permc_spec="COLAMD").solve
    nb = sys_.Bw.shape[1]
    Bd = sys_.Bw.toarray()
    Sw = np.column_stack([lu_w(c * dt * Bd[:, k]) for k in range(nb)]) if nb else np.zeros((sys_.n_w_total, 0))
    GSw = sys_.Eg @ (sys_.Gmat @ Sw)
    rhs = 0.5 * dt * sys_.differential[:, None] * GSw + sys_.Cw @ Sw
    XS = np.column_stack([lu_x(rhs[:, k]) for k in range(nb)])
    Hb = sys_.Hb.toarray()
    Minv = np.linalg.inv(np.eye(nb) - Hb @ XS)
    return _Coupling(lu_w=lu_w, c=c, Sw=Sw, GSw=GSw, XS=XS, Minv=Minv)


def _steps(*, t_end: float, dt: float, n_out: int) -> tuple[int, int, float]:
    """(output intervals, steps per interval, step): the step shrunk to hit the output times."""
    n_intervals = max(n_out - 1, 1)
    steps_per_out = max(1, int(np.ceil(t_end / n_intervals / dt - 1e-9)))
    return n_intervals, steps_per_out, t_end / (n_intervals * steps_per_out)


def simulate_characteristics(
    plant: Plant,
    *,
    t_end: float,
    dt: float,
    n_w: int,
    n_out: int,
    u: Callable[[float], np.ndarray] | None = None,
    k_w: GainFunction | None = None,
    k_x: GainFunction | None = None,
    progress: Callable[[float], None] | None = None,
) -> CharacteristicRun:
    """Integrate (plant) (open loop with input u, or closed by the state feedback (sff1), (sfb2)
    with ``k_w``, ``k_x``) from its initial state over [0, t_end] by characteristics + BDF2.

    One step: w_p = BDF2 history solve with beta = 0; x_p from the trapezoidal rule along the
    characteristics with w^{n+1} = w_p; beta = (I - H_b X_S)^{-1} H_b x_p; then w = w_p + S_w beta,
    x = x_p + X_S beta.  At t = 0 the inflow nodes take the value of their boundary condition (the
    characteristic from the corner carries it); the algebraic w(1) is made consistent likewise.
    """
    if t_end <= 0:
        raise ValueError("t_end must be positive")
    n_int, per_out, h = _steps(t_end=t_end, dt=dt, n_out=n_out)
    sys_ = characteristic_system(plant, dt=h, n_w=n_w, k_w=k_w, k_x=k_x)
    m = plant.n_minus
    lu_x = sys_.solver()
    with np.errstate(under="ignore"):
        first = _coupling(sys_, lu_x, 1.0)
        bdf2 = _coupling(sys_, lu_x, 2.0 / 3.0)

    def uu(t: float) -> np.ndarray:
        return np.zeros(m) if u is None else np.asarray(u(t), dtype=float).reshape(m)

    gw = sys_.grid_w
    w = plant.initial_w(gw.nodes).reshape(-1).astype(float)
    X = np.concatenate([plant.initial_x(g.z)[j] for j, g in enumerate(sys_.grids)]).astype(float)
    # consistent initial state: the boundary conditions at t = 0 (beta, then the inflow nodes).
    # Where the initial data violate a boundary condition at an inflow corner, a jump leaves it
    # along the characteristic through the corner node: that node carries the mean of the two
    # one-sided values (so the piecewise-linear representation centres the jump on its
    # characteristic: second order for every integral over it); the output at t = 0 is the given
    # initial state.
    inflow = sys_.offsets[:-1]
    X_given = X.copy()
    X, w = _consistent(sys_, X, w, uu(0.0))
    X_out0, X_cons = X.copy(), X.copy()
    X_out0[inflow] = X_given[inflow]
    X[inflow] = 0.5 * (X[inflow] + X_given[inflow])
    mass = sys_.Mw.diagonal()
    w_prev = w
    t_out = np.linspace(0.0, t_end, n_int + 1)
    W_out = np.empty((n_int + 1, w.size))
    X_out = np.empty((n_int + 1, X.size))
    W_out[0], X_out[0] = w, X_out0
    half = 0.5 * h
    # the right side of one step as ONE sparse operator on v = (x^n, G_1[w^n], G_1[w_p], w_p) at the
    # parabolic nodes: shift (x + dt/2 (A x + G_1[w^n])) + dt/2 G_1[w_p] (new time, fed rows) + C_w w_p
    Nx = sys_.n_x_total
    shift = sys_.shift
    S1 = shift @ (sp.identity(Nx) + half * sys_.Amat)
    SE = half * (shift @ sys_.Eg)
    ME = sp.diags(half * sys_.differential) @ sys_.Eg
    rhs_op = sp.hstack([S1, SE, ME, sys_.Cw]).tocsr()
    Gmat = sys_.Gmat
    Bu = sys_.Bu
    MH = [cp.Minv @ sys_.Hb.toarray() for cp in (first, bdf2)]
    step = 0
    total = n_int * per_out
    with np.errstate(under="ignore"):
        for k in range(1, n_int + 1):
            for _ in range(per_out):
                cp = first if step == 0 else bdf2
                mh = MH[0] if step == 0 else MH[1]
                hist = mass * w if step == 0 else mass * ((4.0 * w - w_prev) / 3.0)
                wp = cp.lu_w(hist)
                g = (Gmat @ np.stack([w, wp], axis=1)).T.ravel()
                step += 1
                rhs = rhs_op @ np.concatenate((X, g, wp))
                if u is not None:
                    rhs += Bu @ uu(step * h)
                xp = lu_x(rhs)
                if cp.Sw.shape[1]:
                    beta = mh @ xp
                    w_new = wp + cp.Sw @ beta
                    X = xp + cp.XS @ beta
                else:
                    w_new, X = wp, xp
                w_prev, w = w, w_new
            W_out[k], X_out[k] = w, X
            if progress is not None:
                progress(step / total)
    if sys_.input_rows is not None:
        X_in = X_out.copy()
        X_in[0] = X_cons  # u(0): the feedback acting at t = 0+ (the consistent inflow values)
        u_out = np.asarray((sys_.input_rows @ np.concatenate([W_out, X_in], axis=1).T).T)
    else:
        u_out = np.array([uu(t) for t in t_out])
    return CharacteristicRun(system=sys_, t=t_out, w=W_out, X=X_out, u=u_out, norm=sys_.norm(W_out, X_out),
                             dt=h, steps=total)


def _consistent(sys_: CharacteristicSystem, X: np.ndarray, w: np.ndarray, u0: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Initial state with the algebraic values (inflow nodes, w(1); beta of the Robin data is no
    unknown) satisfying their equations at t = 0: one joint linear solve."""
    m = sys_.plant.n_minus
    sw = sys_.grid_w.size
    inflow = sys_.offsets[:-1]
    wd = np.array([i * sw + sw - 1 for i in range(m)])
    # unknowns: X[inflow], w[wd]; equations: inflow rows of Hx X = Cw w + Bu u, w(1) = H_3[x]
    n_in = inflow.size
    Hx = sys_.step_matrix()
    Hb3 = sys_.Hb[:m]
    A = np.zeros((n_in + m, n_in + m))
    b = np.zeros(n_in + m)
    Xz = X.copy()
    Xz[inflow] = 0.0
    wz = w.copy()
    wz[wd] = 0.0
    Hrows = Hx[inflow]
    A[:n_in, :n_in] = Hrows[:, inflow].toarray()
    A[:n_in, n_in:] = -sys_.Cw[inflow][:, wd].toarray()
    b[:n_in] = sys_.Cw[inflow] @ wz + sys_.Bu[inflow] @ u0 - Hrows @ Xz
    A[n_in:, :n_in] = -Hb3[:, inflow].toarray()
    A[n_in:, n_in:] = np.eye(m)
    b[n_in:] = Hb3 @ Xz
    sol = np.linalg.solve(A, b)
    X2, w2 = X.copy(), w.copy()
    X2[inflow] = sol[:n_in]
    w2[wd] = sol[n_in:]
    return X2, w2


def simulation_result(run: CharacteristicRun, *, n_x: int, mode: str) -> SimulationResult:
    """The :class:`~.loop.SimulationResult` of a run: w on the parabolic nodes, x interpolated
    (piecewise linearly) from the characteristic grids to the uniform output grid of n_x cells;
    ``norm`` is the one on the native grids (Theorem 1's norm, trapezoidal rule)."""
    sys_ = run.system
    m, n = sys_.plant.n_minus, sys_.plant.n
    gx = UniformGrid(n_x)
    nt = run.t.size
    x = np.empty((nt, n, gx.size))
    for j, g in enumerate(sys_.grids):
        E = nodal_interpolation(g.z, gx.nodes)
        x[:, j, :] = (E @ sys_.component(run.X, j).T).T
    w = run.w.reshape(nt, m, sys_.grid_w.size)
    y = run.X[:, sys_.outflow_minus].copy()
    return SimulationResult(
        t=run.t, z_w=sys_.grid_w.nodes, z_x=gx.nodes, w=w, x=x, u=run.u, y=y, norm=run.norm, mode=mode,
        dt=run.dt, steps=run.steps,
        diagnostics={"unknowns": float(sys_.n_w_total + sys_.n_x_total), "scheme_characteristics": 1.0},
    )
