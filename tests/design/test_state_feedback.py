"""Stage 1 of the state feedback: kernels of (bcoord), their inverses, the design file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from backstepping import Plant
from backstepping.cli import main
from backstepping.design.state_feedback import controller_kernels, design_state_feedback
from backstepping.kernels.volterra import volterra_apply

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.fixture(scope="module")
def example1() -> Plant:
    return Plant.from_toml(EXAMPLES / "paper-example-1.toml")


def test_hyperbolic_reciprocity_shrinks_under_refinement(example1: Plant) -> None:
    """T_x composed with T_x^{-1} (K_I from the one Volterra resolvent solver) is the identity."""
    rng = np.random.default_rng(7)
    coef = rng.normal(size=(4, 4))
    errs = []
    for n in (50, 100, 200):
        ck = controller_kernels(example1, mu_c=3.0, n=n)
        z = ck.grid
        Z, S = np.meshgrid(z, z, indexing="ij")
        K = np.nan_to_num(ck.K.K(Z, S))
        f = np.stack([np.sin((k + 1) * z + coef[k, 0]) + coef[k, 1] * z**2 for k in range(4)], axis=1)
        g = f - volterra_apply(K, f)
        errs.append(np.abs(ck.K_I.apply(g) - f).max())
    print("K reciprocity errors", errs)
    assert errs[-1] < 1e-5
    assert errs[1] < errs[0] and errs[2] < errs[1]


def test_design_cli_writes_the_kernels(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import xarray as xr

    out = tmp_path / "design.nc"
    assert main(["design", str(EXAMPLES / "paper-example-1.toml"), "--mu-c", "3", "--out", str(out), "--json", "--n", "60"]) == 0
    facts = json.loads(capsys.readouterr().out)
    assert abs(facts["alpha_c"] + 5.319286) < 1e-5 and facts["mu_c"] == 3.0
    with xr.open_dataset(out, engine="h5netcdf") as ds:
        for name in ("P", "P_I", "F0_tilde", "K", "A0_tilde", "K_I"):
            assert name in ds
        P11 = float(ds["P"].sel(P_row=1, P_col=1).isel(z=-1, zeta=-1))
        P22 = float(ds["P"].sel(P_row=2, P_col=2).isel(z=-1, zeta=-1))
        assert abs(P11 - 0.2367) < 5e-4 and abs(P22 + 0.5662) < 5e-4
        assert np.isnan(float(ds["P"].sel(P_row=1, P_col=1).isel(z=0, zeta=-1)))  # zeta > z


def test_design_refuses_a_plant_not_in_strict_feedback_form(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = (EXAMPLES / "paper-example-1.toml").read_text().replace("H3_1 = [[1, 0], [0, 1]]", "H3_1 = [[1, 0], [0, 0]]")
    plant = tmp_path / "p.toml"
    plant.write_text(text)
    out = tmp_path / "d.nc"
    assert main(["design", str(plant), "--mu-c", "3", "--out", str(out)]) == 2
    assert "det H3_1 = 0" in capsys.readouterr().err
    assert not out.exists()


def test_design_refuses_mu_c_without_decay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d.nc"
    assert main(["design", str(EXAMPLES / "paper-example-1.toml"), "--mu-c", "-3", "--out", str(out)]) == 2
    assert "alpha_c" in capsys.readouterr().err and not out.exists()


def test_simulate_state_feedback_from_a_design_file(tmp_path: Path) -> None:
    """design -> DESIGN.nc -> simulate --mode state-feedback --design: the closed loop decays at alpha_c."""
    import xarray as xr

    from backstepping.analysis import fit_rate

    design = tmp_path / "d.nc"
    run = tmp_path / "r.nc"
    plant = str(EXAMPLES / "paper-example-1.toml")
    assert main(["design", plant, "--mu-c", "3", "--out", str(design), "--n", "100"]) == 0
    with xr.open_dataset(design, engine="h5netcdf") as ds:
        assert {"N", "Q", "k_w", "k_x", "k_x_singular"} <= set(ds.data_vars)
        assert np.isnan(float(ds["k_x"].sel(k_x_row=1, k_x_col=1).isel(zeta=-1)))  # singular end point
    args = ["simulate", plant, "--mode", "state-feedback", "--design", str(design), "--t-end", "2", "--out", str(run),
            "--n-w", "32", "--n-x", "128"]
    assert main(args) == 0
    with xr.open_dataset(run, engine="h5netcdf") as ds:
        assert ds.attrs["mode"] == "state-feedback"
        rate = fit_rate(ds["t"].values, ds["norm"].values, window=(1.0, 2.0))
    assert abs(rate + 5.319286) < 0.01 * 5.319286


def test_a_design_that_fails_its_check_is_refined() -> None:
    """Example 1 at N = 12 misses alpha_c by 8.2e-3 (measured); the design redoes itself on N = 24
    (1.4e-3: passes), records the grid it tried first, and says so in its one line."""
    plant = Plant.from_toml(EXAMPLES / "paper-example-1.toml")
    d = design_state_feedback(plant, mu_c=3.0, n=12, refine=1)
    v = d.verification
    assert d.kernels.n == 24 and v.kernel_grid == 24 and v.passed, v.summary()
    assert len(d.refinements) == 1 and d.refinements[0][0] == 12 and d.refinements[0][1] > v.tolerance
    assert "refined to N = 24" in v.summary() and v.as_json()["kernel_grid"] == 24
    once = design_state_feedback(plant, mu_c=3.0, n=12, refine=0)
    assert once.kernels.n == 12 and not once.verification.passed and once.verification.kernel_grid == 12
    with pytest.raises(ValueError, match="refine"):
        design_state_feedback(plant, mu_c=3.0, n=12, refine=-1)
