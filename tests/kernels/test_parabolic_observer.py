"""The observer kernel P-bar of (app:k1o), lines 1-4, solved through the duality map
P-bar(z, zeta) = Theta(z) Y^T(zeta, z) Theta^{-1}(zeta) (Y: the controller kernel for
F_check = Theta F^T Theta^{-1}), checked against direct computations:

* an exact solution of (app:k1o) itself (constant theta, F, Q_0 = 0: a Bessel I_1 kernel),
  with the observed order of convergence;
* the residuals of every line of (app:k1o) for a matrix case with spatially varying Theta and F
  (the paper's example), computed by finite differences of the mapped kernel, falling under
  refinement.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import iv

from backstepping.kernels.parabolic import solve_observer_parabolic_kernel


def _exact(z: np.ndarray, zeta: np.ndarray, *, a: float, theta: float) -> np.ndarray:
    """P-bar(z, zeta) = -(a / theta) zeta I_1(x) / x, x = sqrt(a (zeta^2 - z^2) / theta), zeta >= z."""
    x = np.sqrt(np.maximum(a * (zeta**2 - z**2) / theta, 0.0))
    safe = np.where(x > 1e-8, x, 1.0)
    ratio = np.where(x > 1e-8, iv(1, safe) / safe, 0.5 + x**2 / 16)
    return -(a / theta) * zeta * ratio


def test_exact_bessel_solution_and_order() -> None:
    """(app:k1o) with theta = 1.3, F = 2, Q_0 = 0, mu_o = 1.5: exact P-bar, order ~2."""
    theta, f, mu = 1.3, 2.0, 1.5
    a = f + mu
    errs = []
    ns = (25, 50, 100)
    for n in ns:
        k = solve_observer_parabolic_kernel(theta=[theta], F=np.array([[f]]), Q0=[0.0], mu_o=mu, n=n)
        z = np.linspace(0, 1, 41)
        Z, S = np.meshgrid(z, z, indexing="ij")
        up = S >= Z
        got = k.P_bar(Z, S)[..., 0, 0]
        errs.append(float(np.max(np.abs(np.where(up, got - _exact(Z, S, a=a, theta=theta), 0.0)))))
        # the lower triangle is outside the domain
        assert np.all(np.isnan(got[~up]))
        # P-bar(z, 1) Theta(1) and (P-bar Theta)_zeta(z, 1): the traces the observer gains use
        e1 = k.P_bar_at_1(z)[:, 0, 0] - theta * _exact(z, np.ones_like(z), a=a, theta=theta)
        assert np.max(np.abs(e1)) < 5 * errs[-1] + 1e-12
    slope = np.polyfit(np.log(1.0 / np.array(ns)), np.log(errs), 1)[0]
    assert errs[-1] < 2e-4
    assert slope > 1.8, (errs, slope)


def _example_data():  # type: ignore[no-untyped-def]
    theta = [lambda z: 2 + 0.6 * np.sin(2 * np.pi * z), lambda z: 1 + z**2 * np.sin(2 * np.pi * z)]

    def F(z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        out = np.zeros(z.shape + (2, 2))
        out[..., 0, 1] = out[..., 1, 0] = 0.75 * np.exp(-z)
        out[..., 1, 1] = 2.2 * np.sin(2 * np.pi * z)
        return out

    return theta, F


@pytest.fixture(scope="module")
def example_kernels():  # type: ignore[no-untyped-def]
    theta, F = _example_data()
    return {n: solve_observer_parabolic_kernel(theta=theta, F=F, Q0=[1.0, 1.0], mu_o=6.0, n=n) for n in (50, 100, 200)}


def _bump(Z: np.ndarray, S: np.ndarray, cz: float, cs: float, r: float) -> np.ndarray:
    q = ((Z - cz) ** 2 + (S - cs) ** 2) / r**2
    with np.errstate(under="ignore"):
        return np.where(q < 1, np.exp(-1.0 / np.maximum(1 - q, 1e-3)), 0.0)


def _weak_residual(k, theta, F, *, cz: float, cs: float, r: float) -> float:  # type: ignore[no-untyped-def]
    """(app:o1) in weak form against a bump phi (centre (cz, cs), radius r) inside z < zeta < 1,
    allowed to reach the boundary z = 0, where the Robin line of (app:k1o) supplies P-bar_z(0, .):

        int int P-bar_ij [(theta_i phi)_zz - theta_j phi_zeta zeta] + ((F + mu_o) P-bar)_ij phi
        + int [(theta_i phi)_z P-bar_ij - theta_i phi (Q_0 P-bar - F-bar_0)_ij](0, zeta) dzeta = 0,

    relative to int int phi.  Only values of P-bar enter (no differences of the interpolant)."""
    with np.errstate(under="ignore"):  # the bump's flanks are exp(-1/(1-q)) small
        return _weak_residual_unguarded(k, theta, F, cz=cz, cs=cs, r=r)


def _weak_residual_unguarded(k, theta, F, *, cz: float, cs: float, r: float) -> float:  # type: ignore[no-untyped-def]
    th = lambda s: np.stack([np.broadcast_to(f(s), np.shape(s)) for f in theta], axis=-1)  # noqa: E731
    g = np.linspace(0.0, 1.0, 401)
    hh = g[1] - g[0]
    w = np.full(g.size, hh)
    w[[0, -1]] *= 0.5
    Z, S = np.meshgrid(g, g, indexing="ij")
    phi = _bump(Z, S, cz, cs, r)
    Pv = np.nan_to_num(k.P_bar(Z, S))
    tZ, tS = th(Z), th(S)
    d2 = lambda f, ax: np.gradient(np.gradient(f, hh, axis=ax, edge_order=2), hh, axis=ax, edge_order=2)  # noqa: E731
    phi_ss = d2(phi, 1)
    src = np.einsum("...ij,...jk->...ik", F(Z) + k.dual.mu_c * np.eye(2), Pv)
    P0 = Pv[0]  # P-bar(0, zeta)
    robin = np.einsum("ij,sjk->sik", np.diag(k.dual.Q0), P0) - k.F0_bar(g)
    out = np.zeros((2, 2))
    for i in range(2):
        tphi = tZ[..., i] * phi
        tphi_zz = d2(tphi, 0)
        tphi_z0 = np.gradient(tphi, hh, axis=0, edge_order=2)[0]
        for j in range(2):
            integrand = Pv[..., i, j] * (tphi_zz - tS[..., j] * phi_ss) + src[..., i, j] * phi
            bnd = tphi_z0 * P0[:, i, j] - tZ[0, :, i] * phi[0] * robin[:, i, j]
            out[i, j] = w @ integrand @ w + bnd @ w
    return float(np.max(np.abs(out)) / (w @ phi @ w))


def test_residuals_of_the_kernel_equations_fall_under_refinement(example_kernels) -> None:  # type: ignore[no-untyped-def]
    """(app:o1) in the interior and with the Robin line at z = 0 (weak form, :func:`_weak_residual`),
    the diagonal lines ((sqrt(theta_i) p_i)' = -(F_ii + mu_o) / (2 sqrt(theta_i)), p_i(0) = q_i for the
    diagonal entries, zero off-diagonal entries by (app:o2)) for the paper's Theta, F, Q_0 = I, mu_o = 6."""
    theta, F = _example_data()
    interior, boundary = [], []
    for k in example_kernels.values():
        interior.append(_weak_residual(k, theta, F, cz=0.35, cs=0.7, r=0.2))
        boundary.append(_weak_residual(k, theta, F, cz=0.0, cs=0.6, r=0.3))
    for r in (interior, boundary):
        slope = np.polyfit(np.log([1 / 50, 1 / 100, 1 / 200]), np.log(r), 1)[0]
        assert slope > 1.5, (interior, boundary)
    # measured: 5.6e-2, 1.4e-2, 3.6e-3 (interior), 5.3e-2, 1.3e-2, 2.9e-3 (Robin side): order 2.0
    assert interior[-1] < 5e-3 and boundary[-1] < 5e-3, (interior, boundary)
    # diagonal: exact ODE solution (chebfun quadrature) against the mapped kernel
    k = example_kernels[200]
    z = np.linspace(0, 1, 11)
    D = k.P_bar(z, z)
    assert np.max(np.abs(D[:, 0, 1])) < 1e-12 and np.max(np.abs(D[:, 1, 0])) < 1e-12
    from scipy.integrate import quad

    for i in range(2):
        th_i = theta[i]
        for zk, dk in zip(z, D[:, i, i], strict=True):
            I = quad(lambda s: (F(np.array(s))[i, i] + 6.0) / (2 * np.sqrt(th_i(s))), 0.0, zk, epsabs=1e-13)[0]
            exact = (np.sqrt(th_i(0.0)) * 1.0 - I) / np.sqrt(th_i(zk))
            assert abs(dk - exact) < 1e-9
    # P-bar(0, 0) = Q_0
    assert np.allclose(k.P_bar(0.0, 0.0), np.eye(2), atol=1e-12)


def test_f0_bar_is_strictly_upper_and_traces_agree(example_kernels) -> None:  # type: ignore[no-untyped-def]
    """F-bar_0 strictly upper triangular; P-bar(1, 1) = Y^T(1, 1) is the value of P-bar at the
    corner; P-bar_at_1(z) = P-bar(z, 1) Theta(1)."""
    k = example_kernels[200]
    z = np.linspace(0, 1, 21)
    F0 = k.F0_bar(z)
    assert np.all(F0[:, 1, 0] == 0) and np.all(F0[:, 0, 0] == 0) and np.all(F0[:, 1, 1] == 0)
    assert np.max(np.abs(F0[:, 0, 1])) > 1e-3
    assert np.allclose(k.P_bar_11, k.P_bar(1.0, 1.0), atol=1e-10)
    theta, _ = _example_data()
    th1 = np.array([f(1.0) for f in theta])
    zz = np.linspace(0, 0.95, 20)
    assert np.allclose(k.P_bar_at_1(zz), k.P_bar(zz, np.ones_like(zz)) * th1[None, None, :], atol=1e-3)
    # the value the notes quote for the paper's example (numerics.md, section 3)
    assert np.allclose(np.diag(k.P_bar_11), [-0.5266, -2.2755], atol=2e-4)
