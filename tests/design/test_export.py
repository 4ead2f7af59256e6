"""The design file carries the gains exactly (design layout 2, ``docs/design-file.md``).

Every gain read back from a design file (k_w, k_x, L_w, L, L_0, L_1) is the gain the design
computed: equal at 10^4 random points and on both sides of every jump, with the same singular
terms, and the closed loop (the observer's error system) built from the file has the same
eigenvalues as the one built from the gains in memory.  Checked on example 1, example 2 (state
feedback and observer), a 2x2 plant with G_1^3 and G_2^1 whose k_x jumps (the case of issue 10:
with the gains on the common grid only its closed loop lost 1.6 %), a plant whose k_x has an
interior singular point (H_3^1 with an entry above the diagonal) and an observer whose L has one
(a non-diagonal G_3^2).  The designs are made on coarse grids without their own verification:
what is tested is the file, not the design.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.linalg as sla

from backstepping.design.export import (
    feedback_gains_from_file,
    gain_jumps,
    gains_from_design,
    observer_gains,
    observer_gains_from_file,
    observer_variables,
    state_feedback_gains,
    state_feedback_variables,
)
from backstepping.design.observer import design_observer
from backstepping.design.state_feedback import design_state_feedback
from backstepping.plantfile import load_plant, loads_plant
from backstepping.results import DESIGN_LAYOUT, read_design, write_design
from backstepping.simulate.feedback import GainFunction, close_loop, feedback_matrix
from backstepping.simulate.observer import ObserverGains, observer_error_system
from backstepping.simulate.system import discretise

from .test_other_plants import PLANT_2X1_UPPER

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

#: n_- = n_+ = 2 with a local coupling G_1^3 and G_2^1: k_x jumps at zeta = 0.619 and 0.975
PLANT_2X2_JUMPS = """
name = "n_- = 2, n_+ = 2, local coupling G1_3 and G2_1"
[parabolic]
theta = ["1.2 + 0.2*z", "0.7 + 0.1*sin(pi*z)"]
F = [["1", "0.5*exp(-z)"], ["0.3*z", "0.5"]]
Q0 = [0.5, 1]
[hyperbolic]
lambda = ["3 + z", "2 + z/2", "-2 - z/2", "-4 + z/2"]
A = [["0", "0.5", "0", "0.2*z"], ["0.3", "0", "0", "0"], ["0", "0.4", "0", "0"], ["-0.2", "0", "0.5", "0"]]
Qplus = [[1, 0], [0.5, 1]]
Qminus = [[0.5, 0], [0, -0.5]]
[coupling]
H3_1 = [[1, 0], [0, 1]]
G1_3 = [["0.5", "0"], ["0", "z"], ["1", "0.5"], ["0", "-1"]]
G2_1 = [[1, 0.5], [0, 1]]
[initial]
w = ["cos(pi*z/2)", "1 - z^2"]
x = ["sin(pi*z)", "z", "z*(1 - z)", "1"]
"""

#: n_- = 2, n_+ = 0 with a non-diagonal G_3^2: L has an interior singular point
PLANT_NONDIAGONAL_G32 = """
name = "observer: n_- = 2, n_+ = 0, non-diagonal G3_2"
[parabolic]
theta = ["1.5 + 0.3*z^2", "0.8 - 0.2*sin(pi*z)"]
F = [["1 + z", "0.5*cos(pi*z)"], ["exp(-z)", "2 - z^2"]]
Q0 = [0.5, -0.4]
[hyperbolic]
lambda = ["4 + cos(z)", "2 + z/2"]
A = [["0", "1 + z"], ["-0.5*exp(z)", "0"]]
[coupling]
H3_1 = [[1, 0], [-0.5, 1.5]]
G3_2 = [[1, 0], [0.5, 2]]
"""

#: kernel grid of the designs here (coarse: the file is tested, not the design)
N = 40


@dataclass(frozen=True)
class Case:
    plant: str  # an example's file name or a plant text
    mu_c: float | None
    mu_o: float | None


CASES = {
    "example1": Case("paper-example-1.toml", 3.0, None),
    "example2": Case("paper-example-2.toml", 3.0, 6.0),
    "2x2-jumps": Case(PLANT_2X2_JUMPS, 2.0, None),
    "2x1-interior-singular": Case(PLANT_2X1_UPPER, 3.0, None),
    "observer-interior-singular": Case(PLANT_NONDIAGONAL_G32, None, 2.0),
}


def _plant(case: Case) -> Any:
    return load_plant(EXAMPLES / case.plant) if case.plant.endswith(".toml") else loads_plant(case.plant)


@lru_cache(maxsize=None)
def _designs(name: str) -> tuple[Any, Any, Any]:
    case = CASES[name]
    plant = _plant(case)
    sf = design_state_feedback(plant, mu_c=case.mu_c, n=N, verify=False) if case.mu_c is not None else None
    obs = design_observer(plant, mu_o=case.mu_o, n=N, verify=False) if case.mu_o is not None else None
    return plant, sf, obs


def write_design_file(path: Path, sf: Any, obs: Any) -> None:
    """The design file as ``backstepping design`` writes it."""
    variables: dict[str, Any] = {}
    gains: dict[str, Any] = {}
    grid = None
    if sf is not None:
        variables.update(state_feedback_variables(sf))
        gains.update(state_feedback_gains(sf))
        grid = sf.kernels.grid
    if obs is not None:
        variables.update(observer_variables(obs))
        gains.update(observer_gains(obs.gains))
        grid = obs.kernels.grid
    write_design(path, z=grid, variables=variables, attrs={"plant": "text"}, gains=gains)


def full_L(gains: ObserverGains, z: np.ndarray) -> np.ndarray:
    """L(z) with its singular terms: the bounded part + L_singular z^{-1/2} + c_k (z - b_k)^{-1/2} [z > b_k]."""
    out = gains.L(z)
    terms = ([(0.0, gains.L_singular)] if gains.L_singular is not None else []) + list(gains.L_singular_points)
    for b, c in terms:
        with np.errstate(divide="ignore"):
            live = z > b
            out = out + c * np.where(live, np.abs(z - np.where(live, b, b - 1.0)) ** -0.5, 0.0)[:, None, None]
    return out


def _probe_points(gain: GainFunction, rng: np.random.Generator) -> np.ndarray:
    """10^4 random points in [0, 1], both sides of every jump (the abscissae a rounding error apart)
    and points 1e-9 either side of each jump."""
    jumps = np.asarray(gain_jumps(gain))
    sides = np.concatenate([jumps, np.nextafter(jumps, 2.0), jumps - 1e-9, jumps + 1e-9])
    return np.concatenate([rng.uniform(0.0, 1.0, 10_000), sides, [0.0, 1.0]])


def _rightmost(M: Any, A: Any, count: int = 6) -> np.ndarray:
    """The ``count`` rightmost finite eigenvalues of the pencil (A, M) (dense: small grids)."""
    w = sla.eigvals(A.toarray(), M.toarray())
    w = w[np.isfinite(w)]
    return w[np.lexsort((w.imag, -w.real))][:count]


def _assert_same(a: np.ndarray, b: np.ndarray, what: str) -> None:
    scale = max(1.0, float(np.max(np.abs(a))))
    err = float(np.max(np.abs(a - b)))
    assert err <= 1e-12 * scale, f"{what}: the file's gain differs by {err:.3e}"


@pytest.mark.parametrize("name", list(CASES))
def test_gains_read_back_are_the_designs(name: str, tmp_path: Path, rng: np.random.Generator) -> None:
    plant, sf, obs = _designs(name)
    path = tmp_path / "design.nc"
    write_design_file(path, sf, obs)
    d = read_design(path)
    assert d.layout == DESIGN_LAYOUT
    if sf is not None:
        k_w, k_x = feedback_gains_from_file(d)
        for label, mine, back in (("k_w", sf.k_w, k_w), ("k_x", sf.k_x, k_x)):
            s = _probe_points(mine, rng)
            _assert_same(mine(s), back(s), label)
            np.testing.assert_array_equal(back.zeta, mine.zeta)
            assert [b for b, _ in back.terms()] == [b for b, _ in mine.terms()]
            for (_, c0), (_, c1) in zip(mine.terms(), back.terms(), strict=True):
                np.testing.assert_array_equal(c0, c1)
        if name == "2x2-jumps":
            assert len(gain_jumps(sf.k_x)) == 2
        if name == "2x1-interior-singular":
            assert len(k_x.singular_points) == 1 and 0.0 < k_x.singular_points[0][0] < 1.0
        disc = discretise(plant, n_w=16, n_x=48)
        e_mem = _rightmost(*close_loop(disc, feedback_matrix(disc, k_w=sf.k_w, k_x=sf.k_x)))
        e_file = _rightmost(*close_loop(disc, feedback_matrix(disc, k_w=k_w, k_x=k_x)))
        assert np.max(np.abs(e_file - e_mem)) <= 1e-8 * np.max(np.abs(e_mem))
    if obs is not None:
        back = observer_gains_from_file(d)
        mine = obs.gains
        s = _probe_points(mine.L, rng)
        _assert_same(mine.L_w(s), back.L_w(s), "L_w")
        _assert_same(full_L(mine, s), full_L(back, s), "L")
        np.testing.assert_array_equal(back.L_0, mine.L_0)
        np.testing.assert_array_equal(back.L_1, mine.L_1)
        assert (back.L_singular is None) == (mine.L_singular is None)
        if mine.L_singular is not None:
            np.testing.assert_array_equal(back.L_singular, mine.L_singular)
        assert [b for b, _ in back.L_singular_points] == [b for b, _ in mine.L_singular_points]
        if name == "observer-interior-singular":
            assert len(back.L_singular_points) == 1
        disc = discretise(plant, n_w=16, n_x=48)
        e_mem = _rightmost(*observer_error_system(disc, mine))
        e_file = _rightmost(*observer_error_system(disc, back))
        assert np.max(np.abs(e_file - e_mem)) <= 1e-8 * np.max(np.abs(e_mem))


@pytest.mark.parametrize("name", ["2x2-jumps", "example2"])
def test_the_stored_gain_evaluates_as_documented(name: str, rng: np.random.Generator) -> None:
    """DesignGain(s), the formula of docs/design-file.md (linear interpolation of the values plus
    the singular terms), is the design's gain: k_x and L with their singular terms."""
    _, sf, obs = _designs(name)
    stored = state_feedback_gains(sf)
    s = _probe_points(sf.k_x, rng)
    _assert_same(sf.k_x(s), stored["k_x"](s), "k_x")
    if obs is not None:
        L = observer_gains(obs.gains)["L"]
        assert L.term_at.tolist() == [0.0] and L.term_side.tolist() == [1]
        s = _probe_points(obs.gains.L, rng)
        _assert_same(full_L(obs.gains, s), L(s), "L")


def test_the_grid_samples_alone_lose_the_jumps_of_k_x(tmp_path: Path) -> None:
    """What issue 10 found: read from the grid samples only (a file of layout 1), the 2x2 plant's k_x
    loses its jumps and the closed loop moves (relative shift of the rightmost eigenvalue measured
    9.0e-4 here at N = 40, n_w = 16, n_x = 48); read exactly it does not move at all."""
    plant, sf, _ = _designs("2x2-jumps")
    path = tmp_path / "design.nc"
    write_design_file(path, sf, None)
    d = read_design(path)
    _, kx_grid = gains_from_design(d.z, d["k_w"], d["k_x"], d["k_x_singular"])
    _, kx_exact = feedback_gains_from_file(d)
    disc = discretise(plant, n_w=16, n_x=48)
    e_mem = _rightmost(*close_loop(disc, feedback_matrix(disc, k_w=sf.k_w, k_x=sf.k_x)), count=1)
    e_grid = _rightmost(*close_loop(disc, feedback_matrix(disc, k_w=sf.k_w, k_x=kx_grid)), count=1)
    e_exact = _rightmost(*close_loop(disc, feedback_matrix(disc, k_w=sf.k_w, k_x=kx_exact)), count=1)
    shift = abs(e_grid[0] - e_mem[0]) / abs(e_mem[0])
    print(f"rightmost eigenvalue: memory {e_mem[0]:.6f}, grid samples {e_grid[0]:.6f} (relative {shift:.2e}), "
          f"exact {e_exact[0]:.6f}")
    assert shift > 1e-4
    assert e_exact[0] == e_mem[0]


# ------------------------------------------------------------------------------------ MATLAB
# The README's MATLAB functions gain_at and gain_integral, line by line in numpy (MATLAB's interp1
# on a matrix interpolates each column; unique sorts): what a MATLAB user computes from the .mat file.
_G2 = np.array([-1.0, 1.0]) / np.sqrt(3.0)


def _mat_interp(a: np.ndarray, V: np.ndarray, p: np.ndarray) -> np.ndarray:
    """interp1(a, V, p) for V (K x cols): (numel(p) x cols)."""
    return np.stack([np.interp(p, a, V[:, k]) for k in range(V.shape[1])], axis=1)


def matlab_gain_at(d: dict[str, Any], G: str, s: np.ndarray) -> np.ndarray:
    a = d[f"{G}_abscissa"].ravel()
    V = d[f"{G}_values"]
    K, r, c = V.shape
    v = _mat_interp(a, V.reshape(K, r * c, order="F"), s).reshape(s.size, r, c, order="F")
    b, side, C = d[f"{G}_term_at"].ravel(), d[f"{G}_term_side"].ravel(), d[f"{G}_term_coefficient"]
    for k in range(b.size):
        t = np.zeros(s.size)
        live = side[k] * (s - b[k]) > 0
        t[live] = np.abs(s[live] - b[k]) ** -0.5
        v = v + t[:, None, None] * C[k].reshape(1, r, c)
    return v


def matlab_gain_integral(d: dict[str, Any], G: str, zs: np.ndarray, X: np.ndarray) -> np.ndarray:
    a = d[f"{G}_abscissa"].ravel()
    V = d[f"{G}_values"]
    K, r, c = V.shape
    br = np.unique(np.concatenate([a, zs]))
    m, h = (br[:-1] + br[1:]) / 2, np.diff(br) / 2
    p = (m[:, None] + h[:, None] * _G2[None, :]).ravel(order="F")
    w = np.concatenate([h, h])
    Gp = _mat_interp(a, V.reshape(K, r * c, order="F"), p).reshape(p.size, r, c, order="F")
    Xp = _mat_interp(zs, X, p)
    I = np.zeros(r)
    for j in range(c):
        I = I + Gp[:, :, j].T @ (w * Xp[:, j])
    b, side, C = d[f"{G}_term_at"].ravel(), d[f"{G}_term_side"].ravel(), d[f"{G}_term_coefficient"]
    for k in range(b.size):
        if side[k] < 0:
            e = np.unique(np.concatenate([[0.0], zs[zs < b[k]], [b[k]]]))
        else:
            e = np.unique(np.concatenate([[b[k]], zs[zs > b[k]], [1.0]]))
        tt = np.sort(np.sqrt(np.abs(e - b[k])))
        tm, th = (tt[:-1] + tt[1:]) / 2, np.diff(tt) / 2
        t = (tm[:, None] + th[:, None] * _G2[None, :]).ravel(order="F")
        Xt = _mat_interp(zs, X, b[k] + side[k] * t**2)
        I = I + C[k].reshape(r, c) @ (Xt.T @ (2 * np.concatenate([th, th])))
    return I


def sample_state(disc: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth test state on the grids of ``disc``: W (nodes x n_-), X (nodes x n) and the
    simulator's state vector."""
    zw, zx = disc.grid_w.nodes, disc.grid_x.nodes
    W = np.stack([np.cos((i + 1) * np.pi * zw / 2) + 0.3 * zw for i in range(disc.m)], axis=1)
    X = np.stack([np.sin((j + 1) * np.pi * zx) + 0.1 * j * zx for j in range(disc.n)], axis=1)
    state = np.zeros(disc.size)
    for i in range(disc.m):
        state[disc.w_index(i)] = W[:, i]
    for j in range(disc.n):
        state[disc.x_index(j)] = X[:, j]
    return W, X, state


@pytest.mark.parametrize("name", ["2x1-interior-singular", "example2", "observer-interior-singular"])
def test_the_matlab_file_reproduces_u(name: str, tmp_path: Path, rng: np.random.Generator) -> None:
    """The .mat file (scipy.io.loadmat) and the README's MATLAB recipe give the feedback integrals
    int k_w w + int k_x x of the design's gains for a test state to 1e-12 (the simulator's exact
    product integration on the same P1 state), and L with its singular terms as in memory."""
    import scipy.io

    from backstepping.design.export import mat_contents
    from backstepping.results import write_mat

    plant, sf, obs = _designs(name)
    path = tmp_path / "design.nc"
    write_design_file(path, sf, obs)
    write_mat(tmp_path / "design.mat", mat_contents(read_design(path)))
    d = scipy.io.loadmat(tmp_path / "design.mat")
    assert int(d["design_layout"][0, 0]) == DESIGN_LAYOUT and str(d["plant"][0]) == "text"
    disc = discretise(plant, n_w=24, n_x=96)
    if sf is not None:
        W, X, state = sample_state(disc)
        mine = feedback_matrix(disc, k_w=sf.k_w, k_x=sf.k_x) @ state
        theirs = (matlab_gain_integral(d, "k_w", disc.grid_w.nodes, W)
                  + matlab_gain_integral(d, "k_x", disc.grid_x.nodes, X))
        assert np.max(np.abs(theirs - mine)) <= 1e-12 * np.max(np.abs(mine))
        s = rng.uniform(0.0, 1.0, 1000)
        _assert_same(sf.k_x(s), matlab_gain_at(d, "k_x", s), "k_x (MATLAB)")
    if obs is not None:
        s = rng.uniform(0.0, 1.0, 1000)
        _assert_same(full_L(obs.gains, s), matlab_gain_at(d, "L", s), "L (MATLAB)")
        np.testing.assert_array_equal(d["L_1"], obs.gains.L_1)
