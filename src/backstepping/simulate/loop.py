"""Plant (and controller) as one system; time integration; results.  The observer: :mod:`.observer`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..plant import Plant
from .integrate import consistent_initial_state, integrate_dae, pure_algebraic_rows
from .feedback import GainFunction, close_loop, feedback_matrix
from .system import DiscretePlant, Forcing, discretise

#: the simulation schemes of :class:`SimulationOptions`
SCHEMES: tuple[str, ...] = ("fd", "characteristics")

__all__ = ["SCHEMES", "SimulationOptions", "SimulationResult", "simulate_open_loop", "simulate_state_feedback", "simulate_discrete"]


@dataclass(frozen=True, kw_only=True)
class SimulationOptions:
    """Grids and time step of a simulation.

    ``n_w``, ``n_x``: cells of the parabolic and hyperbolic grids; ``dt``: time step (default:
    the hyperbolic grid's CFL step h_x / max|lambda|); ``n_out``: number of stored time points.
    ``scheme``: ``"fd"`` (the DAE of :mod:`.system`, upwind-biased FD + SDIRK2) or
    ``"characteristics"`` (exact transport along characteristics + BDF2, :mod:`.characteristics`:
    the hyperbolic grids follow from dt, n_x is then only the output grid of x).
    """

    n_w: int = 64
    n_x: int = 256
    dt: float | None = None
    n_out: int = 301
    scheme: str = "fd"

    def __post_init__(self) -> None:
        if self.n_w < 4 or self.n_x < 8:
            raise ValueError("n_w must be >= 4 and n_x >= 8")
        if self.dt is not None and not self.dt > 0:
            raise ValueError("dt must be positive")
        if self.n_out < 2:
            raise ValueError("n_out must be >= 2")
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {', '.join(SCHEMES)}, got {self.scheme!r}")


@dataclass(frozen=True)
class SimulationResult:
    """Trajectories on the simulation grids (shapes as in the results-file contract)."""

    t: np.ndarray
    z_w: np.ndarray
    z_x: np.ndarray
    w: np.ndarray  # (nt, n_-, Nw+1)
    x: np.ndarray  # (nt, n, Nx+1)
    u: np.ndarray  # (nt, n_-)
    y: np.ndarray  # (nt, n_-)
    norm: np.ndarray  # (nt,)
    mode: str
    dt: float
    steps: int
    diagnostics: dict[str, float] = field(default_factory=dict)
    #: estimates of the observer (obs) (modes ``observer``, ``compensator``; None otherwise)
    w_hat: np.ndarray | None = None  # (nt, n_-, Nw+1)
    x_hat: np.ndarray | None = None  # (nt, n, Nx+1)
    #: the norm of (w - w_hat, x - x_hat) (modes ``observer``, ``compensator``)
    error_norm: np.ndarray | None = None  # (nt,)


def _default_dt(plant: Plant, n_x: int) -> float:
    zs = np.linspace(0, 1, 201)
    return (1.0 / n_x) / float(np.max(np.abs(plant.Lambda(zs))))


def time_step(plant: Plant, options: SimulationOptions) -> float:
    """The time step asked of the integrator: ``options.dt``, or the CFL step h_x / max|lambda|
    (the integrator shrinks it to hit the output times: :func:`.integrate.forcing_times`)."""
    return options.dt if options.dt is not None else _default_dt(plant, options.n_x)


def simulate_discrete(
    disc: DiscretePlant,
    *,
    t_end: float,
    u: Callable[[float], np.ndarray] | None = None,
    forcing: Forcing | None = None,
    X0: np.ndarray | None = None,
    dt: float,
    n_out: int,
    progress: Callable[[float], None] | None = None,
    feedback: sp.csr_matrix | None = None,
    mode: str = "open-loop",
) -> SimulationResult:
    """Simulate a discretised plant with input ``u(t)`` and optional forcing.

    With ``feedback`` (the n_- x N matrix of a linear state feedback, see
    :func:`.feedback.feedback_matrix`) the actuated boundary condition is closed,
    x_-(1) = feedback X + u(t) (``u`` is then an additive external input, zero by default).
    """
    m = disc.m
    B = disc.B
    if feedback is None:
        M, A = disc.M, disc.A
    else:
        M, A = close_loop(disc, feedback)

    def uu(t: float) -> np.ndarray:
        return np.zeros(m) if u is None else np.asarray(u(t), dtype=float).reshape(m)

    def r(t: float) -> np.ndarray:
        return B @ uu(t) + disc.load(t, forcing)

    X0 = disc.initial_state() if X0 is None else np.asarray(X0, dtype=float)
    # project only the purely algebraic rows; a boundary row that carries the mass term of the
    # flux w'(1) (G3_2, G2_2 with H_3 != 0) keeps the given initial value
    pure = disc.algebraic & pure_algebraic_rows(M)
    X0 = consistent_initial_state(A, pure, X0, r(0.0))
    res = integrate_dae(M, A, r, X0, t_end=t_end, dt=dt, n_out=n_out, progress=progress)
    w, x = disc.split(res.X)
    u_out = np.array([uu(t) for t in res.t])
    if feedback is not None:
        # the plant's input: u = x_-(1) - Q_- x_+(1) - G_3[w] (hyprfref3), from the closed-loop state
        u_out = np.asarray((disc.input_matrix() @ res.X.T).T)
    return SimulationResult(
        t=res.t,
        z_w=disc.grid_w.nodes,
        z_x=disc.grid_x.nodes,
        w=w,
        x=x,
        u=u_out,
        y=x[:, :m, 0].copy(),
        norm=disc.norm(res.X),
        mode=mode,
        dt=res.dt,
        steps=res.steps,
        diagnostics={"unknowns": float(disc.size), "lu_nnz": float(res.factorisation_nnz)},
    )


def simulate_open_loop(
    plant: Plant,
    *,
    t_end: float,
    u: Callable[[float], np.ndarray] | None = None,
    options: SimulationOptions = SimulationOptions(),
    progress: Callable[[float], None] | None = None,
) -> SimulationResult:
    """Simulate (plant) with the input u(t) (zero by default) from the plant's initial state."""
    if options.scheme == "characteristics":
        from .characteristics import simulate_characteristics, simulation_result

        run = simulate_characteristics(plant, t_end=t_end, dt=time_step(plant, options), n_w=options.n_w,
                                       n_out=options.n_out, u=u, progress=progress)
        return simulation_result(run, n_x=options.n_x, mode="open-loop")
    disc = discretise(plant, n_w=options.n_w, n_x=options.n_x)
    dt = options.dt if options.dt is not None else _default_dt(plant, options.n_x)
    return simulate_discrete(disc, t_end=t_end, u=u, dt=dt, n_out=options.n_out, progress=progress)


def simulate_state_feedback(
    plant: Plant,
    *,
    k_w: GainFunction,
    k_x: GainFunction,
    t_end: float,
    options: SimulationOptions = SimulationOptions(),
    progress: Callable[[float], None] | None = None,
) -> SimulationResult:
    """Simulate (plant) in closed loop with u = int k_w w + int k_x x - G_3[w] - Q_- x_+(1)."""
    if options.scheme == "characteristics":
        from .characteristics import simulate_characteristics, simulation_result

        run = simulate_characteristics(plant, t_end=t_end, dt=time_step(plant, options), n_w=options.n_w,
                                       n_out=options.n_out, k_w=k_w, k_x=k_x, progress=progress)
        return simulation_result(run, n_x=options.n_x, mode="state-feedback")
    disc = discretise(plant, n_w=options.n_w, n_x=options.n_x)
    dt = options.dt if options.dt is not None else _default_dt(plant, options.n_x)
    Kfb = feedback_matrix(disc, k_w=k_w, k_x=k_x)
    return simulate_discrete(
        disc, t_end=t_end, dt=dt, n_out=options.n_out, progress=progress, feedback=Kfb, mode="state-feedback"
    )
