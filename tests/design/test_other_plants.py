"""The state feedback of Section III on plants other than the paper's example (Definition 1).

For a plant in strict feedback form the closed loop is equivalent to the target (plantttf): the
cascade eps~_- vanishes after D_-, x~_+ after D, and what remains is the parabolic cascade whose
spectrum is the union of the Sturm-Liouville spectra of theta_i d^2/dz^2 (w'(0) = 0, w(1) = 0)
shifted by -mu_c (``target_eigenvalues(plant) - mu_c``; Theorem 1).  Checked here for

* ``1x1``: n_- = 1, n_+ = 1, couplings G_1^1, G_1^3, G_1^5, G_2^1, G_2^3, G_3^1, G_3^2, G_3^3;
* ``2x0``: n_- = 2, n_+ = 0 (no x_+ at all), a non-diagonal (lower triangular) H_3^1;
* ``3x1``: n_- = 3, n_+ = 1, lower triangular H_3^1, Volterra coupling G_1^4;
* ``1x3``: n_- = 1, n_+ = 3, a negative H_3^1, Fredholm coupling G_1^5 and G_2^3;
* ``2x1-upper``: an H_3^1 with an entry above the diagonal (Gamma_sing then has an upper entry and
  Q(1, .) an interior (zeta* - zeta)^{-1/2} singularity, which the gains must integrate);

all with spatially varying theta, lambda, F, A and non-zero Q_0, Q_+, Q_-, and on random plants of
the class (hypothesis).

How the errors are measured.  The closed loop is the DAE of :func:`discretise` closed by
:func:`close_loop`; its finite eigenvalues are those of the pencil (A, M).  The parabolic
discretisation (finite differences on n_w cells) has an O(h_w^2) eigenvalue error whose constant
grows with F, Q_0 and mu_c (up to 0.07 at n_w = 32 for ``1x1``: larger than the kernel error at
n = 100); it is removed by Richardson extrapolation from n_w = 24 and 48,
ev = (4 ev_48 - ev_24) / 3 (n_x = 96: the hyperbolic grid's share is < 1e-3).  What is left is
the error of the design on the kernel grid n (plus a sim-grid remainder, 1e-4 .. 3e-3).

Only eigenvalues to the right of the discretisation's spurious modes are compared (the discrete
transport has no exact finite-time extinction: the residual of the feedback shows up as weakly
damped modes at Re ~ log(residual) / D, -10 ... -15 here); the next eigenvalue of the closed loop
must lie well to the left of the last compared one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from backstepping.analysis import fit_rate
from backstepping.design.state_feedback import design_state_feedback
from backstepping.design.target import mu_max, target_eigenvalues
from backstepping.design.verification import verify_spectrum
from backstepping.plantfile import loads_plant
from backstepping.random_plants import _matrix, _num, _q, random_plant  # the plant-file text helpers
from backstepping.simulate import SimulationOptions, simulate_state_feedback
from backstepping.simulate.feedback import close_loop, feedback_matrix
from backstepping.simulate.system import discretise

# ------------------------------------------------------------------------------------ the plants

PLANT_1X1 = """
name = "n_- = 1, n_+ = 1"
[parabolic]
theta = ["1 + z/2 + 0.1*sin(3*z)"]
F = [["2 + sin(pi*z)"]]
Q0 = [-0.5]
[hyperbolic]
lambda = ["3 + z", "-2 - sin(z)"]
A = [["0", "0.5*cos(z)"], ["1 - z", "0"]]
Qplus = [[0.7]]
Qminus = [[0.5]]
[coupling]
H3_1 = [[2]]
G1_1 = [["z*(1-z)"], ["exp(-z)"]]
G1_3 = [["sin(pi*z)"], ["1/2"]]
G1_5 = [["z*zeta"], ["cos(z - zeta)"]]
G2_1 = [[0.5]]
G2_3 = [["1 + zeta"]]
G3_1 = [[0.3]]
G3_2 = [[1]]
G3_3 = [["zeta^2"]]
[initial]
w = ["cos(pi*z/2)"]
x = ["sin(pi*z)", "1 - z"]
"""

PLANT_2X0 = """
name = "n_- = 2, n_+ = 0"
[parabolic]
theta = ["1.5 + 0.3*z^2", "0.8 - 0.2*sin(pi*z)"]
F = [["1 + z", "0.5*cos(pi*z)"], ["exp(-z)", "2 - z^2"]]
Q0 = [0.5, -0.4]
[hyperbolic]
lambda = ["4 + cos(z)", "2 + z/2"]
A = [["0", "1 + z"], ["-0.5*exp(z)", "0"]]
[coupling]
H3_1 = [[1, 0], [-0.5, 1.5]]
G1_1 = [["z", "0"], ["0.5", "-z*(1-z)"]]
G1_4 = [["exp(-(z - zeta))", "0"], ["0", "sin(pi*zeta)*(1+z)"]]
G3_1 = [[0, 0.5], [0.2, 0]]
G3_2 = [[1, 0], [0, 2]]
G3_3 = [["1", "zeta"], ["0", "2 - zeta"]]
[initial]
w = ["cos(pi*z/2)", "1 - z^2"]
x = ["sin(pi*z)", "z"]
"""

PLANT_3X1 = """
name = "n_- = 3, n_+ = 1"
[parabolic]
theta = ["2 + 0.5*z", "1.2 + 0.2*sin(pi*z)", "0.6 + 0.1*z^2"]
F = [["1", "0.5*z", "0"], ["0.3*cos(pi*z)", "1.5", "0.2"], ["0", "exp(-z)", "2*z"]]
Q0 = [0.3, 0, -0.6]
[hyperbolic]
lambda = ["5 + z", "3 + 0.5*sin(z)", "2 - 0.5*z", "-2.5 - z"]
A = [["0", "0.4", "0", "0.3*z"], ["-0.3", "0", "0.5*cos(z)", "0"],
     ["0.2*exp(-z)", "0", "0", "-0.4"], ["0.5", "0", "0.3*z", "0"]]
Qplus = [[0.5, 0, -0.5]]
Qminus = [[1], [0], [-0.5]]
[coupling]
H3_1 = [[1, 0, 0], [0.3, 1.5, 0], [0, -0.4, 1]]
G1_1 = [["0.5", "0", "0"], ["0", "z", "0"], ["0", "0", "-0.5"], ["0.3", "0", "0.3"]]
G1_4 = [["0", "exp(zeta - z)", "0"], ["0.5*z*zeta", "0", "0"], ["0", "0", "cos(pi*zeta)"], ["0", "0.5", "0"]]
G2_1 = [[0.5, 0, 0.5]]
G2_3 = [["zeta", "0", "1 - zeta"]]
G3_2 = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
G3_3 = [["1", "0", "0"], ["0", "zeta", "0"], ["0", "0", "1"]]
[initial]
w = ["cos(pi*z/2)", "1 - z^2", "cos(pi*z/2)^2"]
x = ["sin(pi*z)", "z", "1 - z", "z*(1-z)"]
"""

PLANT_1X3 = """
name = "n_- = 1, n_+ = 3"
[parabolic]
theta = ["0.9 + 0.3*cos(pi*z)"]
F = [["0.5 + 3*z*(1 - z)"]]
Q0 = [0.8]
[hyperbolic]
lambda = ["2 + sin(pi*z)/2", "-1.5 - z/2", "-2.5", "-3.5 + z/2"]
A = [["0", "0.3", "-0.2*z", "0.4*cos(z)"],
     ["0.5*exp(-z)", "0", "0.2", "0"],
     ["-0.3", "0.1*z", "0", "0.3"],
     ["0.2 + 0.2*z", "0", "-0.25", "0"]]
Qplus = [[0.5], [-0.8], [1]]
Qminus = [[0.6, -0.4, 0.3]]
[coupling]
H3_1 = [[-1.5]]
G1_3 = [["0.5*sin(pi*z)"], ["1 - z"], ["0.3"], ["-0.4*z"]]
G1_5 = [["0.3*cos(z - zeta)"], ["0.2*z*zeta"], ["0"], ["-0.5*exp(-zeta)"]]
G2_1 = [[0.4], [0], [-0.3]]
G2_3 = [["zeta"], ["0.5"], ["-cos(pi*zeta)"]]
G3_1 = [[0.7]]
G3_3 = [["1 - zeta^2"]]
[initial]
w = ["cos(pi*z/2)"]
x = ["sin(pi*z)", "z", "1 - z", "z*(1 - z)"]
"""

# the 2x0 plant with an x_+ added and an H_3^1 that has an entry above the diagonal
PLANT_2X1_UPPER = """
name = "n_- = 2, n_+ = 1, H3_1 with an upper entry"
[parabolic]
theta = ["1.5 + 0.3*z^2", "0.8 - 0.2*sin(pi*z)"]
F = [["1 + z", "0.5*cos(pi*z)"], ["exp(-z)", "2 - z^2"]]
Q0 = [0.5, -0.4]
[hyperbolic]
lambda = ["4 + cos(z)", "2 + z/2", "-3 - z"]
A = [["0", "1 + z", "0.2"], ["-0.5*exp(z)", "0", "0"], ["0.3", "-0.2*z", "0"]]
Qplus = [[0.5, -0.5]]
Qminus = [[0.4], [0]]
[coupling]
H3_1 = [[1, 0.5], [0, 1]]
G1_1 = [["z", "0"], ["0.5", "-z*(1-z)"], ["0", "0.3"]]
G3_3 = [["1", "zeta"], ["0", "2 - zeta"]]
[initial]
w = ["cos(pi*z/2)", "1 - z^2"]
x = ["sin(pi*z)", "z", "z*(1 - z)"]
"""


# --------------------------------------------------------------------------------- the helpers

#: Richardson pair of parabolic grids and the hyperbolic grid of the eigenvalue checks
NW_PAIR = (24, 48)
NX = 96


def closed_loop_eigenvalues(plant, design, *, n_w: int, n_x: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Finite eigenvalues of the discretised closed loop, sorted by decreasing real part."""
    disc = discretise(plant, n_w=n_w, n_x=n_x)
    M, A = close_loop(disc, feedback_matrix(disc, k_w=design.k_w, k_x=design.k_x))
    ev = sla.eigvals(A.toarray(), M.toarray())
    ev = ev[np.isfinite(ev)]
    return ev[np.argsort(-ev.real)]


def extrapolated_eigenvalues(plant, design, k: int) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """(the k rightmost eigenvalues extrapolated in n_w, all eigenvalues on the finer grid)."""
    coarse = closed_loop_eigenvalues(plant, design, n_w=NW_PAIR[0], n_x=NX)
    fine = closed_loop_eigenvalues(plant, design, n_w=NW_PAIR[1], n_x=NX)
    r2 = (NW_PAIR[1] / NW_PAIR[0]) ** 2
    return (r2 * fine[:k] - coarse[:k]) / (r2 - 1.0), fine


@dataclass(frozen=True)
class Case:
    name: str
    text: str
    mu_c: float
    k: int  # target eigenvalues compared (those right of the spurious modes)
    tol: dict[int, float]  # kernel grid n -> bound on max |ev - target| (measured values in comments)
    sim_nw: int = 48  # parabolic grid of the simulation
    sim_tol: float = 0.01  # relative, fitted rate vs alpha_c
    marks: tuple = field(default=())


CASES = [
    # tol: bounds at n = 50 and n = 100 on max |ev - target| over the compared eigenvalues, set from
    # the errors measured at n = 50, 100, 200 (in the comments; the n = 200 value is mostly the
    # sim-grid remainder of the extrapolation where it does not fall further)
    # measured: 7.1e-3, 3.5e-3, 2.8e-3
    Case("1x1", PLANT_1X1, 2.0, 1, {50: 1.2e-2, 100: 6e-3}),
    # measured with a local workaround for the n_+ = 0 bug: 8.7e-3, 2.4e-3, 8.5e-4
    Case("2x0", PLANT_2X0, 1.0, 2, {50: 1.5e-2, 100: 4e-3}),
    # measured: 7.7e-4, 1.1e-4, 1.5e-4
    Case("3x1", PLANT_3X1, 1.0, 3, {50: 1.5e-3, 100: 3e-4}),
    # measured: 2.4e-3, 5.1e-4, 2.7e-5
    Case("1x3", PLANT_1X3, 1.5, 1, {50: 4e-3, 100: 1e-3}),
    # measured: 2.0e-2, 7.4e-3, 3.8e-3 (1.0e-3 at n = 400; the unextrapolated n_w = 48 eigenvalues
    # converge like n^-2 from n = 100 on); before the fix of the interior (zeta* - s)^{-1/2}
    # quadrature in feedback_gains: 3.9e-2, 3.5e-2, 3.4e-2
    Case("2x1-upper", PLANT_2X1_UPPER, 1.0, 2, {50: 3e-2, 100: 1.2e-2}),
]
CASE_PARAMS = [pytest.param(c, id=c.name, marks=c.marks) for c in CASES]
BY_NAME = {c.name: c for c in CASES}


@lru_cache(maxsize=None)
def plant_of(name: str):  # type: ignore[no-untyped-def]
    return loads_plant(BY_NAME[name].text, path=f"<{name}>")


@lru_cache(maxsize=None)
def design_of(name: str, n: int):  # type: ignore[no-untyped-def]
    return design_state_feedback(plant_of(name), mu_c=BY_NAME[name].mu_c, n=n)


def test_plants_are_in_strict_feedback_form() -> None:
    for c in CASES:
        plant = plant_of(c.name)
        assert plant.strict_feedback().holds, c.name
    sizes = {(plant_of(c.name).n_minus, plant_of(c.name).n_plus) for c in CASES}
    assert {(1, 1), (2, 0), (3, 1), (1, 3), (2, 1)} <= sizes


# ------------------------------------------------------------------------- (1) the spectrum


@pytest.mark.parametrize("case", CASE_PARAMS)
def test_closed_loop_spectrum_is_the_target_spectrum(case: Case) -> None:
    """The rightmost closed-loop eigenvalues are target_eigenvalues - mu_c; the error shrinks in n."""
    plant = plant_of(case.name)
    target = target_eigenvalues(plant, count=case.k) - case.mu_c
    errors = {}
    for n, tol in case.tol.items():
        d = design_of(case.name, n)
        assert d.alpha_c == pytest.approx(target[0], abs=1e-9)
        ev, fine = extrapolated_eigenvalues(plant, d, case.k)
        assert np.all(np.abs(ev.imag) < 1e-9), ev
        errors[n] = float(np.max(np.abs(ev.real - target)))
        print(f"{case.name} n = {n}: eigenvalue errors {np.abs(ev.real - target)}, next {fine[case.k]}")
        assert errors[n] <= tol, (n, errors[n], ev, target)
        # nothing else near: the next eigenvalue (a spurious mode or the next target one) is far left
        assert fine[case.k].real < target[-1] - 2.0, fine[: case.k + 2]
    ns = sorted(errors)
    assert errors[ns[-1]] < 0.6 * errors[ns[0]], errors


# ------------------------------------------------------------------------ (2) the simulation


@pytest.mark.parametrize("case", CASE_PARAMS)
def test_closed_loop_simulation_decays_at_alpha_c(case: Case) -> None:
    """||(w, x)(t)|| decays at alpha_c after the transport time D (Theorem 1)."""
    plant = plant_of(case.name)
    d = design_of(case.name, 100)
    D = plant.D_minus + plant.D_plus
    t_end = D + 4.0
    opts = SimulationOptions(n_w=case.sim_nw, n_x=128, n_out=401)
    res = simulate_state_feedback(plant, k_w=d.k_w, k_x=d.k_x, t_end=t_end, options=opts)
    assert np.all(np.isfinite(res.norm))
    rate = fit_rate(res.t, res.norm, window=(D + 2.0, t_end))
    # the simulation follows the discrete closed loop it integrates (rightmost eigenvalue) ...
    ev0 = closed_loop_eigenvalues(plant, d, n_w=opts.n_w, n_x=opts.n_x)[0].real
    print(f"{case.name}: D = {D:.3f}, rate {rate:.5f}, discrete eigenvalue {ev0:.5f}, alpha_c {d.alpha_c:.5f}")
    # (measured, relative: 2e-6 .. 1e-4; 3.2e-4 for 3x1 and 2x1-upper, whose second eigenvalues are
    # only 1.8 and 2.1 further left)
    assert rate == pytest.approx(ev0, rel=1e-3)
    # ... and that decays at alpha_c up to the O(h_w^2) of the parabolic grid (measured at n_w = 48:
    # 1x1 0.61%, 2x0 0.33% (n_+ = 0 bug worked around), 3x1 0.16%, 1x3 0.012%, 2x1-upper 0.58%;
    # at n_w = 32 1x1 and 2x1-upper are 1.3% and 1.15% off)
    assert rate == pytest.approx(d.alpha_c, rel=case.sim_tol)
    assert res.norm[-1] < 1e-3 * res.norm[0]


# --------------------------------------------------------------------- (3) random plants


def random_coefficients(draw, m: int, p: int):  # type: ignore[no-untyped-def]
    """The plant-file lines of random smooth coefficients with the orderings of Section II (theta
    and lambda strictly ordered, +-12 % variations), and the lattice sampler u(lo, hi) they used:
    shared by the random plants of the state feedback and of the observer (test_observer.py)."""
    n = m + p

    def u(lo: float, hi: float) -> float:
        # a 1/1000 lattice of [lo, hi]: no denormals or 17-digit numbers in the plant file
        return lo + (hi - lo) * draw(st.integers(0, 1000)) / 1000.0

    def decreasing(k: int, lo: float, hi: float) -> list[float]:
        # consecutive ratios >= 1.5 keep the +-12% variations below ordered on [0, 1]
        top = u(lo * 1.6 ** max(k - 1, 0), hi)
        out = []
        for _ in range(k):
            out.append(top)
            top /= u(1.6, 2.0)
        return out

    theta = [_q(f"{_num(b)}*(1 + {_num(u(-0.12, 0.12))}*sin({_num(u(1, 4))}*z + {_num(u(0, 6.3))}))")
             for b in decreasing(m, 0.5, 2.5)]
    lam = [_q(f"{_num(b)}*(1 + {_num(u(-0.12, 0.12))}*cos({_num(u(1, 3))}*z))") for b in decreasing(m, 1.5, 6.0)]
    lam += [_q(f"-{_num(b)}*(1 + {_num(u(-0.12, 0.12))}*z)") for b in decreasing(p, 1.5, 5.0)[::-1]]
    F = [[_q(f"{_num(u(-0.5, 2.5) if i == j else u(-0.6, 0.6))} + {_num(u(-0.5, 0.5))}*cos(pi*z)")
          for j in range(m)] for i in range(m)]
    A = [[_q("0") if i == j else _q(f"{_num(u(-0.6, 0.6))} + {_num(u(-0.4, 0.4))}*z") for j in range(n)]
         for i in range(n)]
    Q0 = [_num(u(-0.5, 1.0)) for _ in range(m)]
    lines = ["[parabolic]", f"theta = [{', '.join(theta)}]", f"F = {_matrix(F)}", f"Q0 = [{', '.join(Q0)}]",
             "[hyperbolic]", f"lambda = [{', '.join(lam)}]", f"A = {_matrix(A)}"]
    if p:
        lines.append(f"Qplus = {_matrix([[_num(u(-1, 1)) for _ in range(m)] for _ in range(p)])}")
        lines.append(f"Qminus = {_matrix([[_num(u(-1, 1)) for _ in range(p)] for _ in range(m)])}")
    return u, lines


@st.composite
def random_plants(draw, n_plus: st.SearchStrategy[int]):  # type: ignore[no-untyped-def]
    """A plant of the class in strict feedback form: smooth coefficients with the orderings of
    Section II, small couplings in a random subset of the admissible blocks (no w'(1) in G_1, G_2),
    a full invertible H_3^1 and a mu_c with alpha_c in [-3, -1]."""
    m = draw(st.integers(1, 2))
    p = draw(n_plus)
    n = m + p
    u, lines = random_coefficients(draw, m, p)
    # |diagonal| >= 0.6 > |off-diagonal| (m <= 2): invertible
    H = [[_num((1 if draw(st.booleans()) else -1) * u(0.6, 1.8)) if i == j else _num(u(-0.5, 0.5))
          for j in range(m)] for i in range(m)]
    lines += ["[coupling]", f"H3_1 = {_matrix(H)}"]
    s = 0.6
    blocks = {
        "G1_1": (n, lambda: _q(f"{_num(u(-s, s))} + {_num(u(-s, s))}*z")),
        "G1_3": (n, lambda: _q(f"{_num(u(-s, s))}*sin(pi*z)")),
        "G1_4": (n, lambda: _q(f"{_num(u(-s, s))}*exp({_num(u(-1, 1))}*(z - zeta))")),
        "G1_5": (n, lambda: _q(f"{_num(u(-s, s))}*cos(z + {_num(u(-1, 1))}*zeta)")),
        "G2_1": (p, lambda: _num(u(-s, s))),
        "G2_3": (p, lambda: _q(f"{_num(u(-s, s))}*(1 + zeta)")),
        "G3_1": (m, lambda: _num(u(-s, s))),
        "G3_2": (m, lambda: _num(u(-s, s))),
        "G3_3": (m, lambda: _q(f"{_num(u(-s, s))}*zeta^2")),
    }
    for name, (rows, entry) in blocks.items():
        if rows and draw(st.booleans()):
            lines.append(f"{name} = {_matrix([[entry() for _ in range(m)] for _ in range(rows)])}")
    text = "\n".join(lines) + "\n"
    plant = loads_plant(text, path="<random>")
    mu_c = mu_max(plant) + u(1.0, 3.0)
    return text, plant, mu_c


#: kernel grid of the random plants and the bound on |ev - alpha_c| (n_w = 24/48 extrapolated);
#: measured over 40 drawn examples with n_+ in 1..2: max 2.4e-3, over 15 with n_+ = 0 (with the
#: n_+ = 0 bug worked around locally): max 2.2e-3 (n = 60: up to 4.3e-3)
RANDOM_N = 80
RANDOM_TOL = 5e-3


def _check_random_plant(text: str, plant, mu_c: float) -> None:  # type: ignore[no-untyped-def]
    d = design_state_feedback(plant, mu_c=mu_c, n=RANDOM_N)
    alpha = mu_max(plant) - mu_c
    ev, fine = extrapolated_eigenvalues(plant, d, 1)
    print(f"n_- = {plant.n_minus}, n_+ = {plant.n_plus}: alpha_c {alpha:.4f}, error {ev[0].real - alpha:.2e}, "
          f"next {fine[1]:.3f}")
    assert abs(ev[0].imag) < 1e-9
    assert abs(ev[0].real - alpha) <= RANDOM_TOL, text
    assert fine[1].real < alpha - 0.3, text


# no shrinking: each example costs a design (~1 s); a failure is reported as drawn.  Each test
# carries an explicit @seed: ``derandomize`` derives its seed from the test's location, so a clean
# clone elsewhere (CI) would draw other plants than this checkout
_RANDOM_SETTINGS = settings(max_examples=5, deadline=None, derandomize=False, database=None,
                            phases=(Phase.explicit, Phase.generate), suppress_health_check=[HealthCheck.too_slow])


@_RANDOM_SETTINGS
@seed(20261222)
@given(random_plants(st.integers(1, 2)))
def test_random_plants_rightmost_eigenvalue_is_alpha_c(example) -> None:  # type: ignore[no-untyped-def]
    _check_random_plant(*example)


@_RANDOM_SETTINGS
@seed(20261222)
@given(random_plants(st.just(0)))
def test_random_plants_without_x_plus_rightmost_eigenvalue_is_alpha_c(example) -> None:  # type: ignore[no-untyped-def]
    _check_random_plant(*example)


# ------------------------------------------------- (4) the whole class: n_- up to 4, every block

# issue 9's minimal case: n_- = 3, n_+ = 2, H_3^1 diagonal, the one coupling a constant G_1^3 entry
# above the diagonal of its x_- block (w_3 into the x_{-,2} equation).  Before the fix of the jump
# part J of G~_1^4 at the origin (docs/methods-decoupling.md, "The origin of the moving line") its
# closed loop had lambda_1 = -2.0323 / -2.0337 at N = 100 / 200 against alpha_c = -2 (1.7 %, not
# falling) and lambda_2 -3.1715 against -3.1746; the entry below the diagonal (row 3, column 2)
# had lambda_2 = -3.2824 / -3.2871 (3.5 % off) with a right lambda_1.
PLANT_3X2_G13 = """
name = "n_- = 3, n_+ = 2, one G_1^3 entry"
[parabolic]
theta = ["2.2*(1 + 0.1*sin(2*z))", "1.2*(1 - 0.1*sin(3*z+1))", "0.6*(1+0.05*cos(z))"]
F = [["1 + 0.3*cos(pi*z)", "0.2", "-0.3"], ["0.1", "0.5", "0.2*z"], ["-0.2", "0.3", "1.0"]]
Q0 = [0.3, -0.2, 0.5]
[hyperbolic]
lambda = ["5*(1+0.1*cos(z))", "3*(1-0.1*cos(2*z))", "1.7*(1+0.05*cos(z))", "-2*(1+0.1*z)", "-3.5*(1-0.1*z)"]
A = [["0","0.3","-0.2","0.4","0.1*z"],["0.2","0","0.3","-0.3","0.2"],["-0.4","0.1","0","0.2","0.3"],["0.3","-0.2","0.1","0","0.4"],["0.2","0.3","-0.3","0.1","0"]]
Qplus = [[0.5, -0.3, 0.2], [0.1, 0.4, -0.6]]
Qminus = [[0.3, -0.2], [0.5, 0.1], [-0.4, 0.6]]
[coupling]
H3_1 = [[1.2, 0, 0], [0, -0.8, 0], [0, 0, 1.5]]
G1_3 = [["0", "0", "0"], ["0", "0", "G"], ["0", "0", "0"], ["0", "0", "0"], ["0", "0", "0"]]
"""


def _fine_check(plant, mu_c: float, design):  # type: ignore[no-untyped-def]
    """The design's spectrum check on grids twice as fine as its own (n_w = 96/192, n_x = 384)."""
    def pencil(n_w: int, n_x: int):  # type: ignore[no-untyped-def]
        disc = discretise(plant, n_w=n_w, n_x=n_x)
        return close_loop(disc, feedback_matrix(disc, k_w=design.k_w, k_x=design.k_x))

    return verify_spectrum(loop="controller", pencil=pencil, target=target_eigenvalues(plant, count=3) - mu_c,
                           levels=(((96, 192), 384),))


@pytest.mark.parametrize("entry", [(1, 2), (2, 1)], ids=["above-diagonal", "below-diagonal"])
def test_issue9_minimal_case_converges_to_the_target(entry: tuple[int, int]) -> None:
    """lambda_1 within 1e-3 of alpha_c at N = 200, and the largest relative error of the compared
    eigenvalues (lambda_1, lambda_2; the check on grids twice as fine as the design's own) falls
    over N = 25, 50, 100, 200.  Measured: above the diagonal 7.8e-4, 2.1e-4, 5.2e-5, 1.3e-5 (lambda_2;
    order 1.97; lambda_1 4.7e-5 ... 4.2e-6, the check's floor), below 2.5e-4, 7.7e-5, 2.6e-5, 7.2e-6
    (lambda_1; order 1.70)."""
    rows = [["0"] * 3 for _ in range(5)]
    rows[entry[0]][entry[1]] = "0.5"
    text = PLANT_3X2_G13.replace(PLANT_3X2_G13.strip().splitlines()[-1],
                                 "G1_3 = " + _matrix([[_q(e) for e in r] for r in rows]))
    plant = loads_plant(text, path="<3x2 G1_3>")
    mu_c = mu_max(plant) + 2.0
    errors = {}
    for n in (25, 50, 100, 200):
        d = design_state_feedback(plant, mu_c=mu_c, n=n, verify=False)
        v = _fine_check(plant, mu_c, d)
        errors[n] = v.errors[:2]
        print(f"G1_3{entry} N = {n}: relative errors {v.errors}, eigenvalues {v.eigenvalues[:3]}")
    assert abs(v.rightmost[0].real - v.target[0]) <= 1e-3 and abs(v.rightmost[0].imag) < 1e-9
    ns = (25, 50, 100, 200)
    worst = [float(np.max(errors[n])) for n in ns]
    assert all(a > b for a, b in zip(worst[:-1], worst[1:])), worst
    order = float(-np.polyfit(np.log(ns), np.log(worst), 1)[0])
    assert order >= 1.6, (order, worst)


#: a derandomised sample of the whole class (``backstepping.random_plants``): (n_-, n_+, seed),
#: every admissible block present with probability 1/2, full H_3^1 of any sign pattern.  Measured
#: at N = 80 (relative error of the compared eigenvalues, ``design.verification``) in the comments
WHOLE_CLASS = [
    (4, 1, 9001),  # G1_3 G1_5 G2_2 G2_3 G3_1: 2.5e-3 (N = 40, 80, 160: 1.0e-2, 2.5e-3, 5.9e-4, order 2.1)
    (3, 2, 5008),  # G1_3 G2_1 G2_2 G2_3 G3_1 G3_2 G3_3: 4.3e-5
    (2, 3, 5012),  # G1_3 G1_4 G1_5 G2_1 G2_3 G3_1 G3_3: 8.7e-5
    (1, 2, 5011),  # G1_2 G1_4 G2_2 G3_3: 3.0e-6
]
WHOLE_CLASS_N = 80


@pytest.mark.parametrize("m, p, seed", WHOLE_CLASS, ids=[f"{m}x{p}-{s}" for m, p, s in WHOLE_CLASS])
def test_whole_class_designs_verify_themselves(m: int, p: int, seed: int) -> None:
    """The state feedback of random plants of the whole class: finite gains, and the design's own
    spectrum check passes (the rightmost closed-loop eigenvalues are the target's within the check's
    tolerance); ``benchmarks/random_plants.py`` runs 100 such plants."""
    rp = random_plant(seed, form="feedback", n_minus=m, n_plus=p)
    assert (rp.plant.n_minus, rp.plant.n_plus) == (m, p) and rp.plant.strict_feedback().holds
    d = design_state_feedback(rp.plant, mu_c=rp.mu, n=WHOLE_CLASS_N)
    assert np.all(np.isfinite(d.k_w.values)) and np.all(np.isfinite(d.k_x.values))
    v = d.verification
    print(rp.label, v.summary(), v.errors)
    assert v.passed, (rp.label, v.summary(), rp.text)


def test_gains_are_finite_where_a_jump_of_K_meets_a_singular_point_of_Q() -> None:
    """Regression (issue 9): a 3x0 plant with a full H_3^1 (random seed 1010) whose jump level of
    ^-K(., zeta*) and the singular point zeta* = 0.5108 of Q_12(1, .) coincide up to rounding; the
    quadrature piece between them (~1e-16 long) put every node onto the singular point, k_x got NaN
    at zeta* = 0.3559 and the closed loop's LU failed ("Factor is exactly singular", which
    ``simulate --mu-c`` reported as exit 1).  Now: finite gains, the loop closes and verifies."""
    rp = random_plant(1010, form="feedback")
    assert (rp.plant.n_minus, rp.plant.n_plus) == (3, 0)
    d = design_state_feedback(rp.plant, mu_c=rp.mu, n=100)
    assert np.all(np.isfinite(d.k_x.values)) and np.all(np.isfinite(d.k_w.values))
    assert d.verification.passed, d.verification.summary()  # measured 1.8e-4
