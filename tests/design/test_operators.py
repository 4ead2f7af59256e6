"""The operator algebra used to compose the appendix operators: exact integrals, order 2."""

from __future__ import annotations

import numpy as np
import pytest

from backstepping.design.operators import GridOperator, trapezoid_compose, volterra_transform


@pytest.mark.parametrize("lower,upper", [("0", "z"), ("zeta", "z"), ("zeta", "1"), ("0", "1")])
def test_trapezoid_compose_is_second_order(lower: str, upper: str) -> None:
    errs = []
    for N in (25, 50, 100, 200):
        z = np.linspace(0, 1, N + 1)
        A = np.exp(z[:, None] * z[None, :])[:, :, None, None] * np.array([[1.0, 2.0]])[None, None]
        B = np.cos(z[:, None] + 2 * z[None, :])[:, :, None, None] * np.array([[1.0], [-1.0]])[None, None]
        C = trapezoid_compose(A, B, lower=lower, upper=upper)[:, :, 0, 0]
        x, w = np.polynomial.legendre.leggauss(30)
        kk, ll = np.meshgrid(np.arange(N + 1), np.arange(N + 1), indexing="ij")
        a = np.zeros_like(z[ll]) if lower == "0" else z[ll]
        b = z[kk] if upper == "z" else np.ones_like(z[kk])
        s = 0.5 * (a + b)[..., None] + 0.5 * (b - a)[..., None] * x
        f = np.exp(z[kk][..., None] * s) * np.cos(s + 2 * z[ll][..., None]) * (1.0 - 2.0)
        exact = 0.5 * (b - a) * (f @ w)
        if lower == "zeta" and upper == "z":
            exact = exact * (ll <= kk)
        errs.append(np.abs(C - exact).max())
    order = np.polyfit(np.log([1 / 25, 1 / 50, 1 / 100, 1 / 200]), np.log(errs), 1)[0]
    assert 1.95 < order < 2.1
    assert errs[-1] < 1e-5


def test_volterra_transform_and_left_application_agree() -> None:
    N = 80
    z = np.linspace(0, 1, N + 1)
    K = (z[:, None] - z[None, :] + 1.0)[:, :, None, None] * np.ones((1, 1, 1, 2))
    f = np.stack([np.sin(z), np.cos(z)], axis=1)[:, :, None]
    op = GridOperator.zeros(N, 2, 1)
    op = GridOperator(f, op.d1, op.c1, op.L, op.V, op.F)
    out = op.apply_volterra_left(K, keep=slice(0, 1))
    np.testing.assert_allclose(out.c0, volterra_transform(K, f)[:, :1], atol=1e-14)


def _jumping_kernel(z: np.ndarray):  # type: ignore[no-untyped-def]
    """A(z, s) (entries (0, 0) smooth, (0, 1) with a step of height c(z) across s = s*(z) = 0.62 z),
    the jump description, and B(s, zeta) smooth (2 x 1)."""
    from backstepping.design.operators import KernelJump

    Z, S = np.meshgrid(z, z, indexing="ij")
    s_star = 0.62 * z
    c = 0.5 + z
    A = np.zeros(Z.shape + (1, 2))
    A[..., 0, 0] = np.exp(Z * S)
    A[..., 0, 1] = np.cos(Z + S) + np.where(S > s_star[:, None], c[:, None], 0.0)  # from below on the line
    jump = KernelJump(row=0, col=1, s_star=s_star, below=np.cos(z + s_star), above=np.cos(z + s_star) + c)
    B = np.stack([np.sin(S + 2 * Z) + 1.0, np.exp(-S * Z)], axis=-1)[..., None]  # B[s, zeta]
    return A, jump, B


def _jump_exact(z: np.ndarray, lower: str) -> np.ndarray:
    """int_a^z A(z_k, s) B(s, zeta_l) ds by Gauss split at s*, a = 0 or zeta_l."""
    x, w = np.polynomial.legendre.leggauss(20)
    n1 = z.size
    out = np.zeros((n1, n1))
    for k in range(n1):
        for l in range(n1):
            a = 0.0 if lower == "0" else z[l]
            b = z[k]
            if b <= a:
                continue
            ss = 0.62 * z[k]
            for lo, hi in ((a, min(max(ss, a), b)), (min(max(ss, a), b), b)):
                if hi <= lo:
                    continue
                s = 0.5 * (lo + hi) + 0.5 * (hi - lo) * x
                a01 = np.cos(z[k] + s) + np.where(s > ss, 0.5 + z[k], 0.0)
                f = np.exp(z[k] * s) * (np.sin(z[l] + 2 * s) + 1.0) + a01 * np.exp(-z[l] * s)
                out[k, l] += 0.5 * (hi - lo) * (f @ w)
    return out


@pytest.mark.parametrize("lower", ["0", "zeta"])
def test_trapezoid_compose_across_a_jump_is_second_order_with_the_jump(lower: str) -> None:
    """A left factor that jumps inside cells: O(h) (position-dependent) without the jump, O(h^2) with it."""
    with_jump, without = [], []
    Ns = (20, 40, 80)
    for N in Ns:
        z = np.linspace(0, 1, N + 1)
        A, jump, B = _jumping_kernel(z)
        exact = _jump_exact(z, lower)
        with_jump.append(np.abs(trapezoid_compose(A, B, lower=lower, upper="z", jumps=[jump])[:, :, 0, 0] - exact).max())
        without.append(np.abs(trapezoid_compose(A, B, lower=lower, upper="z")[:, :, 0, 0] - exact).max())
    order = np.polyfit(np.log(1.0 / np.array(Ns)), np.log(with_jump), 1)[0]
    order_plain = np.polyfit(np.log(1.0 / np.array(Ns)), np.log(without), 1)[0]
    print("with the jump", with_jump, order, "without", without, order_plain)
    assert order > 1.9
    assert order_plain < 1.2
    assert with_jump[-1] < 0.05 * without[-1]


def test_volterra_left_application_across_a_jump() -> None:
    """The point coefficients (int_0^z K(z, s) c0(s) ds, ``_vint``) use the same split cell."""
    errs = []
    Ns = (20, 40, 80)
    x, w = np.polynomial.legendre.leggauss(20)
    for N in Ns:
        z = np.linspace(0, 1, N + 1)
        A, jump, _ = _jumping_kernel(z)
        f = np.stack([np.cos(z), 1.0 + z**2], axis=1)[:, :, None]  # c0(s): (N+1, 2, 1)
        op = GridOperator.zeros(N, 2, 1)
        op = GridOperator(f, op.d1, op.c1, op.L, op.V, op.F)
        got = op.apply_volterra_left(A, keep=slice(0, 1), jumps=[jump]).c0[:, 0, 0]
        exact = np.empty(N + 1)
        for k, zk in enumerate(z):
            ss = 0.62 * zk
            tot = 0.0
            for lo, hi in ((0.0, ss), (ss, zk)):
                s = 0.5 * (lo + hi) + 0.5 * (hi - lo) * x
                a01 = np.cos(zk + s) + np.where(s > ss, 0.5 + zk, 0.0)
                tot += 0.5 * (hi - lo) * ((np.exp(zk * s) * np.cos(s) + a01 * (1.0 + s**2)) @ w)
            exact[k] = np.cos(zk) - tot
        errs.append(np.abs(got - exact).max())
    order = np.polyfit(np.log(1.0 / np.array(Ns)), np.log(errs), 1)[0]
    assert order > 1.9, errs


def test_block_product_and_lower_composition_equal_their_sums() -> None:
    """``_matmul_blocks`` (one GEMM) is the sum over s and j, and ``trapezoid_compose`` with
    lower = zeta, upper = z the trapezoid rule on [z_b, z_a] of the loops the observer's couplings
    used before (seeded random kernels, N = 9; K lower triangular)."""
    from backstepping.design.operators import _matmul_blocks

    rng = np.random.default_rng(20261222)
    n1, r, q, c = 10, 2, 3, 2
    A = rng.standard_normal((n1, n1, r, q))
    B = rng.standard_normal((n1, n1, q, c))
    assert np.allclose(_matmul_blocks(A, B), np.einsum("asij,sbjk->abik", A, B), rtol=1e-13, atol=1e-13)
    K = np.tril(np.ones((n1, n1)))[:, :, None, None] * B  # K(s, zeta) = 0 for s < zeta
    n = n1 - 1
    ref = np.zeros((n1, n1, r, c))
    for a in range(n1):
        for b in range(a):
            w = np.ones(a - b + 1)
            w[0] = w[-1] = 0.5
            ref[a, b] = sum(w[k] * A[a, b + k] @ K[b + k, b] for k in range(a - b + 1)) / n
    assert np.allclose(trapezoid_compose(A, K, lower="zeta", upper="z"), ref, rtol=1e-13, atol=1e-13)
