"""Every design checks itself against its target spectrum (Theorems 1 and 2).

A wrong gain looks exactly like a right one until the loop is closed.  So each design closes its
loop, on a discretisation that shares no code with the kernel solvers (the simulator's P1 FEM +
upwind FD DAE of :func:`~backstepping.simulate.system.discretise`), and compares the rightmost
eigenvalues with the target spectrum:

* state feedback: the closed loop (plant) + (sff1), (sfb2) is equivalent to (plantttf), whose
  spectrum is the union of the Sturm-Liouville spectra of theta_i d^2/dz^2 (w'(0) = 0, w(1) = 0)
  shifted by -mu_c (the transport parts vanish in finite time); its rightmost point is
  alpha_c = mu_max - mu_c;
* observer: the error system (obse) with the gains (obsgain1), (obsgain2) is equivalent to the
  target (obset3), the same union shifted by -mu_o (alpha_o = mu_max - mu_o).

How.  The finite eigenvalues of the pencil (A, M) of the closed loop (the error system) are found
by shift-invert Arnoldi (one sparse LU per shift; ARPACK on (A - sigma M)^{-1} M) at shifts to the
right of the target eigenvalues: O(N) work, some tens of milliseconds where a dense QZ of the same
pencil takes seconds.  The parabolic grid's O(h_w^2)
eigenvalue error is removed by Richardson extrapolation over n_w and 2 n_w (``VERIFY_N_W``); the
hyperbolic grid (``VERIFY_N_X``) resolves the transport well enough that its spurious modes (the
discrete transport does not vanish in finite time) stay far to the left of the targets compared.

The check verifies its own grids: it runs on two levels of grids (``VERIFY_LEVELS``: (n_w pair,
n_x) = ((48, 96), 192) and ((96, 192), 384)) and takes the finer; where the two differ by more
than a quarter of the tolerance (a gain with features finer than the coarse grid: a 4x2 observer
with H_3^3 moved by 9e-3 between them, then by 3e-4 on the next), it refines once more
(((192, 384), 768)).  ``check_error`` is the last difference between levels: the check's own error
estimate, reported next to ``relative_error``.

Pass criterion: each target eigenvalue t_k with |t_k| <= ``COMPARE_SPAN`` |t_1| (of the three
reported) has a discrete eigenvalue within ``tolerance * |t_k|``, and no discrete eigenvalue found
lies to the right of t_1 + tolerance * |t_1|.  ``relative_error`` is the largest of those relative
distances.
The default tolerance (``VERIFY_TOLERANCE``) is set from measurements (``docs/verification.md``,
``benchmarks/random_plants.py``): designs that are right verify to about 1e-3 at the default kernel
grid, the failures this check exists for were 4 % to 12 % off.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..plant import Plant
from .target import target_eigenvalues

__all__ = [
    "GROWTH_NOTE",
    "SpectrumVerification",
    "conditioning_note",
    "VERIFY_TOLERANCE",
    "pencil_eigenvalues_near",
    "verify_observer",
    "verify_state_feedback",
]

#: relative tolerance of the spectrum check (measured: ``docs/verification.md``)
VERIFY_TOLERANCE = 5e-3
#: the levels of the check's grids: (Richardson pair of parabolic grids, hyperbolic grid); the
#: first two always run, the third where they disagree (module docstring)
VERIFY_LEVELS: tuple[tuple[tuple[int, int], int], ...] = (((48, 96), 192), ((96, 192), 384), ((192, 384), 768))
#: the levels agree when their nearest eigenvalues to the compared targets differ by at most this
#: fraction of the tolerance
LEVEL_AGREEMENT = 0.25
#: target eigenvalues reported
COUNT = 3
#: those with |t_k| <= COMPARE_SPAN |t_1| are compared: the check's own grid error grows with
#: |t_k| (example 1's third, -18.04 = 3.4 t_1, moves by 1 % between n_x = 96 and 768; a 3x1
#: plant with interior singular gains, random seed 1012: its third, 1.95 t_1, is 1.3e-2 off on the
#: check's grids where grids 4 times finer give 4.4e-3, while its first two agree to 2e-4)
COMPARE_SPAN = 1.5

Pencil = tuple[sp.csr_matrix, sp.csr_matrix]


@dataclass(frozen=True)
class SpectrumVerification:
    """The outcome of a design's spectrum check.

    ``rightmost``: the ``COUNT`` rightmost discrete eigenvalues found (extrapolated in n_w);
    ``target``: the ``COUNT`` rightmost target eigenvalues; ``errors[k]``: the relative distance of
    target k to the nearest discrete eigenvalue; ``right_excess``: how far (relative to |t_1|) the
    rightmost discrete eigenvalue lies to the right of t_1 (0 where it does not);
    ``relative_error`` = max(errors, right_excess); ``passed`` = relative_error <= tolerance.
    """

    loop: str  # "controller" or "observer"
    rightmost: np.ndarray
    target: np.ndarray
    errors: np.ndarray
    right_excess: float
    relative_error: float
    tolerance: float
    passed: bool
    compared: int
    n_w: tuple[int, int]
    n_x: int
    seconds: float
    eigenvalues: np.ndarray = field(repr=False)
    #: the check's own error estimate: the change of the compared eigenvalues (relative) between
    #: its last two levels of grids
    check_error: float = float("nan")
    #: the kernel grid N of the design checked, and the grids tried before it with their errors
    #: (a design whose check fails is redone on 2 N: ``state_feedback.refined``)
    kernel_grid: int | None = None
    refinements: tuple[tuple[int, float], ...] = ()
    #: what the design knows about a failure's likely cause (e.g. :func:`conditioning_note`), "" if nothing
    note: str = ""

    def as_json(self) -> dict[str, Any]:
        """The ``verification`` entry of ``design --json`` (``docs/verification.md``)."""
        def num(x: float) -> float | None:  # JSON has no inf/NaN: null where the check found nothing
            return float(x) if np.isfinite(x) else None

        return {
            "rightmost": [[float(e.real), float(e.imag)] for e in self.rightmost],
            "target": [float(t) for t in self.target],
            "errors": [num(e) for e in self.errors],
            "compared": int(self.compared),
            "relative_error": num(self.relative_error),
            "check_error": num(self.check_error),
            "tolerance": float(self.tolerance),
            "passed": bool(self.passed),
            "kernel_grid": self.kernel_grid,
            "refinements": [[int(n), num(e)] for n, e in self.refinements],
            "note": self.note,
        }

    def summary(self) -> str:
        """One line for the text output."""
        what = {"controller": "closed loop", "observer": "observer error system"}[self.loop]
        if self.rightmost.size == 0:
            return f"verification of the {what} FAILED: no finite eigenvalue found near the targets"
        lead = self.rightmost[0]
        verdict = "passed" if self.passed else "FAILED"
        lead_s = f"{lead.real:.4f}" + (f"{lead.imag:+.3f}j" if abs(lead.imag) > 1e-9 else "")
        refined = ""
        if self.refinements:
            tried = ", ".join(f"{e:.1e} at N = {n}" for n, e in self.refinements)
            refined = f"; kernel grid refined to N = {self.kernel_grid} after {tried}"
        return (f"verification of the {what} {verdict}: rightmost eigenvalue {lead_s} vs target "
                f"{self.target[0]:.4f}, relative error {self.relative_error:.1e} (tolerance {self.tolerance:.0e})"
                + refined + (f"; {self.note}" if self.note else ""))


#: a cascade kernel whose weakly singular term amplifies its traces by more than exp(this) is
#: named as the likely cause of a failed check (measured: the failing observers of
#: docs/methods-observer.md section 8 have 6.0 and 13.7; those that verify at most 5.2)
GROWTH_NOTE = 5.5


def conditioning_note(growth: np.ndarray | None, *, kernel: str) -> str:
    """The note of a failed check whose cascade kernel ``kernel`` has ``singular_growth`` g with
    max g > ``GROWTH_NOTE`` ("" otherwise, or without g): its gains carry a factor exp(g) however
    right they are."""
    g = float(np.max(growth)) if growth is not None and np.size(growth) else 0.0
    if g <= GROWTH_NOTE:
        return ""
    return (f"ill-conditioned: the (1 - zeta)^(-1/2) term of {kernel} amplifies the kernels by about exp({g:.1f}) = "
            f"{np.exp(g):.1e} (docs/methods-observer.md section 8); a finer kernel grid (--n) may still verify it")


def pencil_eigenvalues_near(M: sp.spmatrix, A: sp.spmatrix, shifts: np.ndarray, *, k: int = 6) -> np.ndarray:
    """Finite eigenvalues lambda of A v = lambda M v nearest to each shift (shift-invert Arnoldi).

    For a shift sigma, the eigenvalues mu of (A - sigma M)^{-1} M of largest modulus give
    lambda = sigma + 1/mu (the infinite eigenvalues of a singular M map to mu = 0).  Returns the
    union over the shifts (duplicates within 1e-7 relative removed; conjugates added for real
    pencils), sorted by decreasing real part."""
    from ..simulate.integrate import linear_solver

    out: list[np.ndarray] = []
    Mc = sp.csc_matrix(M)
    for s in np.atleast_1d(shifts):
        sigma: complex | float = complex(s) if complex(s).imag != 0.0 else float(complex(s).real)
        dtype = complex if isinstance(sigma, complex) else float
        solve = linear_solver(sp.csc_matrix(A - sigma * Mc, dtype=dtype)).solve  # Schur form on dense rows
        op = spla.LinearOperator(A.shape, matvec=lambda v, solve=solve: solve(Mc @ v), dtype=dtype)  # type: ignore[misc]
        kk = min(k, A.shape[0] - 2)
        # a fixed start vector: ARPACK's default is random, and the check must be reproducible
        v0 = np.random.default_rng(20261222).standard_normal(A.shape[0]).astype(dtype)
        mu = spla.eigs(op, k=kk, which="LM", return_eigenvectors=False, tol=1e-12,
                       ncv=min(A.shape[0] - 1, max(2 * kk + 1, 20)), v0=v0)
        mu = mu[np.abs(mu) > 1e-12]
        out.append(sigma + 1.0 / mu)
    ev = np.concatenate(out) if out else np.zeros(0, complex)
    ev = np.where(np.abs(ev.imag) <= 1e-8 * np.maximum(np.abs(ev), 1.0), ev.real + 0j, ev)  # ARPACK's rounding
    ev = np.concatenate([ev, np.conj(ev)])
    ev = ev[np.argsort(-ev.real, kind="stable")]
    keep: list[complex] = []
    for e in ev:
        if all(abs(e - q) > 1e-7 * max(1.0, abs(e)) for q in keep):
            keep.append(complex(e))
    return np.array(keep, dtype=complex)


def _shifts(target: np.ndarray) -> np.ndarray:
    """Right of t_1 (by half its modulus: anything that would make the loop slower than alpha_c
    is nearer to it than the targets are) and a little to the right of each further target."""
    scale = max(abs(float(target[0])), 1.0)
    return np.array([target[0] + 0.5 * scale] + [t + 0.05 * max(abs(t), 1.0) for t in target[1:]])


def _richardson(coarse: np.ndarray, fine: np.ndarray, ratio: float) -> np.ndarray:
    """(r^2 fine - coarse) / (r^2 - 1), pairing each fine eigenvalue with its nearest coarse one
    (left as it is where no coarse eigenvalue is within 10 % of it: not a converging mode)."""
    r2 = ratio**2
    out = fine.copy()
    for i, e in enumerate(fine):
        if coarse.size == 0:
            break
        j = int(np.argmin(np.abs(coarse - e)))
        if abs(coarse[j] - e) <= 0.1 * max(abs(e), 1.0):
            out[i] = (r2 * e - coarse[j]) / (r2 - 1.0)
    return out


def _nearest(ev: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The eigenvalue of ``ev`` nearest to each target (NaN where there is none)."""
    if ev.size == 0:
        return np.full(targets.shape, np.nan + 0j)
    return np.array([ev[int(np.argmin(np.abs(ev - t)))] for t in targets])


def verify_spectrum(
    *, loop: str, pencil: Callable[[int, int], Pencil], target: np.ndarray,
    tolerance: float = VERIFY_TOLERANCE,
    levels: tuple[tuple[tuple[int, int], int], ...] = VERIFY_LEVELS,
    failure_note: str = "",
) -> SpectrumVerification:
    """Compare the rightmost eigenvalues of ``pencil(n_w, n_x)`` (extrapolated over each level's
    pair of n_w) with ``target`` (the pass criterion and the levels of the module docstring)."""
    started = time.perf_counter()
    target = np.asarray(target, dtype=float)
    compared = target[np.abs(target) <= COMPARE_SPAN * abs(target[0])]
    shifts = _shifts(compared)
    scale = np.maximum(np.abs(target), 1e-12)

    def level(n_w: tuple[int, int], n_x: int) -> np.ndarray:
        found = [pencil_eigenvalues_near(*pencil(nw, n_x), shifts, k=8) for nw in n_w]
        ev = _richardson(found[0], found[1], n_w[1] / n_w[0])
        return ev[np.argsort(-ev.real, kind="stable")]

    ev = level(*levels[0])
    used = levels[0]
    check_error = float("nan")
    for lv in levels[1:]:
        finer = level(*lv)
        change = np.abs(_nearest(finer, compared) - _nearest(ev, compared)) / scale[: compared.size]
        check_error = float(np.max(change)) if np.all(np.isfinite(change)) else float("inf")
        ev, used = finer, lv
        if check_error <= LEVEL_AGREEMENT * tolerance:
            break
    errors = np.array([np.min(np.abs(ev - t)) / s if ev.size else np.inf for t, s in zip(target, scale, strict=True)])
    excess = max(0.0, float((ev[0].real - target[0]) / scale[0])) if ev.size else np.inf
    rel = float(max(np.max(errors[: compared.size]), excess))
    rightmost = ev[:COUNT]
    passed = bool(rel <= tolerance)
    return SpectrumVerification(
        loop=loop, rightmost=rightmost, target=target, errors=errors, right_excess=excess,
        relative_error=rel, tolerance=float(tolerance), passed=passed, compared=int(compared.size),
        n_w=tuple(used[0]), n_x=int(used[1]), seconds=time.perf_counter() - started, eigenvalues=ev,
        check_error=check_error, note="" if passed else failure_note,
    )


def verify_state_feedback(plant: Plant, *, mu_c: float, k_w: Any, k_x: Any,
                          tolerance: float = VERIFY_TOLERANCE,
                          singular_growth: np.ndarray | None = None) -> SpectrumVerification:
    """The closed loop (plant) + (sff1), (sfb2) against target_eigenvalues - mu_c (Theorem 1);
    ``singular_growth``: the design's ``Q.singular_growth``, named in the note of a failed check."""
    from ..simulate.feedback import close_loop, feedback_matrix
    from ..simulate.system import discretise

    def pencil(nw: int, nx: int) -> Pencil:
        disc = discretise(plant, n_w=nw, n_x=nx)
        return close_loop(disc, feedback_matrix(disc, k_w=k_w, k_x=k_x))

    target = target_eigenvalues(plant, count=COUNT) - mu_c
    return verify_spectrum(loop="controller", pencil=pencil, target=target, tolerance=tolerance,
                           failure_note=conditioning_note(singular_growth, kernel="(app:k2)"))


def verify_observer(plant: Plant, *, mu_o: float, gains: Any,
                    tolerance: float = VERIFY_TOLERANCE,
                    singular_growth: np.ndarray | None = None) -> SpectrumVerification:
    """The observer error system (obse) against target_eigenvalues - mu_o (Theorem 2);
    ``singular_growth``: the design's ``Q.singular_growth``, named in the note of a failed check."""
    from ..simulate.observer import observer_error_system
    from ..simulate.system import discretise

    def pencil(nw: int, nx: int) -> Pencil:
        return observer_error_system(discretise(plant, n_w=nw, n_x=nx), gains)

    target = target_eigenvalues(plant, count=COUNT) - mu_o
    return verify_spectrum(loop="observer", pencil=pencil, target=target, tolerance=tolerance,
                           failure_note=conditioning_note(singular_growth, kernel="(app:k2o)"))
