"""The parabolic target systems and their spectra (Theorems 1 and 2).

With mu = 0, the target (parasysttf)-(parasys3ttf) for epsilon~_- = 0 reads
w~_t = Theta w~'' + F~0(z) w~(0), w~'(0) = 0, w~(1) = 0.  F~0 is strictly lower triangular, so the
spectrum is the union of the Sturm-Liouville spectra of theta_i d^2/dz^2 with w'(0) = 0, w(1) = 0.
The observer target (parasysoet3)-(obsprb) has the strictly upper triangular F-bar_0 in its
boundary condition instead: the same union.  mu_max is its largest element; the predicted decay
rates are alpha_c = mu_max - mu_c and alpha_o = mu_max - mu_o.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from ..plant import Plant
from ..spectrum import chebyshev_grid

__all__ = ["target_eigenvalues", "mu_max"]


def target_eigenvalues(plant: Plant, *, count: int = 6, n_cheb: int = 64) -> np.ndarray:
    """The ``count`` largest eigenvalues of the target's parabolic part for mu = 0 (sorted, real).

    Chebyshev collocation of theta_i(z) v'' = mu v with v'(0) = 0, v(1) = 0 for each i (boundary
    rows removed), converged to rounding for the smooth theta of a plant file at n_cheb = 64.
    The result is kept on the plant object (a frozen value; the design, its check and a study's
    draw ask for it several times).
    """
    cache: dict[tuple[int, int], np.ndarray] = plant.__dict__.setdefault("_target_eigenvalues", {})
    key = (int(count), int(n_cheb))
    if key not in cache:
        cache[key] = _target_eigenvalues(plant, count=count, n_cheb=n_cheb)
    return cache[key].copy()


def _target_eigenvalues(plant: Plant, *, count: int, n_cheb: int) -> np.ndarray:
    g = chebyshev_grid(n_cheb)
    z, D = g.z, g.D
    D2 = D @ D
    out: list[np.ndarray] = []
    for i in range(plant.n_minus):
        th = plant.Theta(z)[:, i]
        A = th[:, None] * D2
        # rows: 0 is z = 0 (Neumann), N is z = 1 (Dirichlet); eliminate the Neumann node
        inner = np.arange(1, n_cheb)
        # v_0 from v'(0) = 0: D[0, :] v = 0
        c = -D[0, inner] / D[0, 0]
        Ar = A[np.ix_(inner, inner)] + np.outer(A[inner, 0], c)
        ev = sla.eigvals(Ar)
        ev = np.sort(ev.real[np.abs(ev.imag) < 1e-8 * np.abs(ev).max()])[::-1]
        out.append(ev[: 2 * count])
    allv = np.sort(np.concatenate(out))[::-1]
    return allv[:count]


def mu_max(plant: Plant) -> float:
    """The largest eigenvalue of the parabolic target for mu = 0 (Theorem 1's mu_max)."""
    return float(target_eigenvalues(plant, count=1)[0])
