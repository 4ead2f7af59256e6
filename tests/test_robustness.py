"""Robustness of the state-feedback loop (issue 13, ``docs/robustness.md``): delay margin, gain
margin, mismatch sensitivity and the delay-robust option, each checked against the loop's spectrum
and against simulations (small grids: the long studies are ``benchmarks/robustness.py``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr

from backstepping import robustness as R
from backstepping.analysis import fit_rate
from backstepping.cli import main
from backstepping.design.state_feedback import design_state_feedback
from backstepping.paper import delay_margin_line, example_plant
from backstepping.plantfile import loads_plant
from backstepping.simulate import SimulationOptions
from backstepping.simulate.delay import ActuatorPerturbation, perturbed_loop, simulate_perturbed_state_feedback
from backstepping.simulate.feedback import close_loop, feedback_matrix
from backstepping.simulate.system import discretise

SCALAR = """
name = "scalar, well-posed open loop (n_- = n_+ = 1, H_3^1 = 2, no G_3^2)"
[parabolic]
theta = ["1"]
F = [["2"]]
Q0 = [1]
[hyperbolic]
lambda = ["2", "-1.5"]
A = [["0", "0.5"], ["0.3", "0"]]
Qplus = [[1]]
Qminus = [[QM]]
[coupling]
H3_1 = [[2]]
G1_3 = [["1"], ["0.5"]]
[initial]
w = ["sin(pi*z)"]
x = ["sin(2*pi*z)", "cos(pi*z)"]
"""

TWO_BY_ONE = """
name = "n_- = 2, n_+ = 1, reflection gain 0.67"
[parabolic]
theta = ["2", "1"]
F = [["1", "0.5"], ["0.3", "2"]]
Q0 = [1, 0.5]
[hyperbolic]
lambda = ["3", "2", "-1.5"]
A = [["0", "0.2", "0.3"], ["0.1", "0", "0.2"], ["0.2", "0.1", "0"]]
Qplus = [[0.7, 0.5]]
Qminus = [[-0.6], [0.5]]
[coupling]
H3_1 = [[1, 0], [0, 1]]
G1_3 = [["0.5", "0"], ["0", "0.5"], ["0.2", "0.2"]]
[initial]
w = ["sin(pi*z)", "sin(pi*z/2)"]
x = ["sin(2*pi*z)", "cos(pi*z)", "z"]
"""

OPTIONS = R.RobustnessOptions(n_w=16, n_x=96, n_omega=300, refine=2)
SIM = SimulationOptions(n_w=16, n_x=64, n_out=121)


@pytest.fixture(scope="module")
def scalar():
    """q = Q_- Q_+ = -0.2: rho_0 = 0.2, the paper's design is delay-robust (2 rho_0 < 1)."""
    p = loads_plant(SCALAR.replace("QM", "-0.2"))
    return p, design_state_feedback(p, mu_c=0.0, n=60, verify=False)


@pytest.fixture(scope="module")
def scalar_08():
    """rho_0 = 0.8: delay-robust designs exist (kappa in (0.75, 1.25)), the paper's is not one."""
    p = loads_plant(SCALAR.replace("QM", "-0.8"))
    return p, design_state_feedback(p, mu_c=0.0, n=60, verify=False)


@pytest.fixture(scope="module")
def two_by_one():
    """rho_0 = 0.42 + 0.25 = 0.67: kappa in (0.507, 1.49) is delay-robust, full cancellation is not."""
    p = loads_plant(TWO_BY_ONE)
    return p, design_state_feedback(p, mu_c=1.0, n=60, verify=False)


def test_perturbed_loop_without_perturbation_is_the_closed_loop(scalar):
    p, d = scalar
    disc = discretise(p, n_w=16, n_x=64)
    M0, A0 = close_loop(disc, feedback_matrix(disc, k_w=d.k_w, k_x=d.k_x))
    loop = perturbed_loop(p, k_w=d.k_w, k_x=d.k_x, n_w=16, n_x=64)
    assert abs(loop.A - A0).max() < 1e-14 and abs(loop.M - M0).max() == 0.0


def test_reflection_gain():
    assert R.reflection_gain(np.array([[-0.6], [0.5]]), np.array([[0.7, 0.5]])) == pytest.approx(0.67, rel=1e-8)
    assert R.reflection_gain(-2.0 * np.eye(2), np.eye(2)) == pytest.approx(2.0, rel=1e-8)
    assert R.reflection_gain(np.zeros((1, 0)), np.zeros((0, 1))) == 0.0


def test_delay_margin_agrees_with_spectrum_and_simulation(scalar):
    """Must show 1: the margin of a well-posed plant, checked by the spectrum at 0.98 and 1.02
    times it and by simulations at 0.8 and 1.2 times it (decay, growth at the spectrum's rate)."""
    p, d = scalar
    dm = R.delay_margin(p, k_w=d.k_w, k_x=d.k_x, options=OPTIONS)
    assert dm.converged and 0.3 < dm.margin < 0.4, dm  # measured 0.350 (n_x = 192)
    assert abs(dm.margin - dm.coarse_margin) < 0.01 * dm.margin
    assert dm.check_below < 0.0 < dm.check_above
    for f, sign in ((0.8, -1.0), (1.2, 1.0)):
        pert = ActuatorPerturbation(delay=f * dm.margin)
        run = simulate_perturbed_state_feedback(p, k_w=d.k_w, k_x=d.k_x, t_end=20.0, perturbation=pert, options=SIM)
        rate = fit_rate(run.t, run.norm, window=(8.0, 20.0))
        spec = R.rightmost(p, k_w=d.k_w, k_x=d.k_x, perturbation=pert, n_w=16, n_x=64, refine=1)
        assert sign * rate > 0.05 and sign * spec.real_part > 0.05
        assert rate == pytest.approx(spec.real_part, abs=0.02)


@pytest.mark.parametrize("k", [1, 2])
def test_paper_examples_have_no_delay_margin(k):
    """Must show 2: detected and explained (the w'(1) path), and the discrete spectrum of the
    delayed loop grows under refinement (no convergence: unbounded)."""
    p = example_plant(k)
    rob = R.delay_robustness(p)
    assert not rob.possible and rob.unbounded_open_loop
    assert "no delay margin whatever the gains" in rob.reason and "G3_2" in rob.reason
    dm = R.delay_margin(p, k_w=None, k_x=None)  # type: ignore[arg-type]  # decided by the plant alone
    assert dm.margin == 0.0 and dm.reason == rob.reason
    line = delay_margin_line(p)
    assert line.startswith("delay margin: 0")
    gm = R.gain_margin(p, k_w=None, k_x=None)  # type: ignore[arg-type]
    assert (gm.low, gm.high) == (1.0, 1.0)


def test_paper_example_delayed_spectrum_does_not_converge():
    """Example 2 (the cheaper): with delta = 0.05 the rightmost real part grows with the grid."""
    p = example_plant(2)
    d = design_state_feedback(p, mu_c=3.0, n=40, verify=False)
    grow = []
    for nx in (24, 48):
        _, disc, neut = R.rightmost_against_delay(p, k_w=d.k_w, k_x=d.k_x, delays=np.array([0.05]), n_w=nx // 4,
                                                  n_x=nx, n_delay=16)
        grow.append(disc[0])
        assert neut[0] == math.inf
    assert grow[0] > 0.0 and grow[1] > grow[0] + 1.0, grow


@pytest.mark.parametrize("which, kappa", [("scalar_08", 0.9), ("two_by_one", 0.6)])
def test_delay_robust_option(which, kappa, request):
    """Must show 3: the paper's design has zero margin; keeping kappa of the reflection gives a
    positive margin, verified by simulation (decay at half the margin, where the full cancellation
    grows), at a price in decay rate."""
    p, d = request.getfixturevalue(which)
    rob = R.delay_robustness(p)
    assert rob.possible and not rob.full_cancellation_robust
    lo, hi = rob.keep_reflection
    assert lo < kappa < hi
    assert R.delay_margin(p, k_w=d.k_w, k_x=d.k_x, options=OPTIONS).margin == 0.0
    # n_x = 128 (x 2): on coarser grids the loop gain at the top of the resolved band is still
    # above 0.9 for the scalar plant, and the margin is (rightly) flagged as not converged
    opts = R.RobustnessOptions(n_w=16, n_x=128, n_omega=300, refine=2)
    dm = R.delay_margin(p, k_w=d.k_w, k_x=d.k_x, reflection_kept=kappa, options=opts)
    assert dm.margin > 0.02 and dm.converged and dm.check_below < 0.0 < dm.check_above, dm
    full = R.rightmost(p, k_w=d.k_w, k_x=d.k_x, n_w=16, n_x=64).real_part
    kept = R.rightmost(p, k_w=d.k_w, k_x=d.k_x, perturbation=ActuatorPerturbation(reflection_kept=kappa),
                       n_w=16, n_x=64).real_part
    assert full < kept < 0.0  # the price: measured -2.47 -> -0.11 (scalar), -3.47 -> -0.86 (2 x 1)
    delay = 0.5 * dm.margin
    run = simulate_perturbed_state_feedback(
        p, k_w=d.k_w, k_x=d.k_x, t_end=15.0, options=SIM, perturbation=ActuatorPerturbation(delay=delay, reflection_kept=kappa))
    assert fit_rate(run.t, run.norm, window=(5.0, 15.0)) < 0.0
    # the full cancellation at the same delay: its neutral chains lie right of the axis (the
    # unstable roots sit near omega ~ pi / delta, which the simulation grid here does not resolve)
    assert R.delayed_neutral_abscissa(p, delay=delay) > 0.0


@pytest.mark.parametrize("which", ["scalar", "two_by_one"])
def test_gain_margin_against_spectra(which, request):
    """Must show 4a: the loop with g just inside the margin is stable, just outside unstable."""
    p, d = request.getfixturevalue(which)
    gm = R.gain_margin(p, k_w=d.k_w, k_x=d.k_x, options=OPTIONS)
    assert gm.low < 1.0 < gm.high
    for g, sign in ((gm.high * 0.97, -1), (gm.high * 1.03, 1), (gm.low + 0.03 * abs(gm.low), -1),
                    (gm.low - 0.03 * max(abs(gm.low), 0.1), 1)):
        r = R.rightmost(p, k_w=d.k_w, k_x=d.k_x, perturbation=ActuatorPerturbation(gain=g), n_w=32, n_x=192, refine=1)
        assert sign * r.real_part > 0.0, (g, r)


@pytest.mark.parametrize("which", ["scalar", "two_by_one"])
def test_mismatch_sensitivity_against_direct_spectra(which, request):
    """Must show 4b: where the mismatch leaves G_3 and Q_- alone, the true loop is close_loop of
    the true plant with the nominal gains: its spectrum (assembled independently) gives the same
    change of the rightmost real part; a mismatch of Q_- leaves the reflection
    0.05 Q_- uncancelled, whose neutral chains set the rightmost real part."""
    p, d = request.getfixturevalue(which)
    opts = R.RobustnessOptions(n_w=32, n_x=128, refine=1)
    coeffs = ["theta", "F", "Q0", "Qminus"]
    sens = R.mismatch_sensitivity(p, k_w=d.k_w, k_x=d.k_x, options=opts, coefficients=coeffs)

    def direct(plant):
        disc = discretise(plant, n_w=32, n_x=64)
        M, A = close_loop(disc, feedback_matrix(disc, k_w=d.k_w, k_x=d.k_x))
        return float(R._dense_eigenvalues(M, A)[0].real)

    base = direct(p)
    assert sens.nominal == pytest.approx(base, abs=1e-8)
    for c in ("theta", "F", "Q0"):
        assert sens.change[c] == pytest.approx(direct(R.mismatched_plant(p, c, 1.05)) - base, abs=1e-8), c
    tm, tp = R._tau(p)
    from backstepping.spectrum import neutral_abscissa

    chain = neutral_abscissa(0.05 * p.Qminus, p.Qplus, tm, tp)
    assert sens.change["Qminus"] >= chain - sens.nominal - 1e-9


def test_cli_robustness_json_and_bad_input(tmp_path, capsys):
    plant = tmp_path / "p.toml"
    plant.write_text(SCALAR.replace("QM", "-0.2"))
    code = main(["robustness", str(plant), "--mu-c", "0", "--n", "40", "--n-x", "64", "--n-w", "16", "--json",
                 "--quiet"])
    out, err = capsys.readouterr()
    assert code == 0, err
    facts = json.loads(out)
    for key in ("delay_margin", "delay_margin_reason", "gain_margin", "sensitivity"):
        assert key in facts
    assert 0.3 < facts["delay_margin"] < 0.4 and len(facts["gain_margin"]) == 2
    assert set(facts["sensitivity"]) >= {"theta", "lambda", "F", "A", "H3_1", "G1_3"}
    for args in (["--mu-c", "0", "--design", "x.nc"], [], ["--mu-c", "0", "--mismatch", "0"],
                 ["--mu-c", "0", "--plot", str(tmp_path / "f.xyz")]):
        assert main(["robustness", str(plant), *args]) == 2
        assert "error" in capsys.readouterr().err
    assert not (tmp_path / "f.xyz").exists()


def test_cli_simulate_delay_and_check(tmp_path, capsys):
    plant = tmp_path / "p.toml"
    plant.write_text(SCALAR.replace("QM", "-0.2"))
    out = tmp_path / "run.nc"
    code = main(["simulate", str(plant), "--mode", "state-feedback", "--mu-c", "0", "--n", "40", "--t-end", "1",
                 "--delay", "0.1", "--n-x", "32", "--n-w", "8", "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    with xr.open_dataset(out) as ds:
        assert float(ds.attrs["delay"]) == 0.1
        u, t = np.abs(ds["u"].values), ds["t"].values
        # the actuator starts at rest: u(t) = u_c(t - 0.1) = 0 for t < 0.1, up to the discrete delay
        # line's dispersion ahead of the front
        assert np.max(u[t < 0.05]) < 1e-6 * np.max(u)
    assert main(["simulate", str(plant), "--mode", "observer", "--mu-o", "1", "--t-end", "1", "--delay", "0.1",
                 "--out", str(tmp_path / "x.nc")]) == 2
    assert main(["simulate", str(plant), "--mode", "state-feedback", "--mu-c", "0", "--t-end", "1", "--delay", "-1",
                 "--out", str(tmp_path / "x.nc")]) == 2
    assert not (tmp_path / "x.nc").exists()
    capsys.readouterr()
    assert main(["check", str(plant), "--json"]) == 0
    facts = json.loads(capsys.readouterr().out)
    assert facts["delay_robust_possible"] and facts["delay_robust_design"] and facts["reflection_gain"] == pytest.approx(0.2)



def test_robustness_figure(scalar, tmp_path):
    """``robustness --plot``'s figure: the rightmost real part of the delayed loop against delta on
    two grids, drawn from :func:`robustness.rightmost_against_delay`; on the scalar plant the curve
    is negative below the delay margin (0.3498, ``test_delay_margin_agrees_with_spectrum_and_simulation``)
    and positive above it, on both grids, and the figure is a PNG."""
    from types import SimpleNamespace

    from backstepping.cli_robustness import _figure

    plant, d = scalar
    curves = []

    def curve(*args, **kwargs):  # the figure's own calls, recorded
        out = R.rightmost_against_delay(*args, **kwargs)
        curves.append(out)
        return out

    margin = 0.3498
    report = SimpleNamespace(delay=SimpleNamespace(margin=margin))
    args = SimpleNamespace(keep_reflection=0.0, plot=str(tmp_path / "f.png"))
    png = _figure(plant, d.k_w, d.k_x, report, args, curve, grids=(24, 48), n_delays=7)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert len(curves) == 2
    # the neutral chains once (grid-independent): -inf without delay, negative with (2 rho_0 < 1)
    assert np.all(curves[0][2] < 0.0) and np.all(np.isnan(curves[1][2]))
    for delays, disc, _ in curves:
        assert np.all(disc[delays < 0.8 * margin] < 0.0) and np.all(disc[delays > 1.3 * margin] > 0.0), disc
