"""The spectrum check's linear algebra (``backstepping.design.verification``): the shifted-pencil
solver of the shift-invert Arnoldi, with and without its Schur form on dense rows."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from backstepping.design import verification as V


def _dense_rows_matrix(n: int, d: int, *, dtype: type = float) -> sp.csc_matrix:
    """A tridiagonal matrix whose last d rows are full (seeded), as an integral coupling makes them."""
    rng = np.random.default_rng(20261222)
    T = sp.diags([np.full(n - 1, -1.0), np.full(n, 4.0) + rng.random(n), np.full(n - 1, -1.2)], [-1, 0, 1], format="lil")
    T[n - d:, :] = rng.standard_normal((d, n)) / n
    T[np.arange(n - d, n), np.arange(n - d, n)] = 3.0
    return sp.csc_matrix(T, dtype=dtype)


def test_shift_solver_in_schur_form_equals_the_sparse_lu() -> None:
    n, d = 400, 60
    for dtype, sigma in ((float, 0.0), (complex, 0.5 + 2.0j)):
        S = _dense_rows_matrix(n, d, dtype=dtype) - sigma * sp.identity(n, format="csc")
        solve = V.shift_solver(S)
        assert not hasattr(solve, "__self__")  # the Schur form, not SuperLU.solve
        b = np.random.default_rng(1).standard_normal(n).astype(dtype)
        x = solve(b)
        ref = spla.splu(sp.csc_matrix(S)).solve(b)
        assert np.max(np.abs(x - ref)) <= 1e-12 * np.max(np.abs(ref))
        assert np.max(np.abs(S @ x - b)) <= 1e-12 * np.max(np.abs(b)) * n


def test_shift_solver_falls_back_where_the_sparse_block_is_singular() -> None:
    """S_RR singular (a zero row among the sparse rows, filled only in the dense columns' block...
    here: a sparse row whose only entry sits in a dense row's column), S itself regular."""
    n, d = 200, 40
    S = _dense_rows_matrix(n, d).tolil()
    S[0, :] = 0.0
    S[0, n - 1] = 1.0  # row 0 couples to a dense unknown only: S_RR has a zero row
    S = sp.csc_matrix(S)
    solve = V.shift_solver(S)
    b = np.random.default_rng(2).standard_normal(n)
    x = solve(b)
    assert np.max(np.abs(S @ x - b)) <= 1e-10 * np.max(np.abs(b))


def test_few_dense_rows_keep_the_plain_lu() -> None:
    S = _dense_rows_matrix(300, V.DENSE_ROWS_MIN - 1)
    assert hasattr(V.shift_solver(S), "__self__")


def test_check_of_an_observer_with_integral_couplings_is_the_same_in_schur_form(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Random seed 1028 (3x3, H_1^4, H_1^5): every w row of its error system is dense; the check's
    eigenvalues with the Schur form equal those of the plain LU (measured: relative error of the
    check 3.0128953655e-3 against 3.0128953211e-3 for seed 1017 at N = 100, 7.1 s against 25.2 s)."""
    from backstepping.design.observer import design_observer
    from backstepping.random_plants import random_plant

    rp = random_plant(1028, form="feedforward")
    d = design_observer(rp.plant, mu_o=rp.mu, n=40, verify=False)
    fast = V.verify_observer(rp.plant, mu_o=rp.mu, gains=d.gains)
    monkeypatch.setattr(V, "DENSE_ROW", 2.0)  # no row is dense: the plain LU throughout
    plain = V.verify_observer(rp.plant, mu_o=rp.mu, gains=d.gains)
    assert fast.rightmost.size == plain.rightmost.size
    assert np.max(np.abs(fast.rightmost - plain.rightmost)) <= 1e-8 * np.max(np.abs(plain.rightmost))
    assert abs(fast.relative_error - plain.relative_error) <= 1e-8
