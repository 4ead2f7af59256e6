"""Grid convergence of the closed-loop norm trajectory of example 1 under the state feedback.

The state feedback (sff1), (sfb2) of example 1 (mu_c = 3) is designed once on a fixed kernel grid
(n = 200) and simulated over t in [0, 2] on four simulation grids (n_w, n_x) = (16, 64),
(32, 128), (64, 256), (128, 512), each with a time step that halves with the grid
(dt = 0.005 / 3, ..., 0.005 / 24: 0.85 of the CFL step h_x / max|lambda|, so that the step does
not change irregularly with the rounding of the default rule).  With the design fixed, the
differences between the runs are the simulation error alone (P1 FEM for w, third-order upwind
for x, SDIRK2 in time: second order for smooth solutions).  The closed-loop norm
||(w, x)(t)|| = (||w||_w^2 + ||x||^2)^{1/2} of Theorem 1 is compared on the 401 common output
times; the observed order p is the log-log slope of the three consecutive differences
d_k = max_t |norm_k(t) - norm_{k+1}(t)| (Richardson: d_k ~ C h_k^p), and the finest run's error
is estimated as d_3 / (2^p - 1).

The initial data are inconsistent with the closed loop's actuated boundary condition
(docs/errata.md E3): x_-(1, 0+) = int k_w w_0 + int k_x x_0 = (-0.034, -0.182) while x_0(1) = 0,
so a jump enters at z = 1, crosses x_- (until D_- = 0.367 for the slower x_2) and, reflected at
z = 0 through Q_+, x_+ (until D = 0.634).  The upwind scheme smears it; in L2 the smear would
allow orders < 1, but the *norm* feels the smear only through its L2 mass defect, and at these
jumps and grids the trajectory still converges at about second order.  Measured (2026-12-18):

==========================================  ========  ========  ========  =====
max |norm_k - norm_{k+1}| over              (16,64)-  (32,128)- (64,256)- order
                                            (32,128)  (64,256)  (128,512)
==========================================  ========  ========  ========  =====
[0, 2] (raw, the whole trajectory)          5.11e-3   9.67e-4   2.81e-4   2.09
[0, 2] relative to norm(t)                  9.26e-3   2.23e-3   6.64e-4   1.90
D_- <= t < D (the jump crosses x_+)         3.62e-3   9.40e-4   2.81e-4   1.84
t >= D (the jump has left), relative        2.24e-3   5.60e-4   1.40e-4   2.00
t >= D, absolute                            2.46e-4   6.15e-5   1.54e-5   2.00
fitted decay rate on [D + 0.5, 2]           2.37e-3   5.91e-4   1.47e-4   2.00
==========================================  ========  ========  ========  =====

While the jump is inside (t < D) the consecutive ratios decline (3.85, 3.35 in the x_+ window:
local orders 1.9, 1.7): the smear's lower-order contribution gains weight as the smooth O(h^2)
error shrinks; the asserted order there (1.6) allows that trend, the window after the jump has
left (t >= D) is asserted at second order.  (The fitted rate, -5.3038, differs from
alpha_c = -5.3193 because on [1.13, 2] the second target mode, -8.39, still contributes a few
per cent; it converges in the grid at second order all the same.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backstepping import Plant
from backstepping.analysis import fit_rate
from backstepping.design.state_feedback import design_state_feedback
from backstepping.simulate import SimulationOptions, simulate_state_feedback

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
MU_C = 3.0
KERNEL_N = 200
T_END = 2.0
N_OUT = 401
#: (n_w, n_x, output interval / dt): h_w, h_x and dt halve from one grid to the next
GRIDS = ((16, 64, 3), (32, 128, 6), (64, 256, 12), (128, 512, 24))
H = np.array([1.0 / g[1] for g in GRIDS])


@pytest.fixture(scope="module")
def example1() -> Plant:
    return Plant.from_toml(EXAMPLES / "paper-example-1.toml")


@pytest.fixture(scope="module")
def norms(example1: Plant) -> tuple[np.ndarray, np.ndarray]:
    """(t, norm(t) per grid: (len(GRIDS), N_OUT))."""
    d = design_state_feedback(example1, mu_c=MU_C, n=KERNEL_N)
    out, t = [], None
    for n_w, n_x, k in GRIDS:
        dt = (T_END / (N_OUT - 1)) / k
        assert dt * 8.0 <= 1.0 / n_x  # below the CFL step (max |lambda| = 8)
        res = simulate_state_feedback(example1, k_w=d.k_w, k_x=d.k_x, t_end=T_END,
                                      options=SimulationOptions(n_w=n_w, n_x=n_x, n_out=N_OUT, dt=dt))
        assert res.steps == (N_OUT - 1) * k and np.all(np.isfinite(res.norm))
        if t is not None:
            np.testing.assert_array_equal(res.t, t)
        t = res.t
        out.append(res.norm)
    return t, np.array(out)


def consecutive(values: np.ndarray, mask: np.ndarray, *, relative: bool = False) -> list[float]:
    """max over the masked times of |v_k - v_{k+1}| (relative: divided by v_{k+1})."""
    d = np.abs(values[:-1] - values[1:])
    if relative:
        d = d / values[1:]
    return [float(x) for x in d[:, mask].max(axis=1)]


def order(errs: list[float]) -> float:
    return float(np.polyfit(np.log(H[: len(errs)]), np.log(errs), 1)[0])


def _report(label: str, errs: list[float]) -> float:
    p = order(errs)
    print(f"{label}: " + ", ".join(f"{e:.3e}" for e in errs) + f", observed order {p:.2f}")
    return p


def test_norm_trajectory_raw_order_over_the_whole_run(norms) -> None:  # type: ignore[no-untyped-def]
    """The whole trajectory t in [0, 2], jump phase included (Theorem 1's norm)."""
    t, N = norms
    every = np.ones(t.size, dtype=bool)
    raw = consecutive(N, every)
    rel = consecutive(N, every, relative=True)
    p_raw, p_rel = _report("max_t |norm_k - norm_k+1|", raw), _report("max_t relative", rel)
    # measured 5.11e-3, 9.67e-4, 2.81e-4 (2.09) and 9.26e-3, 2.23e-3, 6.64e-4 (1.90)
    assert raw[0] > raw[1] > raw[2] and rel[0] > rel[1] > rel[2]
    assert p_raw >= 1.8 and p_rel >= 1.7
    assert raw[-1] < 4e-4 and rel[-1] < 1e-3
    # the finest run's estimated error: below 1e-4 of the initial norm 1.586
    assert raw[-1] / (2.0**p_raw - 1.0) < 1e-4 * N[-1, 0]


def test_norm_trajectory_while_the_jump_crosses_x_plus(example1: Plant, norms) -> None:  # type: ignore[no-untyped-def]
    """D_- <= t < D: the jump launched at z = 1 (E3) has left x_- and crosses x_+."""
    t, N = norms
    window = (t >= example1.D_minus) & (t < example1.D_minus + example1.D_plus)
    errs = consecutive(N, window)
    p = _report("max_{D_- <= t < D} |norm_k - norm_k+1|", errs)
    # measured 3.62e-3, 9.40e-4, 2.81e-4 (1.84; consecutive ratios 3.85, 3.35)
    assert errs[0] > errs[1] > errs[2]
    assert p >= 1.6
    assert errs[-1] < 4e-4


def test_norm_trajectory_after_the_jump_has_left(example1: Plant, norms) -> None:  # type: ignore[no-untyped-def]
    """t >= D = D_- + D_+: the target's transport parts have emptied, the norm decays like
    exp(alpha_c t); relative differences (the decay spans four decades) and the fitted rate."""
    t, N = norms
    D = example1.D_minus + example1.D_plus
    after = t >= D
    rel = consecutive(N, after, relative=True)
    raw = consecutive(N, after)
    rates = np.array([fit_rate(t, v, window=(D + 0.5, T_END)) for v in N])
    drates = [float(x) for x in np.abs(np.diff(rates))]
    p_rel, p_raw = _report("max_{t >= D} relative", rel), _report("max_{t >= D} absolute", raw)
    p_rate = _report(f"fitted rate on [D + 0.5, 2] ({rates[-1]:.5f})", drates)
    # measured 2.24e-3, 5.60e-4, 1.40e-4 (2.00); 2.46e-4, 6.15e-5, 1.54e-5 (2.00);
    # rates -5.30069, -5.30305, -5.30364, -5.30379: differences 2.37e-3, 5.91e-4, 1.47e-4 (2.00)
    for errs, p in ((rel, p_rel), (raw, p_raw), (drates, p_rate)):
        assert errs[0] > errs[1] > errs[2], errs
        assert p >= 1.9, (p, errs)
    assert rel[-1] < 2.5e-4 and raw[-1] < 2.5e-5 and drates[-1] < 2.5e-4
    assert N[-1, -1] < 1e-4 * N[-1, 0]
