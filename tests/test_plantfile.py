"""The plant file (plant-file.md): what a bad file gets, and the lossless round trip.

Every bad file is run through the command line: exit status 2, a message on stderr naming the
file and the key (and, for an expression, the offending token), and nothing written.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from backstepping import Plant, PlantError, PlantFileError
from backstepping.cli import main
from backstepping.plant import BLOCKS
from backstepping.plantfile import dumps_plant, load_plant, loads_plant, plant_to_dict, save_plant

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EXAMPLE1 = (EXAMPLES / "paper-example-1.toml").read_text(encoding="utf-8")


def sub(old: str, new: str) -> Callable[[str], str]:
    """Replace ``old`` (which must occur exactly once) by ``new`` in the example's text."""

    def edit(text: str) -> str:
        assert text.count(old) == 1, old
        return text.replace(old, new)

    return edit


def append(extra: str) -> Callable[[str], str]:
    return lambda text: text + "\n" + extra + "\n"


def prepend(extra: str) -> Callable[[str], str]:
    return lambda text: extra + "\n" + text


@dataclass(frozen=True)
class Bad:
    edit: Callable[[str], str]
    key: str
    token: str | None = None
    also: str | None = None  # another piece the message must contain


THETA = 'theta = ["2 + 3/5*sin(2*pi*z)", "1 + z^2*sin(2*pi*z)"]'
LAMBDA = 'lambda = ["6 + 2*z", "4 + z", "-3.5 - z/2", "-5.75 - 3*z/2"]'
F_ROW1 = 'F = [["0",           "3/4*exp(-z)"],'
F_ROW1_TEXT = 'F = [["0", "3/4*exp(-z)"],'

BAD: dict[str, Bad] = {
    # ---------------------------------------------------------------- unknown keys
    "unknown top-level key": Bad(prepend('colour = "red"'), "colour", also="unknown key"),
    "unknown top-level table": Bad(append("[solver]\nn = 3"), "solver", also="unknown key"),
    "unknown key in [parabolic]": Bad(sub("Q0 = [1, 1]", "Q0 = [1, 1]\nkappa = 2"), "parabolic.kappa", also="unknown key"),
    "unknown key in [hyperbolic]": Bad(
        sub("Qplus = [[1, 0], [0, 1]]", "Qplus = [[1, 0], [0, 1]]\nQplu = 1"), "hyperbolic.Qplu", also="unknown key"
    ),
    "unknown key in [initial]": Bad(append("v = [1, 2]"), "initial.v", also="unknown key"),
    "unknown coupling block": Bad(sub("H3_1 = [[1, 0], [0, 1]]", "H3_1 = [[1, 0], [0, 1]]\nG4_1 = [[1, 0], [0, 1]]"), "coupling.G4_1", also="unknown coupling block"),
    "coupling block in lower case": Bad(sub("H3_1 = [[1, 0], [0, 1]]", "h3_1 = [[1, 0], [0, 1]]"), "coupling.h3_1"),
    "misspelt section": Bad(sub("[coupling]\n", "[coupling_]\n"), "coupling_", also="unknown key"),
    "section that is not a table": Bad(lambda t: "initial = 3\n" + t[: t.index("[initial]")], "initial", also="table"),
    # ---------------------------------------------------------------- wrong shapes
    "theta not a list": Bad(sub(THETA, 'theta = "2"'), "parabolic.theta", also="must be a list"),
    "theta entry a list": Bad(sub(THETA, 'theta = [["2"], "1"]'), "parabolic.theta[1]"),
    "theta missing": Bad(sub(THETA, ""), "parabolic.theta", also="required"),
    "lambda shorter than n_-": Bad(sub(LAMBDA, 'lambda = ["6 + 2*z"]'), "hyperbolic.lambda"),
    "F with a row too long": Bad(sub('["3/4*exp(-z)", "11/5*sin(2*pi*z)"]]', '["3/4*exp(-z)", "11/5*sin(2*pi*z)", "0"]]'), "parabolic.F", also="2 x 2"),
    "F with three rows": Bad(sub('["3/4*exp(-z)", "11/5*sin(2*pi*z)"]]', '["3/4*exp(-z)", "11/5*sin(2*pi*z)"], ["0", "0"]]'), "parabolic.F", also="2 x 2"),
    "F not a matrix": Bad(sub('["3/4*exp(-z)", "11/5*sin(2*pi*z)"]]', '"0"]'), "parabolic.F"),
    "A 4 x 3": Bad(sub('["1/6 + z/3", "0", "-1/5*exp(-z/2)", "0"]]', '["1/6 + z/3", "0", "-1/5*exp(-z/2)"]]'), "hyperbolic.A", also="4 x 4"),
    "Q0 too short": Bad(sub("Q0 = [1, 1]", "Q0 = [1]"), "parabolic.Q0", also="2 entries"),
    "Q0 a matrix": Bad(sub("Q0 = [1, 1]", "Q0 = [[1, 0], [0, 1]]"), "parabolic.Q0[1]"),
    "Qplus 2 x 3": Bad(sub("Qplus = [[1, 0], [0, 1]]", "Qplus = [[1, 0, 0], [0, 1, 0]]"), "hyperbolic.Qplus", also="2 x 2"),
    "Qminus 1 x 2": Bad(sub("Qminus = [[-2, 0], [0, -2]]", "Qminus = [[-2, 0]]"), "hyperbolic.Qminus", also="2 x 2"),
    "Qminus not a list": Bad(sub("Qminus = [[-2, 0], [0, -2]]", "Qminus = -2"), "hyperbolic.Qminus"),
    "H3_1 3 x 2": Bad(sub("H3_1 = [[1, 0], [0, 1]]", "H3_1 = [[1, 0], [0, 1], [0, 0]]"), "coupling.H3_1", also="2 x 2"),
    "G1_1 2 x 2 (needs n x m)": Bad(
        sub(',\n        ["-sin(2*pi*z)", "0"],\n        ["exp(z+1)", "0"]]', "]"),
        "coupling.G1_1",
        also="4 x 2",
    ),
    "G2_1 needs p x m": Bad(sub("G2_1 = [[-1, 1], [0, 1]]", "G2_1 = [[-1, 1, 0], [0, 1, 0]]"), "coupling.G2_1", also="2 x 2"),
    "initial.w too long": Bad(sub('w = ["3/4', 'w = ["0", "3/4'), "initial.w", also="2 entries"),
    "initial.x too short": Bad(sub('x = ["sin(2*pi*z)", "sin(2*pi*z)", "sin(2*pi*z)", "sin(2*pi*z)"]', 'x = ["sin(2*pi*z)"]'), "initial.x", also="4 entries"),
    # ------------------------------------------------------- expressions: names and functions
    "unknown name": Bad(sub("2 + 3/5*sin(2*pi*z)", "2 + 3/5*sin(2*pi*q)"), "parabolic.theta[1]", token="q"),
    "zeta in a function of z": Bad(sub('"3/4*exp(-z)"],\n     ["3/4', '"3/4*exp(-zeta)"],\n     ["3/4'), "parabolic.F[1][2]", token="zeta"),
    "t in an initial state": Bad(sub('x = ["sin(2*pi*z)",', 'x = ["sin(2*pi*t)",'), "initial.x[1]", token="t"),
    "z in a constant block": Bad(sub("G2_1 = [[-1, 1], [0, 1]]", 'G2_1 = [["-1", "z"], [0, 1]]'), "coupling.G2_1[1][2]", token="z"),
    "unknown function": Bad(sub('"0.3*exp(z/3)", "0", "-1/6', '"0.3*gamma(z/3)", "0", "-1/6'), "hyperbolic.A[1][2]", token="gamma"),
    "a call": Bad(sub("(1-z)*z\"],\n        [\"cos", "__import__('os')\"],\n        [\"cos"), "coupling.G1_1[1][2]", token="__import__"),
    "a call of open": Bad(sub('G3_3 = [["1", "zeta"]', 'G3_3 = [["open(\'/etc/passwd\')", "zeta"]'), "coupling.G3_3[1][1]", token="open"),
    "an import": Bad(sub("2 + 3/5*sin(2*pi*z)", "import os"), "parabolic.theta[1]", token="import os"),
    "an attribute": Bad(sub("2 + 3/5*sin(2*pi*z)", "z.__class__"), "parabolic.theta[1]", token="z.__class__"),
    "an attribute of a function": Bad(sub("2 + 3/5*sin(2*pi*z)", "2 + sin.__globals__"), "parabolic.theta[1]", token="sin.__globals__"),
    "a subscript": Bad(sub("2 + 3/5*sin(2*pi*z)", "2 + z[0]"), "parabolic.theta[1]", token="z[0]"),
    "a lambda": Bad(sub("2 + 3/5*sin(2*pi*z)", "(lambda: 2)()"), "parabolic.theta[1]", token="lambda: 2"),
    "a bare lambda": Bad(sub("2 + 3/5*sin(2*pi*z)", "lambda z: 2"), "parabolic.theta[1]", token="lambda z: 2"),
    "a string literal": Bad(sub("2 + 3/5*sin(2*pi*z)", "2 + 'a'"), "parabolic.theta[1]", token="'a'"),
    "a boolean": Bad(sub("Q0 = [1, 1]", "Q0 = [true, 1]"), "parabolic.Q0[1]", token="True"),
    "a comprehension": Bad(sub("2 + 3/5*sin(2*pi*z)", "[z for z in (1, 2)]"), "parabolic.theta[1]", token="[z for z in (1, 2)]"),
    "syntax error": Bad(sub("2 + 3/5*sin(2*pi*z)", "2 + * 3"), "parabolic.theta[1]", also="syntax error"),
    # -------------------------------------------------------------------------- theta
    "theta equal": Bad(sub(THETA, 'theta = ["1", "1"]'), "parabolic.theta", also="strictly decreasing"),
    "theta crossing": Bad(sub(THETA, 'theta = ["1 + z", "1.5"]'), "parabolic.theta", also="strictly decreasing"),
    "theta not positive": Bad(sub(THETA, 'theta = ["2", "z - 0.5"]'), "parabolic.theta", also="positive"),
    "theta zero at an end": Bad(sub(THETA, 'theta = ["2", "z"]'), "parabolic.theta", also="positive"),
    # ------------------------------------------------------------------------- lambda
    "lambda_- not positive": Bad(sub(LAMBDA, 'lambda = ["6 + 2*z", "z - 0.5", "-3.5 - z/2", "-5.75 - 3*z/2"]'), "hyperbolic.lambda", also="positive"),
    "lambda_- crossing": Bad(sub(LAMBDA, 'lambda = ["4 + 3*z", "5", "-3.5 - z/2", "-5.75 - 3*z/2"]'), "hyperbolic.lambda", also="strictly decreasing"),
    "lambda_+ not negative": Bad(sub(LAMBDA, 'lambda = ["6 + 2*z", "4 + z", "3.5", "-5.75 - 3*z/2"]'), "hyperbolic.lambda", also="negative"),
    "lambda zero somewhere": Bad(sub(LAMBDA, 'lambda = ["6 + 2*z", "4 + z", "-3.5 - z/2", "-5.75 + 6*z"]'), "hyperbolic.lambda", also="negative"),
    # ------------------------------------------------ advection (issue 12); any diag(A) and order are valid
    "Phi NaN": Bad(sub("Q0 = [1, 1]", 'Q0 = [1, 1]\nPhi = ["0", "log(z - 2)"]'), "parabolic.Phi", also="not finite"),
    "Phi too short": Bad(sub("Q0 = [1, 1]", 'Q0 = [1, 1]\nPhi = ["z"]'), "parabolic.Phi", also="2 entries"),
    "lambda changes sign": Bad(sub(LAMBDA, 'lambda = ["6 + 2*z", "4 - 8*z", "-3.5 - z/2", "-5.75 - 3*z/2"]'), "hyperbolic.lambda", also="z = 0.5"),
    "theta crossing, z named": Bad(sub(THETA, 'theta = ["1 + z", "1.5"]'), "parabolic.theta", also="z = 0.5"),
    # ------------------------------------------------------------------ not finite
    "F infinite at z = 1/2": Bad(sub('"11/5*sin(2*pi*z)"', '"1/(z-0.5)"'), "parabolic.F", also="not finite"),
    "G1_1 NaN everywhere": Bad(sub('["exp(z+1)", "0"]]', '["log(z-2)", "0"]]'), "coupling.G1_1", also="not finite"),
    "G1_4 singular on the diagonal": Bad(sub('"2*exp(zeta/2)"', '"1/(z - zeta)"'), "coupling.G1_4", also="not finite"),
    "theta infinite": Bad(sub("2 + 3/5*sin(2*pi*z)", "2 + 1/(z - 0.5)^2"), "parabolic.theta", also="not finite"),
    "lambda NaN": Bad(sub('"4 + z"', '"4 + sqrt(z - 1/2)"'), "hyperbolic.lambda", also="not finite"),
    "initial state NaN": Bad(sub('x = ["sin(2*pi*z)",', 'x = ["log(z-2)",'), "initial.x", also="not finite"),
    "Q0 infinite": Bad(sub("Q0 = [1, 1]", "Q0 = [inf, 1]"), "parabolic.Q0", also="not finite"),
    "Qplus NaN": Bad(sub("Qplus = [[1, 0], [0, 1]]", "Qplus = [[nan, 0], [0, 1]]"), "hyperbolic.Qplus", also="not finite"),
    "constant block overflowing": Bad(sub("G2_1 = [[-1, 1], [0, 1]]", 'G2_1 = [["9^9^9", 1], [0, 1]]'), "coupling.G2_1", also="not finite"),
    # ------------------------------------------------------------------ invalid TOML
    "invalid TOML": Bad(sub("[parabolic]", "[parabolic"), "(file)", also="not valid TOML"),
    "invalid TOML value": Bad(sub("Q0 = [1, 1]", "Q0 = [1, 1"), "(file)", also="not valid TOML"),
    "duplicate key": Bad(sub("Q0 = [1, 1]", "Q0 = [1, 1]\nQ0 = [2, 2]"), "(file)", also="not valid TOML"),
}


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("case", sorted(BAD), ids=lambda c: c.replace(" ", "-"))
@pytest.mark.parametrize("command", ["check", "simulate"])
def test_bad_file_through_the_cli(case: str, command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = BAD[case]
    path = tmp_path / "bad plant.toml"
    text = bad.edit(EXAMPLE1)
    assert text != EXAMPLE1
    path.write_text(text, encoding="utf-8")
    out = tmp_path / "run.nc"
    fig = tmp_path / "run.png"
    if command == "check":
        args = ["check", str(path), "--json"]
    else:
        args = ["simulate", str(path), "--mode", "open-loop", "--t-end", "0.1", "--out", str(out), "--plot", str(fig)]
    code, stdout, stderr = _cli(args, capsys)
    assert code == 2, stderr
    assert stdout == ""
    assert str(path) in stderr  # the file
    assert f": {bad.key}" in stderr  # the key
    if bad.token is not None:
        assert repr(bad.token) in stderr  # the offending token, quoted
    if bad.also is not None:
        assert bad.also in stderr
    assert "Traceback" not in stderr
    # nothing written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad plant.toml"]


@pytest.mark.parametrize("case", sorted(BAD), ids=lambda c: c.replace(" ", "-"))
def test_bad_file_through_the_api(case: str) -> None:
    bad = BAD[case]
    with pytest.raises(PlantFileError) as info:
        loads_plant(bad.edit(EXAMPLE1), path="x.toml")
    assert info.value.key == bad.key
    assert info.value.path == "x.toml"
    assert str(info.value).startswith(f"x.toml: {bad.key}")
    if bad.token is not None:
        assert info.value.token == bad.token
    assert isinstance(info.value, PlantError)


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _cli(["check", str(tmp_path / "nope.toml")], capsys)
    assert code == 2
    assert "nope.toml" in err and "cannot read" in err
    assert list(tmp_path.iterdir()) == []


def test_example_files_are_valid() -> None:
    for name in ("paper-example-1.toml", "paper-example-2.toml"):
        plant = load_plant(EXAMPLES / name)
        assert plant.source == (EXAMPLES / name).read_text(encoding="utf-8")


def test_unknown_keys_list_the_allowed_ones() -> None:
    with pytest.raises(PlantFileError, match=r"allowed in \[parabolic\]: F, Phi, Q0, theta"):
        loads_plant(sub("Q0 = [1, 1]", "Q0 = [1, 1]\nq0 = 1")(EXAMPLE1))
    with pytest.raises(PlantFileError, match="known: H1_1, H1_2"):
        loads_plant(sub("H3_1 = [[1, 0], [0, 1]]", "K = [[1]]")(EXAMPLE1))


def test_every_block_of_the_contract_is_known() -> None:
    assert list(BLOCKS) == [
        *(f"H1_{k}" for k in range(1, 6)),
        *(f"H2_{k}" for k in range(1, 4)),
        *(f"H3_{k}" for k in range(1, 4)),
        *(f"G1_{k}" for k in range(1, 6)),
        *(f"G2_{k}" for k in range(1, 4)),
        *(f"G3_{k}" for k in range(1, 4)),
    ]


# ------------------------------------------------------------------------------ round trip
def _coefficients(plant: Plant) -> dict[str, np.ndarray]:
    z = np.linspace(0.0, 1.0, 57)
    zz, ss = np.meshgrid(z, z, indexing="ij")
    out: dict[str, np.ndarray] = {
        "theta": plant.Theta(z),
        "lambda": plant.Lambda(z),
        "F": plant.F(z),
        "A": plant.A(z),
        "Q0": plant.Q0,
        "Qplus": plant.Qplus,
        "Qminus": plant.Qminus,
        "w0": plant.initial_w(z),
        "x0": plant.initial_x(z),
    }
    for name, spec in BLOCKS.items():
        block = plant.block(name)
        if len(spec.args) == 2:
            out[name] = block(zz, ss)
        elif len(spec.args) == 1:
            out[name] = block(z)
        else:
            out[name] = block()
    return out


N_PLUS_0 = """
name = "no negative speeds"
[parabolic]
theta = ["1 + z", 0.5]
Q0 = ["1/2", 2]
[hyperbolic]
lambda = ["2", 1.5]
[coupling]
H3_1 = [[1, 0], [0, 1]]
H2_3 = [["zeta", "z^2"], [0, 1]]
G3_2 = [[2, 0], [0, 1]]
"""


@pytest.mark.parametrize("source", ["paper-example-1.toml", "paper-example-2.toml", "n_plus_0"])
def test_round_trip(source: str, tmp_path: Path) -> None:
    if source == "n_plus_0":
        first = tmp_path / "original.toml"
        first.write_text(N_PLUS_0, encoding="utf-8")
    else:
        first = EXAMPLES / source
    p1 = load_plant(first)
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    save_plant(p1, a)
    p2 = load_plant(a)
    p2.to_toml(b)
    p3 = Plant.from_toml(b)
    text_a, text_b = a.read_text(encoding="utf-8"), b.read_text(encoding="utf-8")
    assert text_a == text_b
    assert dumps_plant(p1) == text_a == dumps_plant(p3)
    assert plant_to_dict(p1) == plant_to_dict(p2)
    assert p2.name == p1.name and p2.n_minus == p1.n_minus and p2.n_plus == p1.n_plus
    assert set(p2.coupling) == set(p1.coupling)
    c1, c2, c3 = _coefficients(p1), _coefficients(p2), _coefficients(p3)
    for key in c1:
        np.testing.assert_array_equal(c1[key], c2[key], err_msg=key)
        np.testing.assert_array_equal(c1[key], c3[key], err_msg=key)
    # the text of the expressions survives verbatim
    for i, f in enumerate(p1.theta):
        assert p2.theta[i].source == f.source  # type: ignore[attr-defined]
    assert p2.D == p1.D
    # no temporary files are left beside the written files
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_round_trip_keeps_expressions_as_written() -> None:
    p = loads_plant(EXAMPLE1)
    text = dumps_plant(p)
    assert '"1 + z^2*sin(2*pi*z)"' in text
    assert '"cos(2*pi*z)*exp(zeta/2)"' in text
    assert re.search(r"G2_1 = \[\s*\[\s*-1,\s*1,?\s*\],", text)


def test_saving_a_python_callable_fails_and_writes_nothing(tmp_path: Path) -> None:
    p = load_plant(EXAMPLES / "paper-example-2.toml")
    from dataclasses import replace

    q = replace(p, theta=(lambda z: 2 + 0 * z, p.theta[1]), source=None)
    target = tmp_path / "p.toml"
    with pytest.raises(PlantError) as info:
        save_plant(q, target)
    assert info.value.key == "parabolic.theta[1]"
    assert list(tmp_path.iterdir()) == []
