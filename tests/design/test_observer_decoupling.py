"""The observer decoupling equations (Ke:fso), solved through Lemma 2's map by the solver of
(Ke:fs), checked against a direct solution of (Ke:fso) in its own variables.

For n_- = 1, n_+ = 0, constant theta, lambda, F, no H couplings but H_3^1, the source R-bar_-
vanishes (A-bar_{0,-} is strictly upper triangular, hence 0) and (Ke:fso) reads

    lambda N-bar_zeta = -theta N-bar_zz + mu_o N-bar,  N-bar_z(0, zeta) = 0,  N-bar(1, zeta) = 0,
    N-bar(z, 1) lambda = -M_w(z) / G_3^2,

solved by the cosine series N-bar = sum_k c_k cos(w_k z) exp((theta w_k^2 + mu_o)(zeta - 1) / lambda),
w_k = (k + 1/2) pi, c_k = 2 int_0^1 (-M_w / (G lambda)) cos(w_k z) dz (M_w from the design's
P-bar).  The series is summed with 400 terms (the data's corner inconsistency at (1, 1) is the
Remark-1 layer; it decays like exp(-theta w_k^2 (1 - zeta) / lambda), negligible at zeta <= 0.9).
"""

from __future__ import annotations

import numpy as np
import pytest

from backstepping.design.observer import design_observer
from backstepping.plantfile import loads_plant

PLANT = """
name = "observer, n_- = 1, n_+ = 0, constant coefficients"
[parabolic]
theta = ["1.2"]
F = [["1.5"]]
Q0 = [0.4]
[hyperbolic]
lambda = ["2.5"]
A = [["0"]]
[coupling]
H3_1 = [[1.5]]
G3_2 = [[0.8]]
[initial]
w = ["cos(pi*z/2)"]
x = ["sin(pi*z)"]
"""

THETA, LAM, G, MU = 1.2, 2.5, 0.8, 4.0


def _series(Mw: np.ndarray, zg: np.ndarray, z: np.ndarray, zeta: np.ndarray, *, derivative_at_1: bool = False) -> np.ndarray:
    k = np.arange(400)
    w = (k + 0.5) * np.pi
    data = -Mw / (G * LAM)
    wt = np.full(zg.size, zg[1] - zg[0])
    wt[[0, -1]] *= 0.5
    # c_k by the trapezoid rule on a fine resampling of M_w (cubic in the design's grid)
    c = 2.0 * (wt * data) @ np.cos(np.outer(zg, w))
    with np.errstate(under="ignore"):  # high modes are damped below the smallest float
        decay = np.exp(np.outer(zeta - 1.0, THETA * w**2 + MU) / LAM)  # (len zeta, K)
        if derivative_at_1:
            return (decay * (c * -w * np.sin(w))[None, :]).sum(axis=1)
        return np.einsum("zk,sk->zs", np.cos(np.outer(z, w)) * c[None, :], decay)


@pytest.fixture(scope="module")
def designs():  # type: ignore[no-untyped-def]
    plant = loads_plant(PLANT)
    return {n: design_observer(plant, mu_o=MU, n=n) for n in (50, 100, 200)}


def test_decoupling_kernel_against_the_direct_series_solution(designs) -> None:  # type: ignore[no-untyped-def]
    """N-bar (mapped back from N~) against the series, on 0 <= z <= 1, 0 <= zeta <= 0.9; order ~2."""
    from backstepping.design.state_feedback import _cubic_grid_function

    errs, ns = [], sorted(designs)
    z = np.linspace(0.0, 1.0, 21)
    zeta = np.linspace(0.0, 0.9, 19)
    zg = np.linspace(0.0, 1.0, 4001)
    ref_d = designs[ns[-1]]
    Mw_ref = _cubic_grid_function(ref_d.kernels.grid, ref_d.kernels.M_w)(zg)[:, 0, 0]
    exact = _series(Mw_ref, zg, z, zeta)
    for n in ns:
        d = designs[n]
        Z, S = np.meshgrid(z, zeta, indexing="ij")
        got = d.N_bar(Z, S)[..., 0, 0]
        errs.append(float(np.max(np.abs(got - exact))))
    print("N-bar errors", errs, "max |N-bar|", np.max(np.abs(exact)))
    slope = np.polyfit(np.log(1.0 / np.array(ns)), np.log(errs), 1)[0]
    assert errs[-1] < 1e-3 * np.max(np.abs(exact)) + 1e-4, errs
    assert slope > 1.5, (errs, slope)


def test_boundary_lines_of_the_observer_decoupling_equations(designs) -> None:  # type: ignore[no-untyped-def]
    """(feqico) N-bar(z, 1) Lambda^-(1) = -M_w (G_3^2)^{-1} and (feqrb2o) N-bar(1, zeta) = 0 exactly;
    the trace N-bar_z(1, zeta) that Gamma-bar_0 of (app:k2o) needs against the series."""
    d = designs[200]
    z = d.kernels.grid
    Nb1 = d.N_bar(z, np.ones_like(z))[:, 0, 0]
    assert np.max(np.abs(Nb1 * LAM + d.kernels.M_w[:, 0, 0] / G)) < 1e-12
    zeta = np.linspace(0.0, 0.95, 20)
    assert np.max(np.abs(d.N_bar(np.ones_like(zeta), zeta))) < 1e-12
    from backstepping.design.state_feedback import _cubic_grid_function

    zg = np.linspace(0.0, 1.0, 4001)
    Mw = _cubic_grid_function(z, d.kernels.M_w)(zg)[:, 0, 0]
    zeta = np.linspace(0.0, 0.9, 10)
    exact = _series(Mw, zg, np.array([1.0]), zeta, derivative_at_1=True)
    Nt = d.N_tilde
    got = Nt.flux(1.0 - zeta)[:, 0, 0] / LAM  # N-bar_z(1, zeta) = flux(1 - zeta)^T / lambda
    print("N-bar_z(1, .) error", np.max(np.abs(got - exact)), np.max(np.abs(exact)))
    assert np.max(np.abs(got - exact)) < 5e-3 * np.max(np.abs(exact)), (got, exact)
