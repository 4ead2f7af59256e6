"""The characteristic scheme (``SimulationOptions(scheme="characteristics")``): its order on an exact
solution, its agreement with the FD scheme on the paper's example 1, and its building blocks."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp

from backstepping import Plant
from backstepping.grids import UniformGrid
from backstepping.plantfile import loads_plant
from backstepping.simulate import (
    GainFunction,
    SimulationOptions,
    simulate_open_loop,
    simulate_state_feedback,
)
from backstepping.simulate.characteristics import (
    characteristic_grid,
    characteristic_system,
    hat_moments_on_nodes,
    jump_nodes,
    simulate_characteristics,
    travel_time,
)
from backstepping.simulate.feedback import hat_moments

ROOT = Path(__file__).resolve().parents[2]

# one parabolic, one x_-, one x_+ component; spatially varying theta and lambda, couplings A, G_1
# (local, point and Volterra), G_2, G_3 (point and integral) and w(1) = H_3^1 x_-(0)
MODE_PLANT = """
[parabolic]
theta = ["1 + 0.3*z"]
F = [["0.5"]]
Q0 = [0.4]

[hyperbolic]
lambda = ["1.5 + 0.5*z", "-1 - 0.5*z"]
A = [["0", "0.4"], ["-0.3*z", "0"]]
Qplus = [[0.5]]
Qminus = [[-0.8]]

[coupling]
H3_1 = [[1.2]]
G1_1 = [["0.3"], ["0.2*z"]]
G1_3 = [["0.5*z"], ["-0.4"]]
G1_4 = [["0.3*exp(z)*zeta"], ["0.2*(1 + zeta)"]]
G2_1 = [[0.2]]
G2_3 = [["0.3*zeta"]]
G3_1 = [[0.1]]
G3_3 = [["0.5*zeta"]]
"""

SIGMA = -0.5


def _exponential_solution() -> tuple[Plant, float, float]:
    with np.errstate(under="ignore"):  # scipy's step-size floor: nextafter(0) is subnormal
        return _exponential_solution_unguarded()


def _exponential_solution_unguarded() -> tuple[Plant, float, float]:
    """(plant with the mode as initial state, u_0, norm at t = 0) of the exact solution
    (w, x) = e^{sigma t} (psi(z), phi(z)) with u(t) = u_0 e^{sigma t} of (parasys)-(hyprfref3).

    psi: theta psi'' + f psi = sigma psi, psi'(0) = q psi(0), psi(0) = 1 (an initial value problem);
    phi: Lambda phi' = sigma phi - A phi - G_1[psi] from phi_-(0) = psi(1) / H_3^1 and (Bcp) at z = 0
    (again an initial value problem; the Volterra term int_0^z a(z) b(zeta) psi is carried as an
    extra state); u_0 from (hyprfref3) at z = 1."""
    base = loads_plant(MODE_PLANT)
    th = lambda z: 1.0 + 0.3 * z
    f, q = 0.5, 0.4
    tol = {"rtol": 1e-12, "atol": 1e-14, "method": "DOP853", "dense_output": True}
    par = solve_ivp(lambda z, y: [y[1], (SIGMA - f) * y[0] / th(z)], (0.0, 1.0), [1.0, q], **tol)
    psi = lambda z: par.sol(z)[0]
    lam = lambda z: np.array([1.5 + 0.5 * z, -1.0 - 0.5 * z])
    A = lambda z: np.array([[0.0, 0.4], [-0.3 * z, 0.0]])

    def rhs(z: float, y: np.ndarray) -> np.ndarray:
        phi, vol = y[:2], y[2:]  # vol_j = int_0^z b_j(zeta) psi(zeta) dzeta
        p = psi(z)
        g1 = np.array([0.3, 0.2 * z]) * 1.0 + np.array([0.5 * z, -0.4]) * p + np.array([0.3 * np.exp(z), 0.2]) * vol
        dphi = (SIGMA * phi - A(z) @ phi - g1) / lam(z)
        return np.concatenate([dphi, [z * p, (1.0 + z) * p]])

    int_g2 = quad(lambda z: 0.3 * z * psi(z), 0.0, 1.0, epsabs=1e-14)[0]
    int_g3 = quad(lambda z: 0.5 * z * psi(z), 0.0, 1.0, epsabs=1e-14)[0]
    phim0 = psi(1.0) / 1.2
    phip0 = 0.5 * phim0 + 0.2 * psi(0.0) + int_g2
    hyp = solve_ivp(rhs, (0.0, 1.0), [phim0, phip0, 0.0, 0.0], **tol)
    phi1 = hyp.sol(1.0)[:2]
    u0 = phi1[0] + 0.8 * phi1[1] - 0.1 * psi(0.0) - int_g3
    norm2 = quad(lambda z: psi(z) ** 2 / th(z), 0.0, 1.0, epsabs=1e-14)[0]
    norm2 += sum(quad(lambda z, j=j: hyp.sol(z)[j] ** 2, 0.0, 1.0, epsabs=1e-14)[0] for j in range(2))
    plant = dataclasses.replace(
        base,
        w0=(lambda z: psi(np.asarray(z, dtype=float)),),
        x0=(lambda z: hyp.sol(np.asarray(z, dtype=float))[0], lambda z: hyp.sol(np.asarray(z, dtype=float))[1]),
    )
    return plant, float(u0), float(np.sqrt(norm2))


def test_second_order_on_an_exact_exponential_solution() -> None:
    """Fit log(error) against log(dt) over 4 grids (n_w refined with dt): slope 2 (trapezoidal
    rule along the characteristics, BDF2, P1 FEM; the transport itself is exact)."""
    plant, u0, n0 = _exponential_solution()
    t_end = 1.0
    dts = np.array([1 / 20, 1 / 40, 1 / 80, 1 / 160])
    errs_norm, errs_state = [], []
    for dt, n_w in zip(dts, (8, 16, 32, 64), strict=True):
        run = simulate_characteristics(
            plant, t_end=t_end, dt=float(dt), n_w=n_w, n_out=11, u=lambda t: np.array([u0 * np.exp(SIGMA * t)])
        )
        exact = n0 * np.exp(SIGMA * run.t)
        errs_norm.append(np.max(np.abs(run.norm - exact) / exact))
        # the state at t_end against the mode (every node of every grid)
        sys_ = run.system
        decay = np.exp(SIGMA * t_end)
        xs = [sys_.component(run.X[-1], j) - decay * plant.initial_x(g.z)[j] for j, g in enumerate(sys_.grids)]
        ws = run.w[-1] - decay * plant.initial_w(sys_.grid_w.nodes).ravel()
        errs_state.append(max(np.max(np.abs(ws)), *(np.max(np.abs(e)) for e in xs)))
    slope_norm = np.polyfit(np.log(dts), np.log(errs_norm), 1)[0]
    slope_state = np.polyfit(np.log(dts), np.log(errs_state), 1)[0]
    print(f"norm errors {errs_norm}, slope {slope_norm:.3f}; state errors {errs_state}, slope {slope_state:.3f}")
    assert 1.85 < slope_norm < 2.3, (errs_norm, slope_norm)
    assert 1.85 < slope_state < 2.3, (errs_state, slope_state)
    assert errs_norm[-1] < 1e-4


def test_travel_time_and_grid() -> None:
    """s(z) = int 1/|lambda| against its closed form; the grid steps by dt and ends at the outflow."""
    z, s = travel_time(lambda z: 1.5 + 0.5 * z, inflow_at_one=True)
    np.testing.assert_allclose(s, 2.0 * np.log((1.5 + 0.5 * 1.0) / (1.5 + 0.5 * z)), atol=1e-13)
    g = characteristic_grid(lambda z: -1.0 - 0.5 * z, inflow_at_one=False, dt=0.1)
    T = 2.0 * np.log(1.5)
    np.testing.assert_allclose(g.s[:-1], 0.1 * np.arange(g.s.size - 1), atol=1e-15)
    assert g.s[-1] == pytest.approx(T, abs=1e-13) and g.z[0] == 0.0 and g.z[-1] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(g.z, 2.0 * (np.exp(g.s / 2.0) - 1.0), atol=1e-12)  # z(s) exactly
    kf, th = g.foot
    assert g.s[kf] + th * 0.1 == pytest.approx(T - 0.1, abs=1e-13)


def test_hat_moments_on_nodes_match_the_uniform_ones(rng: np.random.Generator) -> None:
    zeta = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0.0, 1.0, 30)]))
    gain = GainFunction(zeta, rng.normal(size=(zeta.size, 2, 3)), singular=rng.normal(size=(2, 3)))
    grid = UniformGrid(17)
    np.testing.assert_allclose(hat_moments_on_nodes(gain, grid.nodes[::-1])[::-1], hat_moments(gain, grid),
                               rtol=1e-12, atol=1e-13)


def _example_1() -> Plant:
    return Plant.from_toml(ROOT / "examples" / "paper-example-1.toml")


def test_agrees_with_fd_on_example_1_open_loop() -> None:
    """Paper example 1 without G3_2, u = 0, t in [0, 3] (jumps launched at (1, 0) into x_-): the two
    schemes agree to the FD scheme's accuracy.  Against a reference (benchmarks/simulate_open_loop.py,
    docs/simulation-numerics.md) FD n_w = 32, n_x = 128, CFL 1 is off by 3.6e-3 (max relative error
    of the norm), characteristics n_w = 64, dt = 1/1024 by 9.3e-4: they differ by less than the sum."""
    plant = _example_1().without("G3_2")
    fd = simulate_open_loop(plant, t_end=3.0, options=SimulationOptions(n_w=32, n_x=128, dt=1 / 1024))
    ch = simulate_open_loop(plant, t_end=3.0, options=SimulationOptions(n_w=64, dt=1 / 1024, scheme="characteristics"))
    np.testing.assert_array_equal(fd.t, ch.t)
    rel = np.abs(fd.norm - ch.norm) / ch.norm
    assert rel.max() < 3.6e-3 + 9.3e-4, rel.max()
    assert ch.x.shape == (fd.t.size, 4, 257) and ch.w.shape == (fd.t.size, 2, 65)
    # y = x_-(0), the outflow nodes, equals the interpolated output grid's first node
    np.testing.assert_allclose(ch.y, ch.x[:, :2, 0], rtol=0, atol=1e-12 * np.abs(ch.x).max())


def test_agrees_with_fd_in_closed_loop_with_singular_gains(rng: np.random.Generator) -> None:
    """A state feedback (sff1), (sfb2) with smooth random gains plus (1 - zeta)^{-1/2} parts on
    example 1 (the closed-loop rows, the dense int k_x x by block elimination): both schemes on
    fine grids agree to the FD scheme's accuracy there (its error is O(h) at the jumps).  Without
    G3_2 (which the closed loop cancels; it would put w'(1) into the reported u, approximated
    differently by the two schemes) the reported inputs u agree too."""
    plant = _example_1().without("G3_2")
    zeta = np.linspace(0.0, 1.0, 41)
    k_w = GainFunction(zeta, 0.3 * np.sin(np.pi * zeta)[:, None, None] * rng.normal(size=(1, 2, 2)))
    k_x = GainFunction(zeta, 0.2 * np.cos(2 * zeta)[:, None, None] * rng.normal(size=(1, 2, 4)),
                       singular=0.05 * rng.normal(size=(2, 4)))
    kw = {"k_w": k_w, "k_x": k_x, "t_end": 1.0}
    fd = simulate_state_feedback(plant, options=SimulationOptions(n_w=64, n_x=256, dt=1 / 2048, n_out=51), **kw)
    ch = simulate_state_feedback(
        plant, options=SimulationOptions(n_w=64, dt=1 / 2048, n_out=51, scheme="characteristics"), **kw)
    rel = np.abs(fd.norm - ch.norm) / ch.norm
    assert rel.max() < 3e-3, rel.max()
    # the input that acts, u = x_-(1) - Q_- x_+(1) - G_3[w]: the same in both, except at the
    # stored times just after a jump reaches z = 1 in x_+ (FD smears it over a few cells: there its
    # u moves towards the characteristic one under refinement, 0.835 -> 0.931 for n_x 256 -> 512
    # against 0.9441 at t = 0.38); in the time mean they agree to 6e-4 of max |u|
    d = np.abs(ch.u - fd.u) / np.abs(fd.u).max()
    assert np.median(d) < 1e-4 and np.mean(d) < 1e-3, (np.median(d), np.mean(d))


def test_options_and_unsupported_blocks() -> None:
    with pytest.raises(ValueError, match="scheme"):
        SimulationOptions(scheme="spectral")
    plant = _example_1()  # G3_2 (w'(1) in the actuated BC) is not discretised in open loop
    with pytest.raises(NotImplementedError, match="G3_2"):
        simulate_open_loop(plant, t_end=0.1, options=SimulationOptions(scheme="characteristics"))


@pytest.mark.parametrize("mode", ["observer", "compensator"])
def test_observer_modes_refuse_the_characteristic_scheme(mode: str) -> None:
    """The observer and compensator loops are FD only: another scheme is refused, not ignored."""
    from backstepping.plant import PlantError
    from backstepping.simulate.observer import simulate_compensator, simulate_observer

    options = SimulationOptions(scheme="characteristics")
    plant = _example_1()
    with pytest.raises(PlantError, match="scheme 'fd' only, not 'characteristics'"):
        if mode == "observer":
            simulate_observer(plant, gains=None, t_end=0.1, options=options)  # type: ignore[arg-type]
        else:
            simulate_compensator(plant, gains=None, k_w=None, k_x=None, t_end=0.1, options=options)  # type: ignore[arg-type]


# a jump leaves the inflow corner (1, 0) of x_- (x_-(1) = 0 against x_-(1, 0) = 1) and is reflected
# at z = 0 into x_+ (Q_+ = 1, Q_- = 0); T_- = 1/1.7 is no multiple of dt, so the x_+ lattice is
# shifted by the phase of T_- (0.588 dt)
TRANSPORT_PLANT = """
[parabolic]
theta = ["1"]
F = [["0"]]
Q0 = [0]
[hyperbolic]
lambda = ["1.7", "-2.3"]
Qplus = [[1]]
Qminus = [[0]]
[initial]
w = ["0"]
x = ["1", "1"]
"""


def test_a_reflected_jump_stays_on_the_nodes_and_its_norm_is_exact() -> None:
    """Exact transport of a jump through the reflection at z = 0 (the x_+ lattice aligned with the
    x_- outflow, its head node fed from a lattice node of x_-), the jump node carrying the mean of
    the two sides, and the norm integrated with the one-sided values there: the norm of
    ||x||^2 = (1 - 1.7 t)_+ + (1 for t < T_-, then (1 - 2.3 (t - T_-))_+) to rounding at every
    stored time (the plain trapezoidal rule is off by (h_l + h_r) / 8 per jump), except at t = 0.6,
    one step after the jump left x_-: it sits on the head node of x_+, next to the inflow node
    x_+(0) = x_-(0), whose value the outflow interpolation of x_- has smeared (that cell, of width
    lambda phi, is off once)."""
    plant = loads_plant(TRANSPORT_PLANT)
    run = simulate_characteristics(plant, t_end=1.2, dt=1 / 50, n_w=8, n_out=25)
    t, T1 = run.t, 1 / 1.7
    exact = np.clip(1 - 1.7 * t, 0, None) + np.where(t < T1, 1.0, np.clip(1 - 2.3 * (t - T1), 0, None))
    sys_ = run.system
    head = np.abs(t - 0.6) < 1e-9
    np.testing.assert_allclose(run.norm[~head] ** 2, exact[~head], rtol=0, atol=1e-12)
    assert abs(run.norm[head][0] ** 2 - exact[head][0]) < 2.3 * sys_.grids[1].phase
    assert sys_.grids[1].phase == pytest.approx(np.ceil(50 * T1) / 50 - T1, abs=1e-12)
    jumps = jump_nodes(sys_, t=t, corner=np.array([True]))
    k = int(np.argmin(np.abs(t - 0.8)))  # the jump in x_+ at s = 0.8 - T_-
    (node,) = np.nonzero(jumps[k])[0]
    xp = sys_.component(run.X[k], 1)
    i = node - sys_.offsets[1]
    assert sys_.grids[1].s[i] == pytest.approx(0.8 - T1, abs=1e-12)
    np.testing.assert_allclose([xp[i - 1], xp[i], xp[i + 1]], [0.0, 0.5, 1.0], atol=1e-13)
    plain = np.sqrt(run.w**2 @ sys_.weights_w + run.X**2 @ sys_.weights_x)
    assert np.abs(plain[k] ** 2 - exact[k]) > 1e-3  # without the one-sided values


def test_compiled_loop_equals_the_numpy_loop(rng: np.random.Generator) -> None:
    """The numba step loop (``compiled=True``, the default) against the numpy loop: the same
    trajectories to rounding, in open loop with an input (every block of the exact-solution plant,
    G1_4 as low-rank Volterra kernels) and in closed loop (random gains with singular parts)."""
    plant, u0, _ = _exponential_solution()
    kw = {"t_end": 0.5, "dt": 1 / 80, "n_w": 16, "n_out": 6, "u": lambda t: np.array([u0 * np.cos(3 * t)])}
    a, b = (simulate_characteristics(plant, compiled=c, **kw) for c in (True, False))
    np.testing.assert_allclose(a.X, b.X, rtol=0, atol=1e-12 * np.abs(b.X).max())
    np.testing.assert_allclose(a.w, b.w, rtol=0, atol=1e-12 * np.abs(b.w).max())
    sys_ = characteristic_system(plant, dt=1 / 80, n_w=16)
    assert len(sys_.volterra) == 2  # G1_4: 0.3 exp(z) zeta and 0.2 (1 + zeta), rank 1 each
    G = sys_.G_local.copy()
    sw = sys_.grid_w.size
    for j, i, U, V in sys_.volterra:
        G[j * sw:(j + 1) * sw, i * sw:(i + 1) * sw] += sys_.grid_w.volterra(sys_.grid_w.nodes, U @ V.T)
    np.testing.assert_allclose(G, sys_.Gmat, rtol=0, atol=1e-13 * np.abs(sys_.Gmat).max())
    ex1 = _example_1()
    zeta = np.linspace(0.0, 1.0, 41)
    k_w = GainFunction(zeta, 0.3 * np.sin(np.pi * zeta)[:, None, None] * rng.normal(size=(1, 2, 2)))
    k_x = GainFunction(zeta, 0.2 * np.cos(2 * zeta)[:, None, None] * rng.normal(size=(1, 2, 4)),
                       singular=0.05 * rng.normal(size=(2, 4)))
    kw = {"t_end": 0.5, "dt": 1 / 512, "n_w": 32, "n_out": 11, "k_w": k_w, "k_x": k_x}
    a, b = (simulate_characteristics(ex1, compiled=c, **kw) for c in (True, False))
    np.testing.assert_allclose(a.norm, b.norm, rtol=1e-12)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-12 * np.abs(b.u).max())


def test_an_x_plus_corner_jump_keeps_its_lattice_at_phase_0() -> None:
    """With x_+(0, 0) = 0 against Q_+ x_-(0, 0) = 1, a jump leaves the x_+ corner too: that lattice
    keeps phase 0 (its jump on the nodes; the reflection of the x_- jump is then interpolated), and
    the norm is exact while only the two corner jumps are in the domain (t < T_-), except in the
    step after the x_+ jump has left at t = 1/2.3 (its outflow node interpolates across it)."""
    plant = loads_plant(TRANSPORT_PLANT.replace('x = ["1", "1"]', 'x = ["1", "0"]'))
    run = simulate_characteristics(plant, t_end=0.55, dt=1 / 50, n_w=8, n_out=12)
    assert run.system.aligned == (None,) and run.system.grids[1].phase == 0.0
    t = run.t
    exact = np.clip(1 - 1.7 * t, 0, None) + np.minimum(2.3 * t, 1.0)
    leaving = (t > 1 / 2.3) & (t <= 1 / 2.3 + run.dt)
    assert leaving.sum() == 1
    np.testing.assert_allclose(run.norm[~leaving] ** 2, exact[~leaving], rtol=0, atol=1e-12)
    aligned = simulate_characteristics(loads_plant(TRANSPORT_PLANT), t_end=0.1, dt=1 / 50, n_w=8, n_out=2)
    assert aligned.system.aligned == (0,)
