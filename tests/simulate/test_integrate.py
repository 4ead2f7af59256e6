"""``backstepping.simulate.integrate.linear_solver``: the sparse LU, or its Schur form on dense rows."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from backstepping.simulate import integrate


def _dense_rows_matrix(n: int, d: int, *, dtype: type = float) -> sp.csc_matrix:
    """A tridiagonal matrix whose last d rows are full (seeded), as an integral coupling makes them."""
    rng = np.random.default_rng(20261222)
    T = sp.diags([np.full(n - 1, -1.0), np.full(n, 4.0) + rng.random(n), np.full(n - 1, -1.2)], [-1, 0, 1], format="lil")
    T[n - d:, :] = rng.standard_normal((d, n)) / n
    T[np.arange(n - d, n), np.arange(n - d, n)] = 3.0
    return sp.csc_matrix(T, dtype=dtype)


def test_schur_form_equals_the_sparse_lu() -> None:
    n, d = 400, 60
    for dtype, sigma in ((float, 0.0), (complex, 0.5 + 2.0j)):
        S = _dense_rows_matrix(n, d, dtype=dtype) - sigma * sp.identity(n, format="csc")
        factor = integrate.linear_solver(S)
        assert factor.schur
        b = np.random.default_rng(1).standard_normal(n).astype(dtype)
        x = factor.solve(b)
        ref = spla.splu(sp.csc_matrix(S)).solve(b)
        assert np.max(np.abs(x - ref)) <= 1e-12 * np.max(np.abs(ref))
        assert np.max(np.abs(S @ x - b)) <= 1e-12 * np.max(np.abs(b)) * n


def test_falls_back_to_the_plain_lu_where_the_sparse_block_is_singular() -> None:
    """Row 0 couples only to a dense row's unknown: S_RR has a zero row, S itself is regular."""
    n, d = 200, 40
    S = _dense_rows_matrix(n, d).tolil()
    S[0, :] = 0.0
    S[0, n - 1] = 1.0
    S = sp.csc_matrix(S)
    factor = integrate.linear_solver(S)
    assert not factor.schur
    b = np.random.default_rng(2).standard_normal(n)
    assert np.max(np.abs(S @ factor.solve(b) - b)) <= 1e-10 * np.max(np.abs(b))


def test_few_dense_rows_keep_the_plain_lu() -> None:
    assert not integrate.linear_solver(_dense_rows_matrix(300, integrate.DENSE_ROWS_MIN - 1)).schur


def test_a_step_in_schur_form_equals_the_plain_one(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """integrate_dae on M X' = A X with dense rows in A: the same trajectory either way (1e-12)."""
    n, d = 300, 50
    A = -_dense_rows_matrix(n, d)
    M = sp.identity(n, format="csr")
    X0 = np.random.default_rng(3).standard_normal(n)
    run = lambda: integrate.integrate_dae(M, A, lambda t: np.zeros(n), X0, t_end=0.5, dt=0.01, n_out=6).X  # noqa: E731
    fast = run()
    monkeypatch.setattr(integrate, "DENSE_ROW", 2.0)
    plain = run()
    assert np.max(np.abs(fast - plain)) <= 1e-12 * np.max(np.abs(plain))


def test_dense_rows_with_a_minor_share_of_the_entries_keep_the_plain_lu() -> None:
    """34 dense rows holding ~45 % of the entries (the rest a 41-diagonal band): SuperLU's fill is
    moderate there (example 1's closed loop: 25 %), so the plain LU is kept."""
    n, d = 400, 34
    rng = np.random.default_rng(4)
    band = sp.diags([rng.standard_normal(n - abs(k)) * (4.0 if k == 0 else 0.1) for k in range(-20, 21)],
                    list(range(-20, 21)), format="lil")
    band[np.arange(n), np.arange(n)] = 50.0
    band[n - d:, :] = rng.standard_normal((d, n)) / n
    band[np.arange(n - d, n), np.arange(n - d, n)] = 3.0
    S = sp.csc_matrix(band)
    rows = np.diff(sp.csr_matrix(S).indptr)
    share = rows[rows > integrate.DENSE_ROW * n].sum() / S.nnz
    assert 0.3 < share < integrate.DENSE_SHARE
    assert not integrate.linear_solver(S).schur
