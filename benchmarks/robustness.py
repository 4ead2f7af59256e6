"""Delay margins of the paper's design and of the delay-robust option (kept reflection kappa), and
the decay rate it gives up, on three plants (docs/robustness.md, section 5).  Prints one line per
(plant, kappa): alpha(kappa = 0), alpha(kappa), the delay margin, its crossing frequency, the
coarse-grid margin, the spectrum check at 0.98/1.02 times the margin, the loop gain at the top of
the resolved band, seconds.  Long (minutes on 2 cores): not part of the test suite.

    python benchmarks/robustness.py
"""

from __future__ import annotations

import time
from importlib import resources

from backstepping import robustness as R
from backstepping.design.state_feedback import design_state_feedback
from backstepping.plantfile import loads_plant
from backstepping.simulate.delay import ActuatorPerturbation

SCALAR = """
name = "scalar, Q_- Q_+ = QM"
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
"""


def example_1_without_w1_path() -> str:
    text = resources.files("backstepping").joinpath("examples", "paper-example-1.toml").read_text()
    lines = [ln for ln in text.splitlines() if not ln.startswith("G3_2")]
    text = "\n".join(lines).replace("Qminus = [[-2, 0], [0, -2]]", "Qminus = [[-0.7, 0], [0, -0.6]]")
    return text.replace('name = "paper, example 1 (strict feedback form)"', 'name = "example 1 without G_3^2"')


CASES = (
    (SCALAR.replace("QM", "-0.2"), 0.0, (0.0,)),
    (SCALAR.replace("QM", "-0.8"), 0.0, (0.0, 0.8, 0.9, 1.0)),
    (TWO_BY_ONE, 1.0, (0.0, 0.6, 0.8, 1.0)),
    (example_1_without_w1_path(), 3.0, (0.0, 0.6, 0.7, 0.8, 1.0)),
)


def main() -> None:
    options = R.RobustnessOptions(n_omega=400, n_x=128, n_w=24)
    for text, mu_c, kappas in CASES:
        plant = loads_plant(text)
        d = design_state_feedback(plant, mu_c=mu_c, n=100)
        print(f"# {plant.name}: mu_c = {mu_c:g}, alpha_c = {d.alpha_c:.4f}; {d.verification.summary()}")
        print(f"#   {R.delay_robustness(plant).reason}")
        alpha0 = R.rightmost(plant, k_w=d.k_w, k_x=d.k_x, n_w=24, n_x=96).real_part
        for kappa in kappas:
            t = time.perf_counter()
            rm = R.rightmost(plant, k_w=d.k_w, k_x=d.k_x, perturbation=ActuatorPerturbation(reflection_kept=kappa),
                             n_w=24, n_x=96)
            dm = R.delay_margin(plant, k_w=d.k_w, k_x=d.k_x, options=options, reflection_kept=kappa)
            print(f"kappa = {kappa:4.2f}: alpha {alpha0:+.4f} -> {rm.real_part:+.4f}; delay margin {dm.margin:.5g} "
                  f"(omega* = {dm.crossing_frequency}, coarse {dm.coarse_margin}, check {dm.check_below}, "
                  f"{dm.check_above}, tail gain {dm.tail_gain:.3g}, converged {dm.converged}); "
                  f"{time.perf_counter() - t:.1f} s", flush=True)


if __name__ == "__main__":
    main()
