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
from numba import njit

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
    "jump_lines",
    "jump_nodes",
    "nodal_interpolation",
    "require_supported",
    "simulate_characteristics",
    "simulation_result",
]

_GX2 = np.array([-1.0, 1.0]) / np.sqrt(3.0)


@dataclass(frozen=True, kw_only=True)
class CharacteristicGrid:
    """The nodes of one hyperbolic component on its characteristic grid.

    ``s``: travel times from the inflow boundary: the inflow node 0, the lattice phi, phi + dt, ...,
    phi + K dt and the outflow time T (the last node; it coincides with the last lattice node when
    T - phi is a multiple of dt); ``z``: the positions z_j(s); ``phase``: phi in [0, dt) (0: the
    inflow node is the first lattice node; phi > 0: the head node s = phi is fed along the
    characteristic from the inflow boundary at the off-grid time t + dt - phi); ``foot``: (index,
    weight) of the linear interpolation at s = T - dt that feeds the outflow node (None when the
    outflow node is a lattice one); ``inflow_at_one``: True for x_- (lambda > 0).
    """

    s: np.ndarray
    z: np.ndarray
    foot: tuple[int, float] | None
    inflow_at_one: bool
    phase: float = 0.0

    @property
    def size(self) -> int:
        return self.s.size

    @property
    def head(self) -> int | None:
        """Index of the head node s = phase (None for phase 0)."""
        return 1 if self.phase > 0.0 else None

    @property
    def transit(self) -> float:
        """T = |Phi_j(1)|, the travel time through the domain."""
        return float(self.s[-1])

    def interpolation(self, s: float) -> tuple[int, float]:
        """(k, theta): the value at travel time ``s`` is (1 - theta) v[k] + theta v[k + 1]."""
        k = int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, self.size - 2))
        return k, float((s - self.s[k]) / (self.s[k + 1] - self.s[k]))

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


def characteristic_grid(speed: Callable[[np.ndarray], np.ndarray], *, inflow_at_one: bool, dt: float,
                        phase: float = 0.0) -> CharacteristicGrid:
    """The grid of one component of (hypsys): the inflow node s = 0, the lattice s_k = phase + k dt
    (k = 0..K) and the outflow node s = T.  ``phase`` in [0, dt) shifts the lattice (a phase below
    1e-6 dt counts as 0)."""
    zf, sf = travel_time(speed, inflow_at_one=inflow_at_one)
    T = float(sf[-1])
    if not dt < T:
        raise ValueError(f"the time step {dt:g} must be below the transit time {T:g} of every component")
    if not 0.0 <= phase < dt:
        raise ValueError(f"the phase {phase:g} must lie in [0, dt)")
    if phase < 1e-6 * dt:
        phase = 0.0
    K = int(np.floor((T - phase) / dt + 1e-9))
    s = phase + dt * np.arange(K + 1)
    if phase > 0.0:
        s = np.concatenate([[0.0], s])
    if T - s[-1] > 1e-9 * dt:
        s = np.concatenate([s, [T]])
        regular = False
    else:
        s[-1] = T
        regular = True
    grid = CharacteristicGrid(s=s, z=np.interp(s, sf, zf), foot=None, inflow_at_one=inflow_at_one, phase=phase)
    # sf increases along the flow whatever the orientation: z = np.interp(s, sf, zf)
    foot = None if regular else grid.interpolation(T - dt)
    return CharacteristicGrid(s=s, z=grid.z, foot=foot, inflow_at_one=inflow_at_one, phase=phase)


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


def default_alignment(plant: Plant, *, corner: np.ndarray) -> tuple[int | None, ...]:
    """For every x_+ component k, the x_- component its lattice is aligned with: among the x_- with
    a jump at their inflow corner (``corner[:n_-]``), the one with the largest |Q_+[k, i]| (its
    reflection is then exact); None (phase 0) where there is none, or where x_+ component k has a
    corner jump of its own (``corner[n_- + k]``: that jump then starts on the lattice)."""
    m = plant.n_minus
    out: list[int | None] = []
    for k in range(plant.n_plus):
        row = np.abs(plant.Qplus[k]) * np.asarray(corner[:m], dtype=bool) if m else np.zeros(0)
        out.append(int(np.argmax(row)) if row.size and row.max() > 0.0 and not corner[m + k] else None)
    return tuple(out)


def _low_rank(K: np.ndarray, *, tol: float = 1e-13) -> tuple[np.ndarray, np.ndarray] | None:
    """(U, V) with K = U V^T to ``tol`` max|K| (truncated SVD), or None where the rank exceeds a
    quarter of the size (a dense block is then cheaper)."""
    scale = float(np.abs(K).max())
    if scale == 0.0:
        return np.zeros((K.shape[0], 0)), np.zeros((K.shape[1], 0))
    Us, S, Vt = np.linalg.svd(K)
    r0 = max(int(np.count_nonzero(S > 1e-13 * S[0])), 1)  # above the rounding noise of the SVD
    for r in range(r0, min(r0 + 4, min(K.shape) // 4 + 1)):
        U, V = Us[:, :r] * S[:r], Vt[:r].T
        if np.abs(U @ V.T - K).max() <= tol * scale:
            break
    else:
        return None
    return np.ascontiguousarray(U), np.ascontiguousarray(V)


@dataclass(frozen=True, kw_only=True)
class _Coupling:
    """Precomputed responses of one time-step variant (BDF1 first step or BDF2) to beta."""

    lu_w: Callable[[np.ndarray], np.ndarray]
    factor_w: spla.SuperLU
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
    #: the same as Gmat = G_local + the Volterra blocks (G1_4) held as low-rank kernels
    #: (j, i, U, V): K(z_k, zeta_l) = sum_r U[k, r] V[l, r] (to 1e-13 of max |K|), applied as a
    #: cumulative trapezoidal sum in O(r N_w) (the compiled loop; :func:`_volterra_apply`)
    G_local: np.ndarray
    volterra: tuple[tuple[int, int, np.ndarray, np.ndarray], ...]
    Eg: sp.csr_matrix  # (Nx, n (Nw+1)): interpolation of G_1[w] to the hyperbolic nodes
    #: one step along the characteristics, row by row (0 on the inflow rows):
    #: x^{n+1} = P0 x^n + F0 f^n + F1 f^{n+1} + Cw0 w^n + Cw w^{n+1}, f = A x + G_1[w] at the nodes
    P0: sp.csr_matrix  # (Nx, Nx): node k-1 -> k, the foot interpolations (outflow, head nodes)
    F0: sp.csr_matrix  # (Nx, Nx): trapezoidal weights of the sources at the old time
    F1: sp.csr_matrix  # (Nx, Nx): trapezoidal weights of the sources at the new time
    Cw0: sp.csr_matrix  # (Nx, m (Nw+1)): w^n in the head rows (G_2[w] interpolated in time)
    Hx: sp.csr_matrix  # (Nx, Nx): the step's matrix I - F1 A - (the BCs' x^{n+1} terms on the inflow rows)
    #: closed loop: (n_-, Nx) weights of int k_x x; the rows x_-(1) of the step's matrix are then
    #: Hx - E_in feedback_x (the dense part is eliminated by blocks: :meth:`solver`)
    Cw: sp.csr_matrix  # (Nx, m (Nw+1)): w^{n+1} in the inflow and head rows (G_2, G_3 or the feedback int k_w w)
    Bu: sp.csr_matrix  # (Nx, n_-): u in the inflow rows of x_-
    Hb: sp.csr_matrix  # (nb, Nx): beta = (H_3[x], H_2[x])
    weights_w: np.ndarray
    weights_x: np.ndarray
    inflow_minus: np.ndarray  # indices of the inflow nodes x_-(1)
    outflow_minus: np.ndarray  # indices of x_-(0)
    input_rows: sp.csr_matrix | None  # closed loop: u = U (w, x) (the plant's input that acts)
    feedback_x: np.ndarray | None = None
    #: per x_+ component, the x_- component its lattice is aligned with (None: phase 0)
    aligned: tuple[int | None, ...] = ()

    def step_matrix(self) -> sp.csr_matrix:
        """The full matrix of one hyperbolic step (the dense feedback rows included)."""
        if self.feedback_x is None:
            return self.Hx
        E = sp.csr_matrix((np.ones(self.inflow_minus.size), (self.inflow_minus, np.arange(self.inflow_minus.size))),
                          shape=(self.n_x_total, self.inflow_minus.size))
        return sp.csr_matrix(self.Hx - E @ sp.csr_matrix(self.feedback_x))

    def solver(self, *, factors: tuple[spla.SuperLU, np.ndarray, np.ndarray, np.ndarray] | None = None
               ) -> Callable[[np.ndarray], np.ndarray]:
        """Solve the step's system (full matrix): one sparse LU of ``Hx``; with the feedback rows
        x_-(1) = Wx X + r the rank-n_- correction X = Y + Z c, c = (I - Wx Z)^{-1} Wx Y, Z = Hx^{-1} E_in."""
        lu, Z, C, Wx = self.factors() if factors is None else factors
        if Wx.shape[0] == 0:
            return lu.solve

        def solve(b: np.ndarray) -> np.ndarray:
            y = lu.solve(b)
            return y + Z @ (C @ (Wx @ y))

        return solve

    def factors(self) -> tuple[spla.SuperLU, np.ndarray, np.ndarray, np.ndarray]:
        """(LU of ``Hx``, Z, C, Wx) of :meth:`solver` (Z, C, Wx with k = 0 columns in open loop)."""
        lu = spla.splu(sp.csc_matrix(self.Hx), permc_spec="COLAMD")
        if self.feedback_x is None:
            return lu, np.zeros((self.n_x_total, 0)), np.zeros((0, 0)), np.zeros((0, self.n_x_total))
        Wx = self.feedback_x
        k = self.inflow_minus.size
        E = np.zeros((self.n_x_total, k))
        E[self.inflow_minus, np.arange(k)] = 1.0
        with np.errstate(under="ignore"):  # far-away responses decay below the normal range harmlessly
            Z = lu.solve(E)
            C = np.linalg.inv(np.eye(k) - Wx @ Z)
        return lu, Z, C, Wx

    @property
    def n_w_total(self) -> int:
        return self.Mw.shape[0]

    @property
    def n_x_total(self) -> int:
        return self.Amat.shape[0]

    def component(self, X: np.ndarray, j: int) -> np.ndarray:
        """Values of x_j on its grid (last axis of the stacked vector X)."""
        return X[..., self.offsets[j]: self.offsets[j + 1]]

    def norm(self, w: np.ndarray, X: np.ndarray, *, jumps: np.ndarray | None = None) -> np.ndarray:
        """(||w||_w^2 + ||x||_n^2)^{1/2} of Theorem 1 (trapezoidal rule on every grid).

        ``jumps``: (nt, Nx) booleans, the nodes a jump line passes through (:func:`jump_nodes`).
        Such a node carries the mean of the one-sided values a, b, where the trapezoidal rule of x^2
        is off by -(h_l + h_r)(a - b)^2 / 8 (first order); there the two cells are integrated with
        the one-sided values, extrapolated linearly from the two neighbours on each side."""
        with np.errstate(under="ignore"):
            sq = w**2 @ self.weights_w + X**2 @ self.weights_x
            if jumps is not None:
                sq = sq + self._jump_correction(np.atleast_2d(X), np.atleast_2d(jumps)).reshape(np.shape(sq))
            return np.sqrt(sq)

    def _jump_correction(self, X: np.ndarray, jumps: np.ndarray) -> np.ndarray:
        out = np.zeros(X.shape[0])
        for ti, k in zip(*np.nonzero(jumps), strict=True):
            j = int(np.searchsorted(self.offsets, k, side="right") - 1)
            o, z = self.offsets[j], self.grids[j].z
            kl = k - o
            if kl < 1 or kl > z.size - 2:
                continue
            x = X[ti, o:self.offsets[j + 1]]
            sides = []
            for step in (-1, 1):
                n1, n2 = kl + step, kl + 2 * step
                h = abs(z[n1] - z[kl])
                side = x[n1]
                if 0 <= n2 < z.size and abs(z[n2] - z[n1]) >= 0.5 * h:
                    side = x[n1] + (x[n1] - x[n2]) * h / abs(z[n2] - z[n1])
                sides.append((h, side))
            out[ti] += sum(0.5 * h * (v**2 - x[kl] ** 2) for h, v in sides)
        return out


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
    plant: Plant, *, dt: float, n_w: int, k_w: GainFunction | None = None, k_x: GainFunction | None = None,
    aligned: tuple[int | None, ...] | None = None,
) -> CharacteristicSystem:
    """Assemble the operators of (plant) for one step dt: characteristic grids for (hypsys), P1 FEM
    on n_w cells for (parasys); with ``k_w``, ``k_x`` the actuated boundary condition (hyprfref3) is
    closed by the state feedback (sff1), (sfb2): x_-(1) = int k_w w + int k_x x + u.
    ``aligned[k]``: the x_- component whose outflow the lattice of x_+ component k is aligned with
    (None: phase 0, the lattice starts at its inflow); default: the largest |Q_+[k, :]| entry."""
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

    speed = [lambda z, j=j: plant.Lambda(z)[..., j] for j in range(n)]
    minus = [characteristic_grid(speed[j], inflow_at_one=True, dt=dt) for j in range(m)]
    # x_+: the lattice phase of the x_- component reflected into it at z = 0 (Bcp) (its largest
    # |Q_+| entry), so that the jump lines launched at the inflow corner (1, 0) of x_- stay on nodes
    # through the reflection (the head node is then fed from a lattice node of x_-, see the rows below)
    if aligned is None:
        aligned = default_alignment(plant, corner=np.arange(n) < m)  # jumps at the x_- corners only
    phases = []
    for k in range(p_):
        if aligned[k] is not None:
            T = minus[int(aligned[k])].transit
            phi = float(np.ceil(T / dt - 1e-9) * dt - T)
            phases.append(phi if phi > 1e-6 * dt else 0.0)
        else:
            phases.append(0.0)
    plus = [characteristic_grid(speed[m + k], inflow_at_one=False, dt=dt, phase=min(phases[k], np.nextafter(dt, 0.0)))
            for k in range(p_)]
    grids = tuple(minus + plus)
    offsets = np.concatenate([[0], np.cumsum([g.size for g in grids])])
    Nx = int(offsets[-1])
    inflow = np.array([offsets[j] for j in range(n)])  # node s = 0
    outflow = np.array([offsets[j + 1] - 1 for j in range(n)])  # node s = T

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
    G_local = Gmat.copy()
    low_rank: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    for name, volterra in (("G1_4", True), ("G1_5", False)):
        if plant.has(name):
            Kz = plant.block(name)(zw[:, None], zw[None, :])
            for j in range(n):
                for i in range(m):
                    W = gw.volterra(zw, Kz[:, :, j, i]) if volterra else Kz[:, :, j, i] * gw.weights[None, :]
                    Gmat[j * sw:(j + 1) * sw, i * sw:(i + 1) * sw] += W
                    factors = _low_rank(Kz[:, :, j, i]) if volterra else None
                    if factors is None:
                        G_local[j * sw:(j + 1) * sw, i * sw:(i + 1) * sw] += W
                    elif factors[0].shape[1]:
                        low_rank.append((j, i, *factors))
    Eg_rows = []
    for j, g in enumerate(grids):
        E = gw.interpolation(g.z).tocoo()
        Eg_rows.append((offsets[j] + E.row, j * sw + E.col, E.data))
    Eg = sp.csr_matrix(
        (np.concatenate([r[2] for r in Eg_rows]), (np.concatenate([r[0] for r in Eg_rows]),
                                                   np.concatenate([r[1] for r in Eg_rows]))),
        shape=(Nx, n * sw),
    )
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

    # one step along the characteristics: x^{n+1} = P0 x^n + F0 f^n + F1 f^{n+1} + Cw0 w^n + Cw w^{n+1}
    P0, F0, F1 = (sp.lil_matrix((Nx, Nx)) for _ in range(3))
    half = 0.5 * dt
    for j, g in enumerate(grids):
        o = offsets[j]
        first = 1 if g.head is None else 2
        last = g.size - 1 if g.foot is None else g.size - 2
        for k in range(first, last + 1):  # lattice nodes: an exact shift, trapezoidal sources
            P0[o + k, o + k - 1] = 1.0
            F0[o + k, o + k - 1] = half
            F1[o + k, o + k] = half
        if g.foot is not None:  # the outflow node: from the foot s = T - dt, interpolated
            kf, th_f = g.foot
            r = o + g.size - 1
            for c, wt in ((o + kf, 1.0 - th_f), (o + kf + 1, th_f)):
                P0[r, c] += wt
                F0[r, c] += half * wt
            F1[r, r] = half
    Cw0 = sp.lil_matrix((Nx, Nw))
    Cw = sp.lil_matrix((Nx, Nw))
    G2w = None
    for k in range(p_):
        g = grids[m + k]
        if g.head is None:
            continue
        # head node s = phi of x_+ component k at t + dt: from the inflow z = 0 at tau = t + dt - phi,
        # x_k(0, tau) = (Q_+ x_-(0, tau))_k + G_2[w](tau) (Bcp), each x_i(0, tau) from its node at
        # s = T_i - (dt - phi) at time t (a lattice node for the aligned component); the sources
        # by the trapezoidal rule on both pieces, their values at (0, tau) and G_2[w](tau)
        # linearly interpolated in time between the inflow/outflow nodes at t and t + dt
        r = offsets[m + k] + g.head
        phi = g.phase
        a, b, om = dt - phi, phi, phi / dt
        F1[r, r] += 0.5 * b
        F1[r, inflow[m + k]] += 0.5 * b * (1.0 - om)
        F0[r, inflow[m + k]] += 0.5 * b * om
        for i in range(m):
            q = float(plant.Qplus[k, i])
            if q == 0.0:
                continue
            gi = grids[i]
            ki, thi = gi.interpolation(gi.transit - a)
            for c, wt in ((offsets[i] + ki, 1.0 - thi), (offsets[i] + ki + 1, thi)):
                P0[r, c] += q * wt
                F0[r, c] += q * 0.5 * a * wt
            F0[r, outflow[i]] += q * 0.5 * a * om
            F1[r, outflow[i]] += q * 0.5 * a * (1.0 - om)
        if G2w is None:
            G2w = w_functional("G2", p_)
        Cw0[r, :] = om * G2w[k]
        Cw[r, :] = (1.0 - om) * G2w[k]
    P0, F0, F1 = (sp.csr_matrix(M_) for M_ in (P0, F0, F1))

    # ------------------------------------------------------------ boundary conditions
    xm0 = outflow[:m]  # x_-(0)
    xp1 = outflow[m:]  # x_+(1)
    xm1 = inflow[:m]
    xp0 = inflow[m:]
    Hx = sp.lil_matrix(sp.identity(Nx) - F1 @ Amat)
    Bu = sp.lil_matrix((Nx, m))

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
        Gmat=Gmat, G_local=G_local, volterra=tuple(low_rank), Eg=Eg, P0=P0, F0=F0, F1=F1, Cw0=sp.csr_matrix(Cw0), Hx=sp.csr_matrix(Hx), Cw=sp.csr_matrix(Cw),
        Bu=sp.csr_matrix(Bu),
        Hb=sp.csr_matrix(Hb), weights_w=th_w, weights_x=weights_x, inflow_minus=xm1, outflow_minus=xm0,
        input_rows=input_rows, feedback_x=feedback_x, aligned=tuple(aligned),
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
    factor_w = spla.splu(Sw_mat, permc_spec="COLAMD")
    lu_w = factor_w.solve
    nb = sys_.Bw.shape[1]
    Bd = sys_.Bw.toarray()
    Sw = np.column_stack([lu_w(c * dt * Bd[:, k]) for k in range(nb)]) if nb else np.zeros((sys_.n_w_total, 0))
    GSw = sys_.Eg @ (sys_.Gmat @ Sw)
    rhs = sys_.F1 @ GSw + sys_.Cw @ Sw
    XS = np.column_stack([lu_x(rhs[:, k]) for k in range(nb)])
    Hb = sys_.Hb.toarray()
    Minv = np.linalg.inv(np.eye(nb) - Hb @ XS)
    return _Coupling(lu_w=lu_w, factor_w=factor_w, c=c, Sw=Sw, GSw=GSw, XS=XS, Minv=Minv)


@dataclass(frozen=True, kw_only=True)
class _Triangular:
    """The factors of a SuperLU object as plain arrays for :func:`_lu_solve`: P_r A P_c = L U."""

    Lp: np.ndarray
    Li: np.ndarray
    Lx: np.ndarray
    Ld: np.ndarray
    Up: np.ndarray
    Ui: np.ndarray
    Ux: np.ndarray
    Ud: np.ndarray
    perm_r: np.ndarray
    perm_c: np.ndarray

    @classmethod
    def of(cls, lu: spla.SuperLU) -> _Triangular:
        L, U = sp.csc_matrix(lu.L), sp.csc_matrix(lu.U)
        L.sort_indices()
        U.sort_indices()
        return cls(Lp=L.indptr.astype(np.int64), Li=L.indices.astype(np.int64), Lx=L.data.astype(float),
                   Ld=L.diagonal().astype(float), Up=U.indptr.astype(np.int64), Ui=U.indices.astype(np.int64),
                   Ux=U.data.astype(float), Ud=U.diagonal().astype(float), perm_r=lu.perm_r.astype(np.int64),
                   perm_c=lu.perm_c.astype(np.int64))

    def args(self) -> tuple[np.ndarray, ...]:
        return (self.Lp, self.Li, self.Lx, self.Ld, self.Up, self.Ui, self.Ux, self.Ud, self.perm_r, self.perm_c)


@njit(cache=True)
def _lu_solve(Lp, Li, Lx, Ld, Up, Ui, Ux, Ud, perm_r, perm_c, b, work, out):  # pragma: no cover
    """out = A^{-1} b from the SuperLU factors (A = P_r^T L U P_c^T): two sparse triangular solves."""
    n = b.shape[0]
    for j in range(n):
        work[perm_r[j]] = b[j]
    for j in range(n):  # L (CSC, lower)
        yj = work[j] / Ld[j]
        work[j] = yj
        if yj != 0.0:
            for p in range(Lp[j], Lp[j + 1]):
                i = Li[p]
                if i > j:
                    work[i] -= Lx[p] * yj
    for j in range(n - 1, -1, -1):  # U (CSC, upper)
        yj = work[j] / Ud[j]
        work[j] = yj
        if yj != 0.0:
            for p in range(Up[j], Up[j + 1]):
                i = Ui[p]
                if i < j:
                    work[i] -= Ux[p] * yj
    for i in range(n):
        out[i] = work[perm_c[i]]


@njit(cache=True)
def _csr_matvec(indptr, indices, data, x, out):  # pragma: no cover
    for r in range(out.shape[0]):
        acc = 0.0
        for p in range(indptr[r], indptr[r + 1]):
            acc += data[p] * x[indices[p]]
        out[r] = acc


@njit(cache=True)
def _volterra_apply(vb_rows, vb_cols, vb_start, U, V, h, sw, w, out):  # pragma: no cover
    """out[j-block] += sum_r U_r(z) int_0^z V_r w_i (cumulative trapezoidal rule on the nodes: the
    weights of :meth:`~backstepping.grids.UniformGrid.volterra` at the nodes) for every low-rank
    Volterra block (j, i) of G_1^4."""
    for b in range(vb_rows.shape[0]):
        jo = vb_rows[b] * sw
        io = vb_cols[b] * sw
        for r in range(vb_start[b], vb_start[b + 1]):
            acc = 0.0
            y_prev = V[0, r] * w[io]
            for k in range(1, sw):
                y = V[k, r] * w[io + k]
                acc += 0.5 * h * (y_prev + y)
                out[jo + k] += U[k, r] * acc
                y_prev = y


@njit(cache=True)
def _advance(n_steps, bdf, first_step, w, w_prev, X, Gw, mass,  # pragma: no cover
             wLp, wLi, wLx, wLd, wUp, wUi, wUx, wUd, wpr, wpc,
             Gp, Gi, Gx, vb_rows, vb_cols, vb_start, VU, VV, hw, sw, GSw, Rp, Ri, Rx, u_rows, u_steps,
             xLp, xLi, xLx, xLd, xUp, xUi, xUx, xUd, xpr, xpc,
             Z, C, Wx, mhp, mhi, mhx, Sw, XS):
    """``n_steps`` steps of :func:`simulate_characteristics` (its loop body, compiled), in place
    on (w, w_prev, X, Gw = G_1[w] at the parabolic nodes); the BDF1 history for ``bdf`` False.
    ``u_steps[first_step + s]``: the input at the new time of step s (rows ``u_rows``)."""
    nw = w.shape[0]
    nx = X.shape[0]
    ng = Gw.shape[0]
    nb = Sw.shape[1]
    k = Wx.shape[0]
    hist = np.empty(nw)
    wp = np.empty(nw)
    work_w = np.empty(nw)
    gp = np.empty(ng)
    v = np.empty(nx + 2 * ng + 2 * nw)
    rhs = np.empty(nx)
    xp = np.empty(nx)
    work_x = np.empty(nx)
    beta = np.empty(nb)
    c1 = np.empty(k)
    c2 = np.empty(k)
    for s in range(n_steps):
        if bdf:
            for i in range(nw):
                hist[i] = mass[i] * ((4.0 * w[i] - w_prev[i]) / 3.0)
        else:
            for i in range(nw):
                hist[i] = mass[i] * w[i]
        _lu_solve(wLp, wLi, wLx, wLd, wUp, wUi, wUx, wUd, wpr, wpc, hist, work_w, wp)
        _csr_matvec(Gp, Gi, Gx, wp, gp)
        _volterra_apply(vb_rows, vb_cols, vb_start, VU, VV, hw, sw, wp, gp)
        v[:nx] = X
        v[nx:nx + ng] = Gw
        v[nx + ng:nx + 2 * ng] = gp
        v[nx + 2 * ng:nx + 2 * ng + nw] = wp
        v[nx + 2 * ng + nw:] = w
        _csr_matvec(Rp, Ri, Rx, v, rhs)
        for i in range(u_rows.shape[0]):
            rhs[u_rows[i]] += u_steps[first_step + s, i]
        _lu_solve(xLp, xLi, xLx, xLd, xUp, xUi, xUx, xUd, xpr, xpc, rhs, work_x, xp)
        if k:
            for a in range(k):
                acc = 0.0
                for i in range(nx):
                    acc += Wx[a, i] * xp[i]
                c1[a] = acc
            for a in range(k):
                acc = 0.0
                for b in range(k):
                    acc += C[a, b] * c1[b]
                c2[a] = acc
            for i in range(nx):
                acc = 0.0
                for a in range(k):
                    acc += Z[i, a] * c2[a]
                xp[i] += acc
        _csr_matvec(mhp, mhi, mhx, xp, beta)
        for i in range(nw):
            acc = wp[i]
            for a in range(nb):
                acc += Sw[i, a] * beta[a]
            w_prev[i] = w[i]
            w[i] = acc
        for i in range(nx):
            acc = xp[i]
            for a in range(nb):
                acc += XS[i, a] * beta[a]
            X[i] = acc
        for i in range(ng):
            acc = gp[i]
            for a in range(nb):
                acc += GSw[i, a] * beta[a]
            Gw[i] = acc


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
    compiled: bool = True,
) -> CharacteristicRun:
    """Integrate (plant) (open loop with input u, or closed by the state feedback (sff1), (sfb2)
    with ``k_w``, ``k_x``) from its initial state over [0, t_end] by characteristics + BDF2.

    One step: w_p = BDF2 history solve with beta = 0; x_p from the trapezoidal rule along the
    characteristics with w^{n+1} = w_p; beta = (I - H_b X_S)^{-1} H_b x_p; then w = w_p + S_w beta,
    x = x_p + X_S beta.  At t = 0 the inflow nodes take the value of their boundary condition (the
    characteristic from the corner carries it); the algebraic w(1) is made consistent likewise.
    ``compiled``: the step loop compiled by numba (:func:`_advance`, same arithmetic as the numpy
    loop of ``compiled=False`` up to rounding; about 0.2 ms per step less Python overhead).
    """
    if t_end <= 0:
        raise ValueError("t_end must be positive")
    n_int, per_out, h = _steps(t_end=t_end, dt=dt, n_out=n_out)
    m = plant.n_minus

    def uu(t: float) -> np.ndarray:
        return np.zeros(m) if u is None else np.asarray(u(t), dtype=float).reshape(m)

    # consistent initial state: the boundary conditions at t = 0 (beta, then the inflow nodes).
    # Where the initial data violate a boundary condition at an inflow corner, a jump leaves it
    # along the characteristic through the corner node: that node carries the mean of the two
    # one-sided values (so the piecewise-linear representation centres the jump on its
    # characteristic: second order for every integral over it); the output at t = 0 is the given
    # initial state.  A corner jump: the given data violate the BC by more than 1e-3 of the
    # state's size (compatible data leave the discrete BC's quadrature residual, O(h^2); a jump
    # below the threshold would cost at most h 1e-6 / 8 of the norm).  The x_+ lattices are then
    # aligned with the jumps (:func:`default_alignment`); a system assembled for another alignment
    # is assembled again.
    sys_ = characteristic_system(plant, dt=h, n_w=n_w, k_w=k_w, k_x=k_x)
    for attempt in range(3):
        gw = sys_.grid_w
        inflow = sys_.offsets[:-1]
        w = plant.initial_w(gw.nodes).reshape(-1).astype(float)
        X_given = np.concatenate([plant.initial_x(g.z)[j] for j, g in enumerate(sys_.grids)]).astype(float)
        X_cons, w = _consistent(sys_, X_given, w, uu(0.0))
        scale = max(float(np.abs(X_cons).max()), float(np.abs(X_given).max()), 1e-300)
        corner = np.abs(X_cons[inflow] - X_given[inflow]) > 1e-3 * scale
        aligned = default_alignment(plant, corner=corner)
        if aligned == sys_.aligned or attempt == 2:
            break
        sys_ = characteristic_system(plant, dt=h, n_w=n_w, k_w=k_w, k_x=k_x, aligned=aligned)
    factors = sys_.factors()
    lu_x = sys_.solver(factors=factors)
    with np.errstate(under="ignore"):
        first = _coupling(sys_, lu_x, 1.0)
        bdf2 = _coupling(sys_, lu_x, 2.0 / 3.0)
    X_out0 = X_cons.copy()
    X_out0[inflow] = X_given[inflow]
    X = X_cons.copy()
    X[inflow] = 0.5 * (X[inflow] + X_given[inflow])
    t_out = np.linspace(0.0, t_end, n_int + 1)
    W_out = np.empty((n_int + 1, w.size))
    X_out = np.empty((n_int + 1, X.size))
    W_out[0], X_out[0] = w, X_out0
    MH = [cp.Minv @ sys_.Hb.toarray() for cp in (first, bdf2)]
    total = n_int * per_out
    if compiled:
        _compiled_loop(sys_, first=first, bdf2=bdf2, MH=MH, w=w, X=X, W_out=W_out, X_out=X_out, per_out=per_out,
                       factors=factors, u_steps=np.array([uu(k * h) for k in range(1, total + 1)]).reshape(total, m)
                       if u is not None else np.zeros((total, m)), progress=progress)
    else:
        _numpy_loop(sys_, first=first, bdf2=bdf2, MH=MH, w=w, X=X, W_out=W_out, X_out=X_out, per_out=per_out,
                    factors=factors, uu=uu if u is not None else None, h=h, progress=progress)
    if sys_.input_rows is not None:
        X_in = X_out.copy()
        X_in[0] = X_cons  # u(0): the feedback acting at t = 0+ (the consistent inflow values)
        u_out = np.asarray((sys_.input_rows @ np.concatenate([W_out, X_in], axis=1).T).T)
    else:
        u_out = np.array([uu(t) for t in t_out])
    jumps = jump_nodes(sys_, t=t_out, corner=corner)
    jumps[0] = False  # the output at t = 0 is the given (smooth) initial state
    return CharacteristicRun(system=sys_, t=t_out, w=W_out, X=X_out, u=u_out,
                             norm=sys_.norm(W_out, X_out, jumps=jumps),
                             dt=h, steps=total)


def _numpy_loop(sys_: CharacteristicSystem, *, first: _Coupling, bdf2: _Coupling, MH: list[np.ndarray], w: np.ndarray,
                X: np.ndarray, W_out: np.ndarray, X_out: np.ndarray, per_out: int,
                factors: tuple[spla.SuperLU, np.ndarray, np.ndarray, np.ndarray],
                uu: Callable[[float], np.ndarray] | None, h: float, progress: Callable[[float], None] | None) -> None:
    """The step loop of :func:`simulate_characteristics` in numpy (the readable reference)."""
    lu_x = sys_.solver(factors=factors)
    rhs_op = _rhs_operator(sys_)
    mass = sys_.Mw.diagonal()
    Gmat, Bu = sys_.Gmat, sys_.Bu
    w_prev = w
    step = 0
    n_int = W_out.shape[0] - 1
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
                rhs = rhs_op @ np.concatenate((X, g, wp, w))
                if uu is not None:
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


def _compiled_loop(sys_: CharacteristicSystem, *, first: _Coupling, bdf2: _Coupling, MH: list[np.ndarray],
                   w: np.ndarray, X: np.ndarray, W_out: np.ndarray, X_out: np.ndarray, per_out: int,
                   factors: tuple[spla.SuperLU, np.ndarray, np.ndarray, np.ndarray], u_steps: np.ndarray,
                   progress: Callable[[float], None] | None) -> None:
    """The step loop of :func:`simulate_characteristics` by :func:`_advance`: one call per output
    interval (the first step, BDF1, alone)."""
    # the (nested) right side of one step: the operator of _numpy_loop on (x, G w^n, G w_p, w_p, w^n)
    rhs_op = _rhs_operator(sys_)
    lu_x, Z, C, Wx = factors
    tx = _Triangular.of(lu_x).args()
    G = sp.csr_matrix(sys_.G_local)
    G.eliminate_zeros()
    vb = sys_.volterra
    sw = sys_.grid_w.size
    rank_start = np.concatenate([[0], np.cumsum([b[2].shape[1] for b in vb])]).astype(np.int64)
    VU = np.ascontiguousarray(np.concatenate([b[2] for b in vb], axis=1)) if vb else np.zeros((sw, 0))
    VV = np.ascontiguousarray(np.concatenate([b[3] for b in vb], axis=1)) if vb else np.zeros((sw, 0))
    Gargs = (G.indptr.astype(np.int64), G.indices.astype(np.int64), G.data.astype(float),
             np.array([b[0] for b in vb], dtype=np.int64), np.array([b[1] for b in vb], dtype=np.int64), rank_start,
             VU, VV, float(sys_.grid_w.h), int(sw))
    Rargs = _csr_args(rhs_op)
    mass = sys_.Mw.diagonal().astype(float)
    u_rows = sys_.inflow_minus.astype(np.int64)
    variants = []
    for cp, mh in ((first, MH[0]), (bdf2, MH[1])):
        nb = cp.Sw.shape[1]
        variants.append((_Triangular.of(cp.factor_w).args(), np.ascontiguousarray(sys_.Gmat @ cp.Sw).reshape(-1, nb),
                         _csr_args(mh.reshape(nb, -1)), np.ascontiguousarray(cp.Sw),
                         np.ascontiguousarray(cp.XS).reshape(-1, nb)))
    w = np.array(w, dtype=float)
    w_prev = w.copy()
    X = np.array(X, dtype=float)
    Gw = sys_.Gmat @ w
    Z, C, Wx = (np.ascontiguousarray(a, dtype=float) for a in (Z, C, Wx))
    u_steps = np.ascontiguousarray(u_steps, dtype=float)
    step = 0
    n_int = W_out.shape[0] - 1
    total = n_int * per_out

    def advance(n: int, v: int) -> None:
        tw, GSw, mh, Sw, XS = variants[v]
        _advance(n, v == 1, step, w, w_prev, X, Gw, mass, *tw, *Gargs, GSw, *Rargs, u_rows, u_steps, *tx,
                 Z, C, Wx, *mh, Sw, XS)

    for k in range(1, n_int + 1):
        n = per_out
        if step == 0:
            advance(1, 0)
            step, n = 1, per_out - 1
        if n:
            advance(n, 1)
            step += n
        W_out[k], X_out[k] = w, X
        if progress is not None:
            progress(step / total)


def _csr_args(M: np.ndarray | sp.spmatrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indptr, indices, data) of M without its exact zeros, for :func:`_csr_matvec`."""
    S = sp.csr_matrix(M)
    S.eliminate_zeros()
    return S.indptr.astype(np.int64), S.indices.astype(np.int64), S.data.astype(float)


def _rhs_operator(sys_: CharacteristicSystem) -> sp.csr_matrix:
    """The right side of one step as ONE sparse operator on v = (x^n, G_1[w^n], G_1[w_p], w_p, w^n)
    (G_1[w] at the parabolic nodes): (P0 + F0 A) x^n + F0 G_1[w^n] + F1 G_1[w_p] + C_w w_p + C_w0 w^n."""
    S1 = sys_.P0 + sys_.F0 @ sys_.Amat
    SE = sys_.F0 @ sys_.Eg
    ME = sys_.F1 @ sys_.Eg
    return sp.csr_matrix(sp.hstack([S1, SE, ME, sys_.Cw, sys_.Cw0]).tocsr())


def jump_lines(sys_: CharacteristicSystem, *, corner: np.ndarray) -> list[tuple[int, float]]:
    """The known jump lines (component j, launch time t0; the line is s_j = t - t0): from the inflow
    corner of every component j with ``corner[j]`` (length n, or n_- for the x_- corners only),
    and the reflections at z = 0 at t0 = T_i of those of x_- into the x_+ components k with
    Q_+[k, i] != 0 (Bcp)."""
    plant = sys_.plant
    m = plant.n_minus
    corner = np.asarray(corner, dtype=bool)
    lines: list[tuple[int, float]] = []
    for j in np.nonzero(corner)[0]:
        lines.append((int(j), 0.0))
        if j < m:
            for k in range(plant.n_plus):
                if plant.Qplus[k, j] != 0.0:
                    lines.append((m + k, sys_.grids[j].transit))
    return lines


def jump_nodes(sys_: CharacteristicSystem, *, t: np.ndarray, corner: np.ndarray) -> np.ndarray:
    """(nt, Nx) booleans: the nodes on which a jump line sits at the times ``t``.

    The jump lines are known (:func:`jump_lines`): one leaves the inflow corner of every component
    j with ``corner[j]`` (the initial data violate its boundary condition there) along s = t, and
    one of x_- is reflected at z = 0 at t = T_i into every x_+ component k with Q_+[k, i] != 0
    (Bcp), along s = t - T_i.  A line sits on a node where its travel time is a node's (to 1e-6
    dt): always on the lattice of x_-, and in x_+ on the lattice aligned with i, or (phase 0) on
    the one that starts at its own corner jump (:func:`default_alignment`)."""
    dt = sys_.dt
    out = np.zeros((np.size(t), sys_.n_x_total), dtype=bool)
    for j, t0 in jump_lines(sys_, corner=corner):
        g = sys_.grids[j]
        pos = np.asarray(t, dtype=float) - t0
        k = np.clip(np.searchsorted(g.s, pos), 0, g.size - 1)
        for km in (k, np.maximum(k - 1, 0)):
            hit = np.abs(g.s[km] - pos) < 1e-6 * dt
            out[np.nonzero(hit)[0], sys_.offsets[j] + km[hit]] = True
    return out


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
