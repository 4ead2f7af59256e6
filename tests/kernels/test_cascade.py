"""Tests of the cascade kernel solver for (app:k2) (``backstepping.kernels.cascade``).

Exact solutions (scalar, derived in docs/methods-cascade.md; numerics.md 5.1 for constant lambda):
with tau = Phi(z) = int_0^z 1/lambda the boundary condition of (app:k2) becomes the convolution
equation lambda(0) q^ - lambda(0) q^ * g = -g, g(tau) = Gamma_0(Phi^{-1}(tau)), so

* Gamma_0 = gamma:                 q(z) = -(gamma/lambda(0)) exp(gamma Phi(z))
  (constant lambda: -(gamma/lambda) exp(gamma z/lambda), numerics.md);
* Gamma_0 = gamma Phi(z)^{-1/2}:   q(z) = -(b/lambda(0)) [1/sqrt(pi tau) + b erfcx(-b sqrt(tau))],
  b = gamma sqrt(pi) (constant lambda: numerics.md's formula with a = gamma sqrt(pi)/lambda);
* constant lambda: the inverse kernel is Q_I(z, zeta) = -Gamma_0(z - zeta)/lambda.

Measured orders (max norm of sqrt(z) |q - q_exact| at 1000 points, n = 20..160): ~4 for smooth and
for singular Gamma_0; the tests assert a fitted slope >= 3.5.  The strongest test simulates the
closed loop eps_t = Lambda^- eps_z + Gamma_0(z) eps(0), eps(1) = int_0^1 Q(1, .) eps and checks
(i) eps(0, t) against the target cascade (hypsysttf)-(hyprfref3ttf) started from T[eps(0)] and
driven by A0_check, (ii) eps = 0 after sum_i Phi_i(1).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline
from scipy.special import erfcx

from backstepping.kernels._base import SolverDiagnostics
from backstepping.kernels.cascade import (
    CascadeKernel,
    cascade_transform,
    inverse_cascade_transform,
    solve_cascade_kernel,
    solve_observer_cascade_kernel,
)

NS = np.array([20, 40, 80, 160])
ZZ = np.linspace(0.0, 1.0, 1001)[1:]


def fitted_order(ns: np.ndarray, errors: list[float]) -> float:
    return float(-np.polyfit(np.log(ns), np.log(errors), 1)[0])


def const(c: float):
    return lambda z: c + 0.0 * np.asarray(z)


def scalar_gamma(c: float):
    return lambda z: np.full((len(z), 1, 1), c)


# ---- a 2 x 2 case with variable speeds and a full Gamma_0 = Gamma_reg + Gamma_sing z^{-1/2} -----

LAM2 = (lambda z: 3.0 + z, lambda z: 1.0 + 0.5 * z)
PHI2 = (lambda z: np.log1p(z / 3.0), lambda z: 2.0 * np.log1p(z / 2.0))
PHI2_INV = (lambda t: 3.0 * np.expm1(t), lambda t: 2.0 * np.expm1(t / 2.0))
SING2 = np.array([[-0.46, 0.3], [0.5, 0.64]])


def greg2(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z, dtype=float)
    out = np.empty((len(z), 2, 2))
    out[:, 0, 0] = 1.2 * np.cos(2 * z)
    out[:, 0, 1] = -0.9 + z
    out[:, 1, 0] = 1.5 - z * z
    out[:, 1, 1] = 0.7 * np.sin(3 * z) + 0.4
    return out


def gamma0_2(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z, dtype=float)
    return greg2(z) + SING2[None] * z[:, None, None] ** -0.5


BREAKS = (0.4, 0.75)


def greg2_jumps(z: np.ndarray) -> np.ndarray:
    out = greg2(z)
    out[:, 0, 1] += np.where(z >= 0.4, 0.7, 0.0)
    out[:, 0, 0] += np.where(z >= 0.4, 0.3, 0.0)
    out[:, 1, 0] += np.where(z >= 0.75, -0.5, 0.0)
    return out


@pytest.fixture(scope="module")
def kernel2() -> CascadeKernel:
    return solve_cascade_kernel(lam_minus=LAM2, gamma_reg=greg2, gamma_sing=SING2, n=200)


# ---- exact solutions -----------------------------------------------------------------------------


@pytest.mark.parametrize("gamma", [0.7, -1.3])
def test_scalar_constant_gamma_exact_order(gamma: float) -> None:
    lam = 2.0
    errs = []
    for n in NS:
        k = solve_cascade_kernel(lam_minus=[const(lam)], gamma_reg=scalar_gamma(gamma), n=n)
        exact = -(gamma / lam) * np.exp(gamma * ZZ / lam)
        errs.append(float(np.max(np.abs(k.q(ZZ)[:, 0, 0] - exact))))
    assert errs[-1] < 1e-8
    assert fitted_order(NS, errs) >= 3.5


@pytest.mark.parametrize("gamma", [0.7, -1.3])
def test_scalar_singular_gamma_exact_order(gamma: float) -> None:
    lam = 2.0
    a = gamma * np.sqrt(np.pi) / lam
    exact = -a / np.sqrt(ZZ) * (1 / np.sqrt(np.pi) + a * np.sqrt(ZZ) * erfcx(-a * np.sqrt(ZZ)))
    errs = []
    for n in NS:
        k = solve_cascade_kernel(lam_minus=[const(lam)], gamma_reg=scalar_gamma(0.0),
                                 gamma_sing=np.array([[gamma]]), n=n)
        errs.append(float(np.max(np.sqrt(ZZ) * np.abs(k.q(ZZ)[:, 0, 0] - exact))))
        # the leading coefficient of q ~ -gamma/lambda z^{-1/2} is exact
        assert k.v[0, 0, 0] == pytest.approx(-gamma / lam, rel=1e-14)
    assert errs[-1] < 1e-8
    assert fitted_order(NS, errs) >= 3.5


@pytest.mark.parametrize("gamma", [3.0, -3.0])
def test_singular_growth_is_the_exact_growth_of_the_trace(gamma: float) -> None:
    """``singular_growth`` g = b^2 Phi(1), b = Gamma_sing (pi / lambda(0))^{1/2}: for b > 0 the exact
    trace is (b / lambda) [1 / sqrt(pi tau) + b erfcx(-b sqrt(tau))] ~ (2 b^2 / lambda) exp(g) at
    z = 1; for b < 0 it stays bounded and g = 0."""
    lam = 2.0
    k = solve_cascade_kernel(lam_minus=[const(lam)], gamma_reg=scalar_gamma(0.0),
                             gamma_sing=np.array([[gamma]]), n=80)
    b = gamma * np.sqrt(np.pi / lam)
    q1 = abs(float(k.q(np.array([1.0]))[0, 0, 0]))
    exact = abs(b / lam * (1 / np.sqrt(np.pi / lam) + b * erfcx(-b * np.sqrt(1 / lam))))
    assert q1 == pytest.approx(exact, rel=1e-5)  # the solver's own error at n = 80: 3e-6 (b = 3.76), 7e-7 (b = -3.76)
    g = float(k.singular_growth[0])
    if gamma > 0:
        assert g == pytest.approx(b * b / lam, rel=1e-12)
        assert abs(np.log(q1) - (g + np.log(2 * b * b / lam))) < 0.01
    else:
        assert g == 0.0 and q1 < 2.0


def test_scalar_variable_speed_exact_order() -> None:
    """lambda(z) = 2 + sin 2z + z/2: Gamma_0 = gamma, and Gamma_0 = gamma Phi(z)^{-1/2} (given as
    Gamma_sing = gamma sqrt(lambda(0)) plus a regular part that behaves like sqrt(z))."""
    lamf = lambda z: 2.0 + np.sin(2 * z) + 0.5 * z  # noqa: E731
    lam0 = 2.0
    phi = solve_cascade_kernel(lam_minus=[lamf], gamma_reg=scalar_gamma(0.0), n=8, estimate_error=False)
    tau = phi.transit(0, ZZ)
    g1, g2 = 0.9, -0.8

    def greg_sing(z: np.ndarray) -> np.ndarray:
        out = np.zeros((len(z), 1, 1))
        pos = z > 0
        out[pos, 0, 0] = g2 * (phi.transit(0, z[pos]) ** -0.5 - np.sqrt(lam0) / np.sqrt(z[pos]))
        return out

    b = g2 * np.sqrt(np.pi)
    exact_s = -(b / lam0) * (1 / np.sqrt(np.pi * tau) + b * erfcx(-b * np.sqrt(tau)))
    exact_r = -(g1 / lam0) * np.exp(g1 * tau)
    e_r, e_s = [], []
    for n in NS:
        k = solve_cascade_kernel(lam_minus=[lamf], gamma_reg=scalar_gamma(g1), n=n)
        e_r.append(float(np.max(np.abs(k.q(ZZ)[:, 0, 0] - exact_r))))
        k = solve_cascade_kernel(lam_minus=[lamf], gamma_reg=greg_sing,
                                 gamma_sing=np.array([[g2 * np.sqrt(lam0)]]), n=n)
        e_s.append(float(np.max(np.sqrt(ZZ) * np.abs(k.q(ZZ)[:, 0, 0] - exact_s))))
    assert max(e_r[-1], e_s[-1]) < 1e-8
    assert fitted_order(NS, e_r) >= 3.5
    assert fitted_order(NS, e_s) >= 3.5


def test_transit_times_match_closed_form(kernel2: CascadeKernel) -> None:
    z = np.linspace(0, 1, 77)
    for k in range(2):
        assert np.max(np.abs(kernel2.transit(k, z) - PHI2[k](z))) < 1e-13
        t = np.linspace(0, float(PHI2[k](1.0)), 55)
        assert np.max(np.abs(kernel2.transit_inverse(k, t) - PHI2_INV[k](t))) < 1e-13


# ---- 2 x 2: self-convergence, structure, the equations themselves ------------------------------------


@pytest.mark.parametrize("with_breaks", [False, True])
def test_two_by_two_self_convergence(with_breaks: bool) -> None:
    kw = dict(lam_minus=LAM2, gamma_sing=SING2, gamma_reg=greg2_jumps if with_breaks else greg2,
              breakpoints=BREAKS if with_breaks else ())
    ref = solve_cascade_kernel(**kw, n=800, estimate_error=False)
    w = np.sqrt(ZZ)[:, None, None]
    ns = np.array([25, 50, 100, 200])
    errs, ests = [], []
    for n in ns:
        k = solve_cascade_kernel(**kw, n=n)
        e = max(np.max(np.abs(w * (k.q(ZZ) - ref.q(ZZ)))), np.max(np.abs(w * (k.A0_check(ZZ) - ref.A0_check(ZZ)))))
        errs.append(float(e))
        ests.append(k.diagnostics.error_estimate)
    scale = max(np.max(np.abs(w * ref.q(ZZ))), np.max(np.abs(w * ref.A0_check(ZZ))))  # ~30 here
    assert fitted_order(ns, errs) >= 3.5
    assert errs[-1] < 3e-8 * scale
    # the error estimate (N/2, N/4 Richardson) is the right size
    for e, est in zip(errs[1:], ests[1:], strict=True):
        assert 0.2 * e <= est <= 20 * e


def test_structure(kernel2: CascadeKernel) -> None:
    k = kernel2
    z = np.array([0.3, 0.6, 0.9, 1.0])
    zeta = np.array([0.1, 0.5, 0.2, 0.95])
    Q = k.Q(z, zeta)
    assert np.all(Q[:, 1, 0] == 0.0)  # Q_ij = 0 for i > j
    assert np.all(np.isnan(k.Q(0.4, 0.5)))  # outside the triangle
    # Q_12 vanishes above the characteristic through the origin, Phi_2(zeta) > Phi_1(z)
    z0 = 0.5
    star = float(PHI2_INV[1](PHI2[0](z0)))
    assert k.Q(z0, star + 1e-3)[0, 1] == 0.0
    assert k.Q(z0, star - 1e-3)[0, 1] != 0.0
    # the diagonal condition Q_ij(z, z) = 0 for i != j (lambda_i != lambda_j)
    d = np.linspace(0.05, 1.0, 20)
    assert np.all(k.Q(d, d)[:, 0, 1] == 0.0)
    # the solution formula Q_ij(z, zeta) = lambda_j(0)/lambda_j(zeta) q_ij(eta)
    eta = PHI2_INV[0](PHI2[0](0.8) - PHI2[1](0.2))
    assert 0.0 < eta < 0.8
    assert k.Q(0.8, 0.2)[0, 1] == pytest.approx(LAM2[1](0.0) / LAM2[1](0.2) * k.q(eta)[0, 1], rel=1e-12)
    # A0_check is strictly lower triangular; traces upper triangular
    assert np.all(k.A0_check(ZZ)[:, [0, 0, 1], [0, 1, 1]] == 0.0)
    assert np.all(k.q(ZZ)[:, 1, 0] == 0.0)
    assert isinstance(k.diagnostics, SolverDiagnostics)
    assert k.diagnostics.residual < 1e-12


def test_pde_by_finite_differences(kernel2: CascadeKernel) -> None:
    """Lambda^- Q_z + (Q Lambda^-)_zeta = 0 (app:k2, line 1), central differences off the jump line."""
    k = kernel2
    h = 1e-5
    L = lambda x: np.diag([LAM2[0](x), LAM2[1](x)])  # noqa: E731
    for z, ze in [(0.6, 0.2), (0.9, 0.5), (0.4, 0.35), (0.95, 0.05)]:
        Qz = (k.Q(z + h, ze) - k.Q(z - h, ze)) / (2 * h)
        QLz = (k.Q(z, ze + h) @ L(ze + h) - k.Q(z, ze - h) @ L(ze - h)) / (2 * h)
        scale = np.max(np.abs(k.Q(z, ze))) + 1.0
        assert np.max(np.abs(L(z) @ Qz + QLz)) < 1e-5 * scale


def _bc_residual(k: CascadeKernel, z: float, gamma0, lam0: np.ndarray, npts: int = 300,
                breaks: tuple[float, ...] = ()) -> np.ndarray:
    """Q(z, 0) Lambda(0) - int_0^z Q(z, .) Gamma_0 + Gamma_0(z) - A0_check(z), with an independent
    quadrature in zeta: pieces between the jumps of Gamma_0 (``breaks``) and the images of the
    singular points of q, each with zeta = a + (b - a) sin^2 phi (removes square-root ends)."""
    m = k.m
    xg, wg = np.polynomial.legendre.leggauss(npts)
    ph, wph = np.pi / 4 * (xg + 1), np.pi / 4 * wg
    R = k.q(z) * lam0[None, :] + gamma0(np.array([z]))[0] - k.A0_check(z)
    for i in range(m):
        for kk in range(i, m):
            end = z if kk == i else float(k.transit_inverse(kk, k.transit(i, z)))
            cuts = [b for b in breaks if b < end]
            cuts += [float(k.transit_inverse(kk, k.transit(i, z) - k.transit(i, c)))
                     for c in k.singular_points if c < z]
            pts = np.unique(np.clip([0.0, *cuts, end], 0.0, end))
            for a, b in zip(pts[:-1], pts[1:], strict=True):
                x = a + (b - a) * np.sin(ph) ** 2
                jac = 2 * (b - a) * np.sin(ph) * np.cos(ph)
                Qik = k.Q(np.full_like(x, z), x)[:, i, kk]
                R[i, :] -= np.sum((wph * jac * Qik)[:, None] * gamma0(x)[:, kk, :], axis=0)
    return R


def test_boundary_condition_independent_quadrature(kernel2: CascadeKernel) -> None:
    """(app:k2, line 2): upper part of A0_check = 0, lower part = the returned output."""
    lam0 = np.array([LAM2[0](0.0), LAM2[1](0.0)])
    for z in [0.02, 0.3, 0.77, 1.0]:
        R = _bc_residual(kernel2, z, gamma0_2, lam0)
        assert np.max(np.abs(R)) * np.sqrt(z) < 1e-6


def test_three_by_three_random_boundary_condition(rng: np.random.Generator) -> None:
    """Generic m = 3 with random full Gamma_reg, Gamma_sing: (app:k2, line 2) residual falls ~h^4."""
    lam = (lambda z: 5 + z, lambda z: 3 + 0.5 * np.sin(z), lambda z: 1.5 + 0 * z)
    c1, c2, gs = rng.normal(size=(3, 3)), rng.normal(size=(3, 3)), 0.5 * rng.normal(size=(3, 3))

    def greg(z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        return c1[None] * np.cos(z)[:, None, None] + c2[None] * z[:, None, None]

    def g0(x: np.ndarray) -> np.ndarray:
        return greg(x) + gs[None] * x[:, None, None] ** -0.5

    lam0 = np.array([f(0.0) for f in lam])
    res = []
    for n in (50, 100, 200):
        k = solve_cascade_kernel(lam_minus=lam, gamma_reg=greg, gamma_sing=gs, n=n)
        res.append(max(np.max(np.abs(_bc_residual(k, z, g0, lam0))) * np.sqrt(z) for z in (0.1, 0.5, 1.0)))
        assert np.all(k.q(ZZ)[:, [1, 2, 2], [0, 0, 1]] == 0.0)
    assert fitted_order(np.array([50, 100, 200]), res) >= 3.5
    assert res[-1] < 1e-7


def test_breakpoints_jumps_and_boundary_condition() -> None:
    k = solve_cascade_kernel(lam_minus=LAM2, gamma_reg=greg2_jumps, gamma_sing=SING2, breakpoints=BREAKS, n=200)
    lam0 = np.array([LAM2[0](0.0), LAM2[1](0.0)])
    # q jumps by -[Gamma_0,ij]/lambda_j(0) at b (the integral term is continuous)
    # (q is right-continuous; just after b it behaves like q(b) + O(sqrt(z - b)) because the jump
    # meets the z^{-1/2} of Gamma_0, just before b it is smooth)
    b, d = 0.4, 1e-11
    dq = k.q(b) - k.q(b - d)
    dg = greg2_jumps(np.array([b]))[0] - greg2_jumps(np.array([np.nextafter(b, -1.0)]))[0]
    assert dq[0, 0] == pytest.approx(-dg[0, 0] / lam0[0], rel=1e-8)
    assert dq[0, 1] == pytest.approx(-dg[0, 1] / lam0[1], rel=1e-8)
    assert np.max(np.abs(k.q(b) - k.q(b + d))) < 3.0 * np.sqrt(d)
    # the boundary condition holds on both sides of every breakpoint and between them

    def g0(z: np.ndarray) -> np.ndarray:
        return greg2_jumps(z) + SING2[None] * z[:, None, None] ** -0.5

    for z in [0.3, 0.45, 0.74, 0.8, 0.99]:
        R = _bc_residual(k, z, g0, lam0, breaks=BREAKS)
        assert np.max(np.abs(R)) < 1e-6
    jumps = k.boundary_trace.jumps
    assert len(jumps[0][0]) == 2 and len(jumps[0][1]) == 3 and len(jumps[1][1]) == 2


def test_boundary_trace(kernel2: CascadeKernel) -> None:
    k = kernel2
    bt = k.boundary_trace
    assert bt.zeta_star[0, 0] == 1.0 and bt.zeta_star[1, 1] == 1.0 and np.isnan(bt.zeta_star[1, 0])
    assert bt.zeta_star[0, 1] == pytest.approx(float(PHI2_INV[1](PHI2[0](1.0))), rel=1e-13)
    assert bt.jumps[0][1] == (pytest.approx(bt.zeta_star[0, 1]),)
    for i, j in [(0, 0), (0, 1), (1, 1)]:
        zs, c = bt.zeta_star[i, j], bt.singular_coefficient[i, j]
        assert c == pytest.approx(-SING2[i, j] / np.sqrt(LAM2[i](0.0) * LAM2[j](zs)), rel=1e-14)
        # (zeta* < 1 is known to ~1e-16 only: stay 1e-8 away from it)
        d = np.array([1e-6, 1e-8, 1e-10]) if i == j else np.array([1e-4, 1e-6, 1e-8])
        lim = k.Q1(zs - d)[:, i, j] * np.sqrt(d)
        reg = bt.regular(zs - d)[:, i, j]
        # Q = c (zeta* - zeta)^{-1/2} + bounded: sqrt(d) Q -> c like sqrt(d)
        assert np.all(np.abs(lim - c) <= 1.01 * np.abs(reg) * np.sqrt(d) + 1e-12)
        # the remainder is bounded and converges (like sqrt(d)) as zeta -> zeta*
        assert np.all(np.abs(reg) < 10.0)
        assert abs(reg[2] - reg[1]) < 0.2 * abs(reg[1] - reg[0]) + 1e-9
    # Q(1, zeta) = 0 beyond zeta*, and Q1 equals Q(1, .)
    assert k.Q1(bt.zeta_star[0, 1] + 1e-6)[0, 1] == 0.0
    zeta = np.linspace(0, 0.99, 7)
    assert np.array_equal(bt.evaluate(zeta), k.Q(1.0, zeta))


# ---- the transformation (firstdecouplp) and its inverse -----------------------------------------------


@pytest.mark.parametrize("singular", [False, True])
def test_transform_and_inverse_exact_scalar(singular: bool) -> None:
    """Constant lambda: Q_I(z, zeta) = -Gamma_0(z - zeta)/lambda.  With eps~ = 1 + z - 2 z^2,
    eps = eps~ - (gamma/lambda) int_0^z (z - zeta)^{-1/2 or 0} eps~(zeta) dzeta in closed form.
    Order 2 (piecewise-linear interpolation of eps); on a uniform grid for Gamma_0 = gamma, on the
    grid z = (k/N)^2 for Gamma_0 = gamma z^{-1/2} (eps behaves like sqrt(z) there)."""
    from scipy.special import beta

    lam, g = 2.0, -1.3
    c = [1.0, 1.0, -2.0]

    def et(z: np.ndarray) -> np.ndarray:
        return sum(ck * z**p for p, ck in enumerate(c))

    if singular:
        k = solve_cascade_kernel(lam_minus=[const(lam)], gamma_reg=scalar_gamma(0.0),
                                 gamma_sing=np.array([[g]]), n=100)

        def eps(z: np.ndarray) -> np.ndarray:
            return et(z) - (g / lam) * sum(ck * z ** (p + 0.5) * beta(p + 1, 0.5) for p, ck in enumerate(c))
    else:
        k = solve_cascade_kernel(lam_minus=[const(lam)], gamma_reg=scalar_gamma(g), n=100)

        def eps(z: np.ndarray) -> np.ndarray:
            return et(z) - (g / lam) * sum(ck * z ** (p + 1) / (p + 1) for p, ck in enumerate(c))

    ns = np.array([25, 50, 100, 200])
    e_fw, e_inv = [], []
    for n in ns:
        z = np.linspace(0, 1, n + 1) ** (2 if singular else 1)
        e_fw.append(np.max(np.abs(cascade_transform(k, z, eps(z)[:, None])[:, 0] - et(z))))
        e_inv.append(np.max(np.abs(inverse_cascade_transform(k, z, et(z)[:, None])[:, 0] - eps(z))))
    assert fitted_order(ns, e_fw) >= 1.9
    assert fitted_order(ns, e_inv) >= 1.9
    assert max(e_fw[-1], e_inv[-1]) < 1e-4


def test_transform_roundtrip_and_batch(kernel2: CascadeKernel, rng: np.random.Generator) -> None:
    z = np.linspace(0, 1, 121) ** 2
    T = kernel2.transform_operator(z)
    eps = rng.standard_normal((3, len(z), 2))
    et = T.apply(eps)
    assert et.shape == eps.shape
    assert np.max(np.abs(T.inverse(et) - eps)) < 1e-11 * np.max(np.abs(eps))
    assert np.allclose(T.apply(eps[1]), et[1], rtol=0, atol=1e-13)
    # eps~(0) = eps(0): the integral vanishes at z = 0
    assert np.array_equal(et[:, 0, :], eps[:, 0, :])


def test_transform_against_direct_quadrature(kernel2: CascadeKernel) -> None:
    """eps~ on a grid vs. an independent quadrature of int_0^z Q(z, .) eps with eps smooth."""
    eps0 = _eps_functions([0.3, -0.2])
    z = np.linspace(0, 1, 401) ** 2
    e = np.stack([eps0(0, z), eps0(1, z)], axis=-1)
    et = kernel2.transform(z, e)
    for i in range(2):
        direct = _tilde_direct(kernel2, eps0, i, z[1:])
        assert np.max(np.abs(et[1:, i] - direct)) < 2e-5


# ---- the strongest test: the closed loop reaches the target system -------------------------------

_XG, _WG = np.polynomial.legendre.leggauss(8)


def _eps_functions(c: list[float]):
    f = [lambda z: np.sin(np.pi * z) + 0.5 * z, lambda z: np.sin(1.5 * z) - 0.3 * z * z]
    return lambda i, z: f[i](z) + c[i] * np.asarray(z) ** 2


def _tilde_direct(kernel: CascadeKernel, eps0, i: int, z: np.ndarray, npts: int = 64) -> np.ndarray:
    """eps~_i(z) = eps_i(z) - sum_j int_0^z Q_ij(z, .) eps_j by Gauss in phi, zeta = end sin^2 phi."""
    z = np.atleast_1d(np.asarray(z, dtype=float))
    out = eps0(i, z).astype(float)
    pos = z > 0
    zp = z[pos]
    xg, wg = np.polynomial.legendre.leggauss(npts)
    ph, wph = np.pi / 4 * (xg + 1), np.pi / 4 * wg
    for j in range(i, 2):
        end = zp if j == i else np.minimum(PHI2_INV[j](PHI2[i](zp)), zp)
        zeta = end[:, None] * np.sin(ph) ** 2
        jac = 2 * end[:, None] * np.sin(ph) * np.cos(ph)
        Q = kernel.Q(np.broadcast_to(zp[:, None], zeta.shape), zeta)[..., i, j]
        out[pos] -= np.sum(wph * jac * Q * eps0(j, zeta), axis=1)
    return out


def _simulate_closed_loop(kernel: CascadeKernel, K1: int, t_extra: float = 0.25):
    """eps_t = Lambda^- eps_z + Gamma_0(z) eps(0, t), eps(1, t) = int_0^1 Q(1, .) eps(., t).

    Exact transport on characteristic grids (node spacing dt in Phi_i; component 1 aligned with
    z = 1), sources integrated exactly against eps(0, .) linear in time, boundary values implicit
    (a 2m x 2m solve per step).  The feedback integral uses Q(1, .) through ``boundary_trace``
    (zeta* and the square-root substitution u = sqrt(zeta* - zeta)) and eps linear in sqrt(z)."""
    m = 2
    T1, T2 = float(PHI2[0](1.0)), float(PHI2[1](1.0))
    dt = T1 / K1
    Ks = [int(np.ceil(float(PHI2[i](1.0)) / dt - 1e-9)) for i in range(m)]
    tau = [np.arange(Ks[i]) * dt for i in range(m)]
    znodes = [np.append(PHI2_INV[i](tau[i]), 1.0) for i in range(m)]
    a_new = [np.zeros((Ks[i], m)) for i in range(m)]
    a_old = [np.zeros((Ks[i], m)) for i in range(m)]
    for i in range(m):
        Ti = float(PHI2[i](1.0))
        for kk in range(Ks[i]):
            d = dt if kk < Ks[i] - 1 else Ti - tau[i][kk]
            w0, w1 = np.sqrt(tau[i][kk]), np.sqrt(tau[i][kk] + d)
            w = 0.5 * (w1 - w0) * (_XG + 1) + w0
            ww = 0.5 * (w1 - w0) * _WG
            r = w * w - tau[i][kk]
            G = gamma0_2(PHI2_INV[i](w * w))[:, i, :] * (2 * w * ww)[:, None]
            a_new[i][kk] = ((1 - r / dt)[:, None] * G).sum(0)
            a_old[i][kk] = ((r / dt)[:, None] * G).sum(0)
    theta = [1.0 - (float(PHI2[i](1.0)) - tau[i][-1]) / dt for i in range(m)]
    bt = kernel.boundary_trace
    W = [[np.zeros(len(znodes[j])) for j in range(m)] for _ in range(m)]
    for i in range(m):
        for j in range(i, m):
            zj, zs = znodes[j], bt.zeta_star[i, j]
            a, b = zj[:-1], np.minimum(zj[1:], zs)
            idx = np.nonzero(a < zs)[0]
            ua, ub = np.sqrt(zs - a[idx]), np.sqrt(zs - b[idx])
            u = 0.5 * (ua - ub)[:, None] * (_XG + 1) + ub[:, None]
            wu = 0.5 * (ua - ub)[:, None] * _WG
            ze = zs - u * u
            q = kernel.Q1(ze.ravel())[:, i, j].reshape(ze.shape) * 2 * u * wu
            rj = np.sqrt(zj)
            left = (rj[idx + 1][:, None] - np.sqrt(ze)) / (rj[idx + 1] - rj[idx])[:, None]
            np.add.at(W[i][j], idx, (q * left).sum(1))
            np.add.at(W[i][j], idx + 1, (q * (1 - left)).sum(1))
    # initial data eps0 = f + c z^2 with eps0(0) = 0 and compatible with the closed-loop BC
    base = _eps_functions([0.0, 0.0])
    M = np.eye(m) - np.array([[W[i][j] @ znodes[j] ** 2 for j in range(m)] for i in range(m)])
    rhs = np.array([sum(W[i][j] @ base(j, znodes[j]) for j in range(m)) - base(i, 1.0) for i in range(m)])
    eps0 = _eps_functions(list(np.linalg.solve(M, rhs)))
    eps = [eps0(i, znodes[i][:-1]) for i in range(m)]
    U = np.array([eps0(i, 1.0) for i in range(m)])
    y = np.array([eps[i][0] for i in range(m)])
    EU = [np.zeros((Ks[i], m)) for i in range(m)]
    for i in range(m):
        EU[i][-1, i] = theta[i]
    Ay_inv = np.linalg.inv(np.eye(m) - np.array([a_new[i][0] for i in range(m)]))
    WEy = np.array([[sum(W[i][j][:-1] @ a_new[j][:, c] for j in range(m)) for c in range(m)] for i in range(m)])
    WEU = np.array([[sum(W[i][j][:-1] @ EU[j][:, c] for j in range(m)) + W[i][c][-1] for c in range(m)]
                    for i in range(m)])
    AU_inv = np.linalg.inv(np.eye(m) - WEU)
    steps = int(np.ceil((T1 + T2 + t_extra) / dt))
    ts, ys, norms = [0.0], [y.copy()], [max(np.max(np.abs(e)) for e in eps)]
    for n in range(steps):
        E0 = []
        for i in range(m):
            e = np.empty(Ks[i])
            e[:-1] = eps[i][1:]
            e[-1] = (1 - theta[i]) * U[i]
            E0.append(e + a_old[i] @ y)
        y_new = Ay_inv @ np.array([E0[i][0] for i in range(m)])
        U_new = AU_inv @ (np.array([sum(W[i][j][:-1] @ E0[j] for j in range(m)) for i in range(m)]) + WEy @ y_new)
        eps = [E0[i] + a_new[i] @ y_new + EU[i] @ U_new for i in range(m)]
        y, U = y_new, U_new
        ts.append((n + 1) * dt)
        ys.append(y.copy())
        norms.append(max(max(np.max(np.abs(e)) for e in eps), np.max(np.abs(U))))
    return np.array(ts), np.array(ys), np.array(norms), eps0


def _target_output(kernel: CascadeKernel, eps0, ts: np.ndarray) -> np.ndarray:
    """eps~(0, t) of the target cascade (hypsysttf)-(hyprfref3ttf) from eps~(., 0) = T[eps0]:
    eps~_1(0, t) = eps~_1(Phi_1^{-1}(t), 0) (0 after Phi_1(1)); eps~_2(0, t) = transported initial
    value + int A0_check_21(Phi_2^{-1}(t - s)) eps~_1(0, s) ds.  Equal to eps(0, t)."""
    T1, T2 = float(PHI2[0](1.0)), float(PHI2[1](1.0))
    w = np.linspace(0, 1, 801)
    sp = [CubicSpline(w, _tilde_direct(kernel, eps0, i, w * w)) for i in range(2)]

    def tilde0(i: int, z: np.ndarray) -> np.ndarray:
        return sp[i](np.sqrt(np.clip(z, 0, 1)))

    def y1(s: np.ndarray) -> np.ndarray:
        return np.where(s < T1, tilde0(0, PHI2_INV[0](np.minimum(s, T1))), 0.0)

    out = np.zeros((len(ts), 2))
    xg, wg = np.polynomial.legendre.leggauss(40)
    for n, t in enumerate(ts):
        out[n, 0] = y1(t)
        v = float(tilde0(1, PHI2_INV[1](t))) if t < T2 else 0.0
        slo, shi = max(0.0, t - T2), min(t, T1)
        if shi > slo:
            w0, w1 = np.sqrt(t - shi), np.sqrt(t - slo)
            u = 0.5 * (w1 - w0) * (xg + 1) + w0
            wu = 0.5 * (w1 - w0) * wg
            a21 = kernel.A0_check(PHI2_INV[1](u * u))[:, 1, 0]
            v += float(np.sum(a21 * y1(t - u * u) * 2 * u * wu))
        out[n, 1] = v
    return out


def test_closed_loop_reaches_target_system() -> None:
    """The strongest test: the feedback int_0^1 Q(1, .) eps makes eps(0, t) follow the target cascade
    (which needs Q, A0_check and the transformation) and eps vanish after T = Phi_1(1) + Phi_2(1).
    Errors fall like dt^~1.8 (limited by the simulation, the kernel error is ~1e-8)."""
    T1, T2 = float(PHI2[0](1.0)), float(PHI2[1](1.0))
    levels = [25, 50, 100]
    traj, after, y1_after = [], [], []
    for K1 in levels:
        kern = solve_cascade_kernel(lam_minus=LAM2, gamma_reg=greg2, gamma_sing=SING2, n=4 * K1)
        ts, ys, norms, eps0 = _simulate_closed_loop(kern, K1)
        yp = _target_output(kern, eps0, ts)
        scale = np.max(np.abs(yp))
        traj.append(float(np.max(np.abs(ys - yp)) / scale))
        peak = norms[ts < T1 + T2].max()
        after.append(float(norms[ts >= T1 + T2 + 1e-9].max() / peak))
        y1_after.append(float(np.abs(ys[ts >= T1 + 1e-9, 0]).max() / scale))
        # not trivially zero: the state is O(1) just before T
        assert norms[(ts > T1 + T2 - 0.1) & (ts < T1 + T2)].max() > 0.5 * norms[0]
    ns = np.array(levels)
    for errs in (traj, after, y1_after):
        assert fitted_order(ns, errs) >= 1.6
    assert traj[-1] < 3e-4 and after[-1] < 5e-4 and y1_after[-1] < 2e-5


# ---- the observer kernel (app:k2o) by reflection -------------------------------------------------


def test_observer_kernel_by_reflection() -> None:
    """(app:k2o) with Gammab_0 = Gb_reg + Gb_sing (1 - zeta)^{-1/2} (singular at the sensor end):
    boundary condition by an independent quadrature over [zeta, 1], PDE by differences, structure
    (Qb lower, A0_hat strictly upper) and the gain (obsg2a) ^-L~ = -Qb(z, 0) Lambda^-(0)."""
    lam = (lambda z: 6.0 + 2.0 * z, lambda z: 4.0 + z)
    gs = np.array([[-0.16, 0.06], [0.12, -0.68]])

    def gb(z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        out = np.empty((len(z), 2, 2))
        out[:, 0, 0] = 0.5 * np.cos(z)
        out[:, 0, 1] = 1 - z
        out[:, 1, 0] = 0.3 + z * z
        out[:, 1, 1] = -0.4 * np.sin(2 * z)
        return out

    def g0(x: np.ndarray) -> np.ndarray:
        x = np.atleast_1d(x)
        return gb(x) + gs[None] * (1 - x)[:, None, None] ** -0.5

    ok = solve_observer_cascade_kernel(lam_minus=lam, gamma_bar_reg=gb, gamma_bar_sing=gs, n=200)
    Y = ok.mirror
    xg, wg = np.polynomial.legendre.leggauss(300)
    ph, wph = np.pi / 4 * (xg + 1), np.pi / 4 * wg
    for ze in [0.0, 0.2, 0.6, 0.95]:
        R = ok.Q(1.0, ze) - g0(ze)[0] + ok.A0_hat(ze)
        x = 1.0 - ze
        for k in range(2):
            for j in range(k + 1):  # Qb_kj(s, ze) = lam_k(s) Y_jk(1 - ze, 1 - s) / lam_j(ze), j <= k
                # singular where 1 - s = Phi_k^{-1}(Phi_j(1 - ze)) (= 1 - ze for k = j)
                start = ze if k == j else 1.0 - float(Y.transit_inverse(k, Y.transit(j, x)))
                a, b = start, 1.0
                s_ = a + (b - a) * np.sin(ph) ** 2
                jac = 2 * (b - a) * np.sin(ph) * np.cos(ph)
                Qkj = ok.Q(s_, np.full_like(s_, ze))[:, k, j]
                R[:, j] += np.sum((wph * jac * Qkj)[:, None] * g0(s_)[:, :, k], axis=0)
        assert np.max(np.abs(R)) < 1e-6
        assert ok.A0_hat(ze)[0, 0] == 0 and ok.A0_hat(ze)[1, 0] == 0 and ok.A0_hat(ze)[1, 1] == 0
    h = 1e-5
    L = lambda x: np.diag([lam[0](x), lam[1](x)])  # noqa: E731
    for z, ze in [(0.6, 0.2), (0.9, 0.5), (0.4, 0.35)]:
        Qz = (ok.Q(z + h, ze) - ok.Q(z - h, ze)) / (2 * h)
        QLz = (ok.Q(z, ze + h) @ L(ze + h) - ok.Q(z, ze - h) @ L(ze - h)) / (2 * h)
        assert np.max(np.abs(L(z) @ Qz + QLz)) < 1e-5 * (np.max(np.abs(ok.Q(z, ze))) + 1)
        assert ok.Q(z, ze)[0, 1] == 0.0
    zz = np.array([1e-4, 0.5, 1.0])
    assert np.allclose(ok.L_tilde(zz), -ok.Q(zz, 0.0) @ L(0.0), rtol=1e-13, atol=0)
    # ^-L~_ii(z) ~ -Gb_sing_ii sqrt(lambda_i(0) lambda_i(1)) z^{-1/2} at the sensor end
    d = 1e-8
    for i in range(2):
        lim = -gs[i, i] * np.sqrt(lam[i](0.0) * lam[i](1.0))
        assert ok.L_tilde(d)[i, i] * np.sqrt(d) == pytest.approx(lim, rel=1e-3)


# ---- input handling ---------------------------------------------------------------------------------


def test_input_validation() -> None:
    with pytest.raises(ValueError):
        solve_cascade_kernel(lam_minus=[const(1.0), const(2.0)], gamma_reg=lambda z: np.zeros((len(z), 2, 2)))
    with pytest.raises(ValueError):
        solve_cascade_kernel(lam_minus=[const(-1.0)], gamma_reg=scalar_gamma(1.0))
    with pytest.raises(ValueError):
        solve_cascade_kernel(lam_minus=[const(1.0)], gamma_reg=lambda z: np.zeros((len(z), 2, 2)))
    with pytest.raises(ValueError):
        solve_cascade_kernel(lam_minus=[const(1.0)], gamma_reg=scalar_gamma(1.0), breakpoints=[1.5])
    k = solve_cascade_kernel(lam_minus=[const(1.0)], gamma_reg=scalar_gamma(1.0), n=20)
    with pytest.raises(ValueError):
        k.transform(np.linspace(0.1, 1, 5), np.zeros((5, 1)))


def test_keyword_callables_and_scalar_evaluation() -> None:
    """Speeds may be callables of the keyword z (the plant's expressions); scalars evaluate to (m, m)."""

    class Kw:
        def __call__(self, *, z):
            return 2.0 + 0.0 * z

    k = solve_cascade_kernel(lam_minus=[Kw()], gamma_reg=scalar_gamma(0.5), n=40)
    assert k.q(0.5).shape == (1, 1)
    assert k.Q(0.5, 0.25).shape == (1, 1)
    assert k.q(0.5)[0, 0] == pytest.approx(-0.25 * np.exp(0.125), rel=1e-6)
    # z = 0: finite limit without Gamma_sing
    assert k.q(0.0)[0, 0] == pytest.approx(-0.25, rel=1e-6)
