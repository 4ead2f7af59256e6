"""The Plant: forms (Definition 1, Definition 2, Assumption 3), transport times, n_+ = 0, validation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from backstepping import MatrixFunction, Plant, PlantError
from backstepping.expressions import Expression, parse_expression
from backstepping.plantfile import load_plant, loads_plant

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

# A small plant with n_- = 2, n_+ = 1 in strict feedback and strict feedforward form.
BASE = """
[parabolic]
theta = ["2", "1"]
Q0 = [0, 0]

[hyperbolic]
lambda = ["3", "2", "-1"]
Qplus = [[1, 0]]
Qminus = [[0], [0]]
"""


def plant(coupling: str = "", base: str = BASE) -> Plant:
    return loads_plant(base + "\n[coupling]\n" + coupling)


DEF1_OK = "H3_1 = [[1, 0], [0, 1]]\n"
DEF2_OK = "G3_2 = [[1, 0], [0, 1]]\n"


@pytest.fixture(scope="module")
def example1() -> Plant:
    return load_plant(EXAMPLES / "paper-example-1.toml")


@pytest.fixture(scope="module")
def example2() -> Plant:
    return load_plant(EXAMPLES / "paper-example-2.toml")


# ------------------------------------------------------------------------------ the examples
def test_example1_sizes_and_forms(example1: Plant) -> None:
    assert (example1.n_minus, example1.n_plus, example1.n) == (2, 2, 4)
    assert example1.strict_feedback().holds
    assert example1.strict_feedback().failures == ()
    ff = example1.strict_feedforward()
    assert not ff.holds
    # every G_1, G_2 block present and G_3^3 violate Definition 2; G_3^2 = I is fine
    assert set(ff.failures) == {"G1_1 != 0", "G1_3 != 0", "G1_4 != 0", "G2_1 != 0", "G3_3 != 0"}
    cf = example1.compensator_form()
    assert not cf.holds and set(cf.failures) == set(ff.failures)
    assert "G3_3 != 0" in cf.reason()


def test_example2_is_in_compensator_form(example2: Plant) -> None:
    assert example2.strict_feedback().holds
    assert example2.strict_feedforward().holds
    cf = example2.compensator_form()
    assert cf.holds and bool(cf) and cf.reason() == "holds"


def test_example_transport_times(example1: Plant) -> None:
    # numerics.md section 1: transit times 0.14384, 0.22314, 0.26706, 0.15453
    assert example1.transit_time(0) == pytest.approx(math.log(8 / 6) / 2, rel=1e-12)
    assert example1.transit_time(1) == pytest.approx(math.log(5 / 4), rel=1e-12)
    assert example1.transit_time(2) == pytest.approx(2 * math.log(4 / 3.5), rel=1e-12)
    assert example1.transit_time(3) == pytest.approx(2 / 3 * math.log(7.25 / 5.75), rel=1e-12)
    assert round(example1.D_minus, 4) == 0.3670
    assert round(example1.D_plus, 4) == 0.2671
    assert round(example1.D, 4) == 0.6340
    assert example1.D_minus == pytest.approx(math.log(4 / 3) / 2 + math.log(5 / 4), rel=1e-12)
    assert example1.D_plus == pytest.approx(2 * math.log(8 / 7), rel=1e-12)
    assert example1.D == pytest.approx(example1.D_minus + example1.D_plus, rel=1e-15)


def test_example_coefficients(example1: Plant) -> None:
    z = np.linspace(0, 1, 101)
    th = example1.Theta(z)
    assert th.shape == (101, 2)
    np.testing.assert_allclose(th[:, 1], 1 + z**2 * np.sin(2 * np.pi * z), rtol=1e-14)
    # the ranges of numerics.md section 1
    assert th[:, 0].min() == pytest.approx(1.4, abs=1e-3) and th[:, 0].max() == pytest.approx(2.6, abs=1e-3)
    assert th[:, 1].min() == pytest.approx(0.39, abs=0.01) and th[:, 1].max() == pytest.approx(1.10, abs=0.01)
    lam = example1.Lambda(z)
    np.testing.assert_allclose(lam[:, 3], -5.75 - 1.5 * z, rtol=1e-15)
    g13 = example1.block("G1_3")(z)
    assert g13.shape == (101, 4, 2)
    np.testing.assert_allclose(g13[:, 2, 1], 2 * (1 - z) ** 3, rtol=1e-14, atol=1e-15)
    g33 = example1.block("G3_3")(z)
    np.testing.assert_allclose(g33[:, 1, 1], 2 + z**2, rtol=1e-15)
    g14 = example1.block("G1_4")
    zz, ss = np.meshgrid(z, z, indexing="ij")
    np.testing.assert_allclose(g14(zz, ss)[..., 0, 1], np.cos(2 * np.pi * zz) * np.exp(ss / 2), rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(example1.block("G2_1").value(), [[-1, 1], [0, 1]])
    np.testing.assert_array_equal(example1.Qminus, -2 * np.eye(2))
    # the initial state: w0 = (3/4 sin(pi z) - 1/4 sin(3 pi z)) (1, 1)
    w0 = example1.initial_w(z)
    np.testing.assert_allclose(w0[0], 0.75 * np.sin(np.pi * z) - 0.25 * np.sin(3 * np.pi * z), atol=1e-14)
    assert example1.initial_x(z).shape == (4, 101)


def test_blocks_left_out_are_zero(example1: Plant) -> None:
    h11 = example1.block("H1_1")
    assert h11.shape == (2, 2) and h11.is_zero()
    assert not example1.has("H1_1")
    assert example1.block("H1_4")(np.zeros(3), np.zeros(3)).shape == (3, 2, 4)
    assert example1.has("G1_1")


# --------------------------------------------------------------------------- Definition 1
def test_small_plant_in_both_forms() -> None:
    p = plant(DEF1_OK + DEF2_OK)
    assert p.strict_feedback().holds and p.strict_feedforward().holds and p.compensator_form().holds


def test_definition1_needs_invertible_H3_1() -> None:
    p = plant(DEF2_OK)  # H3_1 left out: zero
    r = p.strict_feedback()
    assert not r.holds and r.failures == ("det H3_1 = 0",)
    singular = plant("H3_1 = [[1, 2], [2, 4]]\n" + DEF2_OK)
    assert singular.strict_feedback().failures == ("det H3_1 = 0",)
    assert not singular.compensator_form().holds
    assert "det H3_1 = 0" in singular.compensator_form().failures


@pytest.mark.parametrize(
    ("block", "value"),
    [
        ("H3_2", "[[1], [0]]"),
        ("H3_3", '[["zeta", "0", "0"], ["0", "0", "0"]]'),
        ("H1_1", '[["z", "0"], ["0", "0"]]'),
        ("H1_2", '[["0"], ["1"]]'),
        ("H1_3", '[["0", "0", "sin(z)"], ["0", "0", "0"]]'),
        ("H1_4", '[["z*zeta", "0", "0"], ["0", "0", "0"]]'),
        ("H1_5", '[["0", "0", "0"], ["0", "exp(zeta)", "0"]]'),
        ("H2_1", "[[0, 1], [0, 0]]"),
        ("H2_2", "[[0], [3]]"),
        ("H2_3", '[["0", "z", "0"], ["0", "0", "0"]]'),
    ],
)
def test_definition1_failures_name_the_block(block: str, value: str) -> None:
    p = plant(DEF1_OK + DEF2_OK + f"{block} = {value}\n")
    r = p.strict_feedback()
    assert not r.holds
    assert r.failures == (f"{block} != 0",)
    assert p.strict_feedforward().holds  # an H block leaves Definition 2 alone
    assert p.compensator_form().failures == (f"{block} != 0",)


def test_blocks_that_vanish_identically_do_not_count() -> None:
    p = plant(DEF1_OK + DEF2_OK + 'H1_3 = [["0*z", "0", "0"], ["0", "sin(0)", "0"]]\nG3_1 = [[0, 0], [0, 0]]\n')
    assert p.strict_feedback().holds and p.strict_feedforward().holds
    assert not p.has("H1_3") and not p.has("G3_1")


# --------------------------------------------------------------------------- Definition 2
def test_definition2_needs_invertible_G3_2() -> None:
    p = plant(DEF1_OK)
    r = p.strict_feedforward()
    assert not r.holds and r.failures == ("det G3_2 = 0",)
    assert p.strict_feedback().holds
    assert p.compensator_form().failures == ("det G3_2 = 0",)


@pytest.mark.parametrize(
    ("block", "value"),
    [
        ("G3_1", "[[0, 1], [0, 0]]"),
        ("G3_3", '[["1", "zeta"], ["0", "0"]]'),
        ("G1_1", '[["0", "z"], ["0", "0"], ["0", "0"]]'),
        ("G1_2", '[["0", "0"], ["1", "0"], ["0", "0"]]'),
        ("G1_3", '[["0", "0"], ["0", "0"], ["sin(z)", "0"]]'),
        ("G1_4", '[["z-zeta", "0"], ["0", "0"], ["0", "0"]]'),
        ("G1_5", '[["0", "0"], ["0", "0"], ["0", "z*zeta"]]'),
        ("G2_1", "[[-1, 1]]"),
        ("G2_2", "[[0, 1]]"),
        ("G2_3", '[["0", "cos(zeta)"]]'),
    ],
)
def test_definition2_failures_name_the_block(block: str, value: str) -> None:
    p = plant(DEF1_OK + DEF2_OK + f"{block} = {value}\n")
    r = p.strict_feedforward()
    assert not r.holds
    assert r.failures == (f"{block} != 0",)
    assert p.strict_feedback().holds
    assert p.compensator_form().failures == (f"{block} != 0",)


def test_assumption3_collects_both_definitions_without_duplicates() -> None:
    p = plant('H1_1 = [["z", "0"], ["0", "0"]]\nG2_1 = [[-1, 1]]\n')
    cf = p.compensator_form()
    assert cf.failures == ("det H3_1 = 0", "H1_1 != 0", "det G3_2 = 0", "G2_1 != 0")
    assert cf.name == "Assumption 3"
    assert "H1_1 != 0" in cf.reason() and "G2_1 != 0" in cf.reason()


def test_without_removes_blocks(example1: Plant) -> None:
    reduced = example1.without("G1_1", "G1_3", "G1_4", "G2_1", "G3_3")
    assert reduced.compensator_form().holds
    assert example1.has("G1_1")  # the original is unchanged


# ------------------------------------------------------------------------- transport times
@pytest.mark.parametrize(
    ("lam", "exact"),
    [
        ("6 + 2*z", math.log(8 / 6) / 2),
        ("4 + z", math.log(5 / 4)),
        ("2", 0.5),
        ("exp(z)", 1 - math.exp(-1)),
        ("1/(1 + z^2)", 4 / 3),
        ("2 + sin(2*pi*z)", 1 / math.sqrt(3)),
    ],
)
def test_transit_times_against_analytic_values(lam: str, exact: float) -> None:
    base = f"""
[parabolic]
theta = ["1"]
[hyperbolic]
lambda = ["{lam}"]
[coupling]
H3_1 = [[1]]
"""
    p = loads_plant(base)
    assert p.transit_time(0) == pytest.approx(exact, rel=1e-11)
    assert p.D_minus == pytest.approx(exact, rel=1e-11)


def test_D_plus_is_the_slowest_negative_speed() -> None:
    # lambda_+ = (-1 - z, -3): D_+ = int 1/|lambda_1^+| = ln 2 (the larger transit time)
    p = loads_plant(
        """
[parabolic]
theta = ["1"]
[hyperbolic]
lambda = ["2", "-1 - z", "-3 - z"]
Qplus = [[1], [0]]
Qminus = [[0, 0]]
"""
    )
    assert p.n_plus == 2
    assert p.D_plus == pytest.approx(math.log(2), rel=1e-12)
    assert p.transit_time(2) == pytest.approx(math.log(4 / 3), rel=1e-12)
    assert p.D_minus == pytest.approx(0.5, rel=1e-12)
    assert p.D == pytest.approx(0.5 + math.log(2), rel=1e-12)


# ------------------------------------------------------------------------------ n_+ = 0
N_PLUS_0 = """
[parabolic]
theta = ["1 + z", "1/2"]
F = [["0", "1"], ["1", "0"]]
Q0 = [1, 2]
[hyperbolic]
lambda = ["2", "1"]
A = [["0", "z"], ["-z", "0"]]
[coupling]
H3_1 = [[1, 0], [0, 1]]
G3_2 = [[2, 0], [0, 1]]
G1_3 = [["z", "0"], ["0", "1"]]
"""


def test_plant_without_negative_speeds() -> None:
    p = loads_plant(N_PLUS_0)
    assert (p.n_minus, p.n_plus, p.n) == (2, 0, 2)
    assert p.Qplus.shape == (0, 2) and p.Qminus.shape == (2, 0)
    assert p.D_plus == 0.0
    assert p.D_minus == pytest.approx(0.5 + 1.0, rel=1e-12)
    assert p.D == p.D_minus
    assert p.strict_feedback().holds
    ff = p.strict_feedforward()
    assert not ff.holds and ff.failures == ("G1_3 != 0",)
    assert p.block("H3_2").shape == (2, 0)
    assert p.block("G2_1").is_zero()
    assert p.initial_x(np.linspace(0, 1, 5)).shape == (2, 5)


def test_n_plus_0_refuses_blocks_that_multiply_x_plus() -> None:
    with pytest.raises(PlantError) as info:
        loads_plant(N_PLUS_0 + "H3_2 = [[1], [1]]\n")
    assert info.value.key == "coupling.H3_2"


# ------------------------------------------------------------------- the Python constructor
def const(v: float) -> MatrixFunction:
    return MatrixFunction.constant([[v]])


def zf(src: str) -> Expression:
    return parse_expression(src, variables={"z"})


def scalar_plant(**changes: object) -> Plant:
    args: dict[str, object] = dict(
        theta=(zf("1"),),
        F=MatrixFunction(entries=((zf("0"),),), args=("z",)),
        Q0=[0.0],
        lam=(zf("2"), zf("-1")),
        A=MatrixFunction(entries=((zf("0"), zf("1")), (zf("z"), zf("0"))), args=("z",)),
        Qplus=[[1.0]],
        Qminus=[[0.5]],
        n_minus=1,
        coupling={"H3_1": const(1.0)},
    )
    args.update(changes)
    return Plant(**args)  # type: ignore[arg-type]


def test_python_constructor_accepts_callables() -> None:
    p = scalar_plant(theta=(lambda z: 1.0 + 0 * z,))
    assert p.Theta(np.array([0.0, 1.0])).shape == (2, 1)
    assert p.strict_feedback().holds


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        ({"theta": (zf("z - 0.5"),)}, "parabolic.theta"),
        ({"theta": ()}, "parabolic.theta"),
        ({"lam": (zf("-2"), zf("-1"))}, "hyperbolic.lambda"),
        ({"lam": (zf("2"), zf("1"))}, "hyperbolic.lambda"),
        ({"Phi": (zf("log(z - 2)"),)}, "parabolic.Phi"),  # any diag(A) is valid (issue 12)
        ({"A": MatrixFunction(entries=((zf("0"),),), args=("z",))}, "hyperbolic.A"),
        ({"F": MatrixFunction(entries=((zf("1/(z - 0.5)"),),), args=("z",))}, "parabolic.F"),
        ({"coupling": {"H3_1": MatrixFunction.constant([[1.0, 2.0]])}}, "coupling.H3_1"),
        ({"coupling": {"X9": const(1.0)}}, "coupling.X9"),
        ({"Q0": [float("inf")]}, "parabolic.Q0"),
        ({"w0": (zf("log(z - 2)"),)}, "initial.w"),
    ],
)
def test_python_constructor_validates(changes: dict[str, object], key: str) -> None:
    with pytest.raises(PlantError) as info:
        scalar_plant(**changes)
    assert info.value.key == key


def test_python_constructor_sizes() -> None:
    with pytest.raises(PlantError) as info:
        scalar_plant(theta=(zf("2"), zf("1")))
    assert info.value.key == "parabolic.theta"
    with pytest.raises(PlantError) as info:
        scalar_plant(Qplus=[[1.0, 2.0]])
    assert info.value.key == "hyperbolic.Qplus"
    with pytest.raises(PlantError) as info:
        scalar_plant(lam=())
    assert info.value.key == "hyperbolic.lambda"
