"""How robust is the state-feedback loop?  Delay margin, gain margin, model mismatch, and the
delay-robust option (``docs/robustness.md`` derives everything used here).

The loop is the true plant with the state feedback (sff1), (sfb2) designed for a nominal plant,

    x_-(1, t) = Q_- x_+(1, t) + G_3[w](t) + g u_c(t - delta),
    u_c = int k_w w + int k_x x - G_3^nom[w] - (1 - kappa) Q_-^nom x_+(1),

(g = 1 + eps the gain scaling, delta the input delay, kappa the kept part of the reflection:
kappa = 0 is the paper's design), discretised by :func:`~.simulate.delay.perturbed_loop`.

**High frequency (the neutral part).**  Every integral term of u_c is compact; at high frequency
the loop is the difference equation on the boundary values

    x_-(1, t) = Q_- x_+(1, t) - g (1 - kappa) Q_- x_+(1, t - delta)
                + G_3^2 (w'(1, t) - g w'(1, t - delta)),
    x_+(0, t) = Q_+ x_-(0, t)  (+ G_2^2 w'(1)),   w(1) = H_3^1 x_-(0),

closed by the transports x_-(0, t) = x_-(1, t - tau^-), x_+(1, t) = x_+(0, t - tau^+).

* A w'(1) path (G_3^2 w'(1) with w(1) = H_3^1 x_-(0): the open loop is not exponentially bounded,
  :func:`~.spectrum.high_frequency_analysis`): the delayed input cannot cancel the
  Dirichlet-to-Neumann gain sqrt(s / theta(1)) for any delta > 0 (nor can any g != 1): the
  closed loop's spectrum is unbounded to the right, the delay margin is 0 whatever the gains.
* Otherwise, for small delta the phases of e^{-s delta} and of the transports decouple along the
  root chains (|s| ~ 1/delta), and the loop is stable under small delays iff
  (Logemann-Rebarber-Weiss 1996; Hale-Verduyn Lunel strong stability)

      rho_delta = sup_phases rho((Q_- - g (1 - kappa) Q_- e^{i phi_0}) D_+ Q_+ D_-)
                = (1 + |g (1 - kappa)|) rho_0 < 1,
      rho_0 = sup_phases rho(Q_- D_+ Q_+ D_-)     (D_+-: diagonal unitary),

  rho_0 the gain of the open loop's reflection loop.  The paper's design (kappa = 0, g = 1) needs
  2 rho_0 < 1; kappa in (2 - 1/rho_0, 1/rho_0) is delay-robust where rho_0 < 1 (Auriol, Aarsnes,
  Martin, Di Meglio 2018: no static boundary feedback is delay-robust where rho_0 >= 1).

**Low frequency.**  Where the neutral part is robust the loop can lose stability only by roots
crossing the imaginary axis: with the loop transfer L(s) = C(s) (s M - A)^{-1} B of the
discretised plant (u -> u_c), det(I - e^{-s delta} L(s)) = 0 at s = i omega iff L(i omega) has
an eigenvalue l with |l| = 1 and omega delta = arg l (mod 2 pi): the delay margin is the least
such delta.  The gain margin: g L(i omega) has the eigenvalue 1, i.e. l real, g = 1/l.
Both are checked against the spectrum of the loop (:func:`rightmost`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import optimize

from .plant import MatrixFunction, Plant
from .simulate.delay import ActuatorPerturbation, perturbed_loop
from .simulate.feedback import GainFunction

__all__ = [
    "DelayRobustness",
    "DelayMargin",
    "GainMargin",
    "RobustnessOptions",
    "RobustnessReport",
    "delay_margin",
    "delay_robustness",
    "gain_margin",
    "loop_transfer",
    "mismatch_sensitivity",
    "mismatched_plant",
    "reflection_gain",
    "rightmost",
    "rightmost_against_delay",
    "robustness_report",
    "MISMATCH_COEFFICIENTS",
]

#: the coefficients whose mismatch is reported (besides every coupling block the plant has)
MISMATCH_COEFFICIENTS: tuple[str, ...] = ("theta", "lambda", "F", "A", "Q0", "Qplus", "Qminus")

_REFERENCES = "Logemann, Rebarber and Weiss 1996; Auriol, Aarsnes, Martin and Di Meglio 2018"


# ----------------------------------------------------------------------------- options
@dataclass(frozen=True, kw_only=True)
class RobustnessOptions:
    """Grids and sweeps of the robustness analysis.

    ``n_w``, ``n_x``: the loop's grids (the coarse one; the margins are recomputed on
    ``refine`` times finer grids and the difference is their error estimate);
    ``n_omega``: frequencies of the loop-transfer sweep on (0, omega_max], omega_max
    = ``resolved_fraction`` * n_x * min|lambda| (below it the upwind FD resolves a wave to better
    than a few per cent: k h <= resolved_fraction); ``n_delay``: cells of the delay line;
    ``mismatch``: the relative mismatch of each coefficient.
    """

    n_w: int = 32
    n_x: int = 256
    refine: int = 2
    n_omega: int = 1200
    resolved_fraction: float = 0.25
    n_delay: int = 48
    mismatch: float = 0.05

    def __post_init__(self) -> None:
        if self.n_w < 4 or self.n_x < 8:
            raise ValueError("n_w must be >= 4 and n_x >= 8")
        if self.refine < 1 or self.n_omega < 10 or self.n_delay < 4:
            raise ValueError("refine >= 1, n_omega >= 10 and n_delay >= 4 are needed")
        if not (0.0 < self.resolved_fraction <= 1.0):
            raise ValueError("resolved_fraction must lie in (0, 1]")
        if not (math.isfinite(self.mismatch) and self.mismatch != 0.0):
            raise ValueError("the mismatch must be a finite nonzero number")


# ----------------------------------------------------------------------- neutral part
def reflection_gain(Qminus: np.ndarray, Qplus: np.ndarray) -> float:
    """rho_0 = sup over diagonal unitary D_+, D_- of rho(Q_- D_+ Q_+ D_-): the gain of the boundary
    reflection loop x_-(1) = Q_- x_+(1), x_+(0) = Q_+ x_-(0) with independent transport phases.

    Computed with :func:`~.spectrum.neutral_abscissa` at unit delays, where the supremum over the
    phases of rho at Re s = r is rho_0 e^{-2 r}: rho_0 = exp(2 r*).  0 where the loop is nilpotent
    (n_+ = 0, Q_- = 0 or Q_+ = 0)."""
    from .spectrum import neutral_abscissa

    Qm = np.atleast_2d(np.asarray(Qminus, dtype=float))
    Qp = np.atleast_2d(np.asarray(Qplus, dtype=float))
    m = Qm.shape[0]
    p = Qp.shape[0] if Qp.size else 0
    if p == 0 or Qm.size == 0:
        return 0.0
    r = neutral_abscissa(Qm, Qp, np.ones(m), np.ones(p))
    return 0.0 if r == -math.inf else float(math.exp(2.0 * r))


def _tau(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([plant.transit_time(k) for k in range(plant.n)])
    return t[: plant.n_minus], t[plant.n_minus :]


def delayed_neutral_abscissa(plant: Plant, *, delay: float, gain: float = 1.0, reflection_kept: float = 0.0) -> float:
    """Supremum of Re s over the neutral root chains of the delayed loop (no w'(1) path):
    the r with sup_phases rho((1 + c e^{-r delta}) Q_- D_+(r) Q_+ D_-(r)) = 1, c = |g (1 - kappa)|,
    D(r) = diag(e^{-r tau} e^{i phi}) (for delta -> 0: the neutral abscissa of (1 + c) Q_-);
    delay = 0 gives the neutral abscissa of the residual reflection (1 - g (1 - kappa)) Q_-."""
    from .spectrum import neutral_abscissa

    tm, tp = _tau(plant)
    if plant.n_plus == 0:
        return -math.inf
    c = abs(gain * (1.0 - reflection_kept))
    if delay == 0.0:
        return neutral_abscissa((1.0 - gain * (1.0 - reflection_kept)) * plant.Qminus, plant.Qplus, tm, tp)
    r = neutral_abscissa((1.0 + c) * plant.Qminus, plant.Qplus, tm, tp)
    if r == -math.inf:
        return r
    for _ in range(60):  # fixed point r = NA((1 + c e^{-r delta}) Q_-): monotone, converges fast
        r_new = neutral_abscissa((1.0 + c * math.exp(-r * delay)) * plant.Qminus, plant.Qplus, tm, tp)
        if abs(r_new - r) <= 1e-10 * max(1.0, abs(r)):
            return float(r_new)
        r = r_new
    return float(r)


@dataclass(frozen=True)
class DelayRobustness:
    """What the plant alone says about delay robustness (``check``, ``design``, ``paper``).

    ``possible``: some state feedback u(t - delta) of the class here is delay-robust;
    ``full_cancellation_robust``: the paper's design (kappa = 0) is; ``reflection_gain``: rho_0;
    ``keep_reflection``: the open interval of kappa that is delay-robust (None where none);
    ``reason``: in words."""

    possible: bool
    full_cancellation_robust: bool
    reflection_gain: float
    keep_reflection: tuple[float, float] | None
    unbounded_open_loop: bool
    reason: str

    def as_json(self) -> dict[str, Any]:
        return {
            "delay_robust_possible": self.possible,
            "delay_robust_design": self.full_cancellation_robust,
            "reflection_gain": self.reflection_gain,
            # JSON has no inf: an unbounded end is null
            "keep_reflection_range": ([v if math.isfinite(v) else None for v in self.keep_reflection]
                                      if self.keep_reflection else None),
            "delay_robustness": self.reason,
        }


def delay_robustness(plant: Plant, *, high_frequency: Any = None) -> DelayRobustness:
    """The delay robustness the plant admits (module docstring: the neutral part).

    ``high_frequency``: a :class:`~.spectrum.HighFrequencyReport` of the plant already computed."""
    from .spectrum import high_frequency_analysis

    hf = high_frequency if high_frequency is not None else high_frequency_analysis(plant)
    rho0 = reflection_gain(plant.Qminus, plant.Qplus)
    if hf.unbounded:
        reason = (
            "no delay margin whatever the gains: the open loop is not exponentially bounded ("
            + str(hf.reason).rstrip(".")
            + "); the state feedback cancels G_3[w] (its w'(1) part) exactly only when u acts at once: with "
            "u(t - delta) the uncancelled G_3^2 (w'(1, t) - w'(1, t - delta)) keeps the Dirichlet-to-Neumann gain "
            "sqrt(s / theta(1)) in the loop, so the closed loop's spectrum is unbounded to the right for every "
            f"delta > 0 (and every gain scaling g != 1) ({_REFERENCES})"
        )
        if rho0 >= 1.0:
            reason += (f"; the boundary reflection loop alone, of gain rho_0 = {rho0:.4g} >= 1, would already rule out a "
                       "delay-robust design")
        return DelayRobustness(False, False, rho0, None, True, reason)
    if rho0 >= 1.0:
        reason = (
            f"no delay-robust state feedback exists: the reflection loop x_-(1) = Q_- x_+(1), x_+(0) = Q_+ x_-(0) has "
            f"gain rho_0 = {rho0:.4g} >= 1 (sup over the transport phases of rho(Q_- D Q_+ D)); a delayed input adds "
            f"to it at high frequency and cannot reduce it ({_REFERENCES})"
        )
        return DelayRobustness(False, False, rho0, None, False, reason)
    if rho0 == 0.0:
        reason = ("no boundary reflection loop (rho_0 = 0): the neutral part is stable for every delay; the delay "
                  "margin is set by the low-frequency loop (robustness)")
        return DelayRobustness(True, True, rho0, (-math.inf, math.inf), False, reason)
    lo, hi = 2.0 - 1.0 / rho0, 1.0 / rho0
    full = 2.0 * rho0 < 1.0
    reason = (
        f"the reflection loop has gain rho_0 = {rho0:.4g} < 1: delay-robust state feedback exists; the paper's design "
        f"cancels Q_- x_+(1) exactly, which is delay-robust iff 2 rho_0 < 1 ({'yes' if full else 'no'}: "
        f"2 rho_0 = {2 * rho0:.4g}); keeping a part kappa in ({lo:.4g}, {hi:.4g}) of the reflection is delay-robust "
        f"(robustness --keep-reflection KAPPA), at a price in decay rate ({_REFERENCES})"
    )
    return DelayRobustness(True, full, rho0, (lo, hi), False, reason)


# --------------------------------------------------------------------- loop transfer
def loop_transfer(
    plant: Plant, *, k_w: GainFunction, k_x: GainFunction, omegas: np.ndarray, n_w: int, n_x: int,
    reflection_kept: float = 0.0,
) -> np.ndarray:
    """L(i omega) = C(i omega) (i omega M - A)^{-1} B for each omega: (len, n_-, n_-), the transfer
    from the applied input u to the controller's output u_c (C(s) = C_A + s C_M, the controller
    rows of :func:`~.simulate.delay.perturbed_loop`)."""
    loop = perturbed_loop(
        plant, k_w=k_w, k_x=k_x, n_w=n_w, n_x=n_x,
        perturbation=ActuatorPerturbation(reflection_kept=reflection_kept),
    )
    disc = loop.disc
    B = disc.B.toarray().astype(complex)
    CA, CM = sp.csr_matrix(loop.C_A), sp.csr_matrix(loop.C_M)
    out = np.empty((len(omegas), disc.m, disc.m), dtype=complex)
    M, A = sp.csc_matrix(disc.M, dtype=complex), sp.csc_matrix(disc.A, dtype=complex)
    for k, w in enumerate(np.asarray(omegas, dtype=float)):
        s = 1j * w
        X = spla.splu(sp.csc_matrix(s * M - A)).solve(B)
        out[k] = CA @ X + s * (CM @ X)
    return out


def _omega_grid(plant: Plant, options: RobustnessOptions, n_x: int) -> np.ndarray:
    lam_min = float(np.min(np.abs(plant.Lambda(np.linspace(0.0, 1.0, 201)))))
    omega_max = options.resolved_fraction * n_x * lam_min
    # denser at low frequency, where the gains act (geometric below 1, uniform above)
    # omega = 0 first (L(0) is real: a real eigenvalue l gives a root s = 0 at g = 1/l)
    low = np.geomspace(1e-3, 1.0, 60, endpoint=False)
    return np.concatenate([[0.0], low, np.linspace(1.0, omega_max, options.n_omega)])


def _refine_roots(f: Callable[[float], float], grid: np.ndarray, values: np.ndarray) -> list[float]:
    roots: list[float] = []
    for k in np.nonzero(np.sign(values[:-1]) * np.sign(values[1:]) < 0)[0]:
        try:
            roots.append(float(optimize.brentq(f, grid[k], grid[k + 1], xtol=1e-12, rtol=1e-12)))
        except ValueError:  # pragma: no cover - sign change lost to rounding
            continue
    return roots


# ------------------------------------------------------------------------- spectra
def _dense_eigenvalues(M: sp.spmatrix, A: sp.spmatrix) -> np.ndarray:
    """Finite eigenvalues of A v = s M v (QZ), sorted by decreasing real part."""
    a, b = scipy.linalg.eig(A.toarray(), M.toarray(), right=False, homogeneous_eigvals=True)
    ok = np.abs(b) > 1e-10 * np.abs(a)
    ev = a[ok] / b[ok]
    ev = ev[np.abs(ev) < 1e8]
    return ev[np.argsort(-ev.real, kind="stable")]


def _near(M: sp.spmatrix, A: sp.spmatrix, shifts: Sequence[complex], k: int = 6) -> np.ndarray:
    from .design.verification import pencil_eigenvalues_near

    return pencil_eigenvalues_near(M, A, np.asarray(shifts, dtype=complex), k=k)


@dataclass(frozen=True)
class RightmostEigenvalue:
    """The rightmost point of the loop's spectrum.

    ``real_part`` = max(``discrete``, ``neutral``) (+inf where the spectrum is unbounded);
    ``discrete``: the rightmost eigenvalue of the discretised loop (polished on the finer grid),
    ``coarse``: the same on the coarse grid (the difference is the error estimate);
    ``neutral``: the supremum of the neutral root chains (analytic; their high-frequency part is
    not resolved by any grid)."""

    real_part: float
    discrete: complex
    coarse: complex
    neutral: float
    unbounded: bool
    converged: bool


def rightmost(
    plant: Plant, *, k_w: GainFunction, k_x: GainFunction, perturbation: ActuatorPerturbation = ActuatorPerturbation(),
    nominal: Plant | None = None, n_w: int = 32, n_x: int = 128, refine: int = 2, n_delay: int = 48,
) -> RightmostEigenvalue:
    """The rightmost real part of the loop: dense QZ on the coarse grid (every eigenvalue), then
    shift-invert Arnoldi on ``refine`` times finer grids at the rightmost few found there."""
    loop = perturbed_loop(plant, k_w=k_w, k_x=k_x, n_w=n_w, n_x=n_x, perturbation=perturbation,
                          nominal=nominal, n_delay=n_delay)
    ev = _dense_eigenvalues(loop.M, loop.A)
    # the rightmost few distinct candidates (upper half plane) seed the fine grid
    cand = [e for e in ev[:12] if e.imag >= -1e-9][:4]
    fine = ev[0]
    if refine > 1 and cand:
        floop = perturbed_loop(plant, k_w=k_w, k_x=k_x, n_w=refine * n_w, n_x=refine * n_x, perturbation=perturbation,
                               nominal=nominal, n_delay=refine * n_delay)
        found = _near(floop.M, floop.A, [complex(c) + 0.05 * max(1.0, abs(c.real)) for c in cand], k=4)
        if found.size:
            fine = found[0]
    hf = _loop_high_frequency(plant, perturbation=perturbation, nominal=nominal)
    if hf is not None:
        return RightmostEigenvalue(math.inf, complex(fine), complex(ev[0]), math.inf, True, False)
    neutral = _loop_neutral(plant, perturbation=perturbation, nominal=nominal)
    real = max(float(fine.real), neutral)
    conv = abs(fine.real - ev[0].real) <= 0.05 * max(1.0, abs(fine.real))
    return RightmostEigenvalue(real, complex(fine), complex(ev[0]), neutral, False, bool(conv))


def _surrogate(plant: Plant, *, perturbation: ActuatorPerturbation, nominal: Plant | None) -> Plant:
    """The open loop whose high-frequency part equals the closed loop's at delay 0: the residual
    reflection Q_- - g (1 - kappa) Q_-^nom and the residual G_3^2 - g G_3^{2,nom}."""
    nom = nominal if nominal is not None else plant
    g, kappa = perturbation.gain, perturbation.reflection_kept
    Qm = plant.Qminus - g * (1.0 - kappa) * nom.Qminus
    G32 = plant.block("G3_2").value() - g * nom.block("G3_2").value()
    coupling = {k: v for k, v in plant.coupling.items() if k != "G3_2"}
    if np.any(np.abs(G32) > 1e-14):
        coupling["G3_2"] = MatrixFunction.constant(G32)
    return replace(plant, Qminus=Qm, coupling=coupling, source=None)


def _loop_high_frequency(plant: Plant, *, perturbation: ActuatorPerturbation, nominal: Plant | None) -> Any:
    """The high-frequency report of the loop where its spectrum is unbounded, else None."""
    from .spectrum import high_frequency_analysis

    if perturbation.delay > 0.0:
        # the delayed cancellation never removes a w'(1) path: the open loop's own report decides
        hf = high_frequency_analysis(plant)
        return hf if hf.unbounded else None
    hf = high_frequency_analysis(_surrogate(plant, perturbation=perturbation, nominal=nominal))
    return hf if hf.unbounded else None


def _loop_neutral(plant: Plant, *, perturbation: ActuatorPerturbation, nominal: Plant | None) -> float:
    from .spectrum import neutral_abscissa

    if plant.n_plus == 0:
        return -math.inf
    if perturbation.delay > 0.0 and nominal is None:
        return delayed_neutral_abscissa(plant, delay=perturbation.delay, gain=perturbation.gain,
                                        reflection_kept=perturbation.reflection_kept)
    if perturbation.delay > 0.0:  # pragma: no cover - not used: mismatch is studied without delay
        raise NotImplementedError("the neutral abscissa of a delayed mismatched loop")
    tm, tp = _tau(plant)
    s = _surrogate(plant, perturbation=perturbation, nominal=nominal)
    return neutral_abscissa(s.Qminus, s.Qplus, tm, tp)


# ------------------------------------------------------------------------ delay margin
@dataclass(frozen=True)
class DelayMargin:
    """The delay margin of the loop (module docstring).

    ``margin``: the largest delta of exponential stability on [0, margin) (0 where there is none;
    inf where every delay tried keeps the loop stable); ``reason``: in words;
    ``crossing_frequency``: omega of the root that reaches the imaginary axis at ``margin``;
    ``coarse_margin``: the same on the coarse grid (difference = error estimate);
    ``neutral_radius``: rho_delta; ``stable_without_delay``: alpha(0) < 0; ``tail_gain``, ``converged``:
    the loop gain near the resolution limit and whether the grids agree;
    ``check_below``/``check_above``: real parts of the spectrum's eigenvalue nearest i omega at
    0.98 and 1.02 times the margin (negative, then positive, where the margin is right)."""

    margin: float
    reason: str
    crossing_frequency: float | None
    coarse_margin: float | None
    neutral_radius: float
    stable_without_delay: bool
    check_below: float | None = None
    check_above: float | None = None
    #: largest loop gain |l| in the upper half of the resolved band; converged: grids agree to 2 %
    tail_gain: float = 0.0
    converged: bool = True


def _pairs(e0: np.ndarray, e1: np.ndarray) -> list[tuple[complex, complex]]:
    """The eigenvalues at two neighbouring frequencies matched branch by branch (nearest first;
    ``eigvals`` returns them in no particular order)."""
    left = list(range(e1.size))
    out = []
    for i in np.argsort(np.abs(e0)):
        j = min(left, key=lambda k: abs(e1[k] - e0[i]))
        left.remove(j)
        out.append((complex(e0[i]), complex(e1[j])))
    return out


def _crossings(L: np.ndarray, omegas: np.ndarray) -> list[tuple[float, float]]:
    """(delta, omega) with e^{i omega delta} an eigenvalue of L(i omega) of modulus 1 (grid level)."""
    ell = np.linalg.eigvals(L)  # (K, m)
    out: list[tuple[float, float]] = []
    for k in range(len(omegas) - 1):
        for a0, a1 in _pairs(ell[k], ell[k + 1]):
            fa, fb = abs(a0) - 1.0, abs(a1) - 1.0
            if fa * fb < 0:
                t = fa / (fa - fb)
                w = float(omegas[k] + t * (omegas[k + 1] - omegas[k]))
                ph = float(np.angle(a0 + t * (a1 - a0))) % (2.0 * math.pi)
                if w > 0.0:
                    out.append((ph / w, w))
    return out


def _polish_crossing(plant: Plant, k_w: GainFunction, k_x: GainFunction, omega: float, bracket: float,
                     n_w: int, n_x: int, kappa: float) -> tuple[float, float] | None:
    """Refine a crossing: |l(i omega)| = 1 by Brent's method in omega near ``omega``."""
    def ell(w: float) -> np.ndarray:
        return np.linalg.eigvals(loop_transfer(plant, k_w=k_w, k_x=k_x, omegas=np.array([w]), n_w=n_w, n_x=n_x,
                                               reflection_kept=kappa)[0])

    def f(w: float) -> float:
        return float(np.prod(np.abs(ell(w)) - 1.0))

    a, b = max(omega - bracket, 1e-9), omega + bracket
    if f(a) * f(b) > 0:
        return None
    w = float(optimize.brentq(f, a, b, xtol=1e-10, rtol=1e-12))
    e = ell(w)
    j = int(np.argmin(np.abs(np.abs(e) - 1.0)))
    return (float(np.angle(e[j])) % (2.0 * math.pi)) / w, w


def delay_margin(
    plant: Plant, *, k_w: GainFunction, k_x: GainFunction, reflection_kept: float = 0.0,
    options: RobustnessOptions = RobustnessOptions(), check: bool = True,
) -> DelayMargin:
    """The delay margin of the state-feedback loop (module docstring)."""
    rob = delay_robustness(plant)
    c = abs(1.0 - reflection_kept)
    rho_d = (1.0 + c) * rob.reflection_gain
    if rob.unbounded_open_loop:
        return DelayMargin(0.0, rob.reason, None, None, math.inf, True)
    if rho_d >= 1.0:
        kind = "the paper's design cancels Q_- x_+(1) exactly" if reflection_kept == 0.0 else (
            f"the design cancels {1 - reflection_kept:.4g} of Q_- x_+(1)")
        reason = (
            f"zero delay margin: {kind}, so at high frequency the reflection path x_+(1) -> x_-(1) carries Q_- at once "
            f"(the plant) and -{1 - reflection_kept:.4g} Q_- delayed (the controller); their phases decouple along the "
            f"root chains and the loop gain reaches rho_delta = (1 + {c:.4g}) rho_0 = {rho_d:.4g} >= 1 "
            f"(rho_0 = {rob.reflection_gain:.4g}): unstable for every delta > 0 ({_REFERENCES})"
        )
        if rob.possible:
            lo, hi = rob.keep_reflection or (0.0, 0.0)
            reason += f"; keeping kappa in ({lo:.4g}, {hi:.4g}) of the reflection is delay-robust"
        return DelayMargin(0.0, reason, None, None, rho_d, True)
    # stability without delay
    r0 = rightmost(plant, k_w=k_w, k_x=k_x, perturbation=ActuatorPerturbation(reflection_kept=reflection_kept),
                   n_w=options.n_w, n_x=max(64, options.n_x // 2), refine=1)
    if r0.real_part >= 0.0:
        return DelayMargin(0.0, f"the loop is not stable even without delay (rightmost real part {r0.real_part:.4g})",
                           None, None, rho_d, False)
    found: list[tuple[float, float] | None] = []
    tail = 0.0
    levels = (1, options.refine) if options.refine > 1 else (1,)
    for level in levels:
        nx, nw = level * options.n_x, level * options.n_w
        om = _omega_grid(plant, options, nx)
        L = loop_transfer(plant, k_w=k_w, k_x=k_x, omegas=om, n_w=nw, n_x=nx, reflection_kept=reflection_kept)
        # the loop gain in the upper half of the resolved band: near 1 there, crossings may lie beyond it
        tail = float(np.max(np.abs(np.linalg.eigvals(L[om >= 0.5 * om[-1]]))))
        cr = _crossings(L, om)
        if not cr:
            found.append(None)
            continue
        d, w = min(cr)
        pol = _polish_crossing(plant, k_w, k_x, w, 2.0 * float(np.max(np.diff(om))), nw, nx, reflection_kept)
        found.append(pol if pol is not None else (d, w))
    fine = found[-1]
    coarse = found[0][0] if found[0] is not None and len(found) > 1 else None
    wmax = _omega_grid(plant, options, levels[-1] * options.n_x)[-1]
    caveat = ""
    if tail >= 0.9:
        caveat = (f"; caution: the loop gain is still {tail:.3g} (near 1) at the highest resolved frequencies "
                  f"(omega <= {wmax:.4g}): a crossing beyond them, at a smaller delay, is not excluded (refine)")
    if fine is None:
        reason = (f"stable for every delay: |l(i omega)| != 1 for every eigenvalue l of the loop transfer up to omega = "
                  f"{wmax:.4g} (resolved), and the neutral part is robust (rho_delta = {rho_d:.4g} < 1)" + caveat)
        return DelayMargin(math.inf, reason, None, coarse, rho_d, True, tail_gain=tail, converged=tail < 0.9)
    margin, omega = fine
    reason = (
        f"the neutral part is delay-robust (rho_delta = (1 + {c:.4g}) rho_0 = {rho_d:.4g} < 1), so stability is lost at "
        f"finite frequency: at delta = {margin:.5g} a root crosses the imaginary axis at s = +-{omega:.5g}i "
        f"(an eigenvalue of the loop transfer L(i omega) has modulus 1 and phase omega delta)" + caveat
    )
    converged = tail < 0.9 and (coarse is None or abs(coarse - margin) <= 0.02 * margin)
    if coarse is not None and abs(coarse - margin) > 0.02 * margin:
        reason += f"; not converged under refinement (coarse grid: {coarse:.5g})"
    below = above = None
    if check:
        below, above = _check_crossing(plant, k_w, k_x, margin, omega, reflection_kept, options)
    return DelayMargin(float(margin), reason, float(omega), coarse, rho_d, True, below, above, tail, converged)


def _check_crossing(plant: Plant, k_w: GainFunction, k_x: GainFunction, margin: float, omega: float, kappa: float,
                    options: RobustnessOptions) -> tuple[float, float]:
    """Real parts of the loop's eigenvalue nearest i omega at 0.98 and 1.02 times the margin (spectrum check)."""
    out = []
    nw, nx = options.refine * options.n_w, options.refine * options.n_x
    for f in (0.98, 1.02):
        loop = perturbed_loop(plant, k_w=k_w, k_x=k_x, n_w=nw, n_x=nx,
                              perturbation=ActuatorPerturbation(delay=f * margin, reflection_kept=kappa),
                              n_delay=options.n_delay)
        ev = _near(loop.M, loop.A, [1j * omega], k=4)
        out.append(float(ev[np.argmin(np.abs(ev - 1j * omega))].real))
    return out[0], out[1]


# ------------------------------------------------------------------------- gain margin
@dataclass(frozen=True)
class GainMargin:
    """The interval (low, high) of gain scalings g = 1 + eps of u that keep the loop stable
    (open: at an end point a root is on the imaginary axis; +-inf where unbounded), with the
    reason for each end in words and the frequency of the root there (None: high frequency)."""

    low: float
    high: float
    reason: str
    low_frequency: float | None
    high_frequency: float | None
    coarse: tuple[float, float] | None = None


def _real_axis_crossings(L: np.ndarray, omegas: np.ndarray) -> list[tuple[float, float]]:
    """(g, omega) with g l = 1 for a real eigenvalue l of L(i omega) (omega = 0 included as l(0))."""
    ell = np.linalg.eigvals(L)
    out: list[tuple[float, float]] = []
    for k in range(len(omegas) - 1):
        for a0, a1 in _pairs(ell[k], ell[k + 1]):
            if a0.imag * a1.imag < 0:
                t = a0.imag / (a0.imag - a1.imag)
                lr = float((a0 + t * (a1 - a0)).real)
                if lr != 0.0:
                    out.append((1.0 / lr, float(omegas[k] + t * (omegas[k + 1] - omegas[k]))))
    for l0 in ell[0]:  # omega = 0: a real eigenvalue of L(0), a root at s = 0
        if l0.real != 0.0 and abs(l0.imag) <= 1e-8 * abs(l0):
            out.append((1.0 / float(l0.real), 0.0))
    return out


def gain_margin(
    plant: Plant, *, k_w: GainFunction, k_x: GainFunction, reflection_kept: float = 0.0,
    options: RobustnessOptions = RobustnessOptions(),
) -> GainMargin:
    """The gain margin (module docstring): real-axis crossings of the eigenvalues of L(i omega),
    bounded by the neutral part |1 - g (1 - kappa)| rho_0 < 1 and, with a w'(1) path, g = 1."""
    from .spectrum import high_frequency_analysis

    kappa = reflection_kept
    if high_frequency_analysis(plant).unbounded:
        reason = ("no gain margin: u scaled by g != 1 leaves (1 - g) G_3^2 w'(1) uncancelled, and the open loop's "
                  "w'(1) path (G_3^2 w'(1) with w(1) = H_3^1 x_-(0)) makes the spectrum unbounded to the right")
        return GainMargin(1.0, 1.0, reason, None, None)
    rho0 = reflection_gain(plant.Qminus, plant.Qplus)
    if rho0 > 0.0 and kappa != 1.0:
        a, b = (1.0 - 1.0 / rho0) / (1.0 - kappa), (1.0 + 1.0 / rho0) / (1.0 - kappa)
        n_lo, n_hi = min(a, b), max(a, b)
    else:
        n_lo, n_hi = -math.inf, math.inf
    results: list[tuple[float, float, float | None, float | None]] = []
    for level in (1, options.refine) if options.refine > 1 else (1,):
        om = _omega_grid(plant, options, options.n_x)
        L = loop_transfer(plant, k_w=k_w, k_x=k_x, omegas=om, n_w=level * options.n_w, n_x=level * options.n_x,
                          reflection_kept=kappa)
        cr = _real_axis_crossings(L, om)
        hi, w_hi = n_hi, None
        lo, w_lo = n_lo, None
        for g, w in cr:
            if 1.0 < g < hi:
                hi, w_hi = g, w
            if lo < g < 1.0:
                lo, w_lo = g, w
        results.append((lo, hi, w_lo, w_hi))
    lo, hi, w_lo, w_hi = results[-1]

    def why(g: float, w: float | None) -> str:
        if not math.isfinite(g):
            return "none"
        if w is None:
            return (f"{g:.5g} (high frequency: the residual reflection (1 - g (1 - kappa)) Q_- x_+(1) reaches loop gain "
                    f"1, rho_0 = {rho0:.4g})")
        return f"{g:.5g} (a root crosses the imaginary axis at s = +-{w:.5g}i)"

    reason = f"stable for g in ({lo:.5g}, {hi:.5g}): lower end {why(lo, w_lo)}; upper end {why(hi, w_hi)}"
    coarse = (results[0][0], results[0][1]) if len(results) > 1 else None
    return GainMargin(float(lo), float(hi), reason, w_lo, w_hi, coarse)


# -------------------------------------------------------------------------- mismatch
class _Scaled:
    """c * f (a plant coefficient scaled)."""

    def __init__(self, f: Callable[..., Any], c: float) -> None:
        self.f, self.c = f, c

    def __call__(self, **kw: Any) -> Any:
        return self.c * np.asarray(self.f(**kw), dtype=float)


def _scale_mf(mf: MatrixFunction, c: float) -> MatrixFunction:
    return MatrixFunction(entries=tuple(tuple(_Scaled(f, c) for f in row) for row in mf.entries), args=mf.args,
                          empty_cols=mf.empty_cols)


def mismatched_plant(plant: Plant, coefficient: str, factor: float) -> Plant:
    """The plant with one coefficient (``MISMATCH_COEFFICIENTS`` or a coupling block name) multiplied
    by ``factor``."""
    if coefficient == "theta":
        return replace(plant, theta=tuple(_Scaled(f, factor) for f in plant.theta), source=None)
    if coefficient == "lambda":
        return replace(plant, lam=tuple(_Scaled(f, factor) for f in plant.lam), source=None)
    if coefficient in ("F", "A"):
        return replace(plant, **{coefficient: _scale_mf(getattr(plant, coefficient), factor)}, source=None)
    if coefficient in ("Q0", "Qplus", "Qminus"):
        return replace(plant, **{coefficient: factor * getattr(plant, coefficient)}, source=None)
    if coefficient in plant.coupling:
        coupling = dict(plant.coupling)
        coupling[coefficient] = _scale_mf(coupling[coefficient], factor)
        return replace(plant, coupling=coupling, source=None)
    raise KeyError(f"unknown coefficient {coefficient!r} (one of {', '.join(MISMATCH_COEFFICIENTS)} or a coupling block)")


def mismatch_coefficients(plant: Plant) -> list[str]:
    """The coefficients of ``plant`` whose mismatch is studied: those that are not zero."""
    out = [c for c in MISMATCH_COEFFICIENTS if not (c in ("Qplus", "Qminus") and plant.n_plus == 0)]
    out = [c for c in out if c not in ("F", "A", "Q0", "Qplus", "Qminus") or np.any(_sample(plant, c))]
    return out + sorted(k for k in plant.coupling if not plant.coupling[k].is_zero())


def _sample(plant: Plant, c: str) -> np.ndarray:
    if c in ("F", "A"):
        return getattr(plant, c).sample()
    return np.asarray(getattr(plant, c))


@dataclass(frozen=True)
class MismatchSensitivity:
    """``change[c]``: rightmost real part of the true plant (coefficient c times 1 + mismatch)
    with the nominal gains minus that of the nominal loop (+inf: the true loop's spectrum is
    unbounded); ``nominal``: the nominal loop's rightmost real part."""

    mismatch: float
    nominal: float
    change: dict[str, float]
    reasons: dict[str, str] = field(default_factory=dict)


def mismatch_sensitivity(
    plant: Plant, *, k_w: GainFunction, k_x: GainFunction, reflection_kept: float = 0.0,
    options: RobustnessOptions = RobustnessOptions(), coefficients: Sequence[str] | None = None,
) -> MismatchSensitivity:
    """The change of the rightmost real part under a relative mismatch of each plant coefficient."""
    pert = ActuatorPerturbation(reflection_kept=reflection_kept)
    kw = dict(n_w=options.n_w, n_x=max(64, options.n_x // 2), refine=options.refine)
    nominal = rightmost(plant, k_w=k_w, k_x=k_x, perturbation=pert, **kw)  # type: ignore[arg-type]
    change: dict[str, float] = {}
    reasons: dict[str, str] = {}
    for c in coefficients if coefficients is not None else mismatch_coefficients(plant):
        true = mismatched_plant(plant, c, 1.0 + options.mismatch)
        r = rightmost(true, k_w=k_w, k_x=k_x, perturbation=pert, nominal=plant, **kw)  # type: ignore[arg-type]
        change[c] = r.real_part - nominal.real_part if math.isfinite(r.real_part) else math.inf
        if r.unbounded:
            reasons[c] = ("unbounded: the controller's -G_3^2 w'(1) no longer cancels the plant's, and the residual "
                          "w'(1) path makes the spectrum unbounded to the right")
        elif r.neutral >= r.discrete.real:
            reasons[c] = "set by the neutral chains of the residual boundary reflection"
    return MismatchSensitivity(options.mismatch, nominal.real_part, change, reasons)


# ------------------------------------------------------------------------ the figure
def rightmost_against_delay(
    plant: Plant, *, k_w: GainFunction, k_x: GainFunction, delays: np.ndarray, reflection_kept: float = 0.0,
    n_w: int = 24, n_x: int = 96, n_delay: int = 32, progress: Callable[[float], None] | None = None,
    neutral: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each delay: (rightmost real part of the discretised loop (dense QZ), the neutral chains'
    supremum (analytic; +inf with a w'(1) path; NaN unless ``neutral``: it does not depend on the
    grid), delays).  The discrete curve of a loop with an unbounded spectrum grows with the grid
    (shown by the figure's two grids)."""
    from .spectrum import high_frequency_analysis

    unbounded = high_frequency_analysis(plant).unbounded
    disc = np.empty(len(delays))
    neut = np.empty(len(delays))
    for k, d in enumerate(np.asarray(delays, dtype=float)):
        pert = ActuatorPerturbation(delay=float(d), reflection_kept=reflection_kept)
        loop = perturbed_loop(plant, k_w=k_w, k_x=k_x, n_w=n_w, n_x=n_x, perturbation=pert, n_delay=n_delay)
        disc[k] = float(_dense_eigenvalues(loop.M, loop.A)[0].real)
        if not neutral:
            neut[k] = math.nan
        elif unbounded and d > 0:
            neut[k] = math.inf
        else:
            neut[k] = _loop_neutral(plant, perturbation=pert, nominal=None)
        if progress is not None:
            progress((k + 1) / len(delays))
    return np.asarray(delays, dtype=float), disc, neut


# ------------------------------------------------------------------------ the report
@dataclass(frozen=True)
class RobustnessReport:
    """Everything ``robustness`` reports (``as_json``: the keys of the contract and more)."""

    plant_robustness: DelayRobustness
    delay: DelayMargin
    gain: GainMargin
    sensitivity: MismatchSensitivity
    reflection_kept: float
    alpha_c: float | None
    #: rightmost real part of the loop without delay with the kept reflection, and with kappa = 0
    alpha: float
    alpha_full_cancellation: float
    compensator: str

    @property
    def decay_rate_price(self) -> float:
        """How much decay rate the kept reflection gives up: alpha(kappa) - alpha(0)."""
        return self.alpha - self.alpha_full_cancellation

    def as_json(self) -> dict[str, Any]:
        def num(v: float | None) -> float | None:
            return float(v) if v is not None and math.isfinite(v) else None

        return {
            "delay_margin": num(self.delay.margin),
            "delay_margin_reason": self.delay.reason,
            "delay_margin_crossing_frequency": num(self.delay.crossing_frequency),
            "delay_margin_error": (num(abs(self.delay.margin - self.delay.coarse_margin))
                                   if self.delay.coarse_margin is not None and math.isfinite(self.delay.margin) else None),
            "gain_margin": [num(self.gain.low) if math.isfinite(self.gain.low) else None,
                            num(self.gain.high) if math.isfinite(self.gain.high) else None],
            "gain_margin_reason": self.gain.reason,
            "sensitivity": {k: num(v) for k, v in self.sensitivity.change.items()},
            "sensitivity_mismatch": self.sensitivity.mismatch,
            "sensitivity_reasons": dict(self.sensitivity.reasons),
            "reflection_kept": self.reflection_kept,
            "alpha_c": num(self.alpha_c),
            "rightmost_real_part": num(self.alpha),
            "rightmost_real_part_full_cancellation": num(self.alpha_full_cancellation),
            "decay_rate_price": num(self.decay_rate_price),
            "compensator": self.compensator,
            **self.plant_robustness.as_json(),
        }


def robustness_report(
    plant: Plant, *, k_w: GainFunction, k_x: GainFunction, alpha_c: float | None = None,
    reflection_kept: float = 0.0, options: RobustnessOptions = RobustnessOptions(),
    progress: Callable[[str], None] | None = None,
) -> RobustnessReport:
    """Delay margin, gain margin and mismatch sensitivities of the state-feedback loop."""
    say = progress if progress is not None else (lambda s: None)
    say("delay margin")
    rob = delay_robustness(plant)
    dm = delay_margin(plant, k_w=k_w, k_x=k_x, reflection_kept=reflection_kept, options=options)
    say("gain margin")
    gm = gain_margin(plant, k_w=k_w, k_x=k_x, reflection_kept=reflection_kept, options=options)
    say("mismatch sensitivities")
    sens = mismatch_sensitivity(plant, k_w=k_w, k_x=k_x, reflection_kept=reflection_kept, options=options)
    alpha = sens.nominal
    if reflection_kept != 0.0:
        say("decay rate without the kept reflection")
        full = rightmost(plant, k_w=k_w, k_x=k_x, n_w=options.n_w, n_x=max(64, options.n_x // 2),
                         refine=options.refine).real_part
    else:
        full = alpha
    comp = ("compensator: with the observer fed the applied input u(t - delta), the error system (obse) does not "
            "depend on u (separation), so the compensator's margins are the state feedback's"
            + (" (here zero: " + rob.reason.split(":")[0] + ")" if not rob.possible else ""))
    return RobustnessReport(rob, dm, gm, sens, float(reflection_kept), alpha_c, float(alpha), float(full), comp)
