"""The observer (obs) and the observer-based compensator (Section V) as simulations.

Plant and observer are one DAE, in (X, E) coordinates (the default: plant and error system) or
in (X, X_hat) coordinates (the observer as written, driven by y and u; the error X - X_hat is a
computed difference).  Shown here: the observer as written, started at the true state, keeps a
zero error for arbitrary gains (singular L included) and inputs; its error is the error system
(obse) integrated alone, and the (X, E) simulation agrees with it; only (X, E) resolves an error
below eps ||X||; the injection's quadrature is exact where it should be and converges at its
order on manufactured cases; the compensator with zero observer gains reproduces the state feedback.
"""

from __future__ import annotations

from dataclasses import replace
from importlib import resources

import numpy as np
import pytest
import scipy.sparse as sp

from backstepping.grids import UniformGrid
from backstepping.plant import Plant, PlantError
from backstepping.plantfile import loads_plant
from backstepping.simulate import SimulationOptions, simulate_open_loop, simulate_state_feedback
from backstepping.simulate.feedback import GainFunction, close_loop, feedback_matrix
from backstepping.simulate.integrate import integrate_dae
from backstepping.simulate.observer import (
    ObserverGains,
    compensator_loop_matrices,
    flux_injection,
    hyperbolic_gain_nodal,
    observer_error_system,
    observer_injection,
    observer_injection_mass,
    parabolic_gain_load,
    simulate_compensator,
    simulate_observer,
    singular_cell_averages,
    zero_observer_gains,
)
from backstepping.simulate.system import DiscretePlant, discretise


def example(k: int) -> Plant:
    return Plant.from_toml(str(resources.files("backstepping").joinpath("examples", f"paper-example-{k}.toml")))


#: strict feedforward form (Definition 2) with every H block non-zero, spatially varying, n_+ = 1
FEEDFORWARD = """
[parabolic]
theta = ["1.2 + 0.2*sin(z)", "0.6 + 0.1*z"]
F = [["0.3*cos(z)", "0.5"], ["-0.4*z", "0.2"]]
Q0 = [0.5, -0.3]
[hyperbolic]
lambda = ["2 + z", "1 + 0.5*z", "-1.5 - 0.5*z"]
A = [["0", "0.3*z", "-0.2"], ["0.4", "0", "0.1*exp(z)"], ["0.2*cos(z)", "-0.3", "0"]]
Qplus = [[0.6, -0.4]]
Qminus = [[0.5], [-0.3]]
[coupling]
H1_1 = [["0.2*z", "0.1"], ["0", "-0.3*cos(z)"]]
H1_2 = [["0.2"], ["0.1*z"]]
H1_3 = [["0.3", "0", "0.1*z"], ["0", "-0.2*sin(z)", "0.2"]]
H1_4 = [["0.2*exp(zeta - z)", "0", "0.3*z*zeta"], ["0.1", "0.2*cos(z + zeta)", "0"]]
H1_5 = [["0.1*z*zeta", "0.2", "0"], ["0", "0.1*(1 - zeta)", "0.3*z"]]
H2_1 = [[0.3, 0], [0.1, -0.2]]
H2_2 = [[0.2], [-0.1]]
H2_3 = [["0.2*zeta", "0", "0.1"], ["0", "0.3", "-0.2*zeta^2"]]
H3_1 = [[0.8, 0.1], [0, 0.7]]
H3_2 = [[0.2], [0.1]]
H3_3 = [["0.1", "0.2*zeta", "0"], ["0", "0.1", "0.1*zeta"]]
G3_2 = [[0.5, 0.1], [0, 0.4]]
[initial]
w = ["cos(2*z)", "1 - z^2"]
x = ["sin(3*z)", "z", "cos(z)"]
"""

#: n_- = 1, n_+ = 0 (no x_+ at all), strict feedforward
SCALAR = """
[parabolic]
theta = ["0.8 + 0.2*z"]
F = [["1.5"]]
Q0 = [0.4]
[hyperbolic]
lambda = ["1 + z"]
[coupling]
H1_3 = [["0.5*z"]]
H3_1 = [[0.5]]
G3_2 = [[0.7]]
[initial]
w = ["cos(z)"]
x = ["sin(2*z) + 1"]
"""

OPTIONS = SimulationOptions(n_w=32, n_x=128, n_out=41)


def random_gains(plant: Plant, rng: np.random.Generator, *, scale: float = 1.0) -> ObserverGains:
    """Arbitrary gains: P1 on an abscissa not aligned with the grids, a singular part of L at z = 0."""
    m, n = plant.n_minus, plant.n
    zeta = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0.0, 1.0, 21)]))
    return ObserverGains(
        L_w=GainFunction(zeta, scale * rng.normal(size=(zeta.size, m, m))),
        L_0=scale * rng.normal(size=(m, m)),
        L_1=scale * rng.normal(size=(m, m)),
        L=GainFunction(zeta, scale * rng.normal(size=(zeta.size, n, m))),
        L_singular=scale * rng.normal(size=(n, m)),
    )


def state(disc: DiscretePlant, w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Stack trajectories (nt, ...) into state vectors (nt, N)."""
    return np.concatenate([w.reshape(w.shape[0], -1), x.reshape(x.shape[0], -1)], axis=1)


@pytest.fixture(scope="module")
def state_feedback_gains() -> tuple[GainFunction, GainFunction]:
    from backstepping.design.state_feedback import design_state_feedback

    d = design_state_feedback(example(2), mu_c=3.0, n=100)
    return d.k_w, d.k_x


# ------------------------------------------------------------------ forms
def test_observer_refuses_plants_outside_strict_feedforward_form() -> None:
    plant = example(1)  # strict feedback form: G_1, G_2, G_3^1, G_3^3 present
    with pytest.raises(PlantError, match="strict feedforward form") as err:
        simulate_observer(plant, gains=zero_observer_gains(plant), t_end=0.1, options=OPTIONS)
    assert err.value.key.startswith("coupling.G")
    with pytest.raises(PlantError, match="det G3_2 = 0"):
        observer_injection(discretise(example(2).without("G3_2"), n_w=8, n_x=16), zero_observer_gains(example(2)))
    ff = loads_plant(FEEDFORWARD)  # strict feedforward, but H_1, H_2, H_3^2, H_3^3 violate Definition 1
    with pytest.raises(PlantError, match="Assumption 3") as err:
        z = np.array([0.0, 1.0])
        k = GainFunction(z, np.zeros((2, 2, 2)))
        simulate_compensator(ff, gains=zero_observer_gains(ff), k_w=k, k_x=GainFunction(z, np.zeros((2, 2, 3))), t_end=0.1)
    assert err.value.key.startswith("coupling.H")


# -------------------------------------------------------- zero error from the true state
@pytest.mark.parametrize("name", ["example 2", "feedforward, all H blocks", "n_+ = 0"])
def test_observer_started_at_the_true_state_keeps_a_zero_error(name: str, rng: np.random.Generator) -> None:
    """Arbitrary gains (L singular at z = 0), non-zero input: X_hat(t) = X(t) to rounding.

    "Rounding" is measured: the plant's own trajectory in the joint DAE differs from the plant
    integrated alone (another sparse LU ordering) by as much as X_hat differs from X."""
    plant = {"example 2": example(2), "feedforward, all H blocks": loads_plant(FEEDFORWARD), "n_+ = 0": loads_plant(SCALAR)}[name]
    m = plant.n_minus
    gains = random_gains(plant, rng, scale=0.5)

    def u(t: float) -> np.ndarray:
        return np.sin(3.0 * t + np.arange(m)) + 0.5

    res = simulate_observer(
        plant, gains=gains, t_end=0.5, options=OPTIONS, u=u, w_hat0=plant.initial_w, x_hat0=plant.initial_x,
        coordinates="estimate",
    )
    assert res.mode == "observer" and res.w_hat.shape == res.w.shape and res.x_hat.shape == res.x.shape
    rel = float(np.max(res.error_norm / res.norm))
    dev = max(float(np.max(np.abs(res.w - res.w_hat))), float(np.max(np.abs(res.x - res.x_hat))))
    scale = max(float(np.max(np.abs(res.w))), float(np.max(np.abs(res.x))))
    # the rounding level of the plant itself: the same plant integrated alone (another LU ordering)
    alone = simulate_open_loop(plant, t_end=0.5, u=u, options=OPTIONS)
    own = max(float(np.max(np.abs(res.w - alone.w))), float(np.max(np.abs(res.x - alone.x))))
    # from the zero estimate the same observer has an O(1) error: the injection is active
    cold = simulate_observer(plant, gains=gains, t_end=0.5, options=OPTIONS, u=u, coordinates="estimate")
    print(f"{name}: max ||e|| / ||X|| = {rel:.2e}, max |X - X_hat| / max |X| = {dev / scale:.2e} "
          f"(plant joint vs alone: {own / scale:.2e}); from zero: ||e(T)|| = {cold.error_norm[-1]:.3f}")
    assert rel < 2e-12
    assert dev < 1e-10 * scale
    assert dev < 10.0 * own + 1e-13 * scale
    assert np.allclose(res.u, [u(t) for t in res.t]) and np.array_equal(res.y, res.x[:, :m, 0])
    assert cold.error_norm[-1] > 0.1
    assert np.array_equal(cold.x, res.x)  # the plant does not see the observer
    # in (X, E) coordinates a zero initial error stays exactly zero
    err = simulate_observer(plant, gains=gains, t_end=0.5, options=OPTIONS, u=u, w_hat0=plant.initial_w, x_hat0=plant.initial_x)
    assert np.all(err.error_norm == 0.0) and np.array_equal(err.w_hat, err.w) and np.array_equal(err.x_hat, err.x)
    assert np.array_equal(err.x, alone.x) and np.array_equal(err.w, alone.w)  # the plant integrated as in open loop


# ---------------------------------------------------------- error system (obse)
def test_simulated_error_is_the_error_system_integrated_alone(rng: np.random.Generator) -> None:
    """The observer as written (X, X_hat coordinates): X - X_hat is the solution of (obse) integrated
    alone, M_e E' = A_e E; and the default (X, E) simulation gives the same estimates."""
    plant = example(2)
    gains = replace(random_gains(plant, rng), L_1=plant.block("H3_1").value())  # L_1 = H_3^1 as (obsgain1)

    def u(t: float) -> np.ndarray:
        return np.array([np.sin(3 * t), 1.0])

    res = simulate_observer(plant, gains=gains, t_end=1.0, options=OPTIONS, u=u, coordinates="estimate")
    disc = discretise(plant, n_w=OPTIONS.n_w, n_x=OPTIONS.n_x)
    E = state(disc, res.w - res.w_hat, res.x - res.x_hat)
    Me, Ae = observer_error_system(disc, gains)
    alone = integrate_dae(Me, Ae, lambda t: np.zeros(disc.size), E[0], t_end=1.0, dt=res.dt, n_out=OPTIONS.n_out)
    diff = float(np.max(disc.norm(alone.X - E)))
    ref = simulate_observer(plant, gains=gains, t_end=1.0, options=OPTIONS, u=u)  # (X, E) coordinates
    Eref = state(disc, ref.w - ref.w_hat, ref.x - ref.x_hat)
    dref = float(np.max(disc.norm(Eref - alone.X)))
    dhat = float(np.max(disc.norm(state(disc, ref.w_hat - res.w_hat, ref.x_hat - res.x_hat))))
    big = max(float(res.norm.max()), 1.0)
    print(f"error system alone vs plant - observer: max ||diff|| = {diff:.2e}; vs (X, E) simulation: {dref:.2e}; "
          f"estimates (X, E) vs (X, X_hat): {dhat:.2e} (||e|| from {res.error_norm[0]:.3f} to {res.error_norm[-1]:.3f}, "
          f"max ||X|| = {big:.1f})")
    assert alone.dt == res.dt == ref.dt
    assert diff < 1e-12 * big and dhat < 1e-12 * big
    # (X, E) stores X_hat = X - E, so E read back carries eps ||X|| (~1e-11 here); its error norm is E's own
    assert dref < 1e-10 * float(np.max(disc.norm(alone.X)))
    np.testing.assert_allclose(ref.error_norm, disc.norm(alone.X), rtol=1e-10)
    np.testing.assert_allclose(disc.norm(alone.X), res.error_norm, rtol=1e-10, atol=1e-12)
    # the plant: alone in (X, E), in the joint LU in (X, X_hat); its open loop amplifies rounding (||X|| ~ 3.5e5)
    np.testing.assert_allclose(ref.x, res.x, rtol=0, atol=1e-12 * float(np.max(np.abs(res.x))))


def test_error_coordinates_resolve_an_error_below_eps_times_the_plant_state() -> None:
    """Example 2 in open loop grows without bound (~e^{14 t} here); with L_1 = H_3^1 and no other
    injection the error decays.  X - X_hat of the observer as written stalls at eps ||X||; the
    (X, E) simulation keeps the error's own decay."""
    plant = example(2)
    gains = replace(zero_observer_gains(plant), L_1=plant.block("H3_1").value())
    opts = SimulationOptions(n_w=16, n_x=64, n_out=31)
    err = simulate_observer(plant, gains=gains, t_end=3.0, options=opts)
    est = simulate_observer(plant, gains=gains, t_end=3.0, options=opts, coordinates="estimate")
    rate = float(np.polyfit(err.t[10:], np.log(err.error_norm[10:]), 1)[0])
    print(f"||X(3)|| = {err.norm[-1]:.2e}; ||e(3)||: (X, E) {err.error_norm[-1]:.2e} (decay rate {rate:.2f}), "
          f"(X, X_hat) {est.error_norm[-1]:.2e}")
    assert err.norm[-1] > 1e12 * err.norm[0]
    assert rate < -1.0 and err.error_norm[-1] < 1e-2 * err.error_norm[0]
    assert est.error_norm[-1] > 1e-16 * est.norm[-1] > 1e3 * err.error_norm[-1]
    np.testing.assert_allclose(est.error_norm[:5], err.error_norm[:5], rtol=1e-8)


def test_error_system_with_zero_gains_is_the_plant_with_e_plus_0_set_to_zero() -> None:
    """(obse) with L = 0: the plant's matrices, except that x_+(0) = Q_+ x_-(0) becomes e_+(0) = 0."""
    plant = loads_plant(FEEDFORWARD)
    disc = discretise(plant, n_w=16, n_x=32)
    Me, Ae = observer_error_system(disc, zero_observer_gains(plant))
    xp0 = disc.x_index(plant.n_minus)[0]
    xm0 = [disc.x_index(j)[0] for j in range(plant.n_minus)]
    diff = (Ae - disc.A).tocoo()
    assert abs(Me - disc.M).max() == 0.0
    assert set(zip(diff.row.tolist(), diff.col.tolist(), strict=True)) == {(xp0, c) for c in xm0}
    np.testing.assert_array_equal(diff.toarray()[xp0, xm0], -plant.Qplus[0])
    assert Ae[xp0, xp0] == -1.0


def test_injection_rows_follow_the_boundary_rows_of_the_discretisation(rng: np.random.Generator) -> None:
    """L_0 enters the Robin row as its data (-2 theta(0) / h), L_1 the Dirichlet row, Q_+ the x_+(0)
    row; L_w, L_1 also enter the actuated rows through the flux (G_3^2 phi_X, G_3^2 phi_M)."""
    plant = loads_plant(FEEDFORWARD)
    disc = discretise(plant, n_w=16, n_x=32)
    g = random_gains(plant, rng)
    ell, ellM = observer_injection(disc, g), observer_injection_mass(disc, g)
    h, th0 = disc.grid_w.h, plant.Theta(np.array([0.0]))[0]
    Lw = parabolic_gain_load(g.L_w, grid=disc.grid_w)
    for i in range(2):
        rows = disc.w_index(i)
        np.testing.assert_allclose(ell[rows[0]], Lw[0, i] - 2 * th0[i] / h * g.L_0[i], rtol=1e-14)
        np.testing.assert_array_equal(ell[rows[-1]], g.L_1[i])
        np.testing.assert_array_equal(ell[rows[1:-1]], Lw[1:-1, i])
    np.testing.assert_array_equal(ell[disc.x_index(2)[0]], plant.Qplus[0])
    xm1 = [disc.x_index(j)[-1] for j in range(2)]
    phi_X, phi_M = flux_injection(disc, L_w=g.L_w, L_1=g.L_1)
    G32 = plant.block("G3_2").value()
    np.testing.assert_allclose(ell[xm1], G32 @ phi_X, rtol=1e-14)
    np.testing.assert_allclose(ellM[xm1], G32 @ phi_M, rtol=1e-14)
    c = 0.5 * h / plant.Theta(np.array([1.0]))[0]
    np.testing.assert_allclose(phi_M, c[:, None] * g.L_1, rtol=1e-15)
    other = np.setdiff1d(np.arange(disc.size), xm1)
    assert not np.any(ellM[other])


# ------------------------------------------------------------- injection quadrature
def test_fem_load_of_the_gain_is_its_integral_against_the_hat_functions() -> None:
    grid = UniformGrid(20)
    # constant gain: every node gets the constant, and the load integrates it exactly
    const = GainFunction(np.array([0.0, 1.0]), np.full((2, 1, 1), 2.5))
    load = parabolic_gain_load(const, grid=grid)[:, 0, 0]
    np.testing.assert_allclose(load, 2.5, rtol=1e-14)
    assert abs(grid.weights @ load - 2.5) < 1e-14
    # P1 gain on a non-aligned abscissa with a jump: int L_w phi_k, by Gauss on every piece
    zeta = np.sort(np.concatenate([np.linspace(0.0, 1.0, 37), [0.4 + 1e-14]]))
    vals = np.where(zeta > 0.4, 1.0, 0.0) + np.cos(3 * zeta)
    gain = GainFunction(zeta, vals[:, None, None])
    got = parabolic_gain_load(gain, grid=grid)[:, 0, 0] * grid.weights
    x, w = np.polynomial.legendre.leggauss(4)
    br = np.union1d(zeta, grid.nodes)
    exact = np.zeros(grid.size)
    for a, b in zip(br[:-1], br[1:], strict=True):
        s = 0.5 * (a + b) + 0.5 * (b - a) * x
        exact += 0.5 * (b - a) * (grid.interpolation(s).T @ (w * gain(s)[:, 0, 0]))
    np.testing.assert_allclose(got, exact, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("cells", [8, 37, 256])
def test_singular_cell_averages_integrate_z_to_the_minus_half_exactly(cells: int) -> None:
    grid = UniformGrid(cells)
    h = grid.h
    for weight in ("hat", "box"):
        avg = singular_cell_averages(grid, point=0.0, side="right", weight=weight)
        assert abs(grid.weights @ avg - 2.0) < 1e-13  # int_0^1 z^{-1/2} = 2
        left = singular_cell_averages(grid, point=1.0, side="left", weight=weight)
        np.testing.assert_allclose(left, avg[::-1], rtol=1e-12)
        # a singular point between nodes: int_0^1 (0.3 - z)^{-1/2} [z < 0.3] = 2 sqrt(0.3)
        mid = singular_cell_averages(grid, point=0.3, side="left", weight=weight)
        assert abs(grid.weights @ mid - 2.0 * np.sqrt(0.3)) < 1e-13
    # node 0: int_0^h z^{-1/2} (1 - z/h) dz / (h/2) = (8/3) h^{-1/2};  dual cell: 2 (h/2)^{1/2} / (h/2)
    hat0 = singular_cell_averages(grid, point=0.0, side="right")[0]
    box0 = singular_cell_averages(grid, point=0.0, side="right", weight="box")[0]
    assert abs(hat0 - 8.0 / 3.0 / np.sqrt(h)) < 1e-13 * hat0
    assert abs(box0 - 2.0 * np.sqrt(h / 2) / (h / 2)) < 1e-13 * box0
    # through the observer's nodal gain: sum of cell weights times L = 2 c (+ the bounded part)
    c = np.array([[0.7], [-1.3]])
    L = GainFunction(np.array([0.0, 1.0]), np.array([[[0.5], [0.0]], [[1.5], [0.0]]]))
    nodal = hyperbolic_gain_nodal(L, grid=grid, singular_at_0=c, n_minus=1, weights="hat")
    np.testing.assert_allclose(np.einsum("k,kij->ij", grid.weights, nodal), 2 * c + [[1.0], [0.0]], rtol=1e-13)


def _order(cells: np.ndarray, errors: list[float]) -> float:
    """Slope of the least-squares fit of log error against log h."""
    return float(np.polyfit(np.log(1.0 / cells), np.log(errors), 1)[0])


def test_fem_load_quadrature_converges_at_second_order() -> None:
    """int_0^1 L_w v by the trapezoidal weights times the FEM load values = int L_w I_h v, for
    L_w = cos 2z (P1 on a fine abscissa) and v = exp(z): second order."""
    zeta = np.linspace(0.0, 1.0, 20001)
    cos2 = GainFunction(zeta, np.cos(2 * zeta)[:, None, None])
    exact = (np.e * (np.cos(2) + 2 * np.sin(2)) - 1.0) / 5.0  # int cos(2z) e^z
    cells = np.array([16, 32, 64, 128, 256])
    errs = []
    for n in cells:
        g = UniformGrid(int(n))
        errs.append(abs(g.weights @ (parabolic_gain_load(cos2, grid=g)[:, 0, 0] * np.exp(g.nodes)) - exact))
    order = _order(cells, errs)
    print(f"FEM load quadrature: errors {['%.2e' % e for e in errs]}, order {order:.2f}")
    assert order > 1.95 and errs[-1] < 1e-6


#: two decoupled transport lines of speed 1 (x_- towards z = 0, x_+ towards z = 1), zero inflow
#: (G_3^2 makes it strict feedforward; w stays zero, so w'(1) does too)
TRANSPORT = """
[parabolic]
theta = ["1"]
[hyperbolic]
lambda = ["1", "-1"]
Qplus = [[0]]
Qminus = [[0]]
[coupling]
G3_2 = [[1]]
"""


def _transport_exact(z: np.ndarray, t: float, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x_t = +-x_z + c z^{-1/2} t^2, zero inflow and initial data: along the characteristics
    x_-(z, t) = c_1 int_0^{min(t, 1 - z)} (z + tau)^{-1/2} (t - tau)^2 dtau and
    x_+(z, t) = c_2 int_0^{min(t, z)} (z - tau)^{-1/2} (t - tau)^2 dtau, in closed form."""

    def P(s: np.ndarray, a: np.ndarray, sign: float) -> np.ndarray:  # int s^{-1/2} (a + sign s)^2 ds
        r = np.sqrt(s)
        return 2.0 * a * a * r + sign * (4.0 / 3.0) * a * r**3 + 0.4 * r**5

    T = np.minimum(t, 1.0 - z)
    xm = c[0, 0] * (P(z + T, t + z, -1.0) - P(z, t + z, -1.0))
    T = np.minimum(t, z)
    xp = c[1, 0] * (P(z, t - z, 1.0) - P(z - T, t - z, 1.0))
    return xm, xp


def test_singular_injection_converges_on_a_manufactured_transport() -> None:
    """The hyperbolic injection of L(z) nu(t) with L = c z^{-1/2} and a prescribed nu = t^2, into
    both a x_- line (outflow, i.e. the sensor, at z = 0) and a x_+ line (inflow at z = 0), against
    the exact solution: the stencil form (the upwind stencil applied to 2 c z^{1/2}) converges at
    order 3/2 (the profile has z^{3/2} terms at z = 0); hat-weighted and dual-cell averages of
    z^{-1/2}, though they integrate it exactly, leave an O(h^{-1/2}) residual at the first nodes
    and converge at order 1/2 only."""
    plant = loads_plant(TRANSPORT)
    c = np.array([[0.8], [-0.6]])
    zero = GainFunction(np.array([0.0, 1.0]), np.zeros((2, 2, 1)))
    cells = np.array([32, 64, 128, 256])
    orders: dict[str, tuple[float, float]] = {}
    finest: dict[str, float] = {}
    for weights in ("stencil", "hat", "box"):
        errs, yerrs = [], []
        for nx in cells:
            disc = discretise(plant, n_w=8, n_x=int(nx))
            if weights == "stencil":  # exactly what the observer injects
                b = observer_injection(disc, replace(zero_observer_gains(plant), L_singular=c))[:, 0]
                b[disc.x_index(1)[0]] = 0.0  # the x_+(0) row carries Q_+ nu (zero here)
            else:
                Lx = hyperbolic_gain_nodal(zero, grid=disc.grid_x, singular_at_0=c, n_minus=1, weights=weights)
                b = np.zeros(disc.size)
                b[disc.x_index(0)[:-1]] = Lx[:-1, 0, 0]
                b[disc.x_index(1)[1:]] = Lx[1:, 1, 0]
            res = integrate_dae(disc.M, disc.A, lambda t, b=b: b * t * t, np.zeros(disc.size), t_end=0.6, dt=0.25 / nx, n_out=13)
            _, x = disc.split(res.X)
            z, wts = disc.grid_x.nodes, disc.grid_x.weights
            e = ey = 0.0
            for k, t in enumerate(res.t):
                xm, xp = _transport_exact(z, float(t), c)
                e = max(e, float(np.sqrt(wts @ ((x[k, 0] - xm) ** 2 + (x[k, 1] - xp) ** 2))))
                ey = max(ey, abs(float(x[k, 0, 0] - xm[0])))
            errs.append(e)
            yerrs.append(ey)
        orders[weights] = (_order(cells, errs), _order(cells, yerrs))
        finest[weights] = errs[-1]
        print(f"singular injection, {weights}: max_t ||x - x_exact|| = {['%.2e' % v for v in errs]}, order "
              f"{orders[weights][0]:.2f}; max_t |y - y_exact| = {['%.2e' % v for v in yerrs]}, order {orders[weights][1]:.2f}")
    assert orders["stencil"][0] > 1.4 and orders["stencil"][1] > 1.4
    assert finest["stencil"] < 3e-5
    for weights in ("hat", "box"):
        assert orders[weights][0] < 0.7 and finest[weights] > 30 * finest["stencil"]


def test_observer_error_converges_under_refinement_with_a_singular_gain() -> None:
    """Example 2, every gain non-zero (L singular at z = 0, L_1 = H_3^1 as (obsgain1) so that the
    error system is well-posed), zero initial estimate: the error norm on successive grids
    (n_x = 4 n_w, fixed small dt) differs by a Cauchy sequence of order 2."""
    plant = example(2)
    m, n = plant.n_minus, plant.n
    rng = np.random.default_rng(3)
    zeta = np.linspace(0.0, 1.0, 11)
    gains = ObserverGains(
        L_w=GainFunction(zeta, np.cos(3 * zeta)[:, None, None] * np.array([[1.0, 0.5], [-0.3, 0.8]])),
        L_0=np.array([[0.5, 0.0], [0.2, -0.3]]),
        L_1=plant.block("H3_1").value(),
        L=GainFunction(zeta, np.sin(2 * zeta)[:, None, None] * rng.normal(size=(n, m))),
        L_singular=rng.normal(size=(n, m)),
    )
    norms = []
    for k in (16, 32, 64, 128):
        res = simulate_observer(plant, gains=gains, t_end=0.5, options=SimulationOptions(n_w=k, n_x=4 * k, n_out=11, dt=0.5 / 400))
        norms.append(res.error_norm)
    d = np.array([np.max(np.abs(b - a)) for a, b in zip(norms, norms[1:], strict=False)])
    rates = np.log2(d[:-1] / d[1:])
    print(f"observer error norm, successive differences {['%.2e' % v for v in d]}, orders {np.round(rates, 2)}; "
          f"||e||: {norms[-1][0]:.3f} -> {norms[-1][-1]:.3f}")
    assert np.all(rates > 1.8)
    assert norms[-1][-1] < 0.8 * norms[-1][0]


# ------------------------------------------------------------------- compensator
def _with_flux_mass(disc: DiscretePlant, M: sp.csr_matrix, A: sp.csr_matrix, Z: np.ndarray) -> np.ndarray:
    """u = x_-(1) - Q_- x_+(1) - G_3^2 w'(1) of the plant states Z[:, :N], with the mass term of the
    consistent flux w'(1): the derivatives of its unknowns (x_-(0)) from their ODE rows of M Z' = A Z."""
    N = disc.size
    cols = np.unique(disc.flux_M.indices)
    Mr = sp.csr_matrix(M)[cols]
    assert np.all(np.diff(Mr.indptr) == 1) and np.array_equal(Mr.indices, cols) and np.all(Mr.data == 1.0)
    Xdot = np.zeros((Z.shape[0], N))
    Xdot[:, cols] = (sp.csr_matrix(A)[cols] @ Z.T).T
    G32 = disc.plant.block("G3_2").value()
    X = Z[:, :N]
    return np.asarray((disc.input_matrix() @ X.T).T) - (G32 @ (disc.flux_M @ Xdot.T)).T


def test_compensator_with_zero_observer_gains_reproduces_the_state_feedback(
    state_feedback_gains: tuple[GainFunction, GainFunction],
) -> None:
    """Observer at the true state, no injection: the compensator is the state feedback (sff1), (sfb2).

    In (X, E) coordinates the error stays zero and the two agree to rounding.  In (X, X_hat)
    coordinates the error is a difference of two integrations: with all gains zero the discrete
    error system of example 2 has eigenvalues up to Re = 16.6 (the loop e_w(1) = H_3^1 e_-(0),
    e_-(1) = G_3^2 e_w'(1) is not bounded to the right), so rounding errors of size 1e-16 grow to
    ~1e-7 over t = 1; with L_1 = H_3^1 (as (obsgain1)) and the other gains zero that error
    system is stable and the two agree to 1e-10."""
    plant = example(2)
    k_w, k_x = state_feedback_gains
    sf = simulate_state_feedback(plant, k_w=k_w, k_x=k_x, t_end=1.0, options=OPTIONS)
    disc = discretise(plant, n_w=OPTIONS.n_w, n_x=OPTIONS.n_x)
    Mcl, Acl = close_loop(disc, feedback_matrix(disc, k_w=k_w, k_x=k_x))
    u_sf = _with_flux_mass(disc, Mcl, Acl, state(disc, sf.w, sf.x))
    scale = float(np.max(np.abs(sf.x)))
    for coordinates, label, gains, tol in (
        ("error", "zero gains", zero_observer_gains(plant), 1e-12),
        ("estimate", "zero gains", zero_observer_gains(plant), 1e-5),
        ("estimate", "L_1 = H_3^1", replace(zero_observer_gains(plant), L_1=plant.block("H3_1").value()), 1e-10),
    ):
        cp = simulate_compensator(
            plant, gains=gains, k_w=k_w, k_x=k_x, t_end=1.0, options=OPTIONS, w_hat0=plant.initial_w,
            x_hat0=plant.initial_x, coordinates=coordinates,
        )
        dx = max(float(np.max(np.abs(cp.x - sf.x))), float(np.max(np.abs(cp.w - sf.w)))) / scale
        du = float(np.max(np.abs(cp.u - u_sf))) / float(np.max(np.abs(u_sf)))
        dn = float(np.max(np.abs(cp.norm - sf.norm)))
        print(f"compensator ({coordinates} coordinates, {label}) vs state feedback: max |dX| / max |X| = {dx:.2e}, "
              f"max |du| / max |u| = {du:.2e}, max |d norm| = {dn:.2e}, max ||e|| = {cp.error_norm.max():.2e}; "
              f"norm(T) = {cp.norm[-1]:.4f}")
        assert cp.mode == "compensator"
        assert dx < tol and du < tol and dn < tol
        assert cp.error_norm.max() < tol
        if coordinates == "error":
            assert np.all(cp.error_norm == 0.0)  # the error system alone, from E = 0
    assert sf.norm[-1] < 0.01 * sf.norm[0]  # the state feedback decays (mu_c = 3)
    # the state feedback's own u omits the flux's mass term (O(h)); the compensator's includes it
    assert float(np.max(np.abs(sf.u - u_sf))) > 1e-3


def test_compensator_input_satisfies_the_plants_actuated_boundary_condition(
    state_feedback_gains: tuple[GainFunction, GainFunction], rng: np.random.Generator
) -> None:
    """With arbitrary observer gains and a zero initial estimate: the reported u is the u of (hyprfref3),
    x_-(1) = Q_- x_+(1) + u + G_3^2 w'(1) (consistent flux, mass term included), at every output time,
    and the estimate is u's only source: u = K X_hat - Q_- x_hat_+(1) - G_3^2 w_hat'(1)."""
    plant = example(2)
    k_w, k_x = state_feedback_gains
    gains = replace(random_gains(plant, rng, scale=0.3), L_1=plant.block("H3_1").value())
    cp = simulate_compensator(plant, gains=gains, k_w=k_w, k_x=k_x, t_end=1.0, options=OPTIONS)
    disc = discretise(plant, n_w=OPTIONS.n_w, n_x=OPTIONS.n_x)
    Mc, Ac = compensator_loop_matrices(disc, gains, k_w=k_w, k_x=k_x)
    X = state(disc, cp.w, cp.x)
    Z = np.concatenate([X, X - state(disc, cp.w_hat, cp.x_hat)], axis=1)  # (X, E) coordinates
    # plant part of the closed loop: its rows of x_-(0) are plain ODE rows of (Mc, Ac)
    u_plant = _with_flux_mass(disc, Mc, Ac, Z)
    rel = float(np.max(np.abs(u_plant - cp.u))) / float(np.max(np.abs(cp.u)))
    print(f"compensator with random observer gains: max |u(BC) - u| / max |u| = {rel:.2e}; "
          f"||X||: {cp.norm[0]:.3f} -> {cp.norm[-1]:.3f}, ||e||: {cp.error_norm[0]:.3f} -> {cp.error_norm[-1]:.3f}")
    assert rel < 1e-10
    assert cp.error_norm[0] == pytest.approx(cp.norm[0], rel=1e-12)  # zero initial estimate
    assert np.all(np.isfinite(cp.u))
