"""The gains k_w, k_x of (sff1), (sfb2) for the paper's examples: grid convergence, the closed-loop
spectrum, and the commutation of the composed coupling operator ^-G~_1.

* Gains: self-convergence in the relative L1 norm over the kernel grids n = 50, 100, 200 against
  n = 400 (bounded parts on 20000 midpoints; the (1 - zeta)^{-1/2} coefficients are exact).
  Measured (example 1): k_w 2.2e-3, 5.9e-4, 1.2e-4 (observed order 2.1), k_x 1.6e-3, 4.0e-4,
  8.2e-5 (order 2.1); against n = 800 the n = 200 errors are 1.5e-4 (k_w) and 1.1e-4 (k_x).
  Before the jump-aware quadratures they did not converge (n = 200 against 400: 4e-3 and 1e-3).
* Closed loop: the rightmost eigenvalues of the discretised closed loop are the target's
  Sturm-Liouville eigenvalues minus mu_c (tests/design/test_target.py).  The parabolic grid's
  O(h_w^2) share is removed by Richardson extrapolation from n_w = 24, 48 (n_x = 96); what is left
  is the design error plus a sim-grid remainder ~1e-5.  Only lambda_1, lambda_2 are compared:
  lambda_3 = -18.04 is ill-conditioned (the closed loop is strongly non-normal, modes decaying at
  rate r are amplified like exp(r D) across the transport), its discrete value moves by ~0.1 with
  n_x.  Measured max(|lambda_1 - t_1|, |lambda_2 - t_2|) at n = 50, 100, 200: example 1 1.6e-3,
  4.9e-4, 1.6e-4; example 2 2.1e-3, 5.9e-4, 1.5e-4.
* Commutation: ^-G~_1[T_w w] = [T_x G_1 w]_- + ^-K(z, 0) Lambda_+(0) G_2 w for a smooth w, both
  sides computed independently (the right side by Gauss rules split at the jump line of ^-K);
  measured max residual 2.4e-4, 6.0e-5, 1.5e-5 (order 2.00); without the jump-aware compositions
  1.6e-3, 8.1e-4, 3.9e-4 (order 1).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from backstepping import Plant
from backstepping.design import state_feedback as sf
from backstepping.design.state_feedback import design_state_feedback
from backstepping.simulate.feedback import GainFunction, close_loop, feedback_matrix
from backstepping.simulate.system import discretise

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
MU_C = 3.0
#: target_eigenvalues(example) - mu_c (tests/design/test_target.py); the same for both examples
TARGET = np.array([-5.31929, -8.39029])


@lru_cache(maxsize=None)
def plant_of(example: int) -> Plant:
    return Plant.from_toml(EXAMPLES / f"paper-example-{example}.toml")


@lru_cache(maxsize=None)
def design_of(example: int, n: int):  # type: ignore[no-untyped-def]
    return design_state_feedback(plant_of(example), mu_c=MU_C, n=n)


def _bounded(g: GainFunction, s: np.ndarray) -> np.ndarray:
    return GainFunction(g.zeta, g.values)(s)


def _observed_order(ns: tuple[int, ...], errs: list[float]) -> float:
    return float(np.polyfit(np.log(1.0 / np.array(ns, dtype=float)), np.log(errs), 1)[0])


# ----------------------------------------------------------------------------- (1) the gains


def test_gains_converge_at_second_order_in_the_kernel_grid() -> None:
    ns, ref_n = (50, 100, 200), 400
    s = (np.arange(20000) + 0.5) / 20000
    ref = design_of(1, ref_n)
    errs: dict[str, list[float]] = {"k_w": [], "k_x": []}
    for n in ns:
        d = design_of(1, n)
        for name in errs:
            g, gr = getattr(d, name), getattr(ref, name)
            a, b = _bounded(g, s), _bounded(gr, s)
            errs[name].append(float(np.abs(a - b).mean(axis=0).sum() / np.abs(b).mean(axis=0).sum()))
        # the singular part of k_x is exact (the corner layer of (Ke:fs)): the same on every grid
        np.testing.assert_allclose(d.k_x.singular, ref.k_x.singular, rtol=0, atol=1e-12)
        assert len(d.k_x.singular_points) == len(ref.k_x.singular_points) == 0
    orders = {name: _observed_order(ns, e) for name, e in errs.items()}
    print("relative L1 errors against n = 400", errs, "observed orders", orders)
    for name, e in errs.items():
        assert e[0] > e[1] > e[2], (name, e)
        assert orders[name] >= 1.8, (name, orders[name], e)
    # relative accuracy at n = 200 (measured 1.2e-4 and 8.2e-5)
    assert errs["k_w"][-1] < 2.5e-4
    assert errs["k_x"][-1] < 2e-4


def test_k_x_jumps_where_K_and_Q_jump_at_z_1() -> None:
    """K_12(1, .) and Q_12(1, .) jump at zeta* = 0.6188 (the characteristic through the origin):
    k_x holds both one-sided values there, so its P1 form is exact across the jump."""
    d = design_of(1, 100)
    kx, K, bt = d.k_x, d.kernels.K, d.Q.boundary_trace
    (b,) = K.jumps_at_1()
    assert abs(b - 0.6188) < 1e-4
    i = int(np.searchsorted(kx.zeta, b - 1e-9))  # b (from below), then the next float (from above)
    assert kx.zeta[i + 1] - kx.zeta[i] < 1e-12  # the two abscissae of the jump
    jump = kx.values[i + 1, 0, 1] - kx.values[i, 0, 1]
    dK = K.K(1.0, b, side="above")[0, 1] - K.K(1.0, b, side="below")[0, 1]
    dQ = bt.regular(np.array([b + 1e-9]))[0, 0, 1] - bt.regular(np.array([b - 1e-9]))[0, 0, 1]
    assert abs(dK) > 0.1 and abs(dQ) > 0.03
    assert jump == pytest.approx(dK + dQ, abs=2e-4)
    # on the grid nodes k_x_on_grid() are the node values
    g = d.k_x_on_grid()
    assert g.shape == (101, 2, 4)
    np.testing.assert_allclose(g, kx.values[np.searchsorted(kx.zeta, d.kernels.grid)], rtol=0, atol=0)


# ---------------------------------------------------------------------- (2) the closed loop


def _closed_loop_eigenvalues(plant: Plant, d, n_w: int, n_x: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    disc = discretise(plant, n_w=n_w, n_x=n_x)
    M, A = close_loop(disc, feedback_matrix(disc, k_w=d.k_w, k_x=d.k_x))
    ev = sla.eigvals(A.toarray(), M.toarray())
    ev = ev[np.isfinite(ev)]
    return ev[np.argsort(-ev.real)]


def _extrapolated(plant: Plant, d) -> np.ndarray:  # type: ignore[no-untyped-def]
    """lambda_1, lambda_2 with the parabolic grid's h_w^2 error removed (n_w = 24, 48; n_x = 96)."""
    coarse = _closed_loop_eigenvalues(plant, d, 24, 96)
    fine = _closed_loop_eigenvalues(plant, d, 48, 96)
    assert np.all(np.abs(fine[:2].imag) < 1e-9), fine[:3]
    assert fine[2].real < TARGET[-1] - 5.0, fine[:4]  # nothing else near (lambda_3 ~ -18)
    return (4.0 * fine[:2].real - coarse[:2].real) / 3.0


@pytest.mark.parametrize("example", [1, 2])
def test_closed_loop_eigenvalues_converge_to_the_target(example: int) -> None:
    plant = plant_of(example)
    errors = {}
    for n in (50, 100, 200):
        ev = _extrapolated(plant, design_of(example, n))
        errors[n] = np.abs(ev - TARGET)
        print(f"example {example}, n = {n}: lambda_1,2 = {ev}, errors {errors[n]}")
    worst = [float(errors[n].max()) for n in (50, 100, 200)]
    # the tolerance shrinks with the kernel grid (measured: 1.6e-3, 4.9e-4, 1.6e-4 and 2.1e-3, 5.9e-4, 1.5e-4)
    assert worst[0] > worst[1] > worst[2], worst
    assert worst[1] < 1e-3
    assert worst[2] < 3e-4
    assert errors[200][0] < 2e-4  # lambda_1 (measured 7.7e-5 and 7e-6)


# ----------------------------------------------------------- (3) the composed operator G~_1

_GX4, _GW4 = np.polynomial.legendre.leggauss(4)
_GX20, _GW20 = np.polynomial.legendre.leggauss(20)


def _w(s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, dtype=float)
    return np.stack([np.cos(np.pi * s / 2) * (1 + s), np.exp(-s) * np.sin(2 * s) + 0.3], axis=-1)


def _G1w(plant: Plant, s: np.ndarray) -> np.ndarray:
    """G_1[w](s) of example 1: G_1^1 w(0) + G_1^3 w(s) + int_0^s G_1^4(s, t) w(t) dt, (S, n)."""
    w0 = _w(np.zeros(1))[0]
    out = np.einsum("sij,j->si", plant.block("G1_1")(s), w0) + np.einsum("sij,sj->si", plant.block("G1_3")(s), _w(s))
    t = 0.5 * s[:, None] * (_GX20[None, :] + 1)
    G4 = plant.block("G1_4")(np.broadcast_to(s[:, None], t.shape), t)
    return out + 0.5 * s[:, None] * np.einsum("g,sgij,sgj->si", _GW20, G4, _w(t))


def _commutation_residual(n: int, levels: np.ndarray) -> float:
    plant = plant_of(1)
    assert {"G1_1", "G1_3", "G1_4", "G2_1"} == {b for b in ("G1_1", "G1_2", "G1_3", "G1_4", "G1_5", "G2_1", "G2_2", "G2_3")
                                                if plant.has(b)}
    m = plant.n_minus
    k = sf.controller_kernels(plant, mu_c=MU_C, n=n, inverse_hyperbolic=False)
    c = sf.transformed_couplings(k)
    z, h = k.grid, 1.0 / n
    # w~ = T_w w on the grid (trapezoid with the node samples of P: O(h^2))
    W = h * np.tril(np.ones((n + 1, n + 1)))
    W[:, 0] -= 0.5 * h
    W[np.arange(n + 1), np.arange(n + 1)] -= 0.5 * h
    W[0, 0] = 0.0
    wt = _w(z) - np.einsum("ks,ksij,sj->ki", W, np.nan_to_num(k.sample_P()), _w(z))
    wt_fn = sf._cubic_grid_function(z, wt)
    # left: ^-G~_1[w~] = c0 w~(0) + L w~ + int V w~, the Volterra kernel's jump part J exactly
    J = sf._coupling_jump(k)
    Z, S = np.meshgrid(z, z, indexing="ij")
    Vc = c.V - J(Z, S) * (S <= Z)[..., None, None]
    lhs = np.einsum("kij,j->ki", c.c0, wt[0]) + np.einsum("kij,kj->ki", c.L, wt) + np.einsum("ks,ksij,sj->ki", W, Vc, wt)
    (jl,) = k.K.jump_lines
    zs = jl.zeta(z)
    pts = 0.5 * (zs + z)[:, None] + 0.5 * (z - zs)[:, None] * _GX20[None, :]
    lhs += 0.5 * (z - zs)[:, None] * np.einsum("g,kgij,kgj->ki", _GW20, J(np.broadcast_to(z[:, None], pts.shape), pts), wt_fn(pts))
    assert not np.any(c.d1) and not np.any(c.c1) and not np.any(c.F)
    # right: [T_x G_1 w]_- + ^-K(z, 0) Lambda_+(0) G_2^1 w(0), Gauss on the cells split at zeta*(z)
    lam0 = plant.Lambda(np.array([0.0]))[0]
    G2w = plant.block("G2_1").value() @ _w(np.zeros(1))[0]
    idx = np.round(levels * n).astype(int)
    res = 0.0
    for kk in idx:
        zk = z[kk]
        edges = np.union1d(z[: kk + 1], [zs[kk]])
        lo, hi = edges[:-1], edges[1:]
        sq = ((0.5 * (lo + hi))[:, None] + (0.5 * (hi - lo))[:, None] * _GX4[None, :]).ravel()
        wq = ((0.5 * (hi - lo))[:, None] * _GW4[None, :]).ravel()
        g = _G1w(plant, np.append(sq, zk))
        rhs = g[-1, :m] + (k.K.K(zk, 0.0)[:m, m:] * lam0[m:]) @ G2w
        if sq.size:
            rhs = rhs - np.einsum("s,sij,sj->i", wq, k.K.K(np.full_like(sq, zk), sq)[:, :m], g[:-1])
        res = max(res, float(np.abs(lhs[kk] - rhs).max()))
    return res


def test_composed_coupling_operator_commutes_at_second_order() -> None:
    """T_x G_1 w + K(z, 0) Lambda_+(0) G_2 w = G~_1[T_w w] (operators.py, transformed_couplings)."""
    ns = (50, 100, 200)
    levels = np.arange(51) / 50
    errs = [_commutation_residual(n, levels) for n in ns]
    order = _observed_order(ns, errs)
    print("commutation residuals", errs, "order", order)
    assert order > 1.9, errs
    assert errs[-1] < 3e-5  # measured 1.5e-5


@pytest.mark.parametrize("example, n", [("paper-example-1.toml", 200), ("paper-example-2.toml", 40)])
def test_gains_do_not_depend_on_inverse_hyperbolic(example: str, n: int) -> None:
    """k_x's abscissae come from the jumps of ^-K only: solving K for all n rows (as ``design`` does,
    to write K_I) gives the very same gains (before: up to 1.1e-4 apart in example 2 at N = 40)."""
    plant = Plant.from_toml(Path(__file__).resolve().parents[2] / "examples" / example)
    a = design_state_feedback(plant, mu_c=3.0, n=n, verify=False)
    b = design_state_feedback(plant, mu_c=3.0, n=n, verify=False, inverse_hyperbolic=True)
    assert np.array_equal(a.k_x.zeta, b.k_x.zeta)
    assert np.array_equal(a.k_x.values, b.k_x.values) and np.array_equal(a.k_w.values, b.k_w.values)
