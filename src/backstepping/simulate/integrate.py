"""Time integration of the linear DAE  M X' = A X + r(t).

The default is Alexander's two-stage, second-order, L-stable and stiffly accurate SDIRK method
(gamma = 1 - 1/sqrt 2).  Both stages use the same matrix M - gamma dt A, factorised once
(sparse LU); the algebraic rows (boundary conditions) hold exactly at every stage, i.e. every
boundary condition is imposed at the same time level as the interior (no lag).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = [
    "IntegrationResult", "LinearSolver", "factorise", "linear_solver", "integrate_dae", "consistent_initial_state", "pure_algebraic_rows", "GAMMA", "forcing_times"]

GAMMA = 1.0 - 1.0 / np.sqrt(2.0)


@dataclass(frozen=True)
class IntegrationResult:
    """Output times, states (n_out, N) and diagnostics."""

    t: np.ndarray
    X: np.ndarray
    dt: float
    steps: int
    factorisation_nnz: int


def pure_algebraic_rows(M: sp.spmatrix) -> np.ndarray:
    """Mask of the rows of M that are zero (purely algebraic rows: no mass term, not even one of the
    consistent flux w'(1) written through other unknowns' derivatives)."""
    return np.asarray(abs(sp.csr_matrix(M)).sum(axis=1)).ravel() == 0


def consistent_initial_state(A: sp.csr_matrix, algebraic: np.ndarray, X0: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """Replace the algebraic unknowns of X0 by the solution of their rows of 0 = A X + r(0)."""
    alg = np.flatnonzero(algebraic)
    if alg.size == 0:
        return X0
    dif = np.flatnonzero(~algebraic)
    A = sp.csr_matrix(A)
    Aaa = A[alg][:, alg].toarray()
    rhs = -(A[alg][:, dif] @ X0[dif] + r0[alg])
    X = X0.copy()
    X[alg] = np.linalg.solve(Aaa, rhs)
    return X


def integrate_dae(
    M: sp.spmatrix,
    A: sp.spmatrix,
    r: Callable[[float], np.ndarray],
    X0: np.ndarray,
    *,
    t_end: float,
    dt: float,
    n_out: int,
    progress: Callable[[float], None] | None = None,
    block_split: int | None = None,
) -> IntegrationResult:
    """Integrate from t = 0 to ``t_end`` with about ``dt`` and ``n_out`` equispaced outputs.

    The step is shrunk so that the output times are hit exactly.  With ``block_split`` = s the
    system must be block upper triangular (rows s.. free of the unknowns ..s, e.g. plant and
    observer error (X, E)): every stage is then solved by block back-substitution with one LU per
    diagonal block (:func:`_block_solver`), so the trailing block evolves exactly as it would alone.
    """
    if t_end <= 0:
        raise ValueError("t_end must be positive")
    n_intervals, steps_per_out, h = _steps(t_end=t_end, dt=dt, n_out=n_out)
    g = GAMMA
    M = sp.csc_matrix(M)
    A = sp.csr_matrix(A)
    if block_split is None:
        factor = linear_solver(sp.csc_matrix(M - g * h * A))
        solve, nnz = factor.solve, factor.nnz
    else:
        solve, nnz = _block_solver(sp.csr_matrix(M - g * h * A), block_split)
    t_out = np.linspace(0.0, t_end, n_intervals + 1)
    X_out = np.empty((n_intervals + 1, X0.size))
    X = X0.astype(float).copy()
    X_out[0] = X
    t = 0.0
    total = n_intervals * steps_per_out
    step = 0
    with np.errstate(under="ignore"):  # decaying states underflow harmlessly
        for k in range(1, n_intervals + 1):
            for _ in range(steps_per_out):
                MX = M @ X
                r1 = r(t + g * h)
                Y1 = solve(MX + g * h * r1)
                F1 = A @ Y1 + r1
                X = solve(MX + (1 - g) * h * F1 + g * h * r(t + h))
                step += 1
                t = step * h
            X_out[k] = X
            if progress is not None:
                progress(step / total)
    return IntegrationResult(t=t_out, X=X_out, dt=h, steps=total, factorisation_nnz=nnz)


#: the other column ordering is taken only where its factors have at most this share of COLAMD's
#: entries (a clear gain; elsewhere the factors, and so the rounding, stay as they were)
ORDERING_GAIN = 0.5


def factorise(S: sp.csc_matrix) -> spla.SuperLU:
    """Sparse LU of a step matrix, with the sparser of two column orderings: COLAMD, or minimum
    degree on S^T + S where COLAMD's factors have over twice as many entries.

    Why: the rows of a feedback law u = int k w + int k x (or of an output injection) are dense,
    and COLAMD orders for S^T S, in which a dense row couples every column.  Measured on example
    2's compensator (the plant and estimate block, 870 unknowns, two dense rows): COLAMD 291 135
    entries and 0.254 ms per solve, minimum degree on S^T + S 13 979 and 0.070 ms; the simulation
    solves ~9 000 times.  Example 1's closed loop (67 147 against 58 216) keeps COLAMD.  The choice
    depends only on S (no timing), so a run is reproducible."""
    lu = spla.splu(S, permc_spec="COLAMD")
    if lu.L.nnz + lu.U.nnz > 4 * S.nnz:
        other = spla.splu(S, permc_spec="MMD_AT_PLUS_A")
        if other.L.nnz + other.U.nnz <= ORDERING_GAIN * (lu.L.nnz + lu.U.nnz):
            return other
    return lu


#: a row with more than this fraction of n entries is "dense" (``linear_solver``)
DENSE_ROW = 0.125
#: the Schur form is used from this many dense rows on, and where they hold at least
#: ``DENSE_SHARE`` of the entries: where they hold less, SuperLU's fill is moderate and the plain
#: LU as fast (example 1's closed loop, G_1^4: 153 dense rows with 25 % of the entries at
#: n_w = 192; its spectrum check 0.31 s plain, 0.35 s in the Schur form; the 4x3 observer of random
#: seed 1017: 98 %, 25.2 s plain, 7.1 s Schur).  The plain LU also keeps the examples' numbers to
#: the bit (the Schur form's dense products round differently with the BLAS thread count)
DENSE_ROWS_MIN = 32
DENSE_SHARE = 0.5


@dataclass(frozen=True)
class LinearSolver:
    """x = S^{-1} b (``solve``) for a factorised S; ``nnz``: entries of its factors (of the sparse
    LU, plus |D|^2 for the dense Schur complement); ``schur``: whether the Schur form is used."""

    solve: Callable[[np.ndarray], np.ndarray]
    nnz: int
    schur: bool


def _plain(S: sp.csc_matrix) -> LinearSolver:
    lu = factorise(S)
    return LinearSolver(solve=lu.solve, nnz=lu.L.nnz + lu.U.nnz, schur=False)


def linear_solver(S: sp.spmatrix) -> LinearSolver:
    """Factorise S (a step matrix M - gamma h A, or a shifted pencil A - sigma M): the sparse LU of
    :func:`factorise`, or, where S has dense rows (the integral couplings of H_1^4, H_1^5, G_1^4,
    G_1^5 give every w equation an entry in every x column), the Schur complement on them.

    With D the dense rows (more than ``DENSE_ROW`` n entries; at least ``DENSE_ROWS_MIN`` and fewer
    than n / 2 of them, holding at least ``DENSE_SHARE`` of the entries) and R the rest, taken as the same indices of the unknowns: S_RR = LU
    (sparse, :func:`factorise`), X = S_RR^{-1} S_RD, C = S_DD - S_DR X (dense, |D| x |D|, LAPACK
    LU); then x_D = C^{-1}(b_D - S_DR S_RR^{-1} b_R), x_R = S_RR^{-1} b_R - X x_D.  Measured on the
    4x3 observer of random seed 1017 at n_w = 192, n_x = 384 (n = 3467, 776 dense rows, 2.1e6
    entries): SuperLU with COLAMD makes 8.8e6 factor entries in 1.09 s and solves in 7.0 ms, the
    Schur form factors in 0.35 s and solves in 1.6 ms; that design's spectrum check 25.2 s -> 7.1 s,
    its eigenvalues the same to 1e-10 (``tests/simulate/test_integrate.py``,
    ``tests/design/test_verification.py``).  Where S_RR is singular, or the solve of a test vector
    leaves a residual above 1e-10 relative, the plain LU is used."""
    import scipy.linalg as sla

    S = sp.csc_matrix(S)
    n = S.shape[0]
    Sr = sp.csr_matrix(S)
    per_row = np.diff(Sr.indptr)
    dense = np.flatnonzero(per_row > DENSE_ROW * n)
    if dense.size < DENSE_ROWS_MIN or dense.size >= n // 2 or per_row[dense].sum() < DENSE_SHARE * Sr.nnz:
        return _plain(S)
    rest = np.setdiff1d(np.arange(n), dense)
    S_R, S_D = Sr[rest], Sr[dense]
    try:
        lu = factorise(sp.csc_matrix(S_R[:, rest]))
    except RuntimeError:  # S_RR singular
        return _plain(S)
    with np.errstate(under="ignore"):  # products of small entries underflow harmlessly
        X = lu.solve(S_R[:, dense].toarray())
        S_DR = S_D[:, rest].toarray()
        C = S_D[:, dense].toarray() - S_DR @ X
    try:
        factor = sla.lu_factor(C, check_finite=True)
    except (ValueError, sla.LinAlgError):
        return _plain(S)

    def solve(b: np.ndarray) -> np.ndarray:
        b = np.asarray(b)
        t = lu.solve(np.ascontiguousarray(b[rest]))
        with np.errstate(under="ignore"):
            x_D = sla.lu_solve(factor, b[dense] - S_DR @ t)
            x_R = t - X @ x_D
        out = np.empty(n, dtype=np.result_type(t, x_D))
        out[rest] = x_R
        out[dense] = x_D
        return out

    probe = np.random.default_rng(1).standard_normal(n).astype(S.dtype)
    y = solve(probe)
    scale = float(spla.norm(S, 1)) * float(np.max(np.abs(y))) + float(np.max(np.abs(probe)))
    if not np.all(np.isfinite(y)) or float(np.max(np.abs(S @ y - probe))) > 1e-10 * scale:
        return _plain(S)
    return LinearSolver(solve=solve, nnz=lu.L.nnz + lu.U.nnz + dense.size**2, schur=True)


def _steps(*, t_end: float, dt: float, n_out: int) -> tuple[int, int, float]:
    """(output intervals, steps per interval, step h) of :func:`integrate_dae`."""
    n_intervals = max(n_out - 1, 1)
    steps_per_out = max(1, int(np.ceil(t_end / n_intervals / dt - 1e-9)))
    return n_intervals, steps_per_out, t_end / (n_intervals * steps_per_out)


def forcing_times(*, t_end: float, dt: float, n_out: int, start: int = 0, count: int | None = None) -> np.ndarray:
    """The times at which :func:`integrate_dae` evaluates the forcing r(t) (and so the input u):
    0, then for every step k the stage time (k + gamma) h and the step's end (k + 1) h, in that
    order; ``start``/``count`` select a slice of them (for long runs)."""
    n_intervals, steps_per_out, h = _steps(t_end=t_end, dt=dt, n_out=n_out)
    total = 1 + 2 * n_intervals * steps_per_out
    stop = total if count is None else min(total, start + count)
    j = np.arange(start, stop, dtype=float)
    step = np.floor((j - 1.0) / 2.0)
    return np.where(j == 0.0, 0.0, np.where(j % 2 == 1.0, (step + GAMMA) * h, (step + 1.0) * h))


def _block_solver(S: sp.csr_matrix, split: int) -> tuple[Callable[[np.ndarray], np.ndarray], int]:
    """Solve S y = b for S = [[S_xx, S_xe], [0, S_ee]] (split after ``split`` rows) by
    back-substitution with one LU per diagonal block: y_e first, from its own block only (one
    joint LU would mix rounding of the leading block into the trailing one through pivoting)."""
    s = split
    if S[s:, :s].nnz:
        raise ValueError("the system is not block upper triangular (the trailing rows depend on the leading unknowns)")
    lu_e = linear_solver(sp.csc_matrix(S[s:, s:]))
    lu_x = linear_solver(sp.csc_matrix(S[:s, :s]))
    S_xe = sp.csr_matrix(S[:s, s:])

    def solve(b: np.ndarray) -> np.ndarray:
        ye = lu_e.solve(b[s:])
        return np.concatenate([lu_x.solve(b[:s] - S_xe @ ye), ye])

    return solve, lu_e.nnz + lu_x.nnz
