"""Tests of the hyperbolic kernel solver, (app:k1) lines 5-7 (``backstepping.kernels.hyperbolic``).

Strong tests: an exact 2x2 solution (numerics.md 5.1, re-verified here by substitution) with a
measured convergence order; self-convergence of a case with spatially varying speeds and
couplings, Q_+ != 0 and an artificial region; the boundary data of (app:k1) on the grid; the
closed form of K_ii on the diagonal; the paper's example 1; and the isolated design test: the
hyperbolic subsystem alone, closed with u = -Q_- x_+(1) + int ^-K(1, .) x, vanishes after
D = D_- + D_+ in a self-contained simulation.
"""

from __future__ import annotations

from math import factorial
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.special as sps
from scipy import integrate

from backstepping import Plant
from backstepping.kernels import hyperbolic as hyp
from backstepping.kernels._base import ConvergenceError
from backstepping.kernels.hyperbolic import (
    HyperbolicKernel,
    solve_hyperbolic_kernel,
    solve_hyperbolic_kernel_for,
)

EXAMPLE_1 = Path(__file__).resolve().parents[2] / "examples" / "paper-example-1.toml"


def fitted_order(ns: list[int], errs: list[float]) -> float:
    """Least-squares slope of -log(err) against log(N)."""
    return float(-np.polyfit(np.log(ns), np.log(errs), 1)[0])


def nested_difference(fine: HyperbolicKernel, coarse: HyperbolicKernel, row: int, col: int) -> np.ndarray:
    """|K_fine - K_coarse| at the nodes of the coarse grid (the fine grid refines it by an integer)."""
    a = coarse.rows.index(row)
    ec, ef = coarse._entries[a][col], fine._entries[a][col]
    r = fine.N // coarse.N
    assert r * coarse.N == fine.N
    idx = ef.flat(ec.node_piece, r * ec.node_k, r * ec.node_l)
    assert np.all(idx >= 0)
    assert ef.values is not None and ec.values is not None
    return np.abs(ef.values[idx] - ec.values)


# ----------------------------------------------------------------------------------------------
# exact 2x2 solution (numerics.md 5.1): lambda_1 = -lambda_2 = lam, Q_+ = 0, constant a12, a21
# ----------------------------------------------------------------------------------------------


def _ratio(q: np.ndarray, nu: int) -> np.ndarray:
    """I_nu(s)/s^nu with s^2 = q, as the entire series sum (q/4)^k / (k! (k+nu)!) / 2^nu.

    For q < 0 it is J_nu(x)/x^nu with x^2 = -q (the J-forms of numerics.md)."""
    q = np.asarray(q)
    term = np.full(q.shape, 1.0 / factorial(nu), dtype=q.dtype)
    total = term.copy()
    k = 0
    while np.max(np.abs(term)) > 1e-18:
        term = term * (q / 4) / ((k + 1) * (k + 1 + nu))
        total = total + term
        k += 1
    return total / 2**nu


def exact_2x2(z: np.ndarray, zeta: np.ndarray, lam: float, a12: float, a21: float) -> np.ndarray:
    """K_11 = -c zeta I1(s)/s, K_12 = -(a12/lam)[I1(s)/s + c zeta (z - zeta) I2(s)/s^2], c = a12 a21/lam^2."""
    c = a12 * a21 / lam**2
    q = c * (z**2 - zeta**2)
    k11 = -c * zeta * _ratio(q, 1)
    k12 = -(a12 / lam) * (_ratio(q, 1) + c * zeta * (z - zeta) * _ratio(q, 2))
    return np.stack([k11, k12], axis=-1)


CASES_2X2 = [(1.3, 0.7, -1.1), (1.3, 0.7, 0.9), (0.8, 1.5, 2.0)]
#: bound on the nodal max error at N = 200: the stiff third case (c = 4.7, |a|/lambda ~ 2.5, a
#: longer transit time, so a larger h) has an h^2 constant ~500 times larger than the mild ones
BOUND_200 = {CASES_2X2[0]: 1e-7, CASES_2X2[1]: 1e-7, CASES_2X2[2]: 3e-5}


@pytest.mark.parametrize(("lam", "a12", "a21"), CASES_2X2)
def test_exact_2x2_solves_the_kernel_equations(lam: float, a12: float, a21: float) -> None:
    """The reference itself, by substitution (complex-step derivatives): line 5 for both
    entries, line 7 (K_12(z, z) = a12/(lambda_2 - lambda_1)) and line 6 (K_11(z, 0) = 0 for Q_+ = 0)."""
    rng = np.random.default_rng(7)
    z = rng.uniform(0.1, 1.0, 20)
    zeta = z * rng.uniform(0.0, 1.0, 20)
    e = 1e-30
    Kz = exact_2x2(z + 1j * e, zeta + 0j, lam, a12, a21).imag / e
    Kt = exact_2x2(z + 0j, zeta + 1j * e, lam, a12, a21).imag / e
    K = exact_2x2(z, zeta, lam, a12, a21)
    # lambda_1 K_11,z + (K_11 lambda_1)_zeta = K_12 a21 ; lambda_1 K_12,z + (K_12 lambda_2)_zeta = K_11 a12
    np.testing.assert_allclose(lam * Kz[:, 0] + lam * Kt[:, 0], a21 * K[:, 1], atol=1e-13)
    np.testing.assert_allclose(lam * Kz[:, 1] - lam * Kt[:, 1], a12 * K[:, 0], atol=1e-13)
    np.testing.assert_allclose(exact_2x2(z, z, lam, a12, a21)[:, 1], a12 / (-2 * lam), rtol=1e-14)
    np.testing.assert_allclose(exact_2x2(z, 0 * z, lam, a12, a21)[:, 0], 0.0, atol=0)


def test_exact_2x2_series_are_the_bessel_forms() -> None:
    s = np.linspace(0.05, 3.0, 30)
    np.testing.assert_allclose(_ratio(s**2, 1), sps.iv(1, s) / s, rtol=1e-13)
    np.testing.assert_allclose(_ratio(s**2, 2), sps.iv(2, s) / s**2, rtol=1e-13)
    np.testing.assert_allclose(_ratio(-(s**2), 1), sps.jv(1, s) / s, rtol=1e-12)
    np.testing.assert_allclose(_ratio(-(s**2), 2), sps.jv(2, s) / s**2, rtol=1e-12)


def _solve_2x2(lam: float, a12: float, a21: float, n: int, **kw: object) -> HyperbolicKernel:
    M = np.array([[0.0, a12], [a21, 0.0]])
    return solve_hyperbolic_kernel(
        lam=(lambda z: np.full_like(np.asarray(z, float), lam), lambda z: np.full_like(np.asarray(z, float), -lam)),
        A=lambda z: np.broadcast_to(M, np.shape(z) + (2, 2)),
        Qplus=np.zeros((1, 1)),
        n_minus=1,
        n=n,
        **kw,  # type: ignore[arg-type]
    )


@pytest.mark.parametrize(("lam", "a12", "a21"), CASES_2X2)
def test_exact_2x2_second_order(lam: float, a12: float, a21: float) -> None:
    ns = [25, 50, 100, 200]
    node_err, eval_err, estimates = [], [], []
    zz, tt = np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 41), indexing="ij")
    inside = tt <= zz
    for n in ns:
        k = _solve_2x2(lam, a12, a21, n)
        e = 0.0
        for col in (0, 1):
            nd = k.nodes(0, col)
            e = max(e, float(np.max(np.abs(nd.values - exact_2x2(nd.z, nd.zeta, lam, a12, a21)[:, col]))))
        node_err.append(e)
        Kq = k.K(zz[inside], tt[inside])[:, 0, :]
        eval_err.append(float(np.max(np.abs(Kq - exact_2x2(zz[inside], tt[inside], lam, a12, a21)))))
        estimates.append(k.diagnostics.error_estimate)
        assert k.diagnostics.last_update < 1e-12
    assert fitted_order(ns, node_err) >= 1.95
    assert fitted_order(ns[1:], eval_err[1:]) >= 1.95  # evaluation between nodes: cubic, no loss
    assert node_err[-1] < BOUND_200[(lam, a12, a21)]
    # the Richardson estimate (comparison with n/2) tracks the true nodal error
    for est, err in zip(estimates[1:], node_err[1:], strict=True):
        assert 0.5 * err <= est <= 2.0 * err


# ----------------------------------------------------------------------------------------------
# a general case: varying speeds and couplings, Q_+ != 0, an artificial region (K_21) and a jump
# ----------------------------------------------------------------------------------------------

LAM_GEN = (lambda z: 5.0 + np.sin(3 * z), lambda z: 2.5 + z**2, lambda z: -2.0 - np.cos(z), lambda z: -4.0 + 0.5 * z)
_M_GEN = np.array([[0, 0.8, -0.6, 0.5], [-0.7, 0, 0.4, 0.9], [0.5, -0.9, 0, 0.6], [0.3, 0.7, -0.8, 0]])
QP_GEN = np.array([[0.8, -0.5], [0.3, 1.2]])


def A_GEN(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z, float)[..., None, None]
    return _M_GEN * (1 + 0.5 * np.sin(2 * z + 0.7 * np.arange(4)[None, :]))


@pytest.fixture(scope="module")
def general() -> dict[int, HyperbolicKernel]:
    return {n: solve_hyperbolic_kernel(lam=LAM_GEN, A=A_GEN, Qplus=QP_GEN, n_minus=2, n=n, error_estimate=False)
            for n in (50, 100, 200, 400)}


def test_general_self_convergence(general: dict[int, HyperbolicKernel]) -> None:
    ns = [50, 100, 200]
    for row in (0, 1):
        for col in range(4):
            dmax = [float(nested_difference(general[2 * m], general[m], row, col).max()) for m in ns]
            dl2 = [float(np.sqrt(np.mean(nested_difference(general[2 * m], general[m], row, col) ** 2))) for m in ns]
            assert fitted_order(ns, dmax) >= 1.8, (row, col, dmax)
            assert fitted_order(ns, dl2) >= 1.8, (row, col, dl2)
    assert general[400].jump_lines[0].row == 0 and general[400].jump_lines[0].col == 1
    assert len(general[400].jump_lines) == 1


def test_general_boundary_data_on_the_grid(general: dict[int, HyperbolicKernel]) -> None:
    """(app:k1) line 7 on the diagonal, line 6 at zeta = 0 (upper ^-A0~ = 0) and the artificial
    datum of K_21 at z = 1, at the grid points."""
    k = general[200]
    lam0 = np.array([f(np.array([0.0]))[0] for f in LAM_GEN])
    for row in (0, 1):
        nodes = [k.nodes(row, col) for col in range(4)]
        # diagonal datum at the levels (exact evaluation on the diagonal)
        zl = k._entries[row][0].z_levels
        Kd = k.K(zl, zl, side="above")[:, row]
        a = A_GEN(zl)
        lam = np.stack([f(zl) for f in LAM_GEN], -1)
        for col in range(4):
            if col != row:
                np.testing.assert_allclose(Kd[:, col], a[:, row, col] / (lam[:, col] - lam[:, row]), rtol=1e-13)
        # zeta = 0: K(z_k, 0) (Lambda_-(0) + Lambda_+(0) Q_+) has zero upper entries in row `row`
        K0 = np.zeros((len(zl), 4))
        for col in range(4):
            nd = nodes[col]
            sel = (nd.l == 0) & (nd.piece == 0)
            K0[nd.k[sel], col] = nd.values[sel]
        A0 = K0[:, :2] * lam0[None, :2] + (K0[:, 2:] * lam0[None, 2:]) @ QP_GEN
        assert np.max(np.abs(A0[:, row:])) < 1e-13
    # artificial datum: K_21(1, zeta) = a_21(1)/(lambda_1(1) - lambda_2(1)) on the whole edge z = 1
    zeta, vals = k.trace_at_1(1, 0)
    one = np.array([1.0])
    val = A_GEN(one)[0, 1, 0] / (LAM_GEN[0](one) - LAM_GEN[1](one))[0]
    np.testing.assert_allclose(vals, val, rtol=1e-13)
    assert zeta[0] == 0.0 and zeta[-1] == 1.0


def _kii_diagonal(i: int, z: np.ndarray, lam: tuple, A: object, Qplus: np.ndarray, n_minus: int) -> np.ndarray:
    """K_ii(z, z) in closed form: the diagonal is a characteristic of K_ii, so
    lambda_i(z) K_ii(z, z) = lambda_i(0) K_ii(0, 0) + int_0^z sum_m a_im a_mi / (lambda_m - lambda_i),
    with K_ii(0, 0) from (app:k1) line 6 at the origin."""
    n = len(lam)

    def integrand(s: float) -> float:
        a = A(np.array([s]))[0]  # type: ignore[operator]
        lv = np.array([f(z=np.array([s]))[0] for f in lam])
        return float(sum(a[i, m] * a[m, i] / (lv[m] - lv[i]) for m in range(n) if m != i))

    a0 = A(np.array([0.0]))[0]  # type: ignore[operator]
    l0 = np.array([f(z=np.array([0.0]))[0] for f in lam])
    k00 = -sum(Qplus[q - n_minus, i] * l0[q] * a0[i, q] / (l0[q] - l0[i]) for q in range(n_minus, n)) / l0[i]
    out = []
    for zz in z:
        val, _ = integrate.quad(integrand, 0.0, float(zz), epsabs=1e-14, epsrel=1e-13)
        out.append((l0[i] * k00 + val) / lam[i](z=np.array([zz]))[0])
    return np.array(out)


def test_general_kii_on_the_diagonal_is_fixed_by_the_origin(general: dict[int, HyperbolicKernel]) -> None:
    errs = []
    for n in (100, 200, 400):
        k = general[n]
        e = 0.0
        for i in (0, 1):
            zl = k._entries[i][0].z_levels[::10]
            e = max(e, float(np.max(np.abs(k.K(zl, zl)[:, i, i] - _kii_diagonal(i, zl, LAM_GEN, A_GEN, QP_GEN, 2)))))
        errs.append(e)
    assert fitted_order([100, 200, 400], errs) >= 1.8
    assert errs[-1] < 1e-6


def test_all_rows_match_minus_rows_and_plus_row_data(general: dict[int, HyperbolicKernel]) -> None:
    """rows="all": the x_- rows are the same; the x_+ rows satisfy line 7 and the documented
    artificial data at z = 1 (K_ii(1, .) = 0, K_ij(1, .) = a_ij(1)/(lambda_j(1) - lambda_i(1)) for
    the ++ entry j > i, whose whole edge z = 1 lies below the characteristic through (1, 1))."""
    kall = solve_hyperbolic_kernel(lam=LAM_GEN, A=A_GEN, Qplus=QP_GEN, n_minus=2, n=100, rows="all",
                                   error_estimate=False)
    kmin = general[100]
    assert kall.rows == (0, 1, 2, 3) and kmin.rows == (0, 1)
    zz = np.array([0.3, 0.7, 1.0, 1.0])
    ss = np.array([0.1, 0.5, 0.2, 0.9])
    np.testing.assert_array_equal(kall.K(zz, ss)[:, :2], kmin.K(zz, ss))
    for i in (2, 3):
        _, vals = kall.trace_at_1(i, i)
        np.testing.assert_allclose(vals, 0.0, atol=1e-15)
    one = np.array([1.0])
    _, vals = kall.trace_at_1(2, 3)
    val = A_GEN(one)[0, 2, 3] / (LAM_GEN[3](one) - LAM_GEN[2](one))[0]
    np.testing.assert_allclose(vals, val, rtol=1e-13)
    assert kall.A0_tilde(np.array([0.5])).shape == (1, 4, 2)
    assert any(j.row == 3 and j.col == 2 for j in kall.jump_lines)  # ++ entry j < i: origin jump


def test_result_object_shapes_and_nan_outside(general: dict[int, HyperbolicKernel]) -> None:
    k = general[50]
    assert k.K(0.5, 0.2).shape == (2, 4)
    out = k.K(np.array([[0.5], [0.2]]), np.array([0.1, 0.3]))
    assert out.shape == (2, 2, 2, 4)
    assert np.all(np.isnan(out[1, 1]))  # zeta > z
    assert np.all(np.isfinite(out[0]))
    assert k.A0_tilde(np.linspace(0, 1, 5)).shape == (5, 2, 2)
    assert np.all(k.A0_tilde(np.linspace(0, 1, 5))[:, 0, :] == 0.0)
    assert np.all(k.A0_tilde(np.linspace(0, 1, 5))[:, 1, 1] == 0.0)
    from dataclasses import FrozenInstanceError

    with pytest.raises(FrozenInstanceError):
        k.diagnostics.iterations = 3  # type: ignore[misc]
    with pytest.raises(FrozenInstanceError):
        k.N = 3  # type: ignore[misc]


# ----------------------------------------------------------------------------------------------
# the paper's example 1
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def plant1() -> Plant:
    return Plant.from_toml(EXAMPLE_1)


@pytest.fixture(scope="module")
def example1(plant1: Plant) -> dict[int, HyperbolicKernel]:
    return {n: solve_hyperbolic_kernel_for(plant1, n=n, error_estimate=(n == 200)) for n in (50, 100, 200, 400, 800)}


def test_example1_corner_values_and_geometry(example1: dict[int, HyperbolicKernel], plant1: Plant) -> None:
    k = example1[200]
    # K_12 at the origin: the diagonal datum a12/(lambda2 - lambda1) = 0.3/(4 - 6) = -0.15 against the
    # zeta = 0 condition lambda2(0) K12(0, 0) = -lambda4(0) (Q+)_22 K14(0, 0), K14(0, 0) = a14/(lambda4 - lambda1)
    k14 = (-1 / 6) / (-5.75 - 6.0)
    below = k.K(0.0, 0.0, side="below")
    above = k.K(0.0, 0.0, side="above")
    assert below[0, 1] == pytest.approx(5.75 / 4 * k14, abs=1e-14)
    assert below[0, 1] == pytest.approx(0.020390, abs=5e-7)
    assert above[0, 1] == pytest.approx(-0.15, abs=1e-14)
    assert below[0, 0] == 0.0  # a13 = 0
    assert below[1, 1] == 0.0  # K22(0, 0) = -lambda4(0) K24(0, 0)/lambda2(0) and a24 = 0
    assert below[0, 3] == pytest.approx(k14, abs=1e-14)
    # the jump line Phi_1(z) = Phi_2(zeta) meets z = 1 at zeta* = 4 ((4/3)^(1/2) - 1) = 0.6188
    assert len(k.jump_lines) == 1
    jl = k.jump_lines[0]
    assert (jl.row, jl.col) == (0, 1)
    assert jl.zeta_at_1 == pytest.approx(4 * (np.sqrt(4 / 3) - 1), abs=1e-12)
    assert jl.zeta_at_1 == pytest.approx(0.6188, abs=1e-4)
    zeta, vals = k.trace_at_1(0, 1)
    at = np.nonzero(np.abs(zeta - jl.zeta_at_1) < 1e-9)[0]
    assert len(at) == 2 and abs(vals[at[0]] - vals[at[1]]) > 0.1  # both one-sided values stored
    # artificial region of K_21: the whole edge z = 1 (it starts at z* = 0.3301 on zeta = 0)
    zeta, vals = k.trace_at_1(1, 0)
    np.testing.assert_allclose(vals, -0.3 * np.exp(1 / 3) / (8.0 - 5.0), rtol=1e-13)
    # ^-A0~ strictly lower: A0~_21(0) = lambda1(0) K21(0,0) + lambda3(0) K23(0,0) = 6(-0.15) - 3.5/30
    A0 = k.A0_tilde(np.array([0.0, 0.5, 1.0]))
    assert A0[0, 1, 0] == pytest.approx(-0.9 - 3.5 / 30, abs=1e-12)
    assert np.all(A0[:, 0, :] == 0) and np.all(A0[:, 1, 1] == 0)
    assert plant1.D == pytest.approx(0.6340, abs=5e-5)


def test_example1_self_convergence_on_both_sides_of_the_jump(example1: dict[int, HyperbolicKernel]) -> None:
    ref = example1[800]
    ns = [50, 100, 200, 400]
    (zstar,) = ref.jumps_at_1()
    zs = np.linspace(0, 1, 801)
    far = np.abs(zs - zstar) > 0.01
    # K(1, .): max-norm away from the jump (all entries), the one-sided values of the jumping entry
    # K_12 at the jump, and the L1 norm on each side of it
    err_far = [float(np.max(np.abs(example1[n].K(1.0, zs[far]) - ref.K(1.0, zs[far])))) for n in ns]
    err_jump = [max(abs(float((example1[n].K(1.0, zstar, side=s) - ref.K(1.0, zstar, side=s))[0, 1]))
                    for s in ("below", "above")) for n in ns]
    assert fitted_order(ns[:-1], err_far[:-1]) >= 1.8
    assert fitted_order(ns, err_jump) >= 1.8
    assert err_far[2] < 1e-5  # N = 200 (against N = 800)
    for side, sel in (("below", zs < zstar), ("above", zs > zstar)):
        l1 = [float(np.mean(np.abs(example1[n].K(1.0, zs[sel], side=side) - ref.K(1.0, zs[sel], side=side))))
              for n in ns]
        assert fitted_order(ns, l1) >= 1.8, (side, l1)
    # whole triangle, each side of the jump line separately (nodes of the two pieces), L1 and max
    for col in range(4):
        for row in (0, 1):
            d1 = [float(np.mean(nested_difference(example1[2 * m], example1[m], row, col))) for m in ns]
            dm = [float(np.max(nested_difference(example1[2 * m], example1[m], row, col))) for m in ns]
            assert fitted_order(ns, d1) >= 1.8, (row, col, d1)
            assert fitted_order(ns, dm) >= 1.8, (row, col, dm)
    est = example1[200].diagnostics.error_estimate
    assert 0 < est < 1e-5
    assert example1[200].diagnostics.iterations <= 20


def test_example1_kii_diagonal(example1: dict[int, HyperbolicKernel], plant1: Plant) -> None:
    k = example1[400]
    for i in (0, 1):
        zl = k._entries[i][0].z_levels[::40]
        exact = _kii_diagonal(i, zl, plant1.lam, plant1.A, plant1.Qplus, 2)
        assert np.max(np.abs(k.K(zl, zl)[:, i, i] - exact)) < 1e-7


def test_example1_kernel_pde_residual_decreases(example1: dict[int, HyperbolicKernel], plant1: Plant) -> None:
    """Weak check: the FD residual of line 5 of the evaluated kernel (median over random points away
    from jump lines) decreases like h^2."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 1, (1500, 2))
    pts = pts[pts[:, 1] < pts[:, 0] - 0.02]
    z, s = pts[:, 0], pts[:, 1]
    jl = example1[100].jump_lines[0]
    keep = np.abs(jl.zeta(z) - s) > 0.02
    z, s = z[keep], s[keep]
    h = 1e-6
    lam = lambda x: plant1.Lambda(x)
    med = []
    for n in (100, 200, 400):
        k = example1[n]
        Kz = (k.K(z + h, s) - k.K(z - h, s)) / (2 * h)
        KLs = (k.K(z, s + h) * lam(s + h)[:, None, :] - k.K(z, s - h) * lam(s - h)[:, None, :]) / (2 * h)
        res = lam(z)[:, :2, None] * Kz + KLs - k.K(z, s) @ plant1.A(s)
        med.append(float(np.median(np.abs(res))))
    assert fitted_order([100, 200, 400], med) >= 1.7
    assert med[-1] < 1e-5


# ----------------------------------------------------------------------------------------------
# isolated design test: x_t = Lambda x' + A x, x_+(0) = Q_+ x_-(0), x_-(1) = Q_- x_+(1) + u with
# u = -Q_- x_+(1) + int_0^1 ^-K(1, zeta) x(zeta) dzeta  ==>  x = 0 for t >= D = D_- + D_+
# ----------------------------------------------------------------------------------------------


def _lagrange_matrix(nodes: np.ndarray, pts: np.ndarray, order: int = 4) -> sp.csr_matrix:
    n = len(nodes)
    idx = np.clip(np.searchsorted(nodes, pts) - order // 2, 0, n - order)
    st = idx[:, None] + np.arange(order)[None, :]
    a = nodes[st]
    w = np.ones(a.shape)
    for r in range(order):
        for q in range(order):
            if r != q:
                w[:, r] *= (pts - a[:, q]) / (a[:, r] - a[:, q])
    return sp.csr_matrix((w.ravel(), (np.repeat(np.arange(len(pts)), order), st.ravel())), shape=(len(pts), n))


def simulate_closed_loop(plant: Plant, gain: object, *, dt: float, T: float, jumps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact transport on per-component characteristic grids.

    Component k lives on nodes uniform in tau_k = |Phi_k(z)| with spacing dt (plus the outflow end),
    so one time step moves every value exactly one node; the couplings A x are integrated along the
    characteristics with Heun's method (cubic interpolation between the grids).  The boundary
    conditions are imposed at the new time level: x_+(0) = Q_+ x_-(0), and the closed loop
    x_-(1) = int_0^1 K(1, zeta) x(zeta) dzeta by product integration (Gauss points, split at the
    jumps of K(1, .)) of K against the hat functions of each grid, an n_- x n_- algebraic loop.
    The initial state sin(2 pi z) is corrected in x_- by psi(z) v (psi(1) = 1) so that it satisfies
    the closed-loop boundary condition.  Returns (t, ||x(t)||_L2)."""
    n, m = plant.n, plant.n_minus
    grids = []
    for k in range(n):
        s = np.linspace(0, 1, 20001)
        tau = integrate.cumulative_simpson(1.0 / np.abs(plant.lam[k](z=s)), x=s, initial=0.0)
        Tk = tau[-1]
        M = int(np.floor(Tk / dt + 1e-9))
        if k < m:  # towards z = 0; inflow node 0 at z = 1
            tn = Tk - dt * np.arange(M + 1)
            tn = np.append(tn, 0.0) if tn[-1] > 1e-12 else tn
        else:  # towards z = 1; inflow node 0 at z = 0
            tn = dt * np.arange(M + 1)
            tn = np.append(tn, Tk) if Tk - tn[-1] > 1e-12 else tn
        grids.append((tn, np.interp(tn, tau, s), M))
    off = np.concatenate([[0], np.cumsum([len(g[0]) for g in grids])])
    ntot = int(off[-1])
    rows, cols, vals = [], [], []
    for k in range(n):
        zk = grids[k][1]
        Ak = plant.A(zk)
        for q in range(n):
            if q == k or not np.any(Ak[:, k, q]):
                continue
            zq = grids[q][1]
            o = np.argsort(zq)
            I = _lagrange_matrix(zq[o], zk).tocoo()
            rows.append(off[k] + I.row)
            cols.append(off[q] + o[I.col])
            vals.append(I.data * Ak[I.row, k, q])
    Fm = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(ntot, ntot))
    src = np.full(ntot, -1)
    outflow = []
    for k in range(n):
        tn, _, M = grids[k]
        src[off[k] + 1: off[k] + M + 1] = off[k] + np.arange(M)
        if len(tn) > M + 1:  # the outflow end came from between two nodes
            pre = tn[-1] + (dt if k < m else -dt)
            o = np.argsort(tn)
            I = _lagrange_matrix(tn[o], np.array([pre])).tocoo()
            outflow.append((off[k] + M + 1, off[k] + o[I.col], I.data))
    inflow = off[:-1]
    xg, wg = np.polynomial.legendre.leggauss(6)
    W = np.zeros((m, ntot))
    for q in range(n):
        z = grids[q][1]
        o = np.argsort(z)
        zs = z[o]
        br = np.unique(np.concatenate([zs, jumps[(jumps > 0) & (jumps < 1)]]))
        a, b = br[:-1], br[1:]
        pts = (a[:, None] + 0.5 * (b - a)[:, None] * (xg[None, :] + 1)).ravel()
        wts = (0.5 * (b - a)[:, None] * wg[None, :]).ravel()
        Kq = gain(pts)[:, :, q]  # type: ignore[operator]
        c = np.clip(np.searchsorted(zs, pts) - 1, 0, len(zs) - 2)
        t = (pts - zs[c]) / (zs[c + 1] - zs[c])
        for i in range(m):
            np.add.at(W[i], off[q] + o[c], wts * Kq[:, i] * (1 - t))
            np.add.at(W[i], off[q] + o[c + 1], wts * Kq[:, i] * t)
    Wrest = W.copy()
    Wrest[:, inflow[:m]] = 0.0
    loop = np.linalg.inv(np.eye(m) - W[:, inflow[:m]])
    x_minus_0 = off[1: m + 1] - 1  # the z = 0 end of every x_- grid

    def bcs(x: np.ndarray) -> np.ndarray:
        x[inflow[m:]] = plant.Qplus @ x[x_minus_0]
        x[inflow[:m]] = loop @ (Wrest @ x)
        return x

    def step(x: np.ndarray) -> np.ndarray:
        F = Fm @ x
        base = np.zeros(ntot)
        Fold = np.zeros(ntot)
        ok = src >= 0
        base[ok], Fold[ok] = x[src[ok]], F[src[ok]]
        for r, ci, w in outflow:
            base[r], Fold[r] = w @ x[ci], w @ F[ci]
        pred = bcs(base + dt * Fold)
        return bcs(base + 0.5 * dt * (Fold + Fm @ pred))

    x = np.concatenate([np.sin(2 * np.pi * g[1]) for g in grids])
    Psi = np.zeros((ntot, m))
    for i in range(m):
        Psi[off[i]: off[i + 1], i] = np.sin(0.5 * np.pi * grids[i][1]) ** 2
    x = x + Psi @ np.linalg.solve(np.eye(m) - W @ Psi, W @ x)
    quad = [(off[k] + np.argsort(g[1]), np.sort(g[1])) for k, g in enumerate(grids)]

    def norm(x: np.ndarray) -> float:
        return float(np.sqrt(sum(np.trapezoid(x[i] ** 2, zz) for i, zz in quad)))

    ts, nrm = [0.0], [norm(x)]
    for s_ in range(round(T / dt)):
        x = step(x)
        ts.append((s_ + 1) * dt)
        nrm.append(norm(x))
    return np.array(ts), np.array(nrm)


def test_isolated_design_finite_time(example1: dict[int, HyperbolicKernel], plant1: Plant) -> None:
    k = example1[400]
    D = plant1.D
    assert D == pytest.approx(0.63405, abs=1e-4)
    assert plant1.D_minus == pytest.approx(0.3670, abs=1e-4)
    after, at_09D = [], []
    for nsim in (100, 200, 400):
        dt = plant1.transit_time(0) / nsim
        ts, nrm = simulate_closed_loop(plant1, lambda zeta: k.K(1.0, zeta), dt=dt, T=1.0, jumps=k.jumps_at_1())
        assert np.min(nrm[ts <= 0.5 * D]) > 0.5  # O(1) before D
        at_09D.append(float(np.interp(0.9 * D, ts, nrm)))
        after.append(float(np.max(nrm[ts >= D + 2 * dt])))
    # ||x(t)|| for t >= D is at the discretisation level and decreases under refinement (2nd order)
    assert after[-1] < 2e-6
    assert fitted_order([100, 200, 400], after) >= 1.5
    assert min(at_09D) > 20 * after[-1]
    # the kernel terms matter: with u = -Q_- x_+(1) only (K = 0) x(D) is far from zero
    dt = plant1.transit_time(0) / 100
    ts, nrm0 = simulate_closed_loop(plant1, lambda zeta: np.zeros((len(zeta), 2, 4)), dt=dt, T=1.0, jumps=np.zeros(0))
    assert np.interp(D + 0.01, ts, nrm0) > 1000 * after[-1]


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------


def test_invalid_input_is_refused() -> None:
    ok = {"lam": LAM_GEN, "A": A_GEN, "Qplus": QP_GEN, "n_minus": 2, "n": 20}
    with pytest.raises(ValueError, match="positive"):
        solve_hyperbolic_kernel(**{**ok, "n_minus": 3, "Qplus": np.zeros((1, 3))})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="strictly decreasing"):
        solve_hyperbolic_kernel(**{**ok, "lam": (LAM_GEN[1], LAM_GEN[0], LAM_GEN[2], LAM_GEN[3])})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="zero diagonal"):
        solve_hyperbolic_kernel(**{**ok, "A": lambda z: A_GEN(z) + np.eye(4)})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="rows"):
        solve_hyperbolic_kernel(**{**ok, "rows": "plus"})  # type: ignore[arg-type]


def test_non_convergence_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(hyp, "_krylov", lambda row, tol: (np.zeros(row.n_nodes), False, 0, 1.0))
    with pytest.raises(ConvergenceError, match="did not converge"):
        solve_hyperbolic_kernel(lam=LAM_GEN, A=A_GEN, Qplus=QP_GEN, n_minus=2, n=20, max_iter=2)


def test_jump_line_level_inverts_zeta(example1: dict[int, HyperbolicKernel]) -> None:
    """``JumpLine.level`` (the level s of the jump line at zeta, used by the gains' split rules)
    is the inverse of ``JumpLine.zeta`` on the line's whole range."""
    K = next(iter(example1.values()))
    assert K.jump_lines
    for jl in K.jump_lines:
        zeta = np.linspace(0.0, jl.zeta_at_1, 201)
        s = jl.level(zeta)
        assert np.all((s >= zeta - 1e-14) & (s <= 1.0 + 1e-14))
        np.testing.assert_allclose(jl.zeta(s), zeta, rtol=0, atol=1e-13)
        np.testing.assert_allclose(jl.level(jl.zeta(np.linspace(0.0, 1.0, 101))), np.linspace(0.0, 1.0, 101),
                                   rtol=0, atol=1e-13)
