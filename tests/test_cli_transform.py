"""Issue 12, Deliver 3: check, design and simulate on a plant out of the paper's form (Phi != 0,
a_ii != 0, states out of order) stay in the plant file's coordinates and order."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import xarray as xr

from backstepping.analysis import fit_rate
from backstepping.cli import main
from backstepping.design.export import feedback_gains_from_file, observer_gains_from_file
from backstepping.plant import Plant
from backstepping.plant_transform import design_observer_any, design_state_feedback_any, transform_plant
from backstepping.results import read_design

ROOT = Path(__file__).resolve().parents[1]
ADVECTION = ROOT / "examples" / "advection.toml"
N = 40
MU_C, MU_O = "0", "1"  # mu_max = -2.3117: alpha_c = -2.3117, alpha_o = -3.3117
SIM = ["--t-end", "4", "--n-w", "40", "--n-x", "80", "--n-out", "201", "--quiet"]


def _run(args: list[Any], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def designed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One design file of examples/advection.toml (controller and observer) and its JSON."""
    import io
    from contextlib import redirect_stderr, redirect_stdout

    out = tmp_path_factory.mktemp("design") / "advection.nc"
    buf, err = io.StringIO(), io.StringIO()
    old = np.seterr(all="raise")
    try:
        with redirect_stdout(buf), redirect_stderr(err):
            code = main(["design", str(ADVECTION), "--mu-c", MU_C, "--mu-o", MU_O, "--n", str(N), "--out", str(out),
                         "--json", "--quiet"])
    finally:
        np.seterr(**old)
    return {"code": code, "path": out, "facts": json.loads(buf.getvalue()), "err": err.getvalue()}


def test_design_exits_0_and_verifies_on_the_users_plant(designed: dict[str, Any]) -> None:
    assert designed["code"] == 0, designed["err"]
    facts = designed["facts"]
    for loop in ("controller", "observer"):
        assert facts["verification"][loop]["passed"], facts["verification"][loop]
    d = read_design(designed["path"])
    assert "paper form (transformed)" in str(d.attrs["plant_transform"])
    assert d["k_x"].shape[:2] == (2, 3) and d["L"].shape[:2] == (3, 2)


def test_design_file_gains_are_the_users(designed: dict[str, Any]) -> None:
    """k_w, k_x, L_w, L_0, L_1, L of the file = the in-memory gains mapped to the user's order (1e-12)."""
    plant = Plant.from_toml(ADVECTION)
    d = read_design(designed["path"])
    k_w, k_x = feedback_gains_from_file(d)
    mem = design_state_feedback_any(plant, mu_c=float(MU_C), n=N, verify=False, inverse_hyperbolic=True)
    for got, want in ((k_w, mem.k_w), (k_x, mem.k_x)):
        assert np.array_equal(got.zeta, want.zeta)
        np.testing.assert_allclose(got.values, want.values, rtol=1e-12, atol=1e-12 * np.max(np.abs(want.values)))
        for (b1, c1), (b2, c2) in zip(got.terms(), want.terms(), strict=True):
            assert b1 == b2
            np.testing.assert_allclose(c1, c2, rtol=1e-12, atol=1e-12)
    obs = observer_gains_from_file(d)
    mo = design_observer_any(plant, mu_o=float(MU_O), n=N, verify=False).gains
    for got, want in ((obs.L_w.values, mo.L_w.values), (obs.L_0, mo.L_0), (obs.L_1, mo.L_1)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * max(np.max(np.abs(want)), 1.0))
    z = np.linspace(0.02, 1.0, 50)
    np.testing.assert_allclose(obs.L(z), mo.L(z), rtol=1e-12, atol=1e-12 * np.max(np.abs(mo.L(z))))


def test_simulate_design_equals_mu_c_and_decays_at_alpha_c(
    designed: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = tmp_path / "a.nc", tmp_path / "b.nc"
    code, _, err = _run(["simulate", ADVECTION, "--mode", "state-feedback", "--design", designed["path"], "--out", a,
                         *SIM], capsys)
    assert code == 0, err
    code, out, err = _run(["simulate", ADVECTION, "--mode", "state-feedback", "--mu-c", MU_C, "--n", N, "--out", b,
                           *SIM], capsys)
    assert code == 0, err
    assert "verification of the closed loop passed" in out
    with xr.open_dataset(a) as ra, xr.open_dataset(b) as rb:
        for v in ("w", "x", "u", "y", "norm"):
            scale = float(np.max(np.abs(rb[v].values)))
            np.testing.assert_allclose(ra[v].values, rb[v].values, rtol=1e-8, atol=1e-8 * scale, err_msg=v)
        plant = Plant.from_toml(ADVECTION)
        rate = fit_rate(ra.t.values, ra.norm.values, window=(plant.D + 1.0, 4.0))
        alpha_c = float(ra.attrs["alpha_c"])
        assert abs(rate - alpha_c) < 0.01 * abs(alpha_c), (rate, alpha_c)
        # the plant file's order: x_1 is the x_+ (lambda < 0), u and y are those of (x_2, x_3); the
        # boundary nodes are set by the boundary conditions, the interior ones by [initial]
        x0 = ra["x"].values[0]
        zx = ra["z_x"].values
        np.testing.assert_allclose(x0[0, 1:-1], np.sin(2 * np.pi * zx[1:-1]), atol=1e-12)
        np.testing.assert_allclose(x0[1, 1:-1], 1 - zx[1:-1], atol=1e-12)
        np.testing.assert_allclose(x0[0, 0], x0[1, 0] + 0.5 * x0[2, 0], atol=1e-12)  # x_1(0) = Qplus (x_2, x_3)(0)
        np.testing.assert_allclose(ra["y"].values, ra["x"].values[:, 1:, 0], atol=1e-12)
        w0 = ra["w"].values[0]
        np.testing.assert_allclose(w0[1, 1:-1], np.cos(np.pi * ra["z_w"].values[1:-1] / 2), atol=1e-12)


def test_simulate_compensator_design_equals_mu(
    designed: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = tmp_path / "a.nc", tmp_path / "b.nc"
    sim = ["--t-end", "1", "--n-w", "30", "--n-x", "40", "--n-out", "51", "--quiet"]
    code, _, err = _run(["simulate", ADVECTION, "--mode", "compensator", "--design", designed["path"], "--out", a, *sim],
                        capsys)
    assert code == 0, err
    code, _, err = _run(["simulate", ADVECTION, "--mode", "compensator", "--mu-c", MU_C, "--mu-o", MU_O, "--n", N,
                         "--out", b, *sim], capsys)
    assert code == 0, err
    with xr.open_dataset(a) as ra, xr.open_dataset(b) as rb:
        for v in ("w", "x", "w_hat", "x_hat", "u", "y", "error_norm"):
            scale = float(np.max(np.abs(rb[v].values)))
            np.testing.assert_allclose(ra[v].values, rb[v].values, rtol=1e-8, atol=1e-8 * scale, err_msg=v)
        assert ra["error_norm"].values[-1] < 0.1 * ra["error_norm"].values[0]


def test_check_judges_the_paper_form_plant(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(["check", ADVECTION, "--json"], capsys)
    assert code == 0, err
    facts = json.loads(out)
    assert facts["strict_feedback"] and facts["strict_feedforward"] and facts["compensator_form"]
    assert (facts["n_minus"], facts["n_plus"]) == (2, 1)
    plant = Plant.from_toml(ADVECTION)
    assert facts["D_minus"] == pytest.approx(plant.D_minus) and facts["D_plus"] == pytest.approx(plant.D_plus)
    assert "paper-form plant" in facts["open_loop_reason"]
    # the open loop of this plant is unbounded to the right (w'(1) through G_3^2 with H_3^1): the loop of
    # x_3 of the plant file (lambda_3 = 6 + 2z, delay int 1/lambda_3 = ln(4/3)/2), the paper's x_-,1
    assert not facts["open_loop_bounded"]
    assert f"delay {np.log(4 / 3) / 2:.6f}" in facts["open_loop_reason"]
    tr = transform_plant(plant)
    assert list(tr.permutation.x) == [2, 1, 0]


def _write_variant(tmp_path: Path, *, phi: str, extra: str = "") -> Path:
    text = ADVECTION.read_text().replace('Phi = ["0.6*(1 - z)", "-0.8*z*(1 - z)"]', f"Phi = {phi}")
    assert f"Phi = {phi}" in text
    if extra:
        text = text.replace("[coupling]\n", "[coupling]\n" + extra + "\n")
    path = tmp_path / "variant.toml"
    path.write_text(text)
    return path


def test_refused_transform_exits_2_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Phi(1) != 0 with H_3^1 and G_3^2: the observer is refused (key parabolic.Phi), nothing written;
    with a G_1^2 too, the controller as well; robustness refuses any plant out of the paper's form."""
    plant = _write_variant(tmp_path, phi='["0.5", "0.3"]')
    out = tmp_path / "d.nc"
    code, _, err = _run(["design", plant, "--mu-o", MU_O, "--n", N, "--out", out, "--quiet"], capsys)
    assert code == 2 and "parabolic.Phi" in err and "observer" in err, err
    assert "Error" not in err and not out.exists()
    code, _, err = _run(["simulate", plant, "--mode", "observer", "--mu-o", MU_O, "--n", N, "--out", out, *SIM], capsys)
    assert code == 2 and "parabolic.Phi" in err, err
    assert not out.exists()
    plant2 = _write_variant(tmp_path, phi='["0.5", "0.3"]', extra='G1_2 = [["0.2", "0"], ["0", "0.1"], ["0.1", "0"]]')
    code, _, err = _run(["design", plant2, "--mu-c", MU_C, "--n", N, "--out", out, "--quiet"], capsys)
    assert code == 2 and "parabolic.Phi" in err and "G1_2" in err, err
    assert not out.exists()
    code, _, err = _run(["robustness", ADVECTION, "--mu-c", MU_C, "--n", N, "--quiet"], capsys)
    assert code == 2 and "parabolic.Phi" in err and "paper's form" in err, err


def test_open_loop_input_is_the_plant_files_u(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--input u_1, u_2 act on the plant file's x_-: (x_2(1), x_3(1)); the results file holds them so."""
    out = tmp_path / "ol.nc"
    code, _, err = _run(["simulate", ADVECTION, "--mode", "open-loop", "--input", "sin(t)", "--input", "0",
                         "--t-end", "0.2", "--n-w", "20", "--n-x", "20", "--n-out", "11", "--out", out, "--quiet"], capsys)
    assert code == 0, err
    assert "Error" not in err
    with xr.open_dataset(out) as r:
        np.testing.assert_array_equal(r["u"].values[:, 0], np.sin(r["t"].values))
        np.testing.assert_array_equal(r["u"].values[:, 1], 0.0)
        np.testing.assert_allclose(r["y"].values, r["x"].values[:, 1:, 0], atol=1e-12)
