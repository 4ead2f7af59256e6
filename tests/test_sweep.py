"""``backstepping sweep`` and ``backstepping.sweep`` (issue 14, docs/sweep.md)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from backstepping.cli import main
from backstepping.sweep import (
    SweepSpecError,
    parse_spec,
    partial_path,
    read_spec,
    run_sweep,
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
PAR = EXAMPLES / "paper-example-1-parametrised.toml"
N = 30  # a small kernel grid: the study's numbers are compared with single designs on the same grid

GRID_SPEC = f"""
plant = "{PAR}"
mu_c = [1.0, 2.0, 3.0, 4.0]
n = {N}
verify = false
[grid]
theta1 = [0.5, 2.0, 2.5]   # 0.5: theta_1 = 0.5 + 3/5 sin(2 pi z) turns negative: refused
[save]
gains = true
"""


def _done(store: Path) -> np.ndarray:
    import zarr

    try:
        return np.asarray(zarr.open_group(str(store), mode="r")["status"][...]) != ""
    except Exception:  # noqa: BLE001 - the store is still being created
        return np.zeros(0, dtype=bool)


def test_grid_study_killed_resumed_equals_single_designs(tmp_path: Path) -> None:
    """The 4 x 3 study over mu_c and theta1 of example 1 on 2 workers, killed after some points and
    resumed: the resumed run computes only the missing points, and every point equals the single
    design there (alpha_c, k_w, k_x to 1e-12); the negative theta is recorded as refused."""
    from backstepping.design.export import state_feedback_variables
    from backstepping.design.state_feedback import design_state_feedback
    from backstepping.plantfile import PlantFileError, load_plant

    spec_path = tmp_path / "study.toml"
    spec_path.write_text(GRID_SPEC)
    out = tmp_path / "study.zarr"
    proc = subprocess.Popen([sys.executable, "-m", "backstepping", "sweep", str(spec_path), "--out", str(out),
                             "--workers", "2", "--quiet"], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    staging = partial_path(out)
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None and _done(staging).sum() < 6:
            time.sleep(0.2)  # 4 refused points (fast) and at least 2 designs
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its local cluster (its own session)
        proc.wait()
    assert proc.returncode != 0, "the study finished before it could be interrupted"
    assert not out.exists() and staging.exists()
    done_at_kill = _done(staging)
    assert 6 <= done_at_kill.sum() < 12
    import zarr

    before = {k: np.asarray(zarr.open_group(str(staging), mode="r")[k][...]) for k in ("alpha_c", "k_w", "status")}

    spec = read_spec(spec_path)
    result = run_sweep(spec, out=out, workers=2, resume=True)
    assert result.computed == 12 - done_at_kill.sum() and result.skipped == done_at_kill.sum()
    assert out.exists() and not staging.exists()
    ds = result.dataset
    assert ds["status"].dims == ("mu_c", "theta1") and ds["status"].shape == (4, 3)
    np.testing.assert_array_equal(ds["run"].values, np.where(done_at_kill, 1.0, 2.0))  # nothing recomputed
    np.testing.assert_array_equal(ds["alpha_c"].values[done_at_kill], before["alpha_c"][done_at_kill])
    np.testing.assert_array_equal(ds["status"].values[done_at_kill].astype(str), before["status"][done_at_kill])

    for i, mu_c in enumerate(ds["mu_c"].values):
        for j, theta1 in enumerate(ds["theta1"].values):
            status = str(ds["status"].values[i, j])
            if theta1 < 0.6:
                with pytest.raises(PlantFileError, match=r"theta\[1\] is not positive"):
                    load_plant(PAR, parameters={"theta1": float(theta1)})
                assert status.startswith("refused: ") and "parabolic.theta[1] is not positive" in status
                assert np.isnan(ds["alpha_c"].values[i, j])
                continue
            assert status == "ok"
            plant = load_plant(PAR, parameters={"theta1": float(theta1)})
            d = design_state_feedback(plant, mu_c=float(mu_c), n=N, inverse_hyperbolic=True, verify=False)
            assert abs(ds["alpha_c"].values[i, j] - d.kernels.alpha_c) <= 1e-12 * max(1.0, abs(d.kernels.alpha_c))
            ref = state_feedback_variables(d)
            for name in ("k_w", "k_x", "k_x_singular"):
                got, want = ds[name].values[i, j], np.asarray(ref[name].values, dtype=float)
                assert got.shape == want.shape
                np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
                scale = max(1.0, float(np.nanmax(np.abs(want))))
                assert float(np.nanmax(np.abs(got - want), initial=0.0)) <= 1e-12 * scale, name

    # --resume of the finished study: nothing to compute
    again = run_sweep(spec, out=out, workers=2, resume=True)
    assert again.computed == 0 and again.skipped == 12


def test_monte_carlo_three_coefficients_in_process(tmp_path: Path) -> None:
    """A small Monte Carlo over three uncertain coefficients (the 200-sample one: benchmarks/sweep.py
    --monte-carlo 200), computed in this process (workers = 0): seeded draws, the share of verified
    designs, a plot; np.seterr(all="raise") holds here."""
    from backstepping.cli_sweep import plot_study

    data = {
        "plant": str(PAR), "mu_c": 2.0, "n": N,
        "monte_carlo": {"samples": 2, "seed": 7, "theta1": {"uniform": [1.8, 2.2]}, "c": {"normal": [0.75, 0.05]},
                        "f22": {"lognormal": [0.788, 0.05]}},
    }
    spec = parse_spec(data)
    draws = spec.samples()
    rng = np.random.default_rng(7)
    np.testing.assert_array_equal(draws["theta1"], rng.uniform(1.8, 2.2, 2))
    res = run_sweep(spec, out=tmp_path / "mc.nc", workers=0)
    ds = res.dataset
    assert ds["status"].dims == ("sample",)
    assert list(ds["status"].values) == ["ok"] * 2
    np.testing.assert_array_equal(ds["theta1"].values, draws["theta1"])
    assert set(np.unique(ds["verification_c_passed"].values)) <= {0.0, 1.0}
    assert np.all(ds["verification_c_relative_error"].values >= 0)
    plot_study(ds, tmp_path / "mc.png")
    assert (tmp_path / "mc.png").stat().st_size > 1000
    import xarray as xr

    with xr.open_dataset(tmp_path / "mc.nc") as back:
        np.testing.assert_array_equal(back["alpha_c"].values, ds["alpha_c"].values)


def test_random_plants_saved_kernels_padded(tmp_path: Path) -> None:
    spec = parse_spec({"random_plants": {"count": 2, "seed": 3, "max_n_minus": 2, "max_n_plus": 1},
                       "n": 20, "verify": False, "save": {"kernels": ["K"], "grid": 11}})
    ds = run_sweep(spec, out=None, workers=0).dataset
    assert list(ds["status"].values) == ["ok", "ok"]
    assert ds["K"].shape == (2, 3, 3, 11, 11) and ds["k_w"].shape == (2, 2, 2, 11)
    for s in range(2):
        m, p = int(ds["n_minus"].values[s]), int(ds["n_plus"].values[s])
        assert np.all(np.isnan(ds["k_w"].values[s, m:]))  # padding beyond the plant's size
        assert np.all(np.isfinite(ds["k_w"].values[s, :m, :m]))
        assert "random plant feedback" in str(ds["plant"].values[s]) and np.isfinite(ds["mu_c_used"].values[s])
        assert m + p <= 3


@pytest.mark.parametrize("data", [
    {"random_plants": {"count": 3, "seed": 3, "max_n_minus": 2, "max_n_plus": 1}, "n": 20, "verify": False,
     "save": {"kernels": ["K"], "gains": True, "grid": 11}},
    {"plant": str(PAR), "mu_c": [1.0, 2.0], "n": 20, "verify": False, "grid": {"theta1": [0.5, 2.0]}},
    {"plant": str(PAR), "mu_c": 2.0, "n": 20, "monte_carlo": {"samples": 1, "seed": 7, "c": {"normal": [0.75, 0.05]}}},
])
def test_dataset_from_memory_equals_the_store(tmp_path: Path, data: dict) -> None:
    """A study computed in one run returns its Dataset from the points' results in memory (not
    read back chunk by chunk): it equals the store read back, variable by variable, with its
    attributes (random plants with padding, a grid with a refused point, a one-sample Monte Carlo
    whose drawn coefficient has the chunks of a point variable)."""
    from backstepping.sweep import _load

    res = run_sweep(parse_spec(data), out=tmp_path / "s.zarr", workers=0)
    back = _load(tmp_path / "s.zarr")
    assert res.skipped == 0 and res.computed > 0
    assert list(res.dataset.data_vars) == list(back.data_vars)
    assert res.dataset.identical(back)
    for name in back.variables:
        assert res.dataset[name].dtype == back[name].dtype, name


@pytest.mark.parametrize(
    ("data", "says"),
    [
        ({"mu_c": 2.0}, "give the plant file"),
        ({"plant": str(PAR)}, "give mu_c"),
        ({"plant": str(PAR), "mu_c": 2, "grid": {"a": [1, 2]}}, "grid.a: unknown parameter (the plant file declares: c, f22, theta1)"),
        ({"plant": str(PAR), "mu_c": [1, 1]}, "mu_c: has repeated values"),
        ({"plant": str(PAR), "mu_c": "x"}, "mu_c: must be a finite number"),
        ({"plant": str(PAR), "mu_c": 2, "bogus": 1}, "bogus: unknown key"),
        ({"plant": str(PAR), "mu_c": 2, "grid": {"theta1": 2}}, "grid.theta1: must be a list"),
        ({"plant": str(PAR), "mu_c": 2, "monte_carlo": {"samples": 3, "seed": 1, "c": {"beta": [1, 2]}}},
         "monte_carlo.c: must name one distribution"),
        ({"plant": str(PAR), "mu_c": 2, "monte_carlo": {"samples": 0, "seed": 1, "c": {"uniform": [1, 2]}}},
         "monte_carlo.samples: must be an integer >= 1"),
        ({"plant": str(PAR), "mu_c": 2, "grid": {"c": [1]}, "monte_carlo": {"samples": 2, "seed": 1, "c": {"uniform": [1, 2]}}},
         "monte_carlo.c: is varied twice"),
        ({"plant": str(PAR), "mu_o": 2, "simulate": {"t_end": 1}}, "simulate: simulates the state feedback"),
        ({"plant": str(PAR), "mu_c": 2, "n": 30, "save": {"grid": 8}}, "save.grid: 8 points need"),
        ({"plant": "nope.toml", "mu_c": 2}, "plant: cannot read"),
    ],
)
def test_bad_specs_name_the_key(data: dict, says: str) -> None:
    with pytest.raises(SweepSpecError) as info:
        parse_spec(data, path="s.toml")
    assert says in str(info.value) and str(info.value).startswith("s.toml: ")


def test_cli_refusals_exit_2_and_write_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text('plant = "missing.toml"\nmu_c = 2\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o.zarr"), "--quiet"]) == 2
    assert "s.toml: plant: cannot read" in capsys.readouterr().err
    spec.write_text(f'plant = "{PAR}"\nmu_c = 2\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o.txt"), "--quiet"]) == 2
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o.zarr"), "--workers", "-1", "--quiet"]) == 2
    partial_path(tmp_path / "o.zarr").mkdir()
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o.zarr"), "--quiet"]) == 2
    assert "--resume to continue it" in capsys.readouterr().err
    assert not (tmp_path / "o.zarr").exists() and not (tmp_path / "o.txt").exists()


def test_cli_sweep_in_process_with_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(f'plant = "{PAR}"\nmu_c = 2\nn = 20\nverify = false\n[grid]\ntheta1 = [0.4, 2.0]\n')
    out, fig = tmp_path / "o.zarr", tmp_path / "o.png"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "0", "--plot", str(fig), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "1 ok, 1 refused, 0 failed" in text and out.is_dir() and fig.exists()
    import xarray as xr

    ds = xr.open_zarr(out, consolidated=False)
    assert ds.attrs["mu_c"] == 2.0 and "theta1" in ds.dims


def test_existing_scheduler(tmp_path: Path) -> None:
    """--scheduler ADDRESS: the points run on an existing dask.distributed cluster."""
    import logging

    from distributed import LocalCluster

    spec = parse_spec({"plant": str(PAR), "mu_c": 2.0, "n": 20, "grid": {"theta1": [0.4, 0.5]}})
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster:
        res = run_sweep(spec, out=tmp_path / "s.zarr", scheduler=cluster.scheduler_address)
    assert res.workers == 1 and res.computed == 2
    assert all(str(s).startswith("refused: ") for s in res.dataset["status"].values)


def test_a_plant_out_of_the_paper_form_is_refused_per_point(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """examples/advection.toml (Phi != 0, a_ii != 0, states out of order): each point is recorded as
    refused with the reason (the study does not transform plants), the command ends with status 0."""
    plant = Path(__file__).resolve().parents[1] / "examples" / "advection.toml"
    spec = tmp_path / "s.toml"
    spec.write_text(f'plant = "{plant}"\nmu_c = [0.0, 1.0]\nn = 20\nverify = false\n')
    out = tmp_path / "o.nc"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "0", "--quiet"]) == 0
    assert "0 ok, 2 refused, 0 failed" in capsys.readouterr().out
    import xarray as xr

    with xr.open_dataset(out) as ds:
        assert all(str(v).startswith("refused: the plant is not in the paper's form (Phi != 0")
                   for v in ds["status"].values), ds["status"].values
