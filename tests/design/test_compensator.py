"""Section V: the observer-based compensator on the paper's example 2, and the observer alone.

Theorem 2: the observer error decays at alpha_o = mu_max - mu_o; Theorem 3: the closed loop
col(e_w, e, w_hat, x_hat) at the slower of alpha_c and alpha_o.  Fitted over windows after the
transport time D (0.634 for example 2), where the finite-time parts of both targets have died out.
The error does not depend on u, so it is taken from the compensator run (example 2's open loop is
not exponentially bounded, errata W1).  For the observer alone (mode ``observer``) a plant whose
open loop is bounded is used: the example-2-like plant without H_3^1 (no w'(1) -> x_-(1) -> w(1)
loop), with a non-zero input.
"""

from __future__ import annotations

import numpy as np
import pytest

from backstepping.analysis import fit_rate
from backstepping.design.observer import design_observer
from backstepping.design.state_feedback import design_state_feedback
from backstepping.plantfile import load_plant, loads_plant
from backstepping.simulate import SimulationOptions
from backstepping.simulate.observer import simulate_compensator, simulate_observer

EXAMPLE2 = "src/backstepping/examples/paper-example-2.toml"


@pytest.fixture(scope="module")
def example2_runs():  # type: ignore[no-untyped-def]
    plant = load_plant(EXAMPLE2)
    obs = design_observer(plant, mu_o=6.0, n=100)
    sf = design_state_feedback(plant, mu_c=3.0, n=100)
    run = simulate_compensator(plant, gains=obs.gains, k_w=sf.k_w, k_x=sf.k_x, t_end=4.0,
                               options=SimulationOptions(n_w=32, n_x=128, n_out=401))
    return plant, obs, sf, run


def test_observer_error_decays_at_alpha_o(example2_runs) -> None:  # type: ignore[no-untyped-def]
    """Measured: -8.3082 over t in [1, 3] against alpha_o = -8.3193 (0.13 %; -8.3180 at n_w = 64,
    n_x = 256)."""
    _, obs, _, run = example2_runs
    rate = fit_rate(run.t, run.error_norm, window=(1.0, 3.0))
    assert abs(rate - obs.alpha_o) / abs(obs.alpha_o) < 0.01, (rate, obs.alpha_o)
    # zero initial estimate: the initial error is the plant's initial state
    assert np.isclose(run.error_norm[0], run.norm[0])


def test_compensator_closed_loop_decays_at_the_slower_rate(example2_runs) -> None:  # type: ignore[no-untyped-def]
    """The norm of col(e_w, e, w_hat, x_hat) and the plant's norm at max(alpha_c, alpha_o) = alpha_c
    = -5.3193 (measured -5.3238 over [2, 4])."""
    _, obs, sf, run = example2_runs
    slower = max(obs.alpha_o, sf.alpha_c)
    assert slower == sf.alpha_c
    est = np.sqrt(np.maximum(run.norm**2, 0.0))
    w_hat_x_hat = run.w_hat is not None and run.x_hat is not None
    assert w_hat_x_hat
    closed = np.sqrt(run.error_norm**2 + _estimate_norm(run) ** 2)
    for series in (est, closed):
        rate = fit_rate(run.t, series, window=(2.0, 4.0))
        assert abs(rate - slower) / abs(slower) < 0.01, (rate, slower)
    # the loop really converges: 8 orders of magnitude in 4 s
    assert run.norm[-1] < 1e-7 * run.norm[0]


def _estimate_norm(run) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The norm of (w_hat, x_hat) from the run (same weights as the plant's norm): the estimate is
    X - E, so its norm follows from the stored trajectories."""
    from backstepping.simulate.system import discretise

    plant = load_plant(EXAMPLE2)
    disc = discretise(plant, n_w=run.z_w.size - 1, n_x=run.z_x.size - 1)
    nt = run.t.size
    X_hat = np.concatenate([run.w_hat.reshape(nt, -1), run.x_hat.reshape(nt, -1)], axis=1)
    return disc.norm(X_hat)


OPEN_BOUNDED = """
name = "example-2-like, no H_3^1: bounded open loop"
[parabolic]
theta = ["2 + 3/5*sin(2*pi*z)", "1 + z^2*sin(2*pi*z)"]
F = [["0", "3/4*exp(-z)"], ["3/4*exp(-z)", "11/5*sin(2*pi*z)"]]
Q0 = [1, 1]
[hyperbolic]
lambda = ["6 + 2*z", "4 + z", "-3.5 - z/2", "-5.75 - 3*z/2"]
A = [["0", "0.3*exp(z/3)", "0", "-1/6 - z/3"],
     ["-0.3*exp(z/3)", "0", "-1/4 - z/2", "0"],
     ["0", "1/4 + z/2", "0", "0.2*exp(-z/2)"],
     ["1/6 + z/3", "0", "-1/5*exp(-z/2)", "0"]]
Qplus = [[1, 0], [0, 1]]
Qminus = [[-0.5, 0], [0, -0.5]]
[coupling]
H1_1 = [["1 - z", "0"], ["0", "z"]]
G3_2 = [[1, 0], [0, 1]]
[initial]
w = ["3/4*sin(pi*z) + 1/4*cos(3*pi*z + pi/2)", "3/4*sin(pi*z) + 1/4*cos(3*pi*z + pi/2)"]
x = ["sin(2*pi*z)", "sin(2*pi*z)", "sin(2*pi*z)", "sin(2*pi*z)"]
"""


def test_observer_alone_on_a_bounded_open_loop() -> None:
    """Mode ``observer``: the plant in open loop with u(t) = (sin 3t, cos 2t), the observer from a
    zero estimate; the error decays at alpha_o = mu_max - 5 regardless of u."""
    plant = loads_plant(OPEN_BOUNDED)
    obs = design_observer(plant, mu_o=5.0, n=100)
    run = simulate_observer(plant, gains=obs.gains, t_end=3.0, u=lambda t: np.array([np.sin(3 * t), np.cos(2 * t)]),
                            options=SimulationOptions(n_w=32, n_x=128, n_out=301))
    rate = fit_rate(run.t, run.error_norm, window=(1.0, 3.0))
    assert abs(rate - obs.alpha_o) / abs(obs.alpha_o) < 0.01, (rate, obs.alpha_o)
    # the plant itself does not decay (open loop with a persistent input)
    assert run.norm[-1] > 1e-2
