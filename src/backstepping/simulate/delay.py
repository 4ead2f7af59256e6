"""The state-feedback loop with a perturbed actuator: input delay, gain scaling, partial reflection
cancellation and a mismatched plant, all as one linear DAE on the simulator's discretisation.

The state feedback (sff1), (sfb2), designed for a *nominal* plant, is

    u_c(t) = int k_w w + int k_x x - G_3^nom[w] - (1 - kappa) Q_-^nom x_+(1),

(kappa = 0 is the paper's controller; kappa > 0 leaves a part kappa Q_- x_+(1) of the boundary
reflection uncancelled, the delay-robust option of ``docs/robustness.md``).  The *true* plant
receives

    x_-(1, t) = Q_- x_+(1, t) + G_3[w](t) + g u_c(t - delta)                        (hyprfref3)

with the gain g = 1 + eps and the delay delta >= 0 (u_c = 0 for t < 0: the actuator starts at
rest).  The delay is a transport line per input component, xi_t = -(1/delta) xi_theta on
theta in [0, 1], xi(0, t) = u_c(t), u_c(t - delta) = xi(1, t), discretised with the same
upwind-biased stencil as the hyperbolic states (:func:`.hyperbolic.upwind_derivative`).

Nothing here touches the plant's discretisation: the true plant is
:func:`~.system.discretise` of the true plant, the gains enter through
:func:`~.feedback.feedback_matrix`, and the controller's cancellation terms are read off the
*nominal* plant's discretised boundary row (hyprfref3),
Q_-^nom x_+(1) + G_3^nom[w] = Z_A X - Z_M X' (the w'(1) of G_3^2 is the consistent FEM flux,
which carries a mass term).  With delta = 0, g = 1, kappa = 0 and the true plant equal to the
nominal one, the pencil is exactly that of :func:`~.feedback.close_loop`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..plant import Plant
from .feedback import GainFunction, feedback_matrix, replace_rows
from .hyperbolic import upwind_derivative
from .integrate import consistent_initial_state, integrate_dae, pure_algebraic_rows
from .loop import SimulationOptions, SimulationResult, _default_dt
from .system import DiscretePlant, discretise

__all__ = [
    "ActuatorPerturbation",
    "PerturbedLoop",
    "perturbed_loop",
    "simulate_perturbed_state_feedback",
    "DEFAULT_DELAY_CELLS",
]

#: cells of the discretised delay line (per input component)
DEFAULT_DELAY_CELLS = 48


@dataclass(frozen=True, kw_only=True)
class ActuatorPerturbation:
    """How the applied input differs from the designed one: u(t) = gain * u_c(t - delay), and the
    controller cancels only (1 - reflection_kept) of the boundary reflection Q_- x_+(1)."""

    delay: float = 0.0
    gain: float = 1.0
    reflection_kept: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.delay) and self.delay >= 0.0):
            raise ValueError(f"the delay must be a finite number >= 0, is {self.delay!r}")
        if not np.isfinite(self.gain):
            raise ValueError(f"the gain must be finite, is {self.gain!r}")
        if not np.isfinite(self.reflection_kept):
            raise ValueError(f"the kept reflection must be finite, is {self.reflection_kept!r}")


@dataclass(frozen=True)
class PerturbedLoop:
    """The closed loop M Y' = A Y, Y = (X, xi): X the plant's unknowns (layout of ``disc``), xi the
    nodes of the delay lines (``n_delay + 1`` per input component; none where delay = 0)."""

    disc: DiscretePlant
    M: sp.csr_matrix
    A: sp.csr_matrix
    perturbation: ActuatorPerturbation
    n_delay: int
    #: (n_- x size) rows with u_c = C_A Y + C_M Y' (the controller's output, before the delay)
    C_A: sp.csr_matrix
    C_M: sp.csr_matrix

    @property
    def size(self) -> int:
        return self.A.shape[0]

    def xi_index(self, i: int) -> np.ndarray:
        """Indices of the delay-line nodes of input component i (0-based); node 0 is u_c(t)."""
        if self.n_delay == 0:
            return np.zeros(0, dtype=int)
        s = self.n_delay + 1
        return self.disc.size + np.arange(i * s, (i + 1) * s)


def _controller_rows(nominal: DiscretePlant, Kfb: sp.csr_matrix, kappa: float) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(C_A, C_M) over the plant unknowns with u_c = C_A X + C_M X'."""
    m = nominal.m
    xm1 = np.array([nominal.x_index(j)[-1] for j in range(m)])
    E = sp.csr_matrix((np.ones(m), (np.arange(m), xm1)), shape=(m, nominal.size))
    Z_A = sp.csr_matrix(nominal.A[xm1]) + E  # Q_- x_+(1) + G_3[w] without the flux's mass term
    Z_M = sp.csr_matrix(nominal.M[xm1])  # minus the mass term of G_3^2 w'(1)
    C_A = sp.csr_matrix(Kfb) - Z_A
    p = nominal.plant.n_plus
    if kappa != 0.0 and p:
        xp1 = np.array([nominal.x_index(m + k)[-1] for k in range(p)])
        R = sp.lil_matrix((m, nominal.size))
        R[:, xp1] = kappa * nominal.plant.Qminus
        C_A = C_A + sp.csr_matrix(R)
    return sp.csr_matrix(C_A), Z_M


def perturbed_loop(
    plant: Plant,
    *,
    k_w: GainFunction,
    k_x: GainFunction,
    n_w: int,
    n_x: int,
    perturbation: ActuatorPerturbation = ActuatorPerturbation(),
    nominal: Plant | None = None,
    n_delay: int = DEFAULT_DELAY_CELLS,
) -> PerturbedLoop:
    """The pencil of the true ``plant`` with the state feedback designed for ``nominal`` (default:
    the plant itself) and the actuator ``perturbation`` (module docstring)."""
    true = discretise(plant, n_w=n_w, n_x=n_x)
    nom = true if nominal is None else discretise(nominal, n_w=n_w, n_x=n_x)
    if nom.size != true.size:
        raise ValueError("the nominal and the true plant must have the same dimensions")
    Kfb = feedback_matrix(nom, k_w=k_w, k_x=k_x)
    C_A, C_M = _controller_rows(nom, Kfb, float(perturbation.reflection_kept))
    m, N = true.m, true.size
    g = float(perturbation.gain)
    xm1 = np.array([true.x_index(j)[-1] for j in range(m)])
    delay = float(perturbation.delay)
    if delay == 0.0:
        # rows (hyprfref3): M_row X' = A_row X + g u_c  =>  (M_row - g C_M) X' = (A_row + g C_A) X
        def rows_of(R: sp.spmatrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            c = sp.coo_matrix(R)
            return xm1[c.row], c.col, c.data

        A = replace_rows(true.A, xm1, rows_of(sp.csr_matrix(true.A[xm1]) + g * C_A))
        M = replace_rows(true.M, xm1, rows_of(sp.csr_matrix(true.M[xm1]) - g * C_M))
        # drop the explicit zeros the exact cancellation leaves (the rows become pure algebraic)
        A.eliminate_zeros()
        M.data[np.abs(M.data) < 1e-300] = 0.0
        M.eliminate_zeros()
        return PerturbedLoop(disc=true, M=M, A=A, perturbation=perturbation, n_delay=0, C_A=C_A, C_M=C_M)
    if n_delay < 4:
        raise ValueError("the delay line needs at least 4 cells")
    s = n_delay + 1
    L = m * s
    # the delay line xi_t = -(1/delta) xi_theta, inflow at theta = 0 (its row of D is zero)
    D = upwind_derivative(n_delay, 1.0 / n_delay, inflow_at_one=False)
    blocks_A: list[list[sp.spmatrix | None]] = [[sp.csr_matrix(true.A), None], [None, None]]
    blocks_M: list[list[sp.spmatrix | None]] = [[sp.csr_matrix(true.M), None], [None, None]]
    # plant rows (hyprfref3) receive g xi_i(1)
    Bx = sp.lil_matrix((N, L))
    for i in range(m):
        Bx[xm1[i], i * s + n_delay] = g
    blocks_A[0][1] = sp.csr_matrix(Bx)
    # delay-line rows: node 0 is 0 = -xi_0 + C_A X + C_M X'; nodes 1..n are transport
    Axx = sp.kron(sp.identity(m), (-1.0 / delay) * D).tolil()
    Mxx = sp.kron(sp.identity(m), sp.diags(np.r_[0.0, np.ones(n_delay)])).tolil()
    Ax0 = sp.lil_matrix((L, N))
    Mx0 = sp.lil_matrix((L, N))
    for i in range(m):
        r = i * s
        Axx[r, :] = 0.0
        Axx[r, r] = -1.0
        Ax0[r, :] = C_A[i]
        Mx0[r, :] = -C_M[i]
    blocks_A[1][0], blocks_A[1][1] = sp.csr_matrix(Ax0), sp.csr_matrix(Axx)
    blocks_M[1][0], blocks_M[1][1] = sp.csr_matrix(Mx0), sp.csr_matrix(Mxx)
    A = sp.bmat(blocks_A, format="csr")
    M = sp.bmat(blocks_M, format="csr")
    M.eliminate_zeros()
    Z = sp.csr_matrix((m, L))
    return PerturbedLoop(
        disc=true, M=M, A=A, perturbation=perturbation, n_delay=n_delay,
        C_A=sp.hstack([C_A, Z], format="csr"), C_M=sp.hstack([C_M, Z], format="csr"),
    )


def simulate_perturbed_state_feedback(
    plant: Plant,
    *,
    k_w: GainFunction,
    k_x: GainFunction,
    t_end: float,
    perturbation: ActuatorPerturbation,
    nominal: Plant | None = None,
    options: SimulationOptions = SimulationOptions(),
    n_delay: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimulationResult:
    """Simulate the loop of :func:`perturbed_loop` from the plant's initial state (the delay
    line at rest: u(t) = 0 for t < delay).  ``u`` in the result is the applied input
    g u_c(t - delta); ``diagnostics`` carries the delay, gain and kept reflection."""
    cells = n_delay if n_delay is not None else _delay_cells(plant, options.n_x, perturbation.delay)
    loop = perturbed_loop(
        plant, k_w=k_w, k_x=k_x, n_w=options.n_w, n_x=options.n_x, perturbation=perturbation,
        nominal=nominal, n_delay=cells,
    )
    disc = loop.disc
    dt = options.dt if options.dt is not None else _default_dt(plant, options.n_x)
    if perturbation.delay > 0.0:
        dt = min(dt, perturbation.delay / loop.n_delay)  # CFL of the delay line
    Y0 = np.concatenate([disc.initial_state(), np.zeros(loop.size - disc.size)])
    algebraic = np.concatenate([disc.algebraic, np.zeros(loop.size - disc.size, dtype=bool)])
    for i in range(disc.m):
        idx = loop.xi_index(i)
        if idx.size:
            algebraic[idx[0]] = True
    pure = algebraic & pure_algebraic_rows(loop.M)
    zero = np.zeros(loop.size)
    Y0 = consistent_initial_state(loop.A, pure, Y0, zero)
    res = integrate_dae(loop.M, loop.A, lambda t: zero, Y0, t_end=t_end, dt=dt, n_out=options.n_out, progress=progress)
    X = res.X[:, : disc.size]
    w, x = disc.split(X)
    g = float(perturbation.gain)
    if loop.n_delay:
        u = g * np.stack([res.X[:, loop.xi_index(i)[-1]] for i in range(disc.m)], axis=1)
    else:
        # without delay the applied input is g u_c(t); the w'(1) mass term is left out (as in
        # DiscretePlant.input_matrix, it only reports the input)
        u = g * np.asarray((loop.C_A @ res.X.T).T)
    return SimulationResult(
        t=res.t, z_w=disc.grid_w.nodes, z_x=disc.grid_x.nodes, w=w, x=x, u=u, y=x[:, : disc.m, 0].copy(),
        norm=disc.norm(X), mode="state-feedback", dt=res.dt, steps=res.steps,
        diagnostics={
            "unknowns": float(loop.size), "lu_nnz": float(res.factorisation_nnz), "delay": float(perturbation.delay),
            "gain": g, "reflection_kept": float(perturbation.reflection_kept), "delay_cells": float(loop.n_delay),
        },
    )


def _delay_cells(plant: Plant, n_x: int, delay: float) -> int:
    """Cells of the delay line: at least ``DEFAULT_DELAY_CELLS``, and as fine in time as the
    finest hyperbolic component (one cell per h_x / max|lambda|)."""
    if delay <= 0.0:
        return 0
    speed = float(np.max(np.abs(plant.Lambda(np.linspace(0.0, 1.0, 201)))))
    return int(max(DEFAULT_DELAY_CELLS, np.ceil(delay * n_x * speed)))
