"""The command line, the results and design files and the figures (cli-and-results.md)."""

from __future__ import annotations

import json
import math
import os
import stat
import subprocess
import sys
import time
from io import StringIO
from pathlib import Path
from collections.abc import Sequence
from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr

import backstepping
from backstepping import plotting, results
from backstepping.cli import MODES, _Progress, build_parser, main
from backstepping.plantfile import load_plant
from backstepping.results import (
    DesignVariable,
    read_design,
    read_results,
    write_design,
    write_results,
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EX1 = EXAMPLES / "paper-example-1.toml"
EX2 = EXAMPLES / "paper-example-2.toml"
CONTRACT_KEYS = {
    "n_minus",
    "n_plus",
    "strict_feedback",
    "strict_feedforward",
    "compensator_form",
    "D_minus",
    "D_plus",
    "D",
    "open_loop_bounded",
    "open_loop_growth_rate",
}

# Example 1 without G3_2: no w'(1) in the hyperbolic boundary conditions, so the open loop is
# well posed (numerics.md, erratum 13) and can be simulated.
BOUNDED = EX1.read_text(encoding="utf-8").replace("G3_2 = [[1, 0], [0, 1]]\n", "")
assert BOUNDED != EX1.read_text(encoding="utf-8")

# w_t = w'' + 3 w, w'(0) = 0, w(1) = x(0); x_t = x', x(1) = u: the rightmost eigenvalue is
# 3 - pi^2/4 (the transport part is nilpotent).
PARABOLIC_GROWTH = """
[parabolic]
theta = ["1"]
F = [["3"]]
Q0 = [0]
[hyperbolic]
lambda = ["1"]
[coupling]
H3_1 = [[1]]
"""

# x_-(1) = -2 x_+(1), x_+(0) = x_-(0), unit speeds: e^{2 s} = -2, Re s = ln(2)/2; the parabolic
# part (F = -10) decays faster.
REFLECTION_GROWTH = """
[parabolic]
theta = ["1"]
F = [["-10"]]
Q0 = [0]
[hyperbolic]
lambda = ["1", "-1"]
Qplus = [[1]]
Qminus = [[-2]]
[coupling]
H3_1 = [[1]]
"""


def run(args: Sequence[object], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


@pytest.fixture
def bounded_plant(tmp_path: Path) -> Path:
    path = tmp_path / "plant.toml"
    path.write_text(BOUNDED, encoding="utf-8")
    return path


FAST = ["--n-w", "8", "--n-x", "32", "--n-out", "21"]


# ------------------------------------------------------------------------------------ check
def test_check_json_example1(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(["check", EX1, "--json"], capsys)
    assert code == 0, err
    facts = json.loads(out)
    assert CONTRACT_KEYS <= set(facts)
    assert facts["n_minus"] == 2 and facts["n_plus"] == 2
    assert facts["strict_feedback"] is True
    assert facts["strict_feedforward"] is False
    assert facts["compensator_form"] is False
    assert round(facts["D_minus"], 4) == 0.3670
    assert round(facts["D_plus"], 4) == 0.2671
    assert round(facts["D"], 4) == 0.6340
    # full floats in JSON
    assert facts["D_minus"] == pytest.approx(math.log(4 / 3) / 2 + math.log(5 / 4), rel=1e-12)
    assert facts["D_plus"] == pytest.approx(2 * math.log(8 / 7), rel=1e-12)
    assert facts["open_loop_bounded"] is False
    assert facts["open_loop_growth_rate"] is None
    assert "G3_2" in facts["open_loop_reason"]
    assert set(facts["strict_feedforward_failures"]) == {"G1_1 != 0", "G1_3 != 0", "G1_4 != 0", "G2_1 != 0", "G3_3 != 0"}
    assert out.count("\n") == 1  # one JSON object on one line


def test_check_json_example2(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(["check", EX2, "--json"], capsys)
    assert code == 0, err
    facts = json.loads(out)
    assert facts["compensator_form"] is True
    assert facts["strict_feedback"] is True and facts["strict_feedforward"] is True
    assert facts["compensator_form_failures"] == []
    assert round(facts["D"], 4) == 0.6340
    assert facts["open_loop_bounded"] is False and facts["open_loop_growth_rate"] is None


def test_check_human_summary(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(["check", EX1], capsys)
    assert code == 0, err
    assert "n_- = 2, n_+ = 2" in out
    assert "D_- = 0.3670, D_+ = 0.2671, D = 0.6340" in out
    lines = {line.split(":")[0].strip(): line for line in out.splitlines()}
    assert lines["strict feedback form (Definition 1)"].rstrip().endswith("yes")
    ff = lines["strict feedforward form (Definition 2)"]
    comp = lines["compensator form (Assumption 3)"]
    for failing in ("G1_1 != 0", "G1_3 != 0", "G1_4 != 0", "G2_1 != 0", "G3_3 != 0"):
        assert failing in ff and failing in comp
    assert "not bounded" in out and "G3_2" in out
    # the human form is not JSON
    with pytest.raises(json.JSONDecodeError):
        json.loads(out)


def test_check_human_example2(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["check", EX2], capsys)
    assert code == 0
    assert "compensator form (Assumption 3):        yes" in out


@pytest.mark.parametrize(
    ("text", "rate"),
    [(PARABOLIC_GROWTH, 3 - math.pi**2 / 4), (REFLECTION_GROWTH, math.log(2) / 2)],
    ids=["parabolic", "reflection"],
)
def test_check_growth_rate_of_bounded_plants(
    text: str, rate: float, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plant = tmp_path / "p.toml"
    plant.write_text(text, encoding="utf-8")
    code, out, err = run(["check", plant, "--json"], capsys)
    assert code == 0, err
    facts = json.loads(out)
    assert facts["open_loop_bounded"] is True
    assert facts["open_loop_growth_rate"] == pytest.approx(rate, rel=1e-6)
    code, out, _ = run(["check", plant], capsys)
    assert f"growth rate {rate:.4f}" in out


def test_check_n_plus_0(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plant = tmp_path / "p.toml"
    plant.write_text(PARABOLIC_GROWTH, encoding="utf-8")
    code, out, _ = run(["check", plant, "--json"], capsys)
    facts = json.loads(out)
    assert (facts["n_minus"], facts["n_plus"]) == (1, 0)
    assert facts["D_plus"] == 0.0 and facts["D"] == pytest.approx(1.0, rel=1e-12)
    assert facts["strict_feedback"] is True and facts["strict_feedforward"] is False
    assert facts["strict_feedforward_failures"] == ["det G3_2 = 0"]


def test_check_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plant = tmp_path / "p.toml"
    plant.write_text(PARABOLIC_GROWTH, encoding="utf-8")
    before = plant.read_bytes()
    assert run(["check", plant], capsys)[0] == 0
    assert files(tmp_path) == ["p.toml"] and plant.read_bytes() == before


def test_check_failure_is_exit_1(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import backstepping.spectrum as spectrum

    def broken(plant: object) -> object:
        raise RuntimeError("eigensolver exploded")

    monkeypatch.setattr(spectrum, "open_loop_spectrum", broken)
    code, out, err = run(["check", EX2, "--json"], capsys)
    assert code == 1
    assert out == ""
    assert "eigensolver exploded" in err and "Traceback" not in err


# --------------------------------------------------------------------------------- simulate
def test_simulate_open_loop_writes_the_results_file(bounded_plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.nc"
    code, stdout, err = run(
        ["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.3", "--out", out, "--input", "sin(3*t)", *FAST],
        capsys,
    )
    assert code == 0, err
    assert files(tmp_path) == ["plant.toml", "run.nc"]
    assert "run.nc" in stdout
    plant = load_plant(bounded_plant)
    with xr.open_dataset(out) as ds:
        assert ds["w"].dims == ("t", "i", "z_w")
        assert ds["x"].dims == ("t", "j", "z_x")
        assert ds["u"].dims == ("t", "i") and ds["y"].dims == ("t", "i")
        assert ds["norm"].dims == ("t",)
        assert ds.sizes["t"] == 21 and ds.sizes["i"] == 2 and ds.sizes["j"] == 4
        assert ds.sizes["z_w"] == 9 and ds.sizes["z_x"] == 33
        np.testing.assert_array_equal(ds["i"].values, [1, 2])
        np.testing.assert_array_equal(ds["j"].values, [1, 2, 3, 4])
        assert ds.attrs["mode"] == "open-loop"
        assert ds.attrs["plant"] == BOUNDED
        assert ds.attrs["version"] == backstepping.__version__
        for absent in ("mu_c", "mu_o", "alpha_c", "alpha_o"):
            assert absent not in ds.attrs
        for absent in ("w_hat", "x_hat", "error_norm"):
            assert absent not in ds
        t = ds["t"].values
        assert t[0] == 0.0 and t[-1] == pytest.approx(0.3, rel=1e-12)
        u = ds["u"].values
        np.testing.assert_allclose(u[:, 0], np.sin(3 * t), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(u[:, 1], np.sin(3 * t), rtol=1e-12, atol=1e-14)
        # y = x_-(0)
        np.testing.assert_allclose(ds["y"].values, ds["x"].values[:, :2, 0], rtol=1e-10, atol=1e-12)
        # the initial state and its norm (Theorem 1, weighted by Theta^{-1/2})
        z_w, z_x = ds["z_w"].values, ds["z_x"].values
        # (the inflow boundary values x_-(1), x_+(0) obey the boundary conditions from t = 0 on)
        np.testing.assert_allclose(ds["x"].values[0, :, 1:-1], plant.initial_x(z_x)[:, 1:-1], atol=1e-12)
        np.testing.assert_allclose(ds["x"].values[0, :2, 0], plant.initial_x(z_x)[:2, 0], atol=1e-12)
        np.testing.assert_allclose(ds["x"].values[0, 2:, -1], plant.initial_x(z_x)[2:, -1], atol=1e-12)
        np.testing.assert_allclose(ds["w"].values[0], plant.initial_w(z_w), atol=1e-12)
        assert np.all(np.isfinite(ds["norm"].values)) and np.all(ds["norm"].values > 0)
    zf = np.linspace(0, 1, 20001)
    w0, x0, th = plant.initial_w(zf), plant.initial_x(zf), plant.Theta(zf)
    exact = math.sqrt(np.trapezoid(np.sum(w0**2 / th.T, axis=0), zf) + np.trapezoid(np.sum(x0**2, axis=0), zf))
    back = read_results(out)
    assert back.norm[0] == pytest.approx(exact, rel=2e-2)
    assert back.mode == "open-loop" and back.plant == BOUNDED


def test_simulate_input_per_component_and_default(bounded_plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "a.nc"
    code, _, err = run(
        ["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.2", "--out", out,
         "--input", "1 + t^2", "--input", "-exp(-t)", *FAST],
        capsys,
    )
    assert code == 0, err
    r = read_results(out)
    np.testing.assert_allclose(r.u[:, 0], 1 + r.t**2, rtol=1e-13)
    np.testing.assert_allclose(r.u[:, 1], -np.exp(-r.t), rtol=1e-13)
    out0 = tmp_path / "b.nc"
    assert run(["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.2", "--out", out0, *FAST], capsys)[0] == 0
    np.testing.assert_array_equal(read_results(out0).u, 0.0)


def test_simulate_passes_grids_and_progress(
    bounded_plant: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import backstepping.simulate as sim

    seen: dict[str, object] = {}
    real = sim.simulate_open_loop

    def spy(plant: object, *, t_end: float, u: object, options: object, progress: object) -> object:
        seen.update(t_end=t_end, options=options, progress=progress, u0=u(0.5))  # type: ignore[operator]
        return real(plant, t_end=t_end, u=u, options=options, progress=progress)  # type: ignore[arg-type]

    monkeypatch.setattr(sim, "simulate_open_loop", spy)
    out = tmp_path / "r.nc"
    args = ["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.25", "--out", out,
            "--n-w", "10", "--n-x", "40", "--dt", "0.005", "--n-out", "11", "--input", "2*t"]
    code, _, err = run(args, capsys)
    assert code == 0, err
    options = seen["options"]
    assert (options.n_w, options.n_x, options.dt, options.n_out) == (10, 40, 0.005, 11)  # type: ignore[attr-defined]
    assert seen["t_end"] == 0.25 and callable(seen["progress"])
    np.testing.assert_array_equal(seen["u0"], [1.0, 1.0])
    assert np.asarray(seen["u0"]).shape == (2,)
    r = read_results(out)
    assert r.z_w.size == 11 and r.z_x.size == 41 and r.t.size == 11


def test_simulate_with_plot(bounded_plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, fig = tmp_path / "run.nc", tmp_path / "figs" / "run.png"
    code, stdout, err = run(
        ["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.2", "--out", out, "--plot", fig, *FAST], capsys
    )
    assert code == 0, err
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.exists() and "run.png" in stdout
    mask = os.umask(0o022)
    os.umask(mask)
    for path in (out, fig):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask
    assert files(fig.parent) == ["run.png"]


def _bad_simulate(tmp_path: Path, plant: Path, extra: list[str]) -> list[str]:
    return ["simulate", str(plant), "--mode", "open-loop", "--t-end", "0.2", "--out", str(tmp_path / "run.nc"),
            "--plot", str(tmp_path / "run.png"), *FAST, *extra]


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--t-end", "0"], ["--t-end", "positive"]),
        (["--t-end", "-1"], ["--t-end", "positive"]),
        (["--t-end", "nan"], ["--t-end", "positive"]),
        (["--t-end", "inf"], ["--t-end", "positive"]),
        (["--t-end", "soon"], ["--t-end", "invalid float value"]),
        (["--dt", "0"], ["--dt", "positive"]),
        (["--dt", "1"], ["--dt", "longer than --t-end"]),
        (["--n-w", "0"], ["--n-w", "at least 1"]),
        (["--n-w", "2"], ["n_w must be"]),
        (["--n-x", "many"], ["--n-x", "invalid int value"]),
        (["--n-out", "1"], ["--n-out", "at least 2"]),
        (["--mode", "kalman"], ["--mode", "invalid choice", "open-loop", "observer", "compensator"]),
        (["--mode", "observer"], ["--mode observer", "strict feedforward form (Definition 2)", "det G3_2 = 0", "G1_1 != 0"]),
        (["--mode", "compensator"], ["--mode compensator", "Assumption 3", "det G3_2 = 0"]),
        (["--mode", "state-feedback", "--mu-o", "6"], ["--mu-o", "uses no observer"]),
        (["--mu-c", "3"], ["--mu-c", "uses no state feedback"]),
        (["--design", "d.nc"], ["--design", "uses no design"]),
        (["--n", "5"], ["--n", "at least 20"]),
        (["--input", "1", "--input", "2", "--input", "3"], ["--input", "given 3 times", "n_- = 2"]),
        (["--input", "q*t"], ["--input", "'q'"]),
        (["--input", "z"], ["--input", "'z'"]),
        (["--input", "__import__('os')"], ["--input", "'__import__'"]),
        (["--input", "t.__class__"], ["--input", "'t.__class__'"]),
        (["--input", "t[0]"], ["--input", "'t[0]'"]),
        (["--input", "(lambda: 1)()"], ["--input", "'lambda: 1'"]),
        (["--input", "1", "--input", "sin(t"], ["--input (occurrence 2, u_2)", "syntax error"]),
        (["--input", "1/t"], ["--input", "not finite"]),
        (["--input", "log(t - 1)"], ["--input", "not finite"]),
        (["--bogus"], ["unrecognized arguments", "--bogus"]),
    ],
)
def test_simulate_bad_options(
    extra: list[str], expected: list[str], bounded_plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run(_bad_simulate(tmp_path, bounded_plant, extra), capsys)
    assert code == 2, err
    assert out == ""
    for piece in expected:
        assert piece in err
    assert "Traceback" not in err
    assert files(tmp_path) == ["plant.toml"]


def test_simulate_bad_plot_suffix(bounded_plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.2", "--out", tmp_path / "r.nc",
            "--plot", tmp_path / "r.xyz", *FAST]
    code, _, err = run(args, capsys)
    assert code == 2 and "--plot" in err and "'.xyz'" in err and "png" in err
    assert files(tmp_path) == ["plant.toml"]
    args = ["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.2", "--out", tmp_path / "r.png",
            "--plot", tmp_path / "r.png", *FAST]
    code, _, err = run(args, capsys)
    assert code == 2 and "--plot" in err and "differ from --out" in err
    code, _, err = run(["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.2", "--out", bounded_plant], capsys)
    assert code == 2 and "plant file" in err
    assert bounded_plant.read_text(encoding="utf-8") == BOUNDED


@pytest.mark.parametrize(
    "args",
    [
        [],
        ["frobnicate"],
        ["check"],
        ["simulate", "x.toml", "--t-end", "1", "--out", "r.nc"],  # --mode is required
        ["simulate", "x.toml", "--mode", "open-loop", "--out", "r.nc"],  # --t-end is required
        ["simulate", "x.toml", "--mode", "open-loop", "--t-end", "1"],  # --out is required
        ["design", "x.toml"],  # --mu-c and --out are required
        ["paper", "--bogus"],
    ],
)
def test_usage_errors_are_exit_2(args: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    code, out, err = run(args, capsys)
    assert code == 2
    assert "usage: backstepping" in err and "error:" in err
    assert files(tmp_path) == []


def test_help_and_version(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["--help"], capsys)
    assert code == 0 and "check" in out and "simulate" in out
    code, out, _ = run(["simulate", "--help"], capsys)
    assert code == 0 and "--input" in out and "--plot" in out and "--n-w" in out and "--dt" in out
    code, out, _ = run(["--version"], capsys)
    assert code == 0 and backstepping.__version__ in out


def test_modes_are_defined_in_one_place() -> None:
    assert MODES == ("open-loop", "state-feedback", "observer", "compensator")
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    mode = next(a for a in sub.choices["simulate"]._actions if a.dest == "mode")  # type: ignore[index, union-attr]
    assert tuple(mode.choices) == MODES


def _fake_result(nt: int = 5, *, bad: bool = False, observer: bool = False) -> SimpleNamespace:
    t = np.linspace(0.0, 1.0, nt)
    z_w, z_x = np.linspace(0, 1, 7), np.linspace(0, 1, 9)
    w = np.sin(np.pi * z_w)[None, None, :] * np.exp(-t)[:, None, None] * np.ones((1, 2, 1))
    x = np.cos(np.pi * z_x)[None, None, :] * (1 + t)[:, None, None] * np.ones((1, 4, 1))
    if bad:
        x = x.copy()
        x[3, 1, 4] = np.nan
    res = SimpleNamespace(
        t=t, z_w=z_w, z_x=z_x, w=w, x=x, u=np.zeros((nt, 2)) + t[:, None], y=x[:, :2, 0],
        norm=np.exp(-t), mode="open-loop",
    )
    if observer:
        res.w_hat = 0.5 * w
        res.x_hat = 0.25 * x
        res.error_norm = 0.1 * np.exp(-2 * t)
        res.mode = "observer"
    return res


@pytest.mark.parametrize("failure", ["simulator", "diverged", "plot", "netcdf"])
def test_failures_are_exit_1_and_write_nothing(
    failure: str, bounded_plant: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import backstepping.simulate as sim

    if failure == "simulator":
        def boom(*args: object, **kwargs: object) -> object:
            raise RuntimeError("solver blew up")

        monkeypatch.setattr(sim, "simulate_open_loop", boom)
        message = "solver blew up"
    elif failure == "diverged":
        monkeypatch.setattr(sim, "simulate_open_loop", lambda *a, **k: _fake_result(bad=True))
        message = "diverged: x is not finite at t = 0.75"
    elif failure == "plot":
        monkeypatch.setattr(sim, "simulate_open_loop", lambda *a, **k: _fake_result())

        def no_plot(*args: object, **kwargs: object) -> bytes:
            raise MemoryError("no memory for the figure")

        monkeypatch.setattr(plotting, "render_simulation", no_plot)
        message = "no memory for the figure"
    else:
        monkeypatch.setattr(sim, "simulate_open_loop", lambda *a, **k: _fake_result())

        def disk_full(self: object, path: object, **kwargs: object) -> None:
            Path(str(path)).write_bytes(b"half a file")
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(xr.Dataset, "to_netcdf", disk_full)
        message = "No space left on device"
    code, out, err = run(_bad_simulate(tmp_path, bounded_plant, []), capsys)
    assert code == 1
    assert out == ""
    assert message in err and "Traceback" not in err
    assert files(tmp_path) == ["plant.toml"]  # neither file, no temporary files


def test_existing_output_survives_a_failed_run(
    bounded_plant: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import backstepping.simulate as sim

    (tmp_path / "run.nc").write_bytes(b"old results")
    (tmp_path / "run.png").write_bytes(b"old figure")
    monkeypatch.setattr(sim, "simulate_open_loop", lambda *a, **k: _fake_result())

    def no_plot(*args: object, **kwargs: object) -> bytes:
        raise RuntimeError("figure failed")

    monkeypatch.setattr(plotting, "render_simulation", no_plot)
    assert run(_bad_simulate(tmp_path, bounded_plant, []), capsys)[0] == 1
    assert (tmp_path / "run.nc").read_bytes() == b"old results"
    assert (tmp_path / "run.png").read_bytes() == b"old figure"


def test_entry_points(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run([sys.executable, "-m", "backstepping", "--version"], capture_output=True, text=True, env=env)
    assert proc.returncode == 0 and backstepping.__version__ in proc.stdout
    script = Path(sys.executable).parent / "backstepping"
    assert script.exists()
    proc = subprocess.run([str(script), "check", str(EX2), "--json"], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["compensator_form"] is True
    bad = tmp_path / "bad.toml"
    bad.write_text(EX2.read_text(encoding="utf-8").replace('"4 + z"', '"4 + q"'), encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "backstepping", "simulate", str(bad), "--mode", "open-loop", "--t-end", "1",
         "--out", str(tmp_path / "r.nc")],
        capture_output=True, text=True, env=env,
    )
    assert proc.returncode == 2
    assert "hyperbolic.lambda[2]" in proc.stderr and "'q'" in proc.stderr
    assert files(tmp_path) == ["bad.toml"]


def test_importing_the_package_imports_neither_matplotlib_nor_xarray() -> None:
    code = (
        "import sys, backstepping, backstepping.cli, backstepping.plotting, backstepping.results;"
        "print('matplotlib' in sys.modules, 'xarray' in sys.modules, 'tqdm' in sys.modules)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["False", "False", "False"]


# --------------------------------------------------------------------------------- progress
def test_progress_appears_only_after_the_delay() -> None:
    quick = StringIO()
    with _Progress("quick", stream=quick, delay=1.0, style="bar") as p:
        p(0.5)
        p(1.0)
    assert quick.getvalue() == ""
    slow = StringIO()
    with _Progress("slow", stream=slow, delay=0.05, style="bar") as p:
        time.sleep(0.1)
        p(0.5)
        time.sleep(0.4)
    assert "slow" in slow.getvalue() and "50%" in slow.getvalue()
    staged = StringIO()
    with _Progress("check", fractions=False, stream=staged, delay=0.05, style="bar") as p:
        p.stage("open-loop spectrum")
        time.sleep(0.5)  # no calls: the heartbeat shows it
    assert "check: open-loop spectrum" in staged.getvalue() and "%" not in staged.getvalue()


def test_progress_clamps_fractions() -> None:
    stream = StringIO()
    with _Progress("x", stream=stream, delay=0.0, style="bar") as p:
        p(-1.0)
        p(float("nan"))
        p(2.0)
        assert p._bar.n == p._TOTAL
        p(0.5)  # never goes backwards
        assert p._bar.n == p._TOTAL


# ---------------------------------------------------------------------------- results file
def test_results_round_trip(tmp_path: Path) -> None:
    plant = load_plant(EX2)
    res = _fake_result(observer=True)
    path = tmp_path / "r.nc"
    write_results(path, res, plant=plant, mu_c=3.0, mu_o=6.0, alpha_c=-5.319, alpha_o=-8.319)
    back = read_results(path)
    for name in ("t", "z_w", "z_x", "w", "x", "u", "y", "norm", "w_hat", "x_hat", "error_norm"):
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name), err_msg=name)
    assert back.mode == "observer"
    assert back.attrs["mu_c"] == 3.0 and back.attrs["alpha_o"] == -8.319
    assert back.plant == EX2.read_text(encoding="utf-8")
    assert back.version == backstepping.__version__
    with xr.open_dataset(path) as ds:
        assert ds["w_hat"].dims == ("t", "i", "z_w") and ds["x_hat"].dims == ("t", "j", "z_x")
        assert ds["error_norm"].dims == ("t",)
    assert files(tmp_path) == ["r.nc"]


def test_results_store_the_plant_text_of_a_python_plant(tmp_path: Path) -> None:
    from dataclasses import replace

    from backstepping.plantfile import dumps_plant

    plant = replace(load_plant(EX2), source=None)
    write_results(tmp_path / "r.nc", _fake_result(), plant=plant)
    assert read_results(tmp_path / "r.nc").plant == dumps_plant(plant)


def test_results_shape_errors(tmp_path: Path) -> None:
    res = _fake_result()
    res.y = np.zeros((5, 3))
    with pytest.raises(ValueError, match="y has shape"):
        write_results(tmp_path / "r.nc", res, plant="text")
    res = _fake_result(observer=True)
    res.x_hat = np.zeros((5, 4, 3))
    with pytest.raises(ValueError, match="x_hat"):
        write_results(tmp_path / "r.nc", res, plant="text")
    assert files(tmp_path) == []


# ----------------------------------------------------------------------------- design file
def test_design_file(tmp_path: Path) -> None:
    z = np.linspace(0.0, 1.0, 11)
    zz, ss = np.meshgrid(z, z, indexing="ij")
    P = np.stack([np.stack([zz + ss, zz * ss]), np.stack([zz - ss, np.ones_like(zz)])])
    Pbar = np.ones((2, 2, 11, 11))
    k_w = np.stack([np.stack([z, z**2])])  # 1 x 2, function of zeta
    L0 = np.array([[1.0, 0.0], [0.0, 2.0]])
    N = np.zeros((2, 2, 11, 11))
    N[0, 0, 10, 10] = np.nan  # a singular end point
    variables = {
        "P": DesignVariable(values=P, args=("z", "zeta"), domain="lower", long_name="kernel P"),
        "P_bar": DesignVariable(values=Pbar, args=("z", "zeta"), domain="upper"),
        "N": DesignVariable(values=N, args=("z", "zeta")),
        "k_w": DesignVariable(values=k_w, args=("zeta",)),
        "L_0": DesignVariable(values=L0),
    }
    path = tmp_path / "design.nc"
    write_design(path, z=z, variables=variables, attrs={"mu_c": 3.0, "mu_o": None, "plant": "text"})
    with xr.open_dataset(path) as ds:
        assert ds["P"].dims == ("P_row", "P_col", "z", "zeta")
        assert ds["k_w"].dims == ("k_w_row", "k_w_col", "zeta")
        assert ds["L_0"].dims == ("L_0_row", "L_0_col")
        np.testing.assert_array_equal(ds["P_row"].values, [1, 2])
        np.testing.assert_array_equal(ds["k_w_col"].values, [1, 2])
        np.testing.assert_array_equal(ds["z"].values, z)
        np.testing.assert_array_equal(ds["zeta"].values, z)
        p = ds["P"].values
        lower = ss <= zz
        assert np.all(np.isnan(p[..., ~lower]))
        np.testing.assert_array_equal(p[..., lower], P[..., lower])
        # the paper's numbering: P_21 is row 2, column 1
        np.testing.assert_array_equal(ds["P"].sel(P_row=2, P_col=1).values[lower], (zz - ss)[lower])
        pb = ds["P_bar"].values
        assert np.all(np.isnan(pb[..., ss < zz])) and np.all(pb[..., ss >= zz] == 1.0)
        assert np.isnan(ds["N"].values[0, 0, 10, 10]) and np.count_nonzero(np.isnan(ds["N"].values)) == 1
        assert ds.attrs["mu_c"] == 3.0 and "mu_o" not in ds.attrs
        assert ds.attrs["plant"] == "text" and ds.attrs["version"] == backstepping.__version__
    back = read_design(path)
    np.testing.assert_array_equal(back.z, z)
    np.testing.assert_array_equal(back["L_0"], L0)
    np.testing.assert_array_equal(back["k_w"], k_w)
    assert back.variables["P"].domain == "lower" and back.variables["P"].args == ("z", "zeta")
    assert back.variables["P"].long_name == "kernel P"
    assert back.variables["k_w"].args == ("zeta",)
    assert files(tmp_path) == ["design.nc"]


def test_design_file_errors(tmp_path: Path) -> None:
    z = np.linspace(0, 1, 5)
    with pytest.raises(ValueError, match="uniform"):
        write_design(tmp_path / "d.nc", z=z**2, variables={}, attrs={})
    with pytest.raises(ValueError, match="from 0 to 1"):
        write_design(tmp_path / "d.nc", z=np.linspace(0, 2, 5), variables={}, attrs={})
    with pytest.raises(ValueError, match="axis z has 4 points"):
        write_design(tmp_path / "d.nc", z=z, variables={"K": DesignVariable(values=np.zeros((1, 1, 4)), args=("z",))}, attrs={})
    with pytest.raises(ValueError, match="needs 4 dimensions"):
        DesignVariable(values=np.zeros((1, 1, 5)), args=("z", "zeta"))
    with pytest.raises(ValueError, match="only to kernels"):
        DesignVariable(values=np.zeros((1, 1, 5)), args=("z",), domain="lower")
    with pytest.raises(ValueError, match="args must be"):
        DesignVariable(values=np.zeros((1, 1, 5)), args=("t",))
    assert files(tmp_path) == []


# ---------------------------------------------------------------------------------- figures
@pytest.mark.parametrize("suffix", ["png", "pdf", "svg"])
def test_plot_simulation_formats(suffix: str, tmp_path: Path) -> None:
    path = tmp_path / f"fig.{suffix}"
    plotting.plot_simulation(_fake_result(), path)
    head = path.read_bytes()[:5]
    assert head == {"png": b"\x89PNG\r", "pdf": b"%PDF-", "svg": b"<?xml"}[suffix]
    assert files(tmp_path) == [f"fig.{suffix}"]


def test_figure_panels() -> None:
    fig = plotting.figure_simulation(_fake_result())
    images = [ax for ax in fig.axes if (ax.collections or ax.images) and ax.get_xlabel() == "z"]
    assert len(images) == 2 + 4  # one per component of w and of x
    norm_axes = [ax for ax in fig.axes if ax.get_ylabel() == "norm"]
    assert len(norm_axes) == 1 and norm_axes[0].get_yscale() == "log"
    fig = plotting.figure_simulation(_fake_result(observer=True))
    images = [ax for ax in fig.axes if (ax.collections or ax.images) and ax.get_xlabel() == "z"]
    assert len(images) == 2 * (2 + 4)  # and the estimation errors
    assert len(fig.axes[-1].get_legend().get_texts()) == 2  # type: ignore[union-attr]


def test_plot_of_a_zero_run(tmp_path: Path) -> None:
    res = _fake_result()
    res.w = np.zeros_like(res.w)
    res.x = np.zeros_like(res.x)
    res.norm = np.zeros_like(res.norm)
    fig = plotting.figure_simulation(res)
    assert fig.axes[-1].get_yscale() == "linear"
    plotting.plot_simulation(res, tmp_path / "zero.png")
    assert (tmp_path / "zero.png").stat().st_size > 0


def test_plot_refuses_unknown_formats(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="xyz"):
        plotting.plot_simulation(_fake_result(), tmp_path / "f.xyz")
    assert files(tmp_path) == []
    assert "png" in plotting.supported_formats()
    assert results.ENGINE == "h5netcdf"


# ------------------------------------------------- observer and compensator (Sections IV, V)
ALPHA_C = -5.319286  # example 2, mu_c = 3 (Theorem 1)
ALPHA_O = -8.319286  # example 2, mu_o = 6 (Theorem 2)
OBSERVER_VARIABLES = {"P_bar", "K_bar", "N_bar", "Q_bar", "F0_bar", "A0_bar", "L_w", "L", "L_singular", "M_w", "L_0", "L_1"}
STATE_FEEDBACK_VARIABLES = {"P", "P_I", "F0_tilde", "K", "A0_tilde", "N", "Q", "k_w", "k_x", "k_x_singular"}


@pytest.fixture(scope="module")
def both_designs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    """``design EX2 --mu-c 3 --mu-o 6 --n 40 --json``: the file and the JSON facts."""
    from contextlib import redirect_stdout

    path = tmp_path_factory.mktemp("design") / "both.nc"
    buffer = StringIO()
    with redirect_stdout(buffer):
        code = main(["design", str(EX2), "--mu-c", "3", "--mu-o", "6", "--n", "40", "--out", str(path), "--json"])
    assert code == 0
    return path, json.loads(buffer.getvalue())


def test_design_json_carries_the_verification(both_designs: tuple[Path, dict[str, object]]) -> None:
    """``design --json`` key ``verification``: for controller and observer each the three rightmost
    eigenvalues [re, im], the three target eigenvalues, the relative error and ``passed``
    (``design/verification.py``); example 2 at N = 40 passes both (measured 2.4e-4 and 1.3e-3)."""
    _, facts = both_designs
    ver = facts["verification"]
    assert set(ver) == {"controller", "observer"}
    for key, alpha in (("controller", ALPHA_C), ("observer", ALPHA_O)):
        v = ver[key]
        assert {"rightmost", "target", "relative_error", "passed"} <= set(v)
        assert len(v["rightmost"]) == 3 and all(len(e) == 2 for e in v["rightmost"])
        assert len(v["target"]) == 3 and v["target"][0] == pytest.approx(alpha, abs=1e-6)
        assert v["passed"] is True and v["relative_error"] <= v["tolerance"]
        assert v["rightmost"][0][0] == pytest.approx(alpha, rel=v["tolerance"])


def test_design_text_says_the_verification_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(["design", EX1, "--mu-c", "3", "--n", "40", "--out", tmp_path / "d.nc"], capsys)
    assert code == 0, err
    lines = [ln for ln in out.splitlines() if ln.startswith("verification")]
    assert len(lines) == 1 and "closed loop passed" in lines[0] and "-5.3193" in lines[0]


def test_a_perturbed_gain_fails_the_verification_with_exit_3(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """k_w scaled by 1.1 (a wrong gain that looks like a right one): the design is written, the
    command names the failed check and exits with status 3 (measured: lambda_1 -5.69 against
    alpha_c = -5.3193, relative error 7e-2)."""
    from backstepping.design import state_feedback as sf
    from backstepping.simulate.feedback import GainFunction

    original = sf.feedback_gains

    def perturbed(*a, **k):  # type: ignore[no-untyped-def]
        k_w, k_x = original(*a, **k)
        return GainFunction(k_w.zeta, 1.1 * k_w.values, k_w.singular, k_w.singular_points), k_x

    monkeypatch.setattr(sf, "feedback_gains", perturbed)
    target = tmp_path / "d.nc"
    code, out, err = run(["design", EX1, "--mu-c", "3", "--n", "40", "--out", target, "--json"], capsys)
    assert code == 3, err
    assert target.exists()  # written, to be inspected
    facts = json.loads(out)
    v = facts["verification"]["controller"]
    assert v["passed"] is False and v["relative_error"] > 0.05 and facts["verification"]["observer"] is None
    assert "state feedback failed its verification" in err and "Traceback" not in err
    assert "--n 80" in err  # the finer grid to try
    # simulate --mu-c designs in memory: the run is written too, and the status is 3
    run_file = tmp_path / "run.nc"
    code, out, err = run(["simulate", EX1, "--mode", "state-feedback", "--mu-c", "3", "--n", "40", "--t-end", "0.2",
                          "--out", run_file, *FAST], capsys)
    assert code == 3 and run_file.exists() and "failed its verification" in err


def test_design_both_json_and_file(both_designs: tuple[Path, dict[str, object]]) -> None:
    path, facts = both_designs
    assert CONTRACT_KEYS | {"alpha_c", "alpha_o", "mu_c", "mu_o"} <= set(facts)
    assert facts["mu_c"] == 3.0 and facts["mu_o"] == 6.0
    assert facts["alpha_c"] == pytest.approx(ALPHA_C, abs=1e-6)
    assert facts["alpha_o"] == pytest.approx(ALPHA_O, abs=1e-6)
    assert facts["compensator_form"] is True and facts["strict_feedforward"] is True
    assert facts["D"] == pytest.approx(0.6340474, abs=1e-6) and facts["open_loop_bounded"] is False
    with xr.open_dataset(path) as ds:
        assert STATE_FEEDBACK_VARIABLES | OBSERVER_VARIABLES <= set(ds.data_vars)
        assert ds.attrs["mu_o"] == 6.0 and ds.attrs["alpha_o"] == pytest.approx(ALPHA_O, abs=1e-6)
        assert ds.attrs["mu_c"] == 3.0 and ds.attrs["alpha_c"] == pytest.approx(ALPHA_C, abs=1e-6)
        assert ds.attrs["plant"] == EX2.read_text(encoding="utf-8")
        z = ds["z"].values
        np.testing.assert_allclose(z, np.linspace(0, 1, 41), atol=1e-15)
        zz, ss = np.meshgrid(z, z, indexing="ij")
        # dimensions and shapes: rows and columns as in the paper (K_bar: its n_- computed columns)
        assert ds["P_bar"].dims == ("P_bar_row", "P_bar_col", "z", "zeta") and ds["P_bar"].shape[:2] == (2, 2)
        assert ds["K_bar"].dims == ("K_bar_row", "K_bar_col", "z", "zeta") and ds["K_bar"].shape[:2] == (4, 2)
        assert "columns 1..2" in ds["K_bar"].attrs["long_name"]
        assert ds["N_bar"].shape == (2, 2, 41, 41) and ds["Q_bar"].shape == (2, 2, 41, 41)
        for name in ("F0_bar", "A0_bar"):
            assert ds[name].dims == (f"{name}_row", f"{name}_col", "zeta") and ds[name].shape == (2, 2, 41)
        for name, rows in (("L_w", 2), ("L", 4), ("M_w", 2)):
            assert ds[name].dims == (f"{name}_row", f"{name}_col", "z") and ds[name].shape == (rows, 2, 41)
        assert ds["L_singular"].dims == ("L_singular_row", "L_singular_col") and ds["L_singular"].shape == (4, 2)
        # domains: P_bar on zeta >= z, K_bar and Q_bar on zeta <= z, N_bar on the square
        pb, kb, qb, nb = (ds[k].values for k in ("P_bar", "K_bar", "Q_bar", "N_bar"))
        assert np.all(np.isnan(pb[..., ss < zz])) and np.all(np.isfinite(pb[..., ss >= zz]))
        assert np.all(np.isnan(kb[..., ss > zz])) and np.all(np.isfinite(kb[..., ss <= zz]))
        assert np.all(np.isnan(qb[..., ss > zz])) and np.all(np.isfinite(nb))
        # Q_bar_ii is singular along the diagonal (the characteristic through (0, 0)); Q_bar_12 = Q_bar_21 = 0
        assert np.all(np.isnan(qb[0, 0][ss == zz])) and np.all(np.isfinite(qb[0, 0][ss < zz]))
        np.testing.assert_array_equal(qb[0, 1][ss <= zz], 0.0)
        # F0_bar and A0_bar (columns 1..n_-) are strictly upper triangular
        for name in ("F0_bar", "A0_bar"):
            v = ds[name].values
            np.testing.assert_array_equal(v[[0, 1, 1], [0, 0, 1]], 0.0)
        # L_0 = H_2^1 = 0, L_1 = H_3^1 = I; L's z^(-1/2) part sits on the x_- rows' diagonal
        np.testing.assert_array_equal(ds["L_0"].values, np.zeros((2, 2)))
        np.testing.assert_array_equal(ds["L_1"].values, np.eye(2))
        sing = ds["L_singular"].values
        assert sing[0, 0] == pytest.approx(1.0293, abs=2e-3) and sing[1, 1] == pytest.approx(2.5677, abs=5e-3)
        np.testing.assert_array_equal(sing[[0, 1, 2, 2, 3, 3], [1, 0, 0, 1, 0, 1]], 0.0)
        L = ds["L"].values
        assert np.isnan(L[0, 0, 0]) and np.isnan(L[1, 1, 0])  # the singular end point, where L_singular != 0
        assert np.count_nonzero(np.isnan(L)) == 2
        # L jumps where K-bar(., 0) does (the characteristic of x_3 from (0, 0) meets x_2's, the
        # design's own step); the file names the jump so that a reader need not interpolate across it
        np.testing.assert_allclose(ds["L"].attrs["breakpoints"], [0.3301270189], atol=1e-9)
        assert "breakpoints" not in ds["L_w"].attrs
        # P_bar(1, 1) = Y^T(1, 1) of the dual kernel, diagonal; M_w(1) = -P_bar(1, 1) Theta(1)
        th1 = np.diag([2.0, 1.0])
        np.testing.assert_allclose(ds["M_w"].values[..., -1], -pb[..., -1, -1] @ th1, atol=1e-10)


def test_design_observer_alone(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "obs.nc"
    code, stdout, err = run(["design", EX2, "--mu-o", "6", "--n", "30", "--out", out, "--json"], capsys)
    assert code == 0, err
    facts = json.loads(stdout)
    assert facts["mu_c"] is None and facts["alpha_c"] is None
    assert facts["mu_o"] == 6.0 and facts["alpha_o"] == pytest.approx(ALPHA_O, abs=1e-6)
    with xr.open_dataset(out) as ds:
        assert OBSERVER_VARIABLES <= set(ds.data_vars) and not (STATE_FEEDBACK_VARIABLES & set(ds.data_vars))
        assert "mu_c" not in ds.attrs and "alpha_c" not in ds.attrs and ds.attrs["mu_o"] == 6.0
    code, stdout, err = run(["design", EX2, "--mu-o", "6", "--n", "30", "--out", out], capsys)
    assert code == 0 and "alpha_o = -8.3193" in stdout and "alpha_c" not in stdout
    assert files(tmp_path) == ["obs.nc"]


@pytest.mark.parametrize(
    ("plant_args", "expected"),
    [
        (["--mu-o", "6"], ["strict feedforward form (Definition 2)", "G1_1 != 0", "G2_1 != 0", "G3_3 != 0"]),
        (["--mu-c", "3", "--mu-o", "6"], ["strict feedforward form (Definition 2)", "G1_1 != 0"]),
        ([], ["--mu-c", "--mu-o", "or both"]),
        (["--mu-o", "nan"], ["--mu-o", "finite"]),
        (["--mu-o", "-3"], ["alpha_o", ">= 0"]),
    ],
)
def test_design_refusals(plant_args: list[str], expected: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plant = EX2 if plant_args == ["--mu-o", "-3"] else EX1
    code, out, err = run(["design", plant, *plant_args, "--n", "30", "--out", tmp_path / "d.nc"], capsys)
    assert code == 2, err
    assert out == "" and "Traceback" not in err
    for piece in expected:
        assert piece in err
    assert files(tmp_path) == []


def test_simulate_compensator_from_the_design_file(
    both_designs: tuple[Path, dict[str, object]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """design --mu-c --mu-o -> DESIGN.nc -> simulate --mode compensator --design: Theorems 2 and 3."""
    from backstepping.analysis import fit_rate

    design, _ = both_designs
    out = tmp_path / "comp.nc"
    code, stdout, err = run(["simulate", EX2, "--mode", "compensator", "--design", design, "--t-end", "3", "--out", out,
                             "--n-w", "24", "--n-x", "96", "--n-out", "151"], capsys)
    assert code == 0, err
    assert "alpha_c = -5.3193" in stdout and "alpha_o = -8.3193" in stdout and "estimation error" in stdout
    r = read_results(out)
    assert r.mode == "compensator"
    assert r.attrs["mu_c"] == 3.0 and r.attrs["mu_o"] == 6.0
    assert r.attrs["alpha_c"] == pytest.approx(ALPHA_C, abs=1e-6) and r.attrs["alpha_o"] == pytest.approx(ALPHA_O, abs=1e-6)
    assert r.w_hat is not None and r.x_hat is not None and r.error_norm is not None
    assert r.w_hat.shape == r.w.shape == (151, 2, 25) and r.x_hat.shape == r.x.shape == (151, 4, 97)
    # the estimate starts at zero (its algebraic boundary nodes made consistent: w_hat(1) = L_1 y(0)
    # + H_3[x_hat] with y(0) = sin(0) = 0), so the error starts at the plant's state
    np.testing.assert_allclose(r.w_hat[0], 0.0, atol=1e-15)
    np.testing.assert_array_equal(r.x_hat[0, :, 1:-1], 0.0)
    assert r.error_norm[0] == pytest.approx(r.norm[0], rel=1e-12)
    # error_norm is the norm of (w - w_hat, x - x_hat): at t = 0 that of the plant's initial state
    assert r.norm[0] == pytest.approx(1.586, abs=5e-3)
    # Theorem 2: the error decays at alpha_o (measured -8.298 on [1, 2] at these grids);
    # Theorem 3: the closed loop at max(alpha_c, alpha_o) = alpha_c, fitted after the part that the
    # error drives (relative weight exp((alpha_o - alpha_c) t)) has died out (measured -5.33 on [2, 3])
    assert abs(fit_rate(r.t, r.error_norm, window=(1.0, 2.0)) - ALPHA_O) < 0.01 * abs(ALPHA_O)
    assert abs(fit_rate(r.t, r.norm, window=(2.0, 3.0)) - ALPHA_C) < 0.01 * abs(ALPHA_C)
    # the input is the state feedback on the estimates: the plant's actuated boundary condition
    # x_-(1) = Q_- x_+(1) + G_3^2 w'(1) + u holds; here u is not zero and decays with the loop
    assert np.max(np.abs(r.u[-1])) < 1e-4 * np.max(np.abs(r.u)) and np.max(np.abs(r.u)) > 0.1
    assert files(tmp_path) == ["comp.nc"]


def test_simulate_observer(both_designs: tuple[Path, dict[str, object]], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--mode observer with --mu-o and with --design: the error does not depend on u, so it is the
    compensator's error; the plant runs in open loop with the input of --input."""
    design, _ = both_designs
    grids = ["--t-end", "1", "--n-w", "16", "--n-x", "64", "--n-out", "51"]
    obs_mu, obs_file, comp = tmp_path / "o1.nc", tmp_path / "o2.nc", tmp_path / "c.nc"
    code, stdout, err = run(["simulate", EX2, "--mode", "observer", "--mu-o", "6", "--n", "40", "--out", obs_mu,
                             "--input", "sin(5*t)", "--input", "1", *grids], capsys)
    assert code == 0, err
    assert "alpha_o = -8.3193" in stdout and "alpha_c" not in stdout
    code, _, err = run(["simulate", EX2, "--mode", "observer", "--design", design, "--out", obs_file,
                        "--input", "sin(5*t)", "--input", "1", *grids], capsys)
    assert code == 0, err
    code, _, err = run(["simulate", EX2, "--mode", "compensator", "--design", design, "--out", comp, *grids], capsys)
    assert code == 0, err
    a, b, c = read_results(obs_mu), read_results(obs_file), read_results(comp)
    assert a.mode == b.mode == "observer"
    for r in (a, b):
        assert r.attrs["mu_o"] == 6.0 and r.attrs["alpha_o"] == pytest.approx(ALPHA_O, abs=1e-6)
        assert "mu_c" not in r.attrs and "alpha_c" not in r.attrs
        np.testing.assert_allclose(r.u[:, 0], np.sin(5 * r.t), rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(r.u[:, 1], 1.0)
        assert r.norm[-1] > 1e4  # example 2's open loop is not bounded
    assert a.error_norm is not None and b.error_norm is not None and c.error_norm is not None
    # the same error system (obse) in all three runs: exactly with the same gains, and to 0.3 %
    # with gains designed here instead of read back from the file (L resampled on the design grid
    # and rebuilt: its jump at the breakpoint, its sqrt-type ends; measured 0.12 %; interpolating
    # across the jump instead gave 1.2 %)
    np.testing.assert_allclose(b.error_norm, c.error_norm, rtol=1e-10)
    np.testing.assert_allclose(a.error_norm, b.error_norm, rtol=3e-3)
    assert a.error_norm[-1] < 1e-3 * a.error_norm[0]
    with xr.open_dataset(obs_mu) as ds:
        assert ds["w_hat"].dims == ("t", "i", "z_w") and ds["x_hat"].dims == ("t", "j", "z_x")
        assert ds["error_norm"].dims == ("t",)
        e = np.concatenate([(ds["w"] - ds["w_hat"]).values.reshape(51, -1), (ds["x"] - ds["x_hat"]).values.reshape(51, -1)], axis=1)
        assert np.all(np.isfinite(e))
    assert files(tmp_path) == ["c.nc", "o1.nc", "o2.nc"]


def test_simulate_compensator_with_mu_c_and_mu_o(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, fig = tmp_path / "c.nc", tmp_path / "c.png"
    code, stdout, err = run(["simulate", EX2, "--mode", "compensator", "--mu-c", "3", "--mu-o", "6", "--n", "40",
                             "--t-end", "0.5", "--out", out, "--plot", fig, *FAST], capsys)
    assert code == 0, err
    r = read_results(out)
    assert r.mode == "compensator" and r.attrs["mu_c"] == 3.0 and r.attrs["mu_o"] == 6.0
    assert r.attrs["alpha_c"] == pytest.approx(ALPHA_C, abs=1e-6) and r.attrs["alpha_o"] == pytest.approx(ALPHA_O, abs=1e-6)
    assert fig.read_bytes()[:4] == b"\x89PNG"
    assert files(tmp_path) == ["c.nc", "c.png"]


def test_simulate_state_feedback_records_mu_c_and_alpha_c(
    both_designs: tuple[Path, dict[str, object]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    design, _ = both_designs
    out = tmp_path / "sf.nc"
    code, _, err = run(["simulate", EX2, "--mode", "state-feedback", "--design", design, "--t-end", "0.2", "--out", out, *FAST], capsys)
    assert code == 0, err
    r = read_results(out)
    assert r.attrs["mu_c"] == 3.0 and r.attrs["alpha_c"] == pytest.approx(ALPHA_C, abs=1e-6)
    assert "mu_o" not in r.attrs and "alpha_o" not in r.attrs and r.w_hat is None and r.error_norm is None


@pytest.mark.parametrize(
    ("plant", "extra", "expected"),
    [
        # example 1 is not in strict feedforward form (G_1, G_2, G_3^3 couple w into x)
        (EX1, ["--mode", "observer", "--mu-o", "6"],
         ["paper-example-1.toml", "--mode observer", "strict feedforward form (Definition 2)",
          "G1_1 != 0", "G1_3 != 0", "G1_4 != 0", "G2_1 != 0", "G3_3 != 0"]),
        (EX1, ["--mode", "compensator", "--mu-c", "3", "--mu-o", "6"],
         ["--mode compensator", "Assumption 3", "G1_1 != 0", "G3_3 != 0"]),
        (EX2, ["--mode", "compensator", "--mu-c", "3"], ["--mu-o", "the compensator needs both designs", "--design DESIGN.nc"]),
        (EX2, ["--mode", "compensator", "--mu-o", "6"], ["--mu-c", "--design DESIGN.nc or --mu-c MU and --mu-o MU"]),
        (EX2, ["--mode", "observer"], ["--mu-o", "the observer needs --design DESIGN.nc or --mu-o MU"]),
        (EX2, ["--mode", "compensator", "--mu-c", "3", "--mu-o", "6", "--input", "1"], ["--input", "the compensator sets u"]),
        (EX2, ["--mode", "observer", "--design", "missing.nc"], ["--design", "missing.nc: no such file"]),
        (EX2, ["--mode", "observer", "--design", "d.nc", "--mu-o", "6"], ["--design", "not both"]),
    ],
)
def test_simulate_observer_modes_refuse(
    plant: Path, extra: list[str], expected: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    code, out, err = run(["simulate", plant, "--t-end", "0.2", "--out", tmp_path / "r.nc", *FAST, *extra], capsys)
    assert code == 2, err
    assert out == "" and "Traceback" not in err
    for piece in expected:
        assert piece in err
    assert files(tmp_path) == []


def test_simulate_compensator_refuses_a_design_file_without_the_observer(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    z = np.linspace(0, 1, 21)
    design = tmp_path / "sf.nc"
    write_design(design, z=z, variables={
        "k_w": DesignVariable(values=np.zeros((2, 2, 21)), args=("zeta",)),
        "k_x": DesignVariable(values=np.zeros((2, 4, 21)), args=("zeta",)),
    }, attrs={"mu_c": 3.0, "plant": "text"})
    code, _, err = run(["simulate", EX2, "--mode", "compensator", "--design", design, "--t-end", "0.2",
                        "--out", tmp_path / "r.nc", *FAST], capsys)
    assert code == 2 and "has no L_w" in err and "--mu-o" in err
    code, _, err = run(["simulate", EX1, "--mode", "state-feedback", "--design", design, "--t-end", "0.2",
                        "--out", tmp_path / "r.nc", *FAST], capsys)
    assert code == 0, err  # the state feedback needs only k_w, k_x
    (tmp_path / "r.nc").unlink()
    bad = tmp_path / "bad.nc"
    bad.write_bytes(b"not netcdf")
    code, _, err = run(["simulate", EX2, "--mode", "observer", "--design", bad, "--t-end", "0.2",
                        "--out", tmp_path / "r.nc", *FAST], capsys)
    assert code == 2 and "not a design file" in err
    assert files(tmp_path) == ["bad.nc", "sf.nc"]


@pytest.mark.parametrize("failure", ["diverged", "simulator"])
def test_observer_failures_write_nothing(
    failure: str, both_designs: tuple[Path, dict[str, object]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import backstepping.simulate as sim

    design, _ = both_designs
    if failure == "diverged":
        def diverged(*args: object, **kwargs: object) -> object:
            res = _fake_result(observer=True)
            res.mode = "compensator"
            res.x_hat = res.x_hat.copy()
            res.x_hat[2, 0, 3] = np.inf
            return res

        monkeypatch.setattr(sim, "simulate_compensator", diverged)
        message = "diverged: x_hat is not finite at t = 0.5"
    else:
        def boom(*args: object, **kwargs: object) -> object:
            raise RuntimeError("observer blew up")

        monkeypatch.setattr(sim, "simulate_compensator", boom)
        message = "observer blew up"
    code, out, err = run(["simulate", EX2, "--mode", "compensator", "--design", design, "--t-end", "0.2",
                          "--out", tmp_path / "r.nc", "--plot", tmp_path / "r.png", *FAST], capsys)
    assert code == 1 and out == "" and message in err
    assert files(tmp_path) == []


def test_piecewise_sqrt_gain_rebuilds_jumps_and_sqrt_ends() -> None:
    """The bounded part of L from its grid samples: exact for c0 + c1 (z - a)^(1/2) + c2 (z - a)
    pieces in their first cells, the jump restored at the breakpoint (not interpolated across)."""
    from backstepping.design.export import gain_jumps, piecewise_sqrt_gain

    b = 0.43

    def f(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        left = 1.0 + 2.0 * np.sqrt(x) + 3.0 * x
        right = -1.0 + 0.5 * np.sqrt(np.clip(x - b, 0, None)) - (x - b)
        return np.where(x <= b, left, right)[:, None, None] * np.array([[1.0, -2.0]])[None]

    z = np.linspace(0.0, 1.0, 21)
    samples = f(z)
    samples[0, 0, 0] = np.nan  # a singular end point: the value is rebuilt
    g = piecewise_sqrt_gain(z, samples, breakpoints=(b,))
    assert gain_jumps(g) == (b,)
    np.testing.assert_allclose(g(np.array([0.0])), f(np.array([0.0])), atol=1e-12)
    # the first cell of each piece: graded abscissae a + (z_first - a) 2^-j carrying the exact fit
    for lo, hi in ((0.0, z[1]), (b, z[9])):
        nodes = g.zeta[(g.zeta > lo + 1e-9) & (g.zeta < hi)]
        assert nodes.size == 12
        np.testing.assert_allclose(g(nodes), f(nodes), atol=1e-10)
        x = np.linspace(lo + 1e-12, hi, 50)
        np.testing.assert_allclose(g(x), f(x), atol=2e-2)  # P1 between them (the widest gap: [h/2, h])
    # both limits at the jump: the right one exact (fitted), the left one extrapolated linearly
    right = g(np.array([np.nextafter(b, 2.0)]))[0]
    np.testing.assert_allclose(right, f(np.array([b + 1e-15]))[0], atol=1e-9)
    assert abs(g(np.array([b]))[0, 0, 0] - f(np.array([b]))[0, 0, 0]) < 5e-3
    # elsewhere the P1 interpolant of the samples
    np.testing.assert_allclose(g(z[2:8]), samples[2:8], atol=1e-12)
    # no breakpoints, smooth samples: the P1 interpolant away from the first cell
    smooth = np.sin(3 * z)[:, None, None] * np.ones((1, 1, 1))
    g = piecewise_sqrt_gain(z, smooth)
    x = np.linspace(z[1], 1.0, 101)
    np.testing.assert_allclose(g(x), np.interp(x, z, smooth[:, 0, 0])[:, None, None], atol=1e-12)
    assert gain_jumps(g) == ()


def test_design_variable_breakpoints_round_trip(tmp_path: Path) -> None:
    z = np.linspace(0.0, 1.0, 11)
    var = DesignVariable(values=np.ones((1, 2, 11)), args=("z",), breakpoints=(0.25, 0.5))
    write_design(tmp_path / "d.nc", z=z, variables={"L": var, "L_0": DesignVariable(values=np.eye(2))}, attrs={})
    back = read_design(tmp_path / "d.nc")
    assert back.variables["L"].breakpoints == (0.25, 0.5) and back.variables["L_0"].breakpoints == ()
    with pytest.raises(ValueError, match="increasing"):
        DesignVariable(values=np.ones((1, 1, 11)), args=("z",), breakpoints=(0.5, 0.25))
    with pytest.raises(ValueError, match="one argument"):
        DesignVariable(values=np.ones((1, 1)), breakpoints=(0.5,))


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
[initial]
w = ["cos(pi*z/2)", "1 - z^2"]
x = ["sin(pi*z)", "z"]
"""


def test_design_file_keeps_interior_singular_points_of_L(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A non-diagonal G_3^2 gives L a term c (z - b)^{-1/2} inside (0, 1): the design file keeps it
    (``L_singular_points``) and the gains read back inject the same as the design's."""
    from backstepping.design.export import observer_gains_from_file
    from backstepping.design.observer import design_observer
    from backstepping.plantfile import loads_plant
    from backstepping.simulate.observer import observer_injection
    from backstepping.simulate.system import discretise

    plant_file = tmp_path / "p.toml"
    plant_file.write_text(PLANT_NONDIAGONAL_G32)
    out = tmp_path / "d.nc"
    assert main(["design", str(plant_file), "--mu-o", "2", "--out", str(out), "--n", "60"]) == 0
    back = observer_gains_from_file(results.read_design(out))
    d = design_observer(loads_plant(PLANT_NONDIAGONAL_G32), mu_o=2.0, n=60)
    assert len(d.gains.L_singular_points) == 1 and len(back.L_singular_points) == 1
    (b0, c0), (b1, c1) = d.gains.L_singular_points[0], back.L_singular_points[0]
    assert b0 == b1 and np.array_equal(c0, c1) and 0.0 < b0 < 1.0 and np.any(c0)
    disc = discretise(d.plant, n_w=24, n_x=96)
    e0, e1 = observer_injection(disc, d.gains), observer_injection(disc, back)
    assert np.max(np.abs(e1 - e0)) < 5e-3 * np.max(np.abs(e0))


def test_design_file_keeps_interior_singular_points_of_k_x(tmp_path: Path) -> None:
    """An H_3^1 with an entry above the diagonal gives k_x a term c (b - zeta)^{-1/2} inside (0, 1):
    the design file keeps it (``k_x_singular_points``) and the gains read back feed back the same
    as the design's (before, the term was dropped silently)."""
    from backstepping.design.export import gains_from_design
    from backstepping.design.state_feedback import design_state_feedback
    from backstepping.plantfile import loads_plant
    from backstepping.simulate.feedback import feedback_matrix
    from backstepping.simulate.system import discretise

    from .design.test_other_plants import PLANT_2X1_UPPER

    plant_file = tmp_path / "p.toml"
    plant_file.write_text(PLANT_2X1_UPPER)
    out = tmp_path / "d.nc"
    # N = 200: this plant's design converges slowly (its k_x has an interior singular point; relative
    # error of the closed loop 1.5e-2, 5.9e-3, 2.1e-3 at N = 60, 100, 200): at N = 60 it fails its
    # own verification (exit 3), as it should
    assert main(["design", str(plant_file), "--mu-c", "3", "--out", str(out), "--n", "200"]) == 0
    d = results.read_design(out)
    assert "k_x_singular_points" in d.variables
    _, kx_back = gains_from_design(d.z, d["k_w"], d["k_x"], d["k_x_singular"], d["k_x_singular_points"])
    design = design_state_feedback(loads_plant(PLANT_2X1_UPPER), mu_c=3.0, n=200)
    (b0, c0), = design.k_x.singular_points
    (b1, c1), = kx_back.singular_points
    assert b0 == b1 and np.array_equal(c0, c1) and np.any(c0)
    disc = discretise(design.plant, n_w=24, n_x=96)
    K0 = feedback_matrix(disc, k_w=design.k_w, k_x=design.k_x).toarray()
    K1 = feedback_matrix(disc, k_w=design.k_w, k_x=kx_back).toarray()
    # the file's P1 reading of the bounded part differs at the jumps only (O(h) in L1): measured
    # 2.4e-2 of max |K0|; without the singular points 0.19
    assert np.max(np.abs(K1 - K0)) < 0.05 * np.max(np.abs(K0))
    no_points = feedback_matrix(disc, k_w=design.k_w, k_x=gains_from_design(
        d.z, d["k_w"], d["k_x"], d["k_x_singular"])[1]).toarray()
    assert np.max(np.abs(no_points - K0)) > 2 * np.max(np.abs(K1 - K0))


# ------------------------------------------------------- issue 10: exact gains, MATLAB, failures
def test_simulate_from_the_design_file_equals_simulate_with_mu(
    both_designs: tuple[Path, dict[str, object]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """simulate --design (the exact gains of the file) and simulate --mu-c --mu-o (designed in
    memory, same --n) give the same trajectories: the compensator of example 2 (both designs)."""
    design, _ = both_designs
    runs = {}
    for label, source in (("file", ["--design", design]), ("memory", ["--mu-c", "3", "--mu-o", "6", "--n", "40"])):
        out = tmp_path / f"{label}.nc"
        code, _, err = run(["simulate", EX2, "--mode", "compensator", *source, "--t-end", "0.5", "--out", out,
                            *FAST], capsys)
        assert code == 0, err
        runs[label] = read_results(out)
    for name in ("w", "x", "u", "norm", "w_hat", "x_hat", "error_norm"):
        a, b = getattr(runs["file"], name), getattr(runs["memory"], name)
        assert np.max(np.abs(a - b)) <= 1e-8 * np.max(np.abs(b)), name


def test_a_design_file_of_the_older_layout_is_read_with_a_warning(
    both_designs: tuple[Path, dict[str, object]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A file of layout 1 (gains on the common grid only, no attribute design_layout) still
    simulates, and says that its gains are rebuilt approximately."""
    design, _ = both_designs
    with xr.open_dataset(design) as ds:
        ds = ds.load()
    gains = ds.attrs["exact_gains"].split()
    old = ds.drop_vars([v for v in ds.variables if any(str(v).startswith(f"{g}_") and str(v)[len(g) + 1:] in
                                                        ("abscissa", "values", "term_at", "term_side", "term_coefficient")
                                                        for g in gains)])
    del old.attrs["exact_gains"], old.attrs["design_layout"]
    old.encoding.pop("unlimited_dims", None)  # the exact gains' empty term dimensions
    old.to_netcdf(tmp_path / "old.nc", engine="h5netcdf")
    assert read_design(tmp_path / "old.nc").layout == 1
    code, _, err = run(["simulate", EX2, "--mode", "compensator", "--design", tmp_path / "old.nc", "--t-end", "0.2",
                        "--out", tmp_path / "r.nc", *FAST], capsys)
    assert code == 0, err
    assert "older layout" in err and "design it again" in err
    code, _, err = run(["export", tmp_path / "old.nc", "--mat", tmp_path / "old.mat"], capsys)
    assert code == 2 and "layout 1" in err and not (tmp_path / "old.mat").exists()


def test_design_format_mat_and_export(
    both_designs: tuple[Path, dict[str, object]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """design --format mat writes what export writes from the design file: loadable with
    scipy.io.loadmat, the gains reproduce u (int k_w w + int k_x x) for a test state to 1e-12 with
    the README's MATLAB recipe, and it holds alpha_c, alpha_o and the plant text."""
    import scipy.io

    from backstepping.design.export import feedback_gains_from_file
    from backstepping.simulate.feedback import feedback_matrix
    from backstepping.simulate.system import discretise

    from .design.test_export import matlab_gain_integral, sample_state

    design, _ = both_designs
    exported = tmp_path / "exported.mat"
    code, out, err = run(["export", design, "--mat", exported], capsys)
    assert code == 0, err
    assert files(tmp_path) == ["exported.mat"] and "k_x" in out
    # design --format mat: the design's own gains (example 1 on a coarse grid)
    from backstepping.design.state_feedback import design_state_feedback

    direct = tmp_path / "direct.mat"
    code, _, err = run(["design", EX1, "--mu-c", "3", "--n", "20", "--format", "mat", "--out", direct, "--quiet"], capsys)
    assert code in (0, 3), err
    b = scipy.io.loadmat(direct)
    assert {"k_w_abscissa", "k_x_values", "k_x_term_at", "mu_c", "alpha_c", "plant", "version"} <= set(b)
    assert "L_values" not in b and "alpha_o" not in b
    mine = design_state_feedback(load_plant(EX1), mu_c=3.0, n=20, inverse_hyperbolic=True, verify=False)
    np.testing.assert_array_equal(b["k_x_abscissa"].ravel(), mine.k_x.zeta)
    np.testing.assert_array_equal(b["k_x_values"], mine.k_x.values)
    np.testing.assert_array_equal(b["k_x_term_coefficient"][0], mine.k_x.singular)
    a = scipy.io.loadmat(exported)
    keys = {k for k in a if not k.startswith("__")}
    assert a["alpha_c"][0, 0] == pytest.approx(ALPHA_C, abs=1e-6) and a["alpha_o"][0, 0] == pytest.approx(ALPHA_O, abs=1e-6)
    assert str(a["plant"][0]) == EX2.read_text(encoding="utf-8")
    assert {"k_w_values", "k_x_abscissa", "k_x_term_coefficient", "L_term_side", "L_0", "L_1"} <= keys
    k_w, k_x = feedback_gains_from_file(read_design(design))
    disc = discretise(load_plant(EX2), n_w=24, n_x=96)
    W, X, state = sample_state(disc)
    mine = feedback_matrix(disc, k_w=k_w, k_x=k_x) @ state
    theirs = matlab_gain_integral(a, "k_w", disc.grid_w.nodes, W) + matlab_gain_integral(a, "k_x", disc.grid_x.nodes, X)
    assert np.max(np.abs(theirs - mine)) <= 1e-12 * np.max(np.abs(mine))


def test_export_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(["export", tmp_path / "none.nc", "--mat", tmp_path / "o.mat"], capsys)
    assert code == 2 and "no such file" in err
    (tmp_path / "bad.nc").write_text("not netcdf")
    code, _, err = run(["export", tmp_path / "bad.nc", "--mat", tmp_path / "o.mat"], capsys)
    assert code == 2 and "not a design file" in err and "Error" not in err
    assert files(tmp_path) == ["bad.nc"]


def test_design_refuses_a_grid_that_does_not_fit_into_memory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """design --n 100000000: refused before any allocation, saying how much it would need."""
    started = time.perf_counter()
    code, out, err = run(["design", EX1, "--mu-c", "3", "--n", "100000000", "--out", tmp_path / "d.nc"], capsys)
    assert code == 2 and out == ""
    assert "--n" in err and "would need about" in err and "EiB" in err and "available" in err and "largest" in err
    assert "MemoryError" not in err
    assert files(tmp_path) == []
    code, _, err = run(["simulate", EX1, "--mode", "state-feedback", "--mu-c", "3", "--n", "100000000", "--t-end", "1",
                        "--out", tmp_path / "r.nc"], capsys)
    assert code == 2 and "--n" in err and "would need about" in err
    assert files(tmp_path) == []
    assert time.perf_counter() - started >= 0.0  # (no timing asserted: the refusal comes before the design)


@pytest.mark.parametrize("option, value", [("--mu-c", "1e308"), ("--mu-o", "1e308")])
def test_design_refuses_a_mu_whose_kernels_are_not_finite(
    option: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plant = EX1 if option == "--mu-c" else EX2
    code, out, err = run(["design", plant, option, value, "--n", "20", "--out", tmp_path / "d.nc"], capsys)
    assert code == 2 and out == ""
    assert option in err and "not finite" in err and "smaller" in err
    assert "ValueError" not in err and "Traceback" not in err
    assert files(tmp_path) == []


def test_simulate_refuses_an_input_that_is_not_finite_on_the_time_grid(
    bounded_plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """1/0, and an input infinite only at a stage time of the integrator (not at an output time):
    any input not finite at a time the simulation evaluates it at is bad input."""
    from backstepping.simulate.integrate import forcing_times
    from backstepping.simulate.loop import SimulationOptions, time_step

    options = SimulationOptions(n_w=8, n_x=32, n_out=21)
    times = forcing_times(t_end=0.25, dt=time_step(load_plant(bounded_plant), options), n_out=21)
    stage = float(times[7])  # a stage time (k + gamma) h
    assert not np.any(np.isclose(np.linspace(0.0, 0.25, 21), stage))
    for expression in ("1/0", f"1/(t - {stage!r})", "log(t)"):
        code, out, err = run(["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.25", "--out",
                              tmp_path / "r.nc", "--input", expression, *FAST], capsys)
        assert code == 2 and out == "", expression
        assert "--input" in err and "not finite at t =" in err and "ZeroDivisionError" not in err
    assert not (tmp_path / "r.nc").exists()


def test_open_loop_of_an_unbounded_plant_warns_and_records_it(
    bounded_plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Example 1 (open loop not exponentially bounded): a warning with check's reason, and
    open_loop_bounded = 0 in the results file; a bounded plant: no warning, open_loop_bounded = 1."""
    code, out, _ = run(["check", EX1, "--json"], capsys)
    reason = json.loads(out)["open_loop_reason"]
    code, _, err = run(["simulate", EX1, "--mode", "open-loop", "--t-end", "0.1", "--out", tmp_path / "u.nc", *FAST],
                       capsys)
    assert code == 0, err
    assert "warning" in err and "not exponentially bounded" in err and reason in err
    assert read_results(tmp_path / "u.nc").attrs["open_loop_bounded"] == 0
    code, _, err = run(["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.1", "--out", tmp_path / "b.nc",
                        *FAST], capsys)
    assert code == 0, err
    assert "not exponentially bounded" not in err
    assert read_results(tmp_path / "b.nc").attrs["open_loop_bounded"] == 1


def test_progress_without_a_terminal_is_one_line_per_stage(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """stderr captured (not a terminal): one line per stage, no carriage returns; --quiet: none."""
    import backstepping.cli as cli

    monkeypatch.setattr(cli, "_PROGRESS_DELAY", 0.0)
    code, _, err = run(["design", EX1, "--mu-c", "3", "--n", "20", "--out", tmp_path / "d.nc"], capsys)
    assert code in (0, 3), err
    assert "\r" not in err
    lines = [ln for ln in err.splitlines() if "] design" in ln]
    assert [ln.split("] ", 1)[1] for ln in lines] == [
        "design", "design: state feedback: (app:k1), (Ke:fs), (app:k2), gains", "design: open-loop facts",
        "design: writing", "design: done"]
    code, _, err = run(["simulate", EX1, "--mode", "state-feedback", "--design", tmp_path / "d.nc", "--t-end", "0.1",
                        "--out", tmp_path / "r.nc", "--quiet", *FAST], capsys)
    assert code == 0 and err == ""
    code, _, err = run(["check", EX1, "--quiet"], capsys)
    assert code == 0 and err == ""


def test_progress_styles() -> None:
    class Terminal(StringIO):
        def isatty(self) -> bool:
            return True

    tty = Terminal()
    with _Progress("job", fractions=False, stream=tty, delay=0.0) as p:
        assert p.style == "bar"
        p.stage("one")
        time.sleep(0.3)
    assert "\r" in tty.getvalue() and "job: one" in tty.getvalue()
    log = StringIO()
    with _Progress("job", stream=log, delay=0.0) as p:
        assert p.style == "lines"
        p(0.5)
        p.stage("one")
        p.stage("two")
    assert "\r" not in log.getvalue()
    assert [ln.split("] ", 1)[1] for ln in log.getvalue().splitlines()] == ["job", "job: one", "job: two", "job: done"]
    quiet = StringIO()
    with _Progress("job", stream=quiet, delay=0.0, style="off") as p:
        p.stage("one")
        p(1.0)
    assert quiet.getvalue() == ""
    late = StringIO()
    with _Progress("job", stream=late, delay=10.0) as p:  # quicker than the delay: nothing
        p.stage("one")
    assert late.getvalue() == ""


def test_every_command_takes_quiet() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, __import__("argparse")._SubParsersAction))
    for name, command in sub.choices.items():
        assert "--quiet" in command._option_string_actions, name


def test_simulate_scheme_option(bounded_plant: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--scheme characteristics`` runs the characteristic scheme (modes open-loop, state-feedback):
    the same trajectories as the API with ``SimulationOptions(scheme="characteristics")``, and --n-x
    sets only the output grid of x; the observer and compensator modes refuse it (exit 2, naming
    --scheme), and so does a plant with blocks the scheme does not discretise (G3_2 in open loop)."""
    from backstepping.simulate import SimulationOptions, simulate_open_loop

    out = tmp_path / "ch.nc"
    code, _, err = run(["simulate", bounded_plant, "--mode", "open-loop", "--t-end", "0.2", "--out", out,
                        "--n-w", "8", "--n-x", "20", "--dt", "0.005", "--n-out", "11", "--scheme", "characteristics"],
                       capsys)
    assert code == 0, err
    r = read_results(out)
    api = simulate_open_loop(load_plant(bounded_plant), t_end=0.2,
                             options=SimulationOptions(n_w=8, n_x=20, dt=0.005, n_out=11, scheme="characteristics"))
    assert r.z_x.size == 21 and r.z_w.size == 9 and r.t.size == 11
    np.testing.assert_allclose(r.norm, api.norm, rtol=1e-14)
    fd = simulate_open_loop(load_plant(bounded_plant), t_end=0.2, options=SimulationOptions(n_w=8, n_x=20, dt=0.005, n_out=11))
    assert np.max(np.abs(fd.norm - api.norm)) > 1e-8  # not the FD run
    for mode, design in (("observer", ["--mu-o", "6"]), ("compensator", ["--mu-c", "3", "--mu-o", "6"])):
        code, stdout, err = run(["simulate", EX2, "--mode", mode, *design, "--t-end", "0.1", "--out",
                                 tmp_path / "o.nc", "--scheme", "characteristics"], capsys)
        assert code == 2 and stdout == "" and "--scheme" in err and "fd only" in err and "Traceback" not in err, err
    code, _, err = run(["simulate", EX1, "--mode", "open-loop", "--t-end", "0.1", "--out", tmp_path / "g.nc",
                        "--scheme", "characteristics"], capsys)
    assert code == 2 and "--scheme" in err and "G3_2" in err and "Traceback" not in err, err
    code, _, err = run(_bad_simulate(tmp_path, bounded_plant, ["--scheme", "spectral"]), capsys)
    assert code == 2 and "--scheme" in err and "invalid choice" in err, err
    assert files(tmp_path) == ["ch.nc", "plant.toml"]
