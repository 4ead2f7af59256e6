"""The observer of Section IV: the discretised error system (obse) has the target's spectrum.

For a plant in strict feedforward form the error system is equivalent to the target (obset3): the
transport e~_+ vanishes after D_+, the cascade e-bar_- after D_-, and what remains is the parabolic
cascade (parasysoet3)-(obsprb), whose spectrum is the union of the Sturm-Liouville spectra of
theta_i d^2/dz^2 (v'(0) = 0, v(1) = 0) shifted by -mu_o (Theorem 2: alpha_o = mu_max - mu_o).

The error system is the plant's DAE with the output injection of the observer gains
(:func:`~backstepping.simulate.observer.observer_error_system`); its finite eigenvalues are those of
the pencil (A_e, M_e).  As in ``test_other_plants.py`` the parabolic grid's O(h_w^2) eigenvalue
error is removed by Richardson extrapolation from n_w = 24 and 48 (n_x = 96); what is left is the
design's error on its grid plus a sim-grid remainder.

Plants:

* the paper's example 2 (mu_o = 6: alpha_o = -8.3193);
* ``OBS_1X1``: n_- = 1, n_+ = 1 with every coupling block of (HGmat) an observer allows
  (H_1^1 ... H_1^5, H_2^1 ... H_2^3, H_3^1 ... H_3^3, G_3^2);
* ``OBS_2X0``: n_- = 2, n_+ = 0, Volterra H_1^4, integral H_2^3, non-diagonal H_3^1 and G_3^2 (the
  latter makes Gamma-bar_0 non-diagonal: ^-L~ gets an interior (z - b)^{-1/2} singularity);
* ``OBS_1X2``: n_- = 1, n_+ = 2, H_1^2 and H_3^2 on x_+(1), Fredholm H_1^5, negative H_3^1;

all with spatially varying theta, lambda, F, A and non-zero Q_0, Q_+, Q_-, and random plants of the
class (hypothesis).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import assume
from hypothesis import strategies as st

from backstepping.design.observer import design_observer
from backstepping.design.target import mu_max, target_eigenvalues
from backstepping.plantfile import load_plant, loads_plant
from backstepping.simulate.observer import observer_error_system
from backstepping.simulate.system import discretise

EXAMPLES = "src/backstepping/examples/"

OBS_1X1 = """
name = "observer: n_- = 1, n_+ = 1, every coupling an observer admits"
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
H1_1 = [["z*(1-z)"]]
H1_2 = [["exp(-z)"]]
H1_3 = [["sin(pi*z)", "1/2"]]
H1_4 = [["z*zeta", "1"]]
H1_5 = [["cos(z - zeta)", "z"]]
H2_1 = [[0.5]]
H2_2 = [[0.2]]
H2_3 = [["1 + zeta", "zeta"]]
H3_1 = [[2]]
H3_2 = [[0.3]]
H3_3 = [["zeta^2", "1 - zeta"]]
G3_2 = [[1]]
[initial]
w = ["cos(pi*z/2)"]
x = ["sin(pi*z)", "1 - z"]
"""

OBS_2X0 = """
name = "observer: n_- = 2, n_+ = 0"
[parabolic]
theta = ["1.5 + 0.3*z^2", "0.8 - 0.2*sin(pi*z)"]
F = [["1 + z", "0.5*cos(pi*z)"], ["exp(-z)", "2 - z^2"]]
Q0 = [0.5, -0.4]
[hyperbolic]
lambda = ["4 + cos(z)", "2 + z/2"]
A = [["0", "1 + z"], ["-0.5*exp(z)", "0"]]
[coupling]
H1_4 = [["exp(-(z - zeta))", "0"], ["0", "sin(pi*zeta)*(1+z)"]]
H2_3 = [["1", "zeta"], ["0", "2 - zeta"]]
H3_1 = [[1, 0], [-0.5, 1.5]]
G3_2 = [[1, 0], [0.5, 2]]
[initial]
w = ["cos(pi*z/2)", "1 - z^2"]
x = ["sin(pi*z)", "z"]
"""

OBS_1X2 = """
name = "observer: n_- = 1, n_+ = 2"
[parabolic]
theta = ["0.9 + 0.2*z"]
F = [["3*cos(z)"]]
Q0 = [1.0]
[hyperbolic]
lambda = ["2.5 + z", "-1.5 - z/2", "-3 + sin(z)"]
A = [["0", "0.4", "0.2*z"], ["0.5*exp(-z)", "0", "0.3"], ["-0.4", "0.2", "0"]]
Qplus = [[0.5], [-0.3]]
Qminus = [[0.4, -0.6]]
[coupling]
H1_2 = [["z", "1 - z"]]
H1_5 = [["cos(z + zeta)", "0", "z*zeta"]]
H3_1 = [[-1.5]]
H3_2 = [[0.2, 0.1]]
G3_2 = [[1.2]]
[initial]
w = ["cos(pi*z/2)"]
x = ["sin(pi*z)", "z", "1 - z"]
"""


#: n_- = 2, n_+ = 0: a non-diagonal G_3^2 with H_1^1, H_1^3, H_1^4 entries above and below the
#: diagonal (the issue's class; H_3 = 0).  K-bar_21 jumps across the line from (1, 1) to (0.51, 0).
OBS_2X0_H1 = """
name = "observer: n_- = 2, non-diagonal G_3^2, H_1^1, H_1^3, H_1^4"
[parabolic]
theta = ["1.5 + 0.3*z^2", "0.8 - 0.2*sin(pi*z)"]
F = [["1 + z", "0.5*cos(pi*z)"], ["exp(-z)", "2 - z^2"]]
Q0 = [0.5, -0.4]
[hyperbolic]
lambda = ["4 + cos(z)", "2 + z/2"]
A = [["0", "1 + z"], ["-0.5*exp(z)", "0"]]
[coupling]
G3_2 = [[1, 0.4], [-0.3, 1.2]]
H1_1 = [["0.5", "0.3*z"], ["-0.4", "0.2"]]
H1_3 = [["0.5*sin(pi*z)", "0.3"], ["-0.4", "0.2*z"]]
H1_4 = [["0.5*exp(z-zeta)", "0.3"], ["-0.4", "0.2*z"]]
"""

#: n_- = 3, n_+ = 0: the same blocks, full 3 x 3 (three jump lines of K-bar meet at (1, 1)).
OBS_3X0_H1 = """
name = "observer: n_- = 3, non-diagonal G_3^2, H_1^1, H_1^3, H_1^4"
[parabolic]
theta = ["2.0 + 0.2*sin(2*z)", "1.0 + 0.1*z", "0.5 - 0.05*cos(3*z)"]
F = [["1 + z", "0.5*cos(pi*z)", "0.3"], ["exp(-z)", "1.5 - z^2", "-0.4*z"], ["0.2", "0.3*sin(z)", "1"]]
Q0 = [0.5, -0.4, 0.3]
[hyperbolic]
lambda = ["5 + cos(z)", "3 + z/2", "1.5 + 0.2*z"]
A = [["0", "0.5 + z", "0.3"], ["-0.5*exp(z)", "0", "0.4*z"], ["0.2", "-0.3", "0"]]
[coupling]
G3_2 = [[1, 0.4, -0.2], [-0.3, 1.2, 0.3], [0.25, -0.35, 0.9]]
H1_1 = [["0.5", "0.3*z", "-0.2"], ["-0.4", "0.2", "0.3*z"], ["0.3", "-0.5*z", "0.4"]]
H1_3 = [["0.5*sin(pi*z)", "0.3", "-0.2"], ["-0.4", "0.2*z", "0.5"], ["0.3*z", "-0.4", "0.3*sin(pi*z)"]]
H1_4 = [["0.5*exp(z-zeta)", "0.3", "0.2*z"], ["-0.4", "0.2*z", "-0.3*zeta"], ["0.4", "0.5*exp(zeta-z)", "-0.3"]]
"""


def _finite_eigenvalues(M, A, count: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    ev = sla.eig(A.toarray(), M.toarray(), right=False)
    ev = ev[np.isfinite(ev)]
    return ev[np.argsort(-ev.real)][:count]


def error_spectrum(plant, gains, *, n_x: int = 96, count: int = 3) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Rightmost eigenvalues of the discretised error system, Richardson-extrapolated in n_w (24, 48)."""
    evs = []
    for n_w in (24, 48):
        M, A = observer_error_system(discretise(plant, n_w=n_w, n_x=n_x), gains)
        evs.append(_finite_eigenvalues(M, A, count))
    return (4 * evs[1] - evs[0]) / 3


@lru_cache(maxsize=None)
def _design(key: str, mu_o: float, n: int):  # type: ignore[no-untyped-def]
    plant = load_plant(EXAMPLES + "paper-example-2.toml") if key == "example2" else loads_plant(globals()[key])
    return plant, design_observer(plant, mu_o=mu_o, n=n)


def test_example2_error_eigenvalues_are_the_target_spectrum_minus_mu_o() -> None:
    """Example 2, mu_o = 6: lambda_1, lambda_2 of the error system against -8.31929, -11.39029."""
    plant, d = _design("example2", 6.0, 200)
    target = target_eigenvalues(plant, count=3) - 6.0
    assert np.isclose(d.alpha_o, target[0]) and np.isclose(target[0], -8.319286, atol=1e-5)
    ev = error_spectrum(plant, d.gains, n_x=96, count=2)
    assert np.all(np.abs(ev.imag) < 1e-9)
    rel = np.abs(ev.real - target[:2]) / np.abs(target[:2])
    # measured: 1.6e-4, 1.0e-5
    assert np.all(rel < 5e-4), (ev, target)


@pytest.mark.parametrize("key,mu_o,n_x", [("OBS_1X1", 3.0, 192), ("OBS_2X0", 2.0, 192), ("OBS_1X2", 4.0, 384)])
def test_other_plants_error_eigenvalues(key: str, mu_o: float, n_x: int) -> None:
    """lambda_1 of the error system against the target's; measured relative errors 1.2e-4 (1x1),
    5.3e-4 (2x0), ~5e-4 (1x2; its hyperbolic grid error is the largest: 3.5e-3 at n_x = 192)."""
    plant, d = _design(key, mu_o, 100)
    target = target_eigenvalues(plant, count=2) - mu_o
    ev = error_spectrum(plant, d.gains, n_x=n_x, count=2)
    assert abs(ev[0].imag) < 1e-9
    assert abs(ev[0].real - target[0]) / abs(target[0]) < 2e-3, (ev, target)
    # the next eigenvalue lies at or left of the target's second (or of the spurious transport modes)
    assert ev[1].real < target[0] - 1.0


@pytest.mark.parametrize("key", ["OBS_2X0_H1", "OBS_3X0_H1"])
def test_non_diagonal_G32_with_H1_couplings(key: str) -> None:
    """The issue's class: non-diagonal G_3^2 with H_1^1, H_1^3, H_1^4 (mu_o = mu_max + 2, alpha_o = -2).

    lambda_1 within 1e-3 (absolute) of alpha_o at N = 200.  Measured (this test's n_w = 24/48
    Richardson, n_x = 192): 2x0 -2.1e-3 -> -3.8e-4, 3x0 -2.0e-3 -> +1.2e-4 (before -> after the
    jump part of V was split off, ``docs/methods-observer.md`` section 7).  With the simulator's
    error removed (n_w = 96/192 Richardson, n_x = 1536) the error at N = 100, 200, 400 is
    2x0: -1.02e-3, -3.07e-4, -1.44e-4 (before: +3.1e-3, -2.0e-3, -1.9e-2, no convergence);
    3x0: +2.22e-4, +8.64e-5, +2.23e-5 (before: +5.4e-3, -2.0e-3 at N = 100, 200)."""
    plant = loads_plant(globals()[key])
    mu_o = float(np.round(mu_max(plant) + 2.0, 6))
    plant, d = _design(key, mu_o, 200)
    target = target_eigenvalues(plant, count=2) - mu_o
    ev = error_spectrum(plant, d.gains, n_x=192, count=2)
    assert abs(ev[0].imag) < 1e-9
    assert abs(ev[0].real - d.alpha_o) < 1e-3, (ev, target)
    # the second target eigenvalue is there, to the simulator's grid error (measured 7e-4, 2.2e-3)
    assert abs(ev[1] - target[1]) < 5e-3, (ev, target)


def test_alpha_o_refusals() -> None:
    """alpha_o >= 0 and plants outside Definition 2 are refused with the condition named."""
    from backstepping.plant import PlantError

    plant = load_plant(EXAMPLES + "paper-example-2.toml")
    with pytest.raises(PlantError, match="alpha_o"):
        design_observer(plant, mu_o=-10.0, n=50)
    with pytest.raises(PlantError, match="G1_1 != 0"):
        design_observer(load_plant(EXAMPLES + "paper-example-1.toml"), mu_o=6.0, n=50)


# ------------------------------------------------------------------------------ random plants
from .test_other_plants import _matrix, _num, _q, random_coefficients  # noqa: E402


@st.composite
def random_observer_plants(draw, n_plus: st.SearchStrategy[int], n_minus: st.SearchStrategy[int] | None = None):  # type: ignore[no-untyped-def]
    """A plant of the class in strict feedforward form: smooth coefficients with the orderings of
    Section II, small couplings in a random subset of every block an observer admits (H_1^1 ...
    H_1^5, H_2^1 ... H_2^3, H_3^1 ... H_3^3), an invertible G_3^2 of any sign pattern (diagonal
    entries of either sign, off-diagonal entries up to 0.5 above and below, condition number below
    20) and a mu_o with alpha_o in [-3, -1].  n_- in 1..4 unless ``n_minus`` is given."""
    m = draw(n_minus if n_minus is not None else st.integers(1, 4))
    p = draw(n_plus)
    n = m + p
    u, lines = random_coefficients(draw, m, p)
    G = np.array([[(1 if draw(st.booleans()) else -1) * u(0.6, 1.8) if i == j else u(-0.5, 0.5)
                   for j in range(m)] for i in range(m)])
    assume(np.linalg.cond(G) < 20.0)
    lines += ["[coupling]", f"G3_2 = {_matrix([[_num(x) for x in row] for row in G])}"]
    s = 0.6
    blocks = {
        "H1_1": (m, lambda: _q(f"{_num(u(-s, s))} + {_num(u(-s, s))}*z")),
        "H1_2": (p, lambda: _q(f"{_num(u(-s, s))}*(1 - z)")),
        "H1_3": (n, lambda: _q(f"{_num(u(-s, s))}*sin(pi*z)")),
        "H1_4": (n, lambda: _q(f"{_num(u(-s, s))}*exp({_num(u(-1, 1))}*(z - zeta))")),
        "H1_5": (n, lambda: _q(f"{_num(u(-s, s))}*cos(z + {_num(u(-1, 1))}*zeta)")),
        "H2_1": (m, lambda: _num(u(-s, s))),
        "H2_2": (p, lambda: _num(u(-s, s))),
        "H2_3": (n, lambda: _q(f"{_num(u(-s, s))}*(1 + zeta)")),
        "H3_1": (m, lambda: _num(u(-1.5, 1.5))),
        "H3_2": (p, lambda: _num(u(-s, s))),
        "H3_3": (n, lambda: _q(f"{_num(u(-s, s))}*zeta^2")),
    }
    for name, (cols, entry) in blocks.items():
        if cols and draw(st.booleans()):
            lines.append(f"{name} = {_matrix([[entry() for _ in range(cols)] for _ in range(m)])}")
    text = "\n".join(lines) + "\n"
    plant = loads_plant(text, path="<random>")
    mu_o = mu_max(plant) + u(1.0, 3.0)
    return text, plant, mu_o


#: kernel grid of the random plants and the bound on |ev - alpha_o| / |alpha_o| (n_w = 24/48
#: extrapolated, n_x = 192)
RANDOM_N = 80
RANDOM_TOL = 5e-3


def _check_random_observer(text: str, plant, mu_o: float) -> None:  # type: ignore[no-untyped-def]
    """n_- <= 3: the error system's rightmost eigenvalue is alpha_o (this test's own dense spectrum)
    and the design's check passes.  n_- = 4: the observer is not yet right on all of that part of
    the class (README limits, ``docs/methods-observer.md`` section 7: 4 of 11 random 4xp plants
    were 7e-3 ... 4e-2 off at N = 200), so there the property asserted is the one issue 9 puts first:
    never silently wrong -- a design that misses alpha_o by more than twice the tolerance fails its
    own verification, one within half of it passes."""
    d = design_observer(plant, mu_o=mu_o, n=RANDOM_N)
    ev = error_spectrum(plant, d.gains, n_x=192, count=2)
    rel = abs(ev[0] - d.alpha_o) / abs(d.alpha_o)
    print(f"n_- = {plant.n_minus}, n_+ = {plant.n_plus}: alpha_o {d.alpha_o:.4f}, rel. error {rel:.2e}, "
          f"next {ev[1].real:.3f}; {d.verification.summary()}")
    if rel > 2.0 * RANDOM_TOL:
        assert not d.verification.passed, text  # never a confident alpha_o for a design that misses it
    elif rel < 0.5 * RANDOM_TOL:
        assert d.verification.passed, text
    if plant.n_minus <= 3:
        assert abs(ev[0].imag) < 1e-9, text
        assert rel <= RANDOM_TOL, text
        assert ev[1].real < d.alpha_o - 0.3, text


#: the random plants of the suite: hypothesis draws (even with derandomize, even with @seed) came
#: out different in a clean clone than in this checkout, so CI ran plants nobody had measured; the
#: plants are drawn by ``backstepping.random_plants`` (numpy-seeded: the same everywhere) instead,
#: (seed, n_-, n_+) with every admissible block present with probability 1/2.  ``random_observer_plants``
#: stays for exploratory runs (``--hypothesis-seed``).  Measured at N = 80 (relative error of the
#: design's own check): 1000 7.5e-5 (1x2), 1013 5.8e-4 (1x3), 1004 2.2e-3 (3x0); this test's dense spectrum: 7.3e-5, 5.7e-4, 8.1e-4, 2.2e-4 (1019, 2x0), 3.1e-4 (1006, 3x1)
OBSERVER_SAMPLE = [1000, 1013, 1004, 1019, 1006]


@pytest.mark.parametrize("seed_", OBSERVER_SAMPLE, ids=[f"seed{s}" for s in OBSERVER_SAMPLE])
def test_random_plants_error_eigenvalue_is_alpha_o(seed_: int) -> None:
    from backstepping.random_plants import random_plant

    rp = random_plant(seed_, form="feedforward")
    _check_random_observer(rp.text, rp.plant, rp.mu)


#: a 2x0 plant (H_1^1, H_1^5, H_2^1, H_3^3, G_3^2 with a negative diagonal) that a clean-clone CI
#: run drew: its error system is unstable (rightmost eigenvalue +2.32 -+ 5.07j at N = 80,
#: +1.16 -+ 13.7j at N = 200, against alpha_o = -1.544; +4.7 -+ 13.3j with the code of the start of
#: 2026-12-22, before the self-check existed: silently wrong then).  Open (README limits): the check
#: must flag it, and "is right" is a strict xfail.
OBS_2X0_UNSTABLE = """
[parabolic]
theta = ["0.8*(1 + 0.024*sin(1.867*z + 0.4851))", "0.431593*(1 + -0.01536*sin(3.328*z + 2.2743))"]
F = [["2.275 + -0.167*cos(pi*z)", "-0.5832 + -0.337*cos(pi*z)"], ["-0.1032 + -0.416*cos(pi*z)", "2.263 + 0.144*cos(pi*z)"]]
Q0 = [0.223, 0.1975]
[hyperbolic]
lambda = ["6*(1 + -0.09672*cos(2.384*z))", "3.74813*(1 + -0.11976*cos(1.392*z))"]
A = [["0", "-0.2784 + -0.3696*z"], ["-0.582 + -0.1624*z", "0"]]
[coupling]
G3_2 = [[-1.3116, 0.211], [-0.176, -1.3728]]
H1_1 = [["-0.042 + -0.3252*z", "-0.4944 + -0.4884*z"], ["-0.2724 + -0.1416*z", "0.2976 + -0.0036*z"]]
H1_5 = [["-0.366*cos(z + 0.31*zeta)", "-0.5244*cos(z + -0.522*zeta)"], ["-0.504*cos(z + -0.344*zeta)", "-0.24*cos(z + -0.958*zeta)"]]
H2_1 = [[0.0456, 0.384], [-0.0216, 0.3468]]
H3_3 = [["-0.2412*zeta^2", "-0.6*zeta^2"], ["-0.5604*zeta^2", "-0.588*zeta^2"]]
"""


def _unstable_2x0():  # type: ignore[no-untyped-def]
    from backstepping.design.target import mu_max

    plant = loads_plant(OBS_2X0_UNSTABLE, path="<2x0 unstable>")
    return plant, mu_max(plant) + 1.544


def test_a_wrong_observer_is_flagged_by_its_own_check() -> None:
    plant, mu_o = _unstable_2x0()
    d = design_observer(plant, mu_o=mu_o, n=80, refine=0)
    v = d.verification
    assert not v.passed and v.rightmost[0].real > 0.0, v.summary()
    # the likely cause is named: its cascade kernel's weakly singular term (growth 13.7 measured)
    assert float(np.max(d.Q.singular_growth)) > 13.0
    assert "ill-conditioned: the (1 - zeta)^(-1/2) term of (app:k2o)" in v.summary()


@pytest.mark.xfail(strict=True, reason="open (issue 9): the observer of this 2x0 plant gives an unstable error system "
                   "(its cascade kernel amplifies by exp(13.7): docs/methods-observer.md section 8)")
def test_observer_of_the_unstable_2x0_plant_is_right() -> None:
    plant, mu_o = _unstable_2x0()
    assert design_observer(plant, mu_o=mu_o, n=80, refine=0).verification.passed


def _scalar_plant(g32: float, h33: float):  # type: ignore[no-untyped-def]
    """n_- = 1, n_+ = 0 with w'(1) in x(1) (G_3^2) and int x in w(1) (H_3^3): the smallest
    plant of the ill-conditioned observers (docs/methods-observer.md section 8)."""
    plant = loads_plant(f"""
[parabolic]
theta = ["0.8*(1 + 0.024*sin(1.867*z + 0.4851))"]
F = [["2.275 + -0.167*cos(pi*z)"]]
Q0 = [0.223]
[hyperbolic]
lambda = ["6*(1 + -0.09672*cos(2.384*z))"]
A = [["0"]]
[coupling]
G3_2 = [[{g32}]]
H3_3 = [["{h33}*zeta^2"]]
""", path="<1x0>")
    return plant, mu_max(plant) + 1.544


def test_scalar_observer_gains_grow_like_the_weakly_singular_cascade_term() -> None:
    """Where the (1 - zeta)^{-1/2} term of Gamma-bar_0 (app:k2o) has the growing sign, the
    cascade trace (and the gains) grow like exp(g), g = ``Q.singular_growth`` (the exact law of
    ``tests/kernels/test_cascade.py``): measured d ln max|v| / dg = 1.08, 1.07 for
    H_3^3 = -0.8, -1.0, -1.2 zeta^2 (max|L| 1.4e3, 8.2e5, 1.7e9 at N = 50); with H_3^3 of the
    other sign g = 0 and the trace stays of order one.  The gains are what the paper's kernels
    are: they converge in N, and no grid verifies the largest of them in floating point."""
    logs, growth = [], []
    for h in (-0.8, -1.0, -1.2):
        plant, mu = _scalar_plant(-1.3116, h)
        d = design_observer(plant, mu_o=mu, n=100, refine=0, verify=False)
        growth.append(float(d.Q.singular_growth[0]))
        logs.append(float(np.log(np.max(np.abs(d.Q.mirror.v)))))
    slopes = np.diff(logs) / np.diff(growth)
    assert np.all((slopes > 0.9) & (slopes < 1.3)), (logs, growth)
    assert logs[-1] > 15.0
    for h in (0.8, 1.0, 1.2):
        plant, mu = _scalar_plant(-1.3116, h)
        d = design_observer(plant, mu_o=mu, n=100, refine=0, verify=False)
        assert float(d.Q.singular_growth[0]) == 0.0
        assert np.log(np.max(np.abs(d.Q.mirror.v))) < 2.0


def test_scalar_observer_with_large_gains_verifies_under_refinement() -> None:
    """H_3^3 = 2 zeta^2 (the bounded sign, but a singular coefficient of -25.6): max|L| = 334,
    converged in N; the error system's lambda_1 is hypersensitive to the gains near the sensor end
    (their z^{-1/2} part).  With L graded only over max(4h, 0.02) above z = 0 and its steps it
    converged pre-asymptotically (relative errors 1.09e-2, 6.66e-3, 3.62e-3, 1.25e-3, 6.3e-4 at
    N = 50 ... 800; order 0.6 over 100..400); with the sqrt grading over [b, b + 1/4]
    (``observer._sqrt_offsets``) 4.76e-3, 2.14e-3, 7.34e-4, 1.95e-4 at N = 50 ... 400 (order 1.73
    over 100..400, measured)."""
    plant, mu = _scalar_plant(-1.3116, 2.0)
    errs, sizes = [], []
    ns = (100, 200, 400)
    for n in ns:
        d = design_observer(plant, mu_o=mu, n=n, refine=0)
        errs.append(d.verification.relative_error)
        sizes.append(float(np.nanmax(np.abs(d.gains.L.values))))
    order = -np.polyfit(np.log(ns), np.log(errs), 1)[0]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 4e-4, errs
    assert order > 1.5, (order, errs)
    assert abs(sizes[2] - sizes[1]) < 1e-3 * sizes[2] and sizes[2] > 300.0


def test_observer_gains_are_finite_where_a_jump_level_meets_a_singular_point() -> None:
    """Regression (issue 9): a 4x2 plant (random seed 1020) whose jump level of K-bar and an interior
    singular point b = 0.4692 of ^-L~ coincide up to rounding; the quadrature piece between them put
    its nodes onto b and L was NaN at z = 0.8569 ("Factor is exactly singular" in the error system).
    Now finite, and the error system verifies (measured 4.7e-3 at N = 80, 9.4e-4 at N = 200)."""
    from backstepping.random_plants import random_plant

    rp = random_plant(1020, form="feedforward")
    assert (rp.plant.n_minus, rp.plant.n_plus) == (4, 2)
    d = design_observer(rp.plant, mu_o=rp.mu, n=80)
    for g in (d.gains.L_w, d.gains.L):
        assert np.all(np.isfinite(g.values))
    assert d.verification.passed, d.verification.summary()


#: n_- = 4 observers from ``backstepping.random_plants`` (N = 80): seed 1018 (4x2, H_1^1, H_2^2,
#: H_3^1) is right (measured 9.6e-5); seed 1031 (4x2, H_1^1, H_2^2, H_2^3, H_3^3) belongs to the part
#: of the class the observer does not get right yet (measured 1.2e-1 at N = 80, 4.2e-2 at N = 200:
#: README limits) and must be flagged by its own verification, never reported as achieving alpha_o
N_MINUS_4 = [(1018, True), (1031, False)]


@pytest.mark.parametrize("seed_, right", N_MINUS_4, ids=[f"seed{s}" for s, _ in N_MINUS_4])
def test_n_minus_4_observers_verify_or_are_flagged(seed_: int, right: bool) -> None:
    from backstepping.random_plants import random_plant

    rp = random_plant(seed_, form="feedforward")
    assert rp.plant.n_minus == 4 and rp.plant.strict_feedforward().holds
    v = design_observer(rp.plant, mu_o=rp.mu, n=RANDOM_N, refine=0).verification  # this grid, not a refined one
    print(rp.label, v.summary())
    if right:
        assert v.passed, v.summary()
    else:
        assert not v.passed and v.relative_error > 10 * v.tolerance, v.summary()


@pytest.mark.xfail(strict=True, reason="ill-conditioned by the paper's construction: seed 1031's cascade kernel "
                   "amplifies by exp(6.0) (docs/methods-observer.md sections 8, 9): 1.7e-2 at N = 200, 7.3e-3 at "
                   "N = 400, verifies at N = 800 (1.2e-3; refine=2, benchmarks/random_plants.py)")
def test_n_minus_4_observer_with_integral_boundary_couplings_is_right() -> None:
    from backstepping.random_plants import random_plant

    rp = random_plant(1031, form="feedforward")
    assert design_observer(rp.plant, mu_o=rp.mu, n=200, refine=0).verification.passed


def test_a_design_that_fails_its_check_is_refined() -> None:
    """Example 2's observer at N = 12 misses alpha_o by 1.6e-2 (measured); the design redoes itself on
    N = 24 (4.3e-3: passes) and records the grid it tried first."""
    plant = load_plant(Path(__file__).resolve().parents[2] / "examples" / "paper-example-2.toml")
    d = design_observer(plant, mu_o=6.0, n=12, refine=1)
    v = d.verification
    assert d.kernels.n == 24 and v.kernel_grid == 24 and v.passed, v.summary()
    assert len(d.refinements) == 1 and d.refinements[0][0] == 12 and d.refinements[0][1] > v.tolerance
    assert d.refinements == v.refinements and "refined to N = 24" in v.summary()
    assert v.as_json()["refinements"] == [[12, d.refinements[0][1]]]
    once = design_observer(plant, mu_o=6.0, n=12, refine=0)
    assert once.kernels.n == 12 and not once.verification.passed and once.refinements == ()


def test_column_integral_from_grid_samples_equals_the_rules() -> None:
    """The Fredholm coupling's column integrals int_zeta^1 H_1^5(z, s) K-bar_-(s, zeta) ds from the
    kernel's grid samples (cubic in s, one matrix product) equal the Gauss rules at the kernel's own
    values to O(h^4): measured 4.2e-9 and 2.8e-10 relative at N = 40 and 80 (random seed 1017,
    order 3.9), and the couplings' F to 5e-12 at N = 120."""
    from backstepping.design.observer import observer_kernels
    from backstepping.random_plants import random_plant

    rp = random_plant(1017, form="feedforward")
    assert rp.plant.has("H1_5")
    k = observer_kernels(rp.plant, mu_o=rp.mu, n=40)
    z = k.grid
    rules = k.column_rules
    H = rp.plant.block("H1_5")
    exact = rules.integrate(np.asarray(H(z[:, None], rules.s[None, :]), dtype=float), z.size)
    Zg, Sg = np.meshgrid(z, z, indexing="ij")
    grid = rules.integrate_grid(H(Zg, Sg))
    assert np.max(np.abs(grid - exact)) < 2e-8 * np.max(np.abs(exact))
