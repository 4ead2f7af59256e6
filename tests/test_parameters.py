"""Parametrised plant files: ``[parameters]`` and ``--set NAME=VALUE`` (issue 14, docs/parameters.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from backstepping.cli import main
from backstepping.expressions import parse_expression
from backstepping.parameters import SetOptionError, parse_set_options, used_parameters
from backstepping.plantfile import PlantFileError, dumps_plant, load_plant, loads_plant

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EX1 = EXAMPLES / "paper-example-1.toml"
PAR = EXAMPLES / "paper-example-1-parametrised.toml"
Z = np.linspace(0.0, 1.0, 101)

SMALL = """[parameters]
a = 2
b = 0.5
[parabolic]
theta = ["a + b*z"]
[hyperbolic]
lambda = ["3*a", "-1"]
A = [["0", "b*z"], ["b", "0"]]
Qplus = [[1]]
Qminus = [[0.5]]
[coupling]
H3_1 = [[1]]
"""


def test_defaults_give_the_example_itself() -> None:
    p, q = load_plant(PAR), load_plant(EX1)
    for f in ("Theta", "Lambda"):
        np.testing.assert_array_equal(getattr(p, f)(Z), getattr(q, f)(Z))
    np.testing.assert_array_equal(p.F(Z), q.F(Z))
    np.testing.assert_array_equal(p.A(Z), q.A(Z))
    assert used_parameters(p) == {"c": 0.75, "f22": 2.2, "theta1": 2.0}


def test_overrides_are_bound_and_recorded() -> None:
    p = loads_plant(SMALL, parameters={"a": 3.0})
    np.testing.assert_allclose(p.Theta(Z)[:, 0], 3.0 + 0.5 * Z, rtol=0, atol=0)
    np.testing.assert_allclose(p.Lambda(Z)[:, 0], 9.0)
    assert "a = 3.0" in (p.source or "")  # the text of the results attribute ``plant`` has the value used
    q = loads_plant(dumps_plant(p))  # round trip: [parameters] written back with the values used
    np.testing.assert_array_equal(q.Theta(Z), p.Theta(Z))
    np.testing.assert_array_equal(q.A(Z), p.A(Z))
    assert used_parameters(q) == {"a": 3.0, "b": 0.5}
    assert "[parameters]" in dumps_plant(q)
    assert loads_plant(SMALL).source == SMALL  # no override: the text verbatim


@pytest.mark.parametrize(
    ("table", "key", "says"),
    [
        ("z = 1", "parameters.z", "reserved"),
        ("pi = 1", "parameters.pi", "reserved"),
        ("exp = 1", "parameters.exp", "reserved"),
        ('a = "2*z"', "parameters.a", "must be a number"),  # numbers only: never an expression
        ("a = true", "parameters.a", "must be a number"),
        ("a = nan", "parameters.a", "finite"),
        ("a = [1, 2]", "parameters.a", "must be a number"),
    ],
)
def test_bad_parameter_tables_are_refused(table: str, key: str, says: str) -> None:
    text = SMALL.replace("a = 2", table) if table.startswith("a ") else SMALL.replace("a = 2", f"{table}\na = 2")
    with pytest.raises(PlantFileError) as info:
        loads_plant(text, path="p.toml")
    assert key in str(info.value) and says in str(info.value)


def test_unknown_names_and_values() -> None:
    with pytest.raises(PlantFileError, match=r"--set c: unknown parameter \(the plant file declares: a, b\)"):
        loads_plant(SMALL, parameters={"c": 1.0})
    with pytest.raises(PlantFileError, match=r"unknown name 'c'.*parameters: a, b"):
        loads_plant(SMALL.replace('"a + b*z"', '"a + c*z"'))
    with pytest.raises(PlantFileError, match=r"--set a: must be a finite number"):
        loads_plant(SMALL, parameters={"a": float("inf")})
    with pytest.raises(PlantFileError, match=r"parabolic.theta\[1\] is not positive"):
        loads_plant(SMALL, parameters={"a": -1.0})  # a theta that turns negative


def test_parameters_are_numbers_in_the_expression_language() -> None:
    e = parse_expression("k*z + sin(k)", variables={"z"}, parameters={"k": 2.0})
    np.testing.assert_allclose(e(z=Z), 2.0 * Z + np.sin(2.0))
    assert e.parameters == (("k", 2.0),) and e.used == frozenset({"z"})
    assert parse_expression("k*z", variables={"z"}, parameters={"k": 1.0}) != parse_expression(
        "k*z", variables={"z"}, parameters={"k": 2.0})


def test_parse_set_options() -> None:
    assert parse_set_options(["a=0.8", "b = -2", "c=pi/2"]) == {"a": 0.8, "b": -2.0, "c": np.pi / 2}
    for bad, says in (("a", "NAME=VALUE"), ("=1", "NAME=VALUE"), ("a=x", "not a number"), ("a=1/0", "not a finite"),
                      ("1a=2", "not a parameter name"), ("a=__import__('os')", "not a number")):
        with pytest.raises(SetOptionError, match=says):
            parse_set_options([bad])
    with pytest.raises(SetOptionError, match="given twice"):
        parse_set_options(["a=1", "a=2"])


def test_cli_set_on_check(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", str(PAR), "--json", "--quiet", "--set", "theta1=3", "--set", "c=0.5"]) == 0
    facts = json.loads(capsys.readouterr().out)
    assert facts["strict_feedback"] is True


@pytest.mark.parametrize(
    ("sets", "says"),
    [
        (["nope=1"], "--set nope: unknown parameter"),
        (["theta1=abc"], "--set theta1: the value 'abc' is not a number"),
        (["theta1"], "expected NAME=VALUE"),
        (["theta1=0.5"], "parabolic.theta[1] is not positive"),
    ],
)
def test_cli_bad_set_exits_2_and_writes_nothing(sets: list[str], says: str, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d.nc"
    argv = ["design", str(PAR), "--mu-c", "2", "--n", "20", "--out", str(out), "--quiet"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert says in err and "Error" not in err.split(":", 2)[1]
    assert not out.exists()
    for command in (["check", str(PAR)], ["simulate", str(PAR), "--mode", "open-loop", "--t-end", "0.1",
                                          "--out", str(tmp_path / "r.nc")]):
        assert main(command + ["--quiet"] + [a for s in sets for a in ("--set", s)]) == 2
    assert not (tmp_path / "r.nc").exists()


def test_cli_simulate_records_the_values_used(tmp_path: Path) -> None:
    out = tmp_path / "run.nc"
    assert main(["simulate", str(PAR), "--mode", "open-loop", "--t-end", "0.05", "--n-w", "8", "--n-x", "16",
                 "--out", str(out), "--quiet", "--set", "theta1=2.5"]) == 0
    with xr.open_dataset(out) as ds:
        text = ds.attrs["plant"]
    assert "theta1 = 2.5" in text
    assert used_parameters(loads_plant(text))["theta1"] == 2.5
