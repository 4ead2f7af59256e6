"""The observer (obs) and the observer-based compensator of Section V, as simulations.

The observer (obs) of a plant in strict feedforward form (Definition 2) is discretised by the *same*
matrices as the plant (:class:`~.system.DiscretePlant`), plus the output injection of the
innovation nu = y - x_hat_-(0) = C (X - X_hat):

    M X_hat' = A X_hat + B u + ell nu + ell_M nu'                                       (obs)

``ell`` (:func:`observer_injection`) is the column map of the gains, row by row:

* parabolic nodes 0 <= k < n_w: L_w(z) nu as the P1-FEM load of the lumped scheme,
  int L_w phi_k / int phi_k (exact product integration of the gain against the hat functions,
  :func:`.feedback.hat_moments`), i.e. exactly how a distributed source enters a lumped FEM row;
* the Robin row (node 0) also gets L_0 nu, in the form of the row's Robin data: -2 theta_i(0) / h L_0;
* the Dirichlet row (node n_w) is 0 = -w_hat(1) + H_3[x_hat] + L_1 nu, so it gets L_1;
* hyperbolic differential nodes: L(z) nu at the FD nodes, with the bounded part at the node (as
  A(z) x enters) and the singular part L_singular z^{-1/2} as the FD form of a cell average: the
  component's own upwind-biased stencil D_j applied to the exact antiderivative 2 z^{1/2}
  (:func:`hyperbolic_gain_nodal`).  The singular injection makes the error profile ~ z^{1/2}
  near z = 0, and this choice differentiates the injected profile with the same stencil as the
  transport term, so nothing of size h^{-1/2} is left at the first nodes.  Plain cell averages of
  z^{-1/2} (hat-weighted or over the dual cell [z_k - h/2, z_k + h/2]; :func:`singular_cell_averages`)
  integrate z^{-1/2} exactly with the trapezoidal weights, but measured on a manufactured case
  they make the scheme converge at order 1/2 only; the stencil form converges at order 2
  (``tests/simulate/test_observer.py``);
* the inflow rows of x_+(0) are 0 = -x_hat_+(0) + Q_+ x_hat_-(0) + Q_+ nu (x_hat_+(0) = Q_+ y), so
  they get Q_+ and e_+(0) = 0 holds exactly;
* the actuated rows x_hat_-(1) = Q_- x_hat_+(1) + G_3^2 w_hat'(1) + u use the observer's own
  consistent flux (see :mod:`.parabolic`),
  w_hat'(1) = (w_n - w_{n-1}) / h + (h / 2) theta(1)^{-1} (w_hat_n' - (F w_hat + H_1[x_hat] + L_w nu)(1)),
  with w_hat_n = H_3[x_hat] + L_1 nu: the injection contributes -c L_w-load(1) nu to ``ell`` and
  c L_1 nu' to the mass term ``ell_M`` (:func:`observer_injection_mass`), c = h / (2 theta(1)).

Subtracting from the plant M X' = A X + B u gives the discrete error system (obse) exactly:
(M + ell_M C) E' = (A - ell C) E (:func:`observer_error_system`).

**How it is simulated.**  Plant and observer are one DAE (block matrices,
:func:`observer_loop_matrices`), in one of two coordinate systems:

* ``coordinates="error"`` (default): Z = (X, E), the plant and the error system (obse) side by side,
  X_hat = X - E for the output.  The error is then resolved to its own rounding however large
  the plant state is.  This matters: the open loop of example 2 is not bounded to the right (on
  the 32/128 grid ||X|| grows like e^{15 t}, faster on finer grids) while the designed observer's
  error (mu_o = 6) decays like e^{-8.3 t}; the difference X - X_hat of two integrated states
  cannot fall below eps ||X||, and measured it stalls at ~1e-5 near t = 1.5 and then grows with
  ||X|| (2e6 at t = 3, against 4e-11 in error coordinates).
* ``coordinates="estimate"``: Z = (X, X_hat), the observer exactly as (obs) is written, driven by
  y = C X and u; E = X - X_hat is a computed difference.  The tests use it to show that an
  observer started at the true state keeps E = 0 and that its error is the error system's.

The compensator (:func:`compensator_loop_matrices`) feeds
u = int k_w w_hat + int k_x x_hat - G_3[w_hat] - Q_- x_hat_+(1) (state feedback (sff1), (sfb2)
on the estimates) back.  With G_3[w_hat] = G_3^2 w_hat'(1) (Definition 2) the actuated boundary
conditions become, exactly,

    plant:     x_-(1) = Q_- e_+(1) + G_3^2 e_w'(1) + K X_hat,
    observer:  x_hat_-(1) = K X_hat          (error: e_-(1) = Q_- e_+(1) + G_3^2 e_w'(1), as in (obse)),

where e_w'(1) is the plant's consistent flux minus the observer's (its mass term written
through the time derivatives of the differential unknowns x_-(0), x_hat_-(0), as the plant's own
G_3^2 flux in :mod:`.system`), and K X_hat = int k_w w_hat + int k_x x_hat
(:func:`.feedback.feedback_matrix`).

**Initial states.**  The plant starts from the plant file's initial state, the observer from
(w_hat0, x_hat0) (zero by default); both are made consistent in (X, E) coordinates whichever
coordinates are integrated (:func:`_initial_state`).  Mode ``observer`` projects only the purely
algebraic rows (of the plant, as :func:`.loop.simulate_open_loop`, and of the error system);
mode ``compensator`` also solves the actuated rows, whose mass term involves only x_-(0)',
e_-(0)' (explicit in their ODE rows), so that t = 0 is consistent as in
:func:`.loop.simulate_state_feedback` (where these rows are purely algebraic).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp

from ..grids import UniformGrid
from ..plant import Plant, PlantError
from .feedback import GainFunction, feedback_matrix, hat_moments
from .integrate import IntegrationResult, consistent_initial_state, integrate_dae, pure_algebraic_rows
from .loop import SimulationOptions, SimulationResult, _default_dt
from .system import DiscretePlant, discretise

__all__ = [
    "ObserverGains",
    "zero_observer_gains",
    "require_strict_feedforward",
    "require_compensator_form",
    "singular_cell_averages",
    "parabolic_gain_load",
    "singular_antiderivative",
    "hyperbolic_gain_nodal",
    "parabolic_injection",
    "hyperbolic_injection",
    "flux_injection",
    "observer_injection",
    "observer_injection_mass",
    "observer_error_system",
    "observer_loop_matrices",
    "COORDINATES",
    "compensator_input",
    "compensator_loop_matrices",
    "integrate_cascade",
    "simulate_observer",
    "simulate_compensator",
]

#: An initial estimate: nodal values ((n_-, N_w+1) or (n, N_x+1)), or a function of z returning
#: them (like :meth:`~backstepping.plant.Plant.initial_w`), or None for zero.
InitialEstimate = np.ndarray | Callable[[np.ndarray], np.ndarray] | None

#: The coordinates of the joint DAE (see the module docstring).
Coordinates = Literal["error", "estimate"]


@dataclass(frozen=True)
class ObserverGains:
    """Output injection gains of the observer (obs): L_w(z), L_0, L_1, L(z)."""

    L_w: GainFunction  # (n_-, n_-) as function of z, bounded (P1 on its abscissa)
    L_0: np.ndarray  # (n_-, n_-)
    L_1: np.ndarray  # (n_-, n_-)
    L: GainFunction  # (n, n_-) bounded part, function of z
    #: (n, n_-): L(z) = L.bounded(z) + L_singular * z**-0.5 (singular at z = 0)
    L_singular: np.ndarray | None = None
    #: further singular terms of L: (b, c) adds c (z - b)^{-1/2} for z > b (interior points where a
    #: non-diagonal G_3^2 makes Gamma-bar_0 singular off the diagonal)
    L_singular_points: tuple[tuple[float, np.ndarray], ...] = ()


def zero_observer_gains(plant: Plant) -> ObserverGains:
    """Gains that inject nothing (the observer is then a copy of the plant driven by u and Q_+ y)."""
    m, n = plant.n_minus, plant.n
    z = np.array([0.0, 1.0])
    return ObserverGains(
        L_w=GainFunction(z, np.zeros((2, m, m))),
        L_0=np.zeros((m, m)),
        L_1=np.zeros((m, m)),
        L=GainFunction(z, np.zeros((2, n, m))),
    )


# --------------------------------------------------------------------------- forms
def _refuse(report, what: str) -> None:  # type: ignore[no-untyped-def]
    """Raise a PlantError naming the first failing block of a FormReport (nothing if it holds)."""
    if report:
        return
    block = report.failures[0].replace("det ", "").split()[0]
    raise PlantError(f"{what}; it fails: {report.reason()}", key=f"coupling.{block}")


def require_strict_feedforward(plant: Plant) -> None:
    """Refuse a plant that is not in strict feedforward form (Definition 2), naming the failing condition.

    The observer (obs) has no G_1[w_hat], G_2[w_hat], G_3^1, G_3^3 terms; its error system (obse)
    closes only where these vanish, and needs det G_3^2 != 0 (full sensing)."""
    _refuse(plant.strict_feedforward(), "the observer (obs) needs the strict feedforward form (Definition 2)")


def require_compensator_form(plant: Plant) -> None:
    """Refuse a plant that violates Assumption 3 (strict feedback and strict feedforward form)."""
    _refuse(plant.compensator_form(), "the observer-based compensator needs Assumption 3")


def _check_gains(disc: DiscretePlant, gains: ObserverGains) -> None:
    m, n = disc.m, disc.n
    for name, value, shape in (
        ("L_0", gains.L_0, (m, m)),
        ("L_1", gains.L_1, (m, m)),
        ("L_w", gains.L_w.values[0], (m, m)),
        ("L", gains.L.values[0], (n, m)),
        *((("L_singular", gains.L_singular, (n, m)),) if gains.L_singular is not None else ()),
    ):
        if np.shape(value) != shape:
            raise ValueError(f"observer gain {name} must be {shape[0]} x {shape[1]}, is {np.shape(value)}")


# ----------------------------------------------------------------------- injection
_GX2 = np.array([-1.0, 1.0]) / np.sqrt(3.0)


def singular_cell_averages(grid: UniformGrid, *, point: float, side: str, weight: str = "hat") -> np.ndarray:
    """Weighted cell averages of the singular function f = |z - point|^{-1/2} at the nodes of ``grid``.

    ``side`` is ``"right"`` for f(z) = (z - point)^{-1/2} [z > point] (e.g. z^{-1/2}, point = 0)
    and ``"left"`` for (point - z)^{-1/2} [z < point].  With ``weight="hat"`` node k gets
    int f phi_k / int phi_k, phi_k the hat function (the P1-FEM load divided by the lumped mass,
    as :func:`parabolic_gain_load` treats a singular part of L_w); with ``weight="box"`` the plain
    average over the dual cell [z_k - h/2, z_k + h/2] (clipped to [0, 1]).  Both are exact
    (substitution z = point +- s^2 and 2-point Gauss, respectively antiderivatives) and both satisfy
    sum_k weights_k avg_k = int_0^1 f, the trapezoidal weights being int phi_k = dual-cell lengths.
    The hyperbolic injection does not use them (see :func:`hyperbolic_gain_nodal`)."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', not {side!r}")
    z, h = grid.nodes, grid.h
    if weight == "box":
        lo = np.clip(z - 0.5 * h, 0.0, 1.0)
        hi = np.clip(z + 0.5 * h, 0.0, 1.0)
        if side == "right":
            def F(x: np.ndarray) -> np.ndarray:
                return 2.0 * np.sqrt(np.maximum(x - point, 0.0))
        else:
            def F(x: np.ndarray) -> np.ndarray:
                return -2.0 * np.sqrt(np.maximum(point - x, 0.0))
        return (F(hi) - F(lo)) / (hi - lo)
    if weight != "hat":
        raise ValueError(f"weight must be 'hat' or 'box', not {weight!r}")
    sign = 1.0 if side == "right" else -1.0
    knots = np.union1d(z[sign * (z - point) >= 0.0], [point])
    s = np.sort(np.sqrt(np.abs(knots - point)))  # images of the nodes under z = point + sign s^2
    sa, sb = s[:-1], s[1:]
    mid, half = 0.5 * (sa + sb), 0.5 * (sb - sa)
    pts = (mid[:, None] + half[:, None] * _GX2[None, :]).ravel()
    wts = np.repeat(2.0 * half, 2)  # f dz = 2 ds; phi_k(point + sign s^2) is quadratic in s per piece
    E = grid.interpolation(point + sign * pts**2)
    moments = np.asarray(E.multiply(wts[:, None]).sum(axis=0)).ravel()
    return moments / grid.weights


def parabolic_gain_load(gain: GainFunction, *, grid: UniformGrid) -> np.ndarray:
    """The distributed gain L_w(z) of (parasyso) on the lumped P1-FEM grid: (n+1, rows, cols).

    Node k gets int L_w phi_k / int phi_k (the consistent load divided by the lumped mass; the
    integral is exact for the P1 gain and its singular parts, :func:`.feedback.hat_moments`), so
    that sum_k weights_k value_k = int_0^1 L_w exactly."""
    return hat_moments(gain, grid) / grid.weights[:, None, None]


def singular_antiderivative(z: np.ndarray, *, point: float, side: str) -> np.ndarray:
    """An antiderivative F of f = |z - point|^{-1/2} on one side of ``point`` (zero on the other):
    2 (z - point)^{1/2} for ``side="right"``, -2 (point - z)^{1/2} for ``side="left"``."""
    z = np.asarray(z, dtype=float)
    if side == "right":
        return 2.0 * np.sqrt(np.maximum(z - point, 0.0))
    if side == "left":
        return -2.0 * np.sqrt(np.maximum(point - z, 0.0))
    raise ValueError(f"side must be 'left' or 'right', not {side!r}")


def p1_antiderivative(gain: GainFunction, x: np.ndarray) -> np.ndarray:
    """int_0^x k(s) ds of the P1 (bounded) part of ``gain`` at the points x, exactly (jumps,
    represented by two abscissae a rounding error apart, included): (len(x), rows, cols)."""
    za = np.asarray(gain.zeta, dtype=float)
    va = np.asarray(gain.values, dtype=float)
    x = np.asarray(x, dtype=float)
    cum = np.concatenate([np.zeros((1,) + va.shape[1:]), np.cumsum(0.5 * (va[1:] + va[:-1]) * np.diff(za)[:, None, None], axis=0)])
    i = np.clip(np.searchsorted(za, x, side="right") - 1, 0, za.size - 2)
    t = np.clip(x - za[i], 0.0, None)[:, None, None]
    slope = (va[i + 1] - va[i]) / np.maximum(za[i + 1] - za[i], 1e-300)[:, None, None]
    out = cum[i] + t * va[i] + 0.5 * t**2 * slope
    if za[0] > 0.0:  # constant continuation below the first abscissa
        below = x < za[0]
        out[below] = (x[below] - za[0])[:, None, None] * va[0]
    return out


def hyperbolic_gain_nodal(
    gain: GainFunction,
    *,
    grid: UniformGrid,
    singular_at_0: np.ndarray | None,
    n_minus: int,
    weights: str = "stencil",
    singular_right: tuple[tuple[float, np.ndarray], ...] = (),
) -> np.ndarray:
    """The gain L(z) of (hypsyso) at the FD nodes, row j as component j's equation sees it: (n+1, rows, cols).

    The bounded (P1) part enters at the nodes (as A(z) x does).  A singular part f (``singular_at_0``
    z^{-1/2}, and the (b - z)^{-1/2} terms the GainFunction carries) enters, with the default
    ``weights="stencil"``, as D_j F: component j's own upwind-biased difference matrix
    (:func:`.hyperbolic.upwind_derivative`) applied to the exact antiderivative F of f
    (:func:`singular_antiderivative`).  This is the finite-difference form of a cell average (for
    a two-point stencil it *is* the average over the stencil's cell), and it is consistent with
    the transport operator: the singular profile e ~ F that the injection creates near z = 0 is
    differentiated by the same stencil, so lambda D e - D F cancels exactly where lambda is
    constant.  Cell averages (``weights="hat"``: int f phi_k / int phi_k, ``"box"``: over
    [z_k - h/2, z_k + h/2], :func:`singular_cell_averages`) integrate f exactly but leave an O(h^{-1/2})
    residual at the first nodes, and the observer converges at order 1/2 only
    (``test_observer.py``).  Rows j < ``n_minus`` are x_- components (inflow at z = 1); the value
    at a component's inflow node is not used (its row holds a boundary condition)."""
    from .hyperbolic import upwind_derivative

    from .hyperbolic import upwind_derivative as _D

    if weights == "stencil":
        # the bounded part too as D_j applied to its exact antiderivative: where the P1 gain jumps
        # (L jumps where K-bar(., 0) does) pointwise samples are O(1) wrong in the cell of the jump
        # and the error depends on where the jump falls between nodes; the antiderivative form is
        # the FD analogue of the cell average there and O(h^3) where the gain is smooth
        G = p1_antiderivative(gain, grid.nodes)
        bounded = np.stack(
            [np.asarray(_D(grid.n, grid.h, inflow_at_one=j < n_minus) @ G[:, j, :]) for j in range(G.shape[1])], axis=1
        )
    else:
        bounded = GainFunction(gain.zeta, gain.values)(grid.nodes)  # (n+1, rows, cols)
    terms: list[tuple[float, str, np.ndarray]] = [(b, "left", np.asarray(c, float)) for b, c in gain.terms()]
    if singular_at_0 is not None and np.any(singular_at_0):
        terms.append((0.0, "right", np.asarray(singular_at_0, float)))
    terms += [(float(b), "right", np.asarray(c, float)) for b, c in singular_right if np.any(c)]
    L = bounded.copy()
    rows = bounded.shape[1]
    for point, side, c in terms:
        if weights == "stencil":
            F = singular_antiderivative(grid.nodes, point=point, side=side)
            for j in range(rows):
                D = upwind_derivative(grid.n, grid.h, inflow_at_one=j < n_minus)
                L[:, j, :] += (D @ F)[:, None] * c[j][None, :]
        elif weights in ("hat", "box"):
            avg = singular_cell_averages(grid, point=point, side=side, weight=weights)
            L += avg[:, None, None] * c[None]
        else:
            raise ValueError(f"weights must be 'stencil', 'hat' or 'box', not {weights!r}")
    return L


def parabolic_injection(disc: DiscretePlant, *, L_w: GainFunction, L_0: np.ndarray, L_1: np.ndarray) -> np.ndarray:
    """Rows of the parabolic nodes in ``ell``: L_w(z) in (parasyso), L_0 in the Robin row, L_1 in (parasys3o).

    Returns the (N x n_-) column map restricted to the w rows (other rows zero)."""
    m, gw = disc.m, disc.grid_w
    ell = np.zeros((disc.size, m))
    Lw = parabolic_gain_load(L_w, grid=gw)  # (Nw+1, m, m)
    th0 = disc.plant.Theta(np.array([0.0]))[0]
    for i in range(m):
        rows = disc.w_index(i)
        ell[rows[:-1]] = Lw[:-1, i, :]
        # Robin data g_0 = L_0 nu enters node 0 as -2 theta_i(0) g_0 / h (see system.py, Forcing.g0)
        ell[rows[0]] += -2.0 * th0[i] / gw.h * np.asarray(L_0, float)[i]
        # Dirichlet row: 0 = -w_hat(1) + H_3[x_hat] + L_1 nu
        ell[rows[-1]] = np.asarray(L_1, float)[i]
    return ell


def hyperbolic_injection(
    disc: DiscretePlant, *, L: GainFunction, L_singular: np.ndarray | None,
    singular_right: tuple[tuple[float, np.ndarray], ...] = (),
) -> np.ndarray:
    """Rows of the hyperbolic nodes in ``ell``: L(z) in (hypsyso) and Q_+ in x_hat_+(0) = Q_+ y (hyprfref3o).

    The bounded part of L enters at the FD nodes; every singular part (L_singular z^{-1/2}, and
    any (b - z)^{-1/2} term the GainFunction carries) as the stencil applied to its antiderivative
    (:func:`hyperbolic_gain_nodal`).  The inflow rows x_hat_-(1) get nothing here (their
    injection comes through the flux, :func:`flux_injection`)."""
    m, n, gx = disc.m, disc.n, disc.grid_x
    p = disc.plant
    ell = np.zeros((disc.size, m))
    Lx = hyperbolic_gain_nodal(L, grid=gx, singular_at_0=L_singular, n_minus=m, singular_right=singular_right)
    for j in range(n):
        rows = disc.x_index(j)
        if j < m:
            ell[rows[:-1]] = Lx[:-1, j, :]
        else:
            ell[rows[1:]] = Lx[1:, j, :]
            ell[rows[0]] = p.Qplus[j - m]
    return ell


def flux_injection(disc: DiscretePlant, *, L_w: GainFunction, L_1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The injection's part of the observer's consistent flux w_hat'(1) (see :mod:`.parabolic`):

    w_hat'(1) = flux_X X_hat + flux_M X_hat' + phi_X nu + phi_M nu',  phi_X = -c L_w-load(1),
    phi_M = c L_1, c = diag(h / (2 theta(1))): from the source L_w nu at the last node and from
    w_hat_n' = d/dt (H_3[x_hat] + L_1 nu).  Returns (phi_X, phi_M), each (n_-, n_-)."""
    gw = disc.grid_w
    c = 0.5 * gw.h / disc.plant.Theta(np.array([1.0]))[0]  # (m,)
    Lw_end = parabolic_gain_load(L_w, grid=gw)[-1]  # (m, m)
    return -c[:, None] * Lw_end, c[:, None] * np.asarray(L_1, float)


def observer_injection(disc: DiscretePlant, gains: ObserverGains) -> np.ndarray:
    """``ell`` (N x n_-): the column map of the injection of nu = y - x_hat_-(0) into the discretised (obs).

    Sum of :func:`parabolic_injection`, :func:`hyperbolic_injection` and the flux's part
    U phi_X (U = ``disc.flux_users``: how the rows use w'(1), i.e. G_3^2 in the rows x_hat_-(1))."""
    require_strict_feedforward(disc.plant)
    _check_gains(disc, gains)
    phi_X, _ = flux_injection(disc, L_w=gains.L_w, L_1=gains.L_1)
    return (
        parabolic_injection(disc, L_w=gains.L_w, L_0=gains.L_0, L_1=gains.L_1)
        + hyperbolic_injection(disc, L=gains.L, L_singular=gains.L_singular, singular_right=gains.L_singular_points)
        + np.asarray(disc.flux_users @ phi_X)
    )


def observer_injection_mass(disc: DiscretePlant, gains: ObserverGains) -> np.ndarray:
    """``ell_M`` (N x n_-): the injection of nu' (mass term of the observer's flux w_hat'(1)), U phi_M."""
    require_strict_feedforward(disc.plant)
    _check_gains(disc, gains)
    _, phi_M = flux_injection(disc, L_w=gains.L_w, L_1=gains.L_1)
    return np.asarray(disc.flux_users @ phi_M)


def observer_error_system(disc: DiscretePlant, gains: ObserverGains) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """The discretised error system (obse): (M + ell_M C) E' = (A - ell C) E, E = X - X_hat.

    Returns the pair (M_e, A_e).  Exact consequence of plant and observer sharing the matrices:
    e_+(0) = 0 (the row of x_+(0) loses Q_+ x_-(0)), e_w(1) = H_3[e] - L_1 e_-(0), etc."""
    C = disc.output_matrix()
    ell = sp.csr_matrix(observer_injection(disc, gains))
    ellM = sp.csr_matrix(observer_injection_mass(disc, gains))
    Me = (disc.M + ellM @ C).tocsr()
    Ae = (disc.A - ell @ C).tocsr()
    Me.eliminate_zeros()
    Ae.eliminate_zeros()
    return Me, Ae


# ------------------------------------------------------------------ joint systems
#: Coordinates of the joint DAE: ``"error"`` Z = (X, E) (plant and error system (obse)),
#: ``"estimate"`` Z = (X, X_hat) (plant and observer (obs) as written, driven by y and u).
COORDINATES: tuple[Coordinates, ...] = ("error", "estimate")


def _check_coordinates(coordinates: str) -> None:
    if coordinates not in COORDINATES:
        raise ValueError(f"coordinates must be one of {COORDINATES}, not {coordinates!r}")


def _to_estimate(N: int) -> sp.csr_matrix:
    """T with (X, X_hat) = T (X, E), X_hat = X - E."""
    I = sp.identity(N, format="csr")
    return sp.bmat([[I, None], [I, -I]], format="csr")


def observer_loop_matrices(
    disc: DiscretePlant, gains: ObserverGains, *, coordinates: Coordinates = "error"
) -> tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]:
    """(M_j, A_j, B_j) of plant (plant) and observer (obs) as one DAE M_j Z' = A_j Z + B_j u.

    ``coordinates="estimate"``, Z = (X, X_hat), the observer as written, driven by y = C X and u:

        [ M         0          ] Z' = [ A      0        ] Z + [ B ] u
        [ -ell_M C  M + ell_M C ]      [ ell C  A - ell C ]     [ B ]

    ``coordinates="error"``, Z = (X, E), plant and error system (obse) side by side (the same DAE
    transformed by X_hat = X - E; the error does not see u):

        [ M  0   ] Z' = [ A  0   ] Z + [ B ] u
        [ 0  M_e ]      [ 0  A_e ]     [ 0 ]
    """
    _check_coordinates(coordinates)
    M, A, B = disc.M, disc.A, disc.B
    if coordinates == "error":
        Me, Ae = observer_error_system(disc, gains)
        Mj = sp.block_diag([M, Me], format="csr")
        Aj = sp.block_diag([A, Ae], format="csr")
        Bj = sp.vstack([B, sp.csr_matrix(B.shape)], format="csr")
        return Mj, Aj, Bj
    C = disc.output_matrix()
    ell = sp.csr_matrix(observer_injection(disc, gains))
    ellM = sp.csr_matrix(observer_injection_mass(disc, gains))
    Mj = sp.bmat([[M, None], [-(ellM @ C), M + ellM @ C]], format="csr")
    Aj = sp.bmat([[A, None], [ell @ C, A - ell @ C]], format="csr")
    Bj = sp.vstack([B, B], format="csr")
    for X in (Mj, Aj):
        X.eliminate_zeros()
    return Mj, Aj, Bj


def _xminus_inflow(disc: DiscretePlant) -> np.ndarray:
    return np.array([disc.x_index(j)[-1] for j in range(disc.m)])


def _xplus_outflow_matrix(disc: DiscretePlant) -> sp.csr_matrix:
    """S_+ with S_+ X = x_+(1): (n_+ x N)."""
    p_ = disc.plant.n_plus
    cols = np.array([disc.x_index(disc.m + k)[-1] for k in range(p_)], dtype=int)
    return sp.csr_matrix((np.ones(p_), (np.arange(p_), cols)), shape=(p_, disc.size))


def compensator_input(
    disc: DiscretePlant, gains: ObserverGains, *, k_w: GainFunction, k_x: GainFunction, coordinates: Coordinates = "error"
) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """u = U_Z Z + U_M Z' of the compensator: the state feedback (sff1), (sfb2) on the estimates,

    u = int k_w w_hat + int k_x x_hat - G_3^2 w_hat'(1) - Q_- x_hat_+(1), with the observer's
    consistent flux w_hat'(1) = flux_X X_hat + flux_M X_hat' + phi_X nu + phi_M nu', nu = C E;
    Z = (X, E) or (X, X_hat) as ``coordinates`` says."""
    _check_coordinates(coordinates)
    N, m = disc.size, disc.m
    C = disc.output_matrix()
    K = feedback_matrix(disc, k_w=k_w, k_x=k_x)
    phi_X, phi_M = (sp.csr_matrix(a) for a in flux_injection(disc, L_w=gains.L_w, L_1=gains.L_1))
    G32 = sp.csr_matrix(disc.plant.block("G3_2").value())
    Qm = sp.csr_matrix(disc.plant.Qminus)
    Sp = _xplus_outflow_matrix(disc)
    # in (X, X_hat): the observer's flux, with nu = C X - C X_hat
    FX = sp.hstack([phi_X @ C, disc.flux_X - phi_X @ C], format="csr")
    FM = sp.hstack([phi_M @ C, disc.flux_M - phi_M @ C], format="csr")
    UZ = sp.hstack([sp.csr_matrix((m, N)), K - Qm @ Sp], format="csr") - G32 @ FX
    UM = -(G32 @ FM)
    if coordinates == "error":
        T = _to_estimate(N)
        UZ, UM = UZ @ T, UM @ T
    UZ, UM = sp.csr_matrix(UZ), sp.csr_matrix(UM)
    UZ.eliminate_zeros()
    UM.eliminate_zeros()
    return UZ, UM


def compensator_loop_matrices(
    disc: DiscretePlant, gains: ObserverGains, *, k_w: GainFunction, k_x: GainFunction, coordinates: Coordinates = "error"
) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(M_c, A_c) of plant and observer closed by the compensator (Section V): M_c Z' = A_c Z.

    The rows of :func:`observer_loop_matrices`, except the actuated ones, which become

        plant:     0 = -x_-(1) + Q_- e_+(1) + G_3^2 e_w'(1) + K X_hat
        observer:  0 = -x_hat_-(1) + K X_hat                 (``coordinates="estimate"``)
        error:     0 = -e_-(1) + Q_- e_+(1) + G_3^2 e_w'(1)   (``coordinates="error"``: unchanged, (obse))

    with K X_hat = int k_w w_hat + int k_x x_hat and e_w'(1) = (flux_X - phi_X C) E +
    (flux_M - phi_M C) E' (the plant's consistent flux minus the observer's): u of (sff1), (sfb2)
    substituted, G_3[w] - G_3[w_hat] and Q_- (x_+(1) - x_hat_+(1)) left as the error terms.
    In (X, E) the closed loop is block triangular: the error system does not see the feedback
    (separation, proof of Theorem 3)."""
    require_compensator_form(disc.plant)
    _check_coordinates(coordinates)
    Mj, Aj, _ = observer_loop_matrices(disc, gains, coordinates=coordinates)
    N, m = disc.size, disc.m
    C = disc.output_matrix()
    K = feedback_matrix(disc, k_w=k_w, k_x=k_x)
    phi_X, phi_M = (sp.csr_matrix(a) for a in flux_injection(disc, L_w=gains.L_w, L_1=gains.L_1))
    G32 = sp.csr_matrix(disc.plant.block("G3_2").value())
    Qm = sp.csr_matrix(disc.plant.Qminus)
    Sp = _xplus_outflow_matrix(disc)
    xm1 = _xminus_inflow(disc)
    Ein = sp.csr_matrix((np.ones(m), (np.arange(m), xm1)), shape=(m, N))  # picks x_-(1)
    eflux_X = disc.flux_X - phi_X @ C  # e_w'(1) = eflux_X E + eflux_M E'
    eflux_M = disc.flux_M - phi_M @ C
    errA = Qm @ Sp + G32 @ eflux_X  # acts on E
    if coordinates == "error":  # Z = (X, E), X_hat = X - E
        plant_A = sp.hstack([K - Ein, errA - K], format="csr")
        plant_M = sp.hstack([sp.csr_matrix((m, N)), -(G32 @ eflux_M)], format="csr")
        rows = xm1
        new_A, new_M = plant_A, plant_M
    else:  # Z = (X, X_hat), E = X - X_hat
        plant_A = sp.hstack([-Ein + errA, K - errA], format="csr")
        plant_M = sp.hstack([-(G32 @ eflux_M), G32 @ eflux_M], format="csr")
        obs_A = sp.hstack([sp.csr_matrix((m, N)), K - Ein], format="csr")
        obs_M = sp.csr_matrix((m, 2 * N))
        rows = np.concatenate([xm1, N + xm1])
        new_A, new_M = sp.vstack([plant_A, obs_A]), sp.vstack([plant_M, obs_M])
    keep = np.ones(2 * N)
    keep[rows] = 0.0
    D = sp.diags(keep)
    P = sp.csr_matrix((np.ones(rows.size), (rows, np.arange(rows.size))), shape=(2 * N, rows.size))
    Ac = (D @ Aj + P @ new_A).tocsr()
    Mc = (D @ Mj + P @ new_M).tocsr()
    Ac.eliminate_zeros()
    Mc.eliminate_zeros()
    return Mc, Ac


# -------------------------------------------------------------------- simulation
def _estimate(disc: DiscretePlant, w_hat0: InitialEstimate, x_hat0: InitialEstimate) -> np.ndarray:
    """Nodal values of the initial estimate (zero by default)."""

    def nodal(v: InitialEstimate, grid: UniformGrid, rows: int, name: str) -> np.ndarray:
        if v is None:
            return np.zeros((rows, grid.size))
        a = v(grid.nodes) if callable(v) else v
        a = np.asarray(a, dtype=float)
        if a.shape != (rows, grid.size):
            raise ValueError(f"{name} must have shape {(rows, grid.size)}, has {a.shape}")
        return a

    return disc.join(nodal(w_hat0, disc.grid_w, disc.m, "w_hat0"), nodal(x_hat0, disc.grid_x, disc.n, "x_hat0"))


def _plain_differential(M: sp.csr_matrix) -> np.ndarray:
    """Mask of the unknowns c whose row of M is the unit row e_c (their derivative is explicit: (A Z)_c)."""
    M = sp.csr_matrix(M)
    diag = M.diagonal()
    return (np.diff(M.indptr) == 1) & (diag == 1.0)


def _derivative_map(M: sp.csr_matrix, A: sp.csr_matrix, cols: np.ndarray) -> sp.csr_matrix:
    """D with Z'[cols] = D Z for plain differential unknowns (unit rows of M Z' = A Z)."""
    plain = _plain_differential(M)
    if not np.all(plain[cols]):
        bad = cols[~plain[cols]]
        raise ValueError(f"unknowns {bad.tolist()} are not plain differential unknowns; their derivative is not explicit")
    return sp.csr_matrix(A[cols])


def _index_one_initial_state(M: sp.csr_matrix, A: sp.csr_matrix, Z0: np.ndarray, *, block: slice) -> np.ndarray:
    """Make the rows ``block`` of M Z' = A Z consistent at t = 0 by changing their algebraic unknowns.

    Every row of the block without a unit mass row must be algebraic up to derivatives of plain
    differential unknowns (index 1): those derivatives are substituted by their ODE rows,
    Z'_D = (A Z)_D, and the resulting algebraic rows are solved for the block's unknowns that
    carry no derivative; the other unknowns are kept.  (The compensator's actuated rows carry the
    mass term of e_w'(1); the state feedback's rows are purely algebraic and projected the same way.)"""
    M, A = sp.csr_matrix(M), sp.csr_matrix(A)
    plain = _plain_differential(M)
    idx = np.arange(Z0.size)[block]
    rows = idx[~plain[idx]]
    Mr = M[rows]
    if Mr.nnz and not np.all(plain[np.unique(Mr.indices)]):
        raise ValueError("the DAE is not of index one in the plain differential unknowns")
    Ar = (A[rows] - Mr @ A).tocsr()  # rows with Z' substituted (Mr only touches plain unknowns)
    no_derivative = np.asarray(abs(M).sum(axis=0)).ravel() == 0
    alg = idx[no_derivative[idx]]
    if alg.size != rows.size:
        raise ValueError("the DAE does not have as many algebraic rows as algebraic unknowns")
    rest = np.setdiff1d(np.arange(Z0.size), alg)
    Z = Z0.copy()
    Z[alg] = np.linalg.solve(Ar[:, alg].toarray(), -(Ar[:, rest] @ Z0[rest]))
    return Z


def _initial_state(
    disc: DiscretePlant,
    gains: ObserverGains,
    *,
    w_hat0: InitialEstimate,
    x_hat0: InitialEstimate,
    coordinates: Coordinates,
    loop: tuple[sp.csr_matrix, sp.csr_matrix] | None,
    r0: np.ndarray,
) -> np.ndarray:
    """Z(0): the plant file's initial state X0 and the error E0 = X0 - X_hat0, made consistent in
    (X, E) coordinates whatever ``coordinates`` the simulation uses (so both start alike).

    Open loop (``loop`` None): the purely algebraic rows of the plant (as
    :func:`.loop.simulate_open_loop`) and of the error system.  Compensator (``loop`` = (M_c, A_c)
    in (X, E)): first the error rows (index one, E alone: a zero error stays exactly zero), then
    the plant's rows given E, the actuated ones included (as the state feedback's)."""
    N = disc.size
    X0 = disc.initial_state()
    E0 = X0 - _estimate(disc, w_hat0, x_hat0)
    if loop is None:
        Me, Ae = observer_error_system(disc, gains)
        X0 = consistent_initial_state(disc.A, pure_algebraic_rows(disc.M), X0, r0[:N])
        E0 = consistent_initial_state(Ae, pure_algebraic_rows(Me), E0, np.zeros(N))
        Z0 = np.concatenate([X0, E0])
    else:
        Mc, Ac = loop
        Z0 = _index_one_initial_state(Mc, Ac, np.concatenate([X0, E0]), block=slice(N, 2 * N))
        Z0 = _index_one_initial_state(Mc, Ac, Z0, block=slice(0, N))
    if coordinates == "estimate":
        Z0 = np.concatenate([Z0[:N], Z0[:N] - Z0[N:]])
    return Z0


def integrate_cascade(
    M: sp.spmatrix,
    A: sp.spmatrix,
    Z0: np.ndarray,
    *,
    split: int,
    t_end: float,
    dt: float,
    n_out: int,
    progress: Callable[[float], None] | None = None,
) -> IntegrationResult:
    """:func:`.integrate.integrate_dae` (the same SDIRK2, steps and outputs) for M Z' = A Z with M, A
    block upper triangular: Z = (X, E), the rows of E (from ``split`` on) free of X.

    Every stage is solved by block back-substitution with one LU per block: E with its own
    matrix M_E - gamma dt A_E (so E is integrated exactly as the error system alone, and a zero
    error stays exactly zero), then X with E known.  One joint LU would mix rounding of X into E
    through pivoting, which an unstable error system (zero gains) amplifies."""
    M, A = sp.csr_matrix(M), sp.csr_matrix(A)
    if M[split:, :split].nnz or A[split:, :split].nnz:
        raise ValueError("the system is not block upper triangular (the rows of E depend on X)")
    zero = np.zeros(Z0.size)
    return integrate_dae(M, A, lambda t: zero, Z0, t_end=t_end, dt=dt, n_out=n_out, progress=progress,
                         block_split=split)


def _result(
    disc: DiscretePlant,
    *,
    t: np.ndarray,
    Z: np.ndarray,
    coordinates: Coordinates,
    u: np.ndarray,
    mode: str,
    dt: float,
    steps: int,
    nnz: int,
) -> SimulationResult:
    N, m = disc.size, disc.m
    X = Z[:, :N]
    if coordinates == "error":
        E = Z[:, N:]
        Xh = X - E
    else:
        Xh = Z[:, N:]
        E = X - Xh
    w, x = disc.split(X)
    w_hat, x_hat = disc.split(Xh)
    return SimulationResult(
        t=t,
        z_w=disc.grid_w.nodes,
        z_x=disc.grid_x.nodes,
        w=w,
        x=x,
        u=u,
        y=x[:, :m, 0].copy(),
        norm=disc.norm(X),
        mode=mode,
        dt=dt,
        steps=steps,
        diagnostics={"unknowns": float(2 * N), "lu_nnz": float(nnz)},
        w_hat=w_hat,
        x_hat=x_hat,
        error_norm=disc.norm(E),
    )


def _require_fd(options: SimulationOptions, *, mode: str) -> None:
    """The observer loops are simulated by the FD scheme only: refuse another ``options.scheme``
    (a PlantError, as the other refusals of this module) instead of silently ignoring it."""
    if options.scheme != "fd":
        raise PlantError(
            f"mode {mode} is simulated by the scheme 'fd' only, not {options.scheme!r} "
            "(the characteristic scheme covers the modes open-loop and state-feedback)",
            key="options.scheme",
        )


def simulate_observer(
    plant: Plant,
    *,
    gains: ObserverGains,
    t_end: float,
    options: SimulationOptions = SimulationOptions(),
    u: Callable[[float], np.ndarray] | None = None,
    w_hat0: InitialEstimate = None,
    x_hat0: InitialEstimate = None,
    progress: Callable[[float], None] | None = None,
    coordinates: Coordinates = "error",
) -> SimulationResult:
    """Mode ``observer``: the plant (plant) in open loop with input u(t) (zero by default), from the
    plant file's initial state, and the observer (obs) running on y and u from the estimate
    (w_hat0, x_hat0) (zero by default).  One DAE (:func:`observer_loop_matrices`).

    ``coordinates="error"`` (default) integrates plant and error system (obse), X_hat = X - E:
    the error is resolved down to its own rounding even where the open-loop plant grows without
    bound (example 2: the error decays like e^{-8.3 t} while ||X|| grows by 1e5 per unit time,
    and X - X_hat of two separately integrated states would stop at eps ||X||).
    ``coordinates="estimate"`` integrates the observer (obs) as written, driven by y and u; the
    two agree to rounding (``tests/simulate/test_observer.py``)."""
    _require_fd(options, mode="observer")
    require_strict_feedforward(plant)
    _check_coordinates(coordinates)
    disc = discretise(plant, n_w=options.n_w, n_x=options.n_x)
    dt = options.dt if options.dt is not None else _default_dt(plant, options.n_x)
    Mj, Aj, Bj = observer_loop_matrices(disc, gains, coordinates=coordinates)
    m = disc.m

    def uu(t: float) -> np.ndarray:
        return np.zeros(m) if u is None else np.asarray(u(t), dtype=float).reshape(m)

    def r(t: float) -> np.ndarray:
        return Bj @ uu(t)

    Z0 = _initial_state(disc, gains, w_hat0=w_hat0, x_hat0=x_hat0, coordinates=coordinates, loop=None, r0=r(0.0))
    if coordinates == "estimate":
        res = integrate_dae(Mj, Aj, r, Z0, t_end=t_end, dt=dt, n_out=options.n_out, progress=progress)
        Z, t_out, h, steps, nnz = res.X, res.t, res.dt, res.steps, res.factorisation_nnz
    else:  # the blocks are decoupled: the plant as simulate_open_loop, the error system alone
        N = disc.size
        Me, Ae = observer_error_system(disc, gains)

        def half(offset: float) -> Callable[[float], None] | None:
            return None if progress is None else (lambda f: progress(offset + 0.5 * f))

        px = integrate_dae(disc.M, disc.A, lambda t: disc.B @ uu(t), Z0[:N], t_end=t_end, dt=dt, n_out=options.n_out,
                           progress=half(0.0))
        pe = integrate_dae(Me, Ae, lambda t: np.zeros(N), Z0[N:], t_end=t_end, dt=dt, n_out=options.n_out,
                           progress=half(0.5))
        Z = np.concatenate([px.X, pe.X], axis=1)
        t_out, h, steps, nnz = px.t, px.dt, px.steps, px.factorisation_nnz + pe.factorisation_nnz
    u_out = np.array([uu(t) for t in t_out])
    return _result(
        disc, t=t_out, Z=Z, coordinates=coordinates, u=u_out, mode="observer", dt=h, steps=steps, nnz=nnz
    )


def simulate_compensator(
    plant: Plant,
    *,
    gains: ObserverGains,
    k_w: GainFunction,
    k_x: GainFunction,
    t_end: float,
    options: SimulationOptions = SimulationOptions(),
    w_hat0: InitialEstimate = None,
    x_hat0: InitialEstimate = None,
    progress: Callable[[float], None] | None = None,
    coordinates: Coordinates = "error",
) -> SimulationResult:
    """Mode ``compensator`` (Section V, Theorem 3): u = int k_w w_hat + int k_x x_hat - G_3[w_hat] - Q_- x_hat_+(1),
    the state feedback (sff1), (sfb2) on the estimates of the observer (obs).  Needs Assumption 3.

    ``coordinates`` as in :func:`simulate_observer`.  The reported u includes the mass term of
    w_hat'(1) (through x_-(0)', e_-(0)', explicit in their ODE rows)."""
    _require_fd(options, mode="compensator")
    require_compensator_form(plant)
    _check_coordinates(coordinates)
    disc = discretise(plant, n_w=options.n_w, n_x=options.n_x)
    dt = options.dt if options.dt is not None else _default_dt(plant, options.n_x)
    Mc, Ac = compensator_loop_matrices(disc, gains, k_w=k_w, k_x=k_x, coordinates=coordinates)
    zero = np.zeros(2 * disc.size)

    def r(t: float) -> np.ndarray:
        return zero

    loop = Mc, Ac
    if coordinates == "estimate":
        loop = compensator_loop_matrices(disc, gains, k_w=k_w, k_x=k_x, coordinates="error")
    Z0 = _initial_state(disc, gains, w_hat0=w_hat0, x_hat0=x_hat0, coordinates=coordinates, loop=loop, r0=zero)
    if coordinates == "estimate":
        res = integrate_dae(Mc, Ac, r, Z0, t_end=t_end, dt=dt, n_out=options.n_out, progress=progress)
    else:  # block triangular: the error system does not see the feedback (separation)
        res = integrate_cascade(Mc, Ac, Z0, split=disc.size, t_end=t_end, dt=dt, n_out=options.n_out, progress=progress)
    UZ, UM = compensator_input(disc, gains, k_w=k_w, k_x=k_x, coordinates=coordinates)
    cols = np.unique(UM.indices)
    u_out = np.asarray((UZ @ res.X.T).T)
    if cols.size:
        D = _derivative_map(Mc, Ac, cols)
        u_out = u_out + np.asarray((UM[:, cols] @ (D @ res.X.T)).T)
    return _result(
        disc, t=res.t, Z=res.X, coordinates=coordinates, u=u_out, mode="compensator", dt=res.dt, steps=res.steps,
        nnz=res.factorisation_nnz,
    )
