"""The main job, on coarse grids: files, report and the decay rates of both examples of Section VI.

One run of :func:`run_paper` (kernel grids N = 100, simulation grids n_w = 32, n_x = 128) serves
every test.  Measured at these grids: example 1's closed loop -5.299 on [1, 2]; example 2's observer
error -8.309 on [1, 3] (0.12 % from alpha_o), the compensator's closed-loop norm of Theorem 3
-5.332 on [2, 3] (0.24 % from alpha_c) and -5.419 on [1, 3].
"""

from __future__ import annotations

import re

import pytest

from backstepping.paper import PaperResults, run_paper

ALPHA_C = -5.319286  # mu_max - mu_c, mu_c = 3 (both examples share Theta, F, Q_0: same mu_max)
ALPHA_O = -8.319286  # mu_max - mu_o, mu_o = 6 (Theorem 2: mu-bar_max = mu_max)


@pytest.fixture(scope="module")
def paper(tmp_path_factory: pytest.TempPathFactory) -> PaperResults:
    return run_paper(tmp_path_factory.mktemp("paper") / "out", n=100, n_w=32, n_x=128, t_end=2.0, t_end_2=3.0)


def test_paper_writes_the_figures_and_the_report(paper: PaperResults) -> None:
    for name in ("fig4-states.png", "fig4-norm.png", "fig5-norms.png", "fig5-states.png", "report.md"):
        assert (paper.out / name).read_bytes()[:4] == (b"# ba" if name == "report.md" else b"\x89PNG")
    assert sorted(p.name for p in paper.out.iterdir()) == [
        "fig4-norm.png", "fig4-states.png", "fig5-norms.png", "fig5-states.png", "report.md"]


def test_paper_example_1_decays_at_the_predicted_rate(paper: PaperResults) -> None:
    alpha = paper.numbers["alpha_c"]
    assert abs(alpha - ALPHA_C) < 1e-5
    # norm decays at alpha_c: fitted over t in [1, 2] (after D = 0.634)
    assert abs(paper.numbers["fitted_rate_c"] - alpha) < 0.01 * abs(alpha)
    assert "alpha_c = -5.319286" in (paper.out / "report.md").read_text()


def test_paper_example_2_observer_error_decays_at_alpha_o(paper: PaperResults) -> None:
    n = paper.numbers
    assert abs(n["alpha_o"] - ALPHA_O) < 1e-5 and abs(n["alpha_c_2"] - ALPHA_C) < 1e-5
    # Theorem 2: the observer error decays at alpha_o, fitted over [1, 3] (after D = 0.634)
    assert abs(n["fitted_rate_o"] - ALPHA_O) < 0.01 * abs(ALPHA_O)
    assert n["error_norm_0"] == pytest.approx(1.586, abs=2e-3)  # the estimate starts at zero: e(0) = x(0)
    assert n["error_norm_end"] < 1e-9


def test_paper_example_2_compensator_decays_at_the_slower_rate(paper: PaperResults) -> None:
    n = paper.numbers
    assert n["alpha_cl"] == pytest.approx(ALPHA_C, abs=1e-5)  # max(alpha_c, alpha_o)
    # Theorem 3: ||x_cl|| decays at max(alpha_c, alpha_o) = alpha_c.  The part of the closed loop
    # that the observer error drives decays like exp(alpha_o t), relative to the alpha_c mode like
    # exp(-3 t): on [2, 3] it biases the fitted slope by ~0.2 %, on [1, 3] by ~2 % (measured
    # -5.42 there; example 2's state feedback alone fits -5.316 on [1, 3]).  1 % as for example 1.
    assert abs(n["fitted_rate_cl"] - ALPHA_C) < 0.01 * abs(ALPHA_C)
    assert abs(n["fitted_rate_plant_2"] - ALPHA_C) < 0.01 * abs(ALPHA_C)
    # the early window is slower to settle but decays faster, never slower, than alpha_c
    assert ALPHA_C - 0.05 * abs(ALPHA_C) < n["fitted_rate_cl_early"] < ALPHA_C
    assert n["cl_norm_end"] < 1e-5 * n["cl_norm_0"]


def test_paper_report_has_the_numbers_of_example_2(paper: PaperResults) -> None:
    report = (paper.out / "report.md").read_text()
    assert "## Example 2" in report
    assert "alpha_o = -8.319286" in report and "alpha_c = -5.319286" in report
    m = re.search(r"observer error .*fitted decay rate on t in \[1, 3\]: (-\d+\.\d+)", report)
    assert m is not None and float(m.group(1)) == pytest.approx(paper.numbers["fitted_rate_o"], abs=1e-4)
    m = re.search(r"closed loop .*fitted decay rate on t in \[2, 3\]: (-\d+\.\d+)", report)
    assert m is not None and float(m.group(1)) == pytest.approx(paper.numbers["fitted_rate_cl"], abs=1e-4)
    for timing in ("design_time_c_2_s", "design_time_o_s", "simulation_time_2_s"):
        assert f"{paper.numbers[timing]:.2f} s" in report
    assert "fig5-norms.png" in report


def test_paper_in_two_processes_equals_one_after_the_other(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """``paper`` runs example 1 in a second process while this one runs example 2 (where there
    are two cores); the report, every number but the timings and the verifications are those of
    the two run one after the other in this process, to the bit."""
    grids = dict(n=40, n_w=16, n_x=64, t_end=2.0, t_end_2=2.0)
    both = run_paper(tmp_path / "both", parallel=True, **grids)
    one = run_paper(tmp_path / "one", parallel=False, **grids)

    def untimed(text: str) -> str:
        return re.sub(r"\d+\.\d+ s\b", "T s", text)

    assert untimed((tmp_path / "both" / "report.md").read_text()) == untimed((tmp_path / "one" / "report.md").read_text())
    assert list(both.numbers) == list(one.numbers)
    for key, value in one.numbers.items():
        if not key.endswith("_s"):
            assert both.numbers[key] == value, key
    assert list(both.verifications) == list(one.verifications)
    for key, v in one.verifications.items():
        assert both.verifications[key].relative_error == v.relative_error  # type: ignore[attr-defined]
    assert sorted(p.name for p in (tmp_path / "both").iterdir()) == sorted(p.name for p in (tmp_path / "one").iterdir())
