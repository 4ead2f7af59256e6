"""The exact gains of the design file (layout 2, ``docs/design-file.md``): :class:`DesignGain`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from backstepping.results import DESIGN_LAYOUT, DesignGain, DesignVariable, read_design, write_design


def _gain() -> DesignGain:
    a = np.array([0.0, 0.25, 0.5, np.nextafter(0.5, 2.0), 1.0])
    v = np.stack([np.stack([a, 1.0 + a, -a, 2.0 * a])]).reshape(1, 4, 5).copy()
    v[..., 3:] += 1.0  # a jump at 0.5
    return DesignGain(abscissa=a, values=v, term_at=np.array([1.0, 0.0]), term_side=np.array([-1, 1]),
                      term_coefficient=np.stack([np.full((1, 4), 0.5), np.arange(4.0).reshape(1, 4)], axis=-1),
                      long_name="a gain")


def test_a_gain_evaluates_with_its_jumps_and_singular_terms() -> None:
    g = _gain()
    s = np.array([0.1, 0.5, np.nextafter(0.5, 2.0), 0.75])
    expected = np.interp(s, g.abscissa, g.values[0, 1]) + 0.5 * (1.0 - s) ** -0.5 + 1.0 * s**-0.5
    np.testing.assert_allclose(g(s)[:, 0, 1], expected, rtol=1e-15)
    jump = g(np.nextafter(0.5, 2.0)) - g(np.array(0.5))  # the values jump by 1 at 0.5, the terms do not
    np.testing.assert_allclose(jump, np.ones((1, 4)), atol=1e-12)
    # at the point of a term the term counts as 0: the values at 0 and 1 are finite
    assert np.all(np.isfinite(g(np.array([0.0, 1.0]))))


def test_gains_round_trip_through_the_file(tmp_path: Path) -> None:
    z = np.linspace(0.0, 1.0, 6)
    g = _gain()
    plain = DesignGain(abscissa=z, values=np.ones((2, 2, 6)))
    variables = {"k_x": DesignVariable(values=np.zeros((1, 4, 6)), args=("zeta",))}
    write_design(tmp_path / "d.nc", z=z, variables=variables, attrs={}, gains={"k_x": g, "L_w": plain})
    back = read_design(tmp_path / "d.nc")
    assert back.layout == DESIGN_LAYOUT and list(back.gains) == ["k_x", "L_w"]
    assert set(back.variables) == {"k_x"}
    for name, mine in (("k_x", g), ("L_w", plain)):
        b = back.gains[name]
        np.testing.assert_array_equal(b.abscissa, mine.abscissa)
        np.testing.assert_array_equal(b.values, mine.values)
        np.testing.assert_array_equal(b.term_at, mine.term_at)
        np.testing.assert_array_equal(b.term_side, mine.term_side)
        np.testing.assert_array_equal(b.term_coefficient, mine.term_coefficient)
        assert b.long_name == mine.long_name
    with xr.open_dataset(tmp_path / "d.nc") as ds:
        assert ds["k_x_values"].dims == ("k_x_row", "k_x_col", "k_x_abscissa")
        assert ds["k_x_term_coefficient"].dims == ("k_x_row", "k_x_col", "k_x_term")
        assert ds["L_w_term_at"].size == 0 and ds.attrs["exact_gains"] == "k_x L_w"


def test_a_file_of_layout_1_has_no_exact_gains(tmp_path: Path) -> None:
    z = np.linspace(0.0, 1.0, 6)
    write_design(tmp_path / "d.nc", z=z, variables={"k_w": DesignVariable(values=np.ones((1, 1, 6)), args=("zeta",))},
                 attrs={})
    back = read_design(tmp_path / "d.nc")
    assert back.layout == 1 and back.gains == {}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"abscissa": np.array([0.0, 0.5, 0.5, 1.0, 1.0])}, "strictly increasing"),
        ({"abscissa": np.array([0.0, 0.25, 0.5, 0.75, 1.5])}, "inside"),
        ({"values": np.full((1, 4, 5), np.nan)}, "finite"),
        ({"values": np.zeros((1, 4, 4))}, "values must be"),
        ({"term_side": np.array([-1, 0])}, "term_side"),
        ({"term_at": np.array([1.0, 2.0])}, "term_at"),
        ({"term_at": np.array([1.0])}, "must agree"),
    ],
)
def test_malformed_gains_are_refused(change: dict[str, np.ndarray], message: str) -> None:
    g = _gain()
    fields = {"abscissa": g.abscissa, "values": g.values, "term_at": g.term_at, "term_side": g.term_side,
              "term_coefficient": g.term_coefficient}
    fields.update(change)
    with pytest.raises(ValueError, match=message):
        DesignGain(**fields)


def test_a_file_that_lacks_a_part_of_a_gain_is_refused(tmp_path: Path) -> None:
    z = np.linspace(0.0, 1.0, 6)
    write_design(tmp_path / "d.nc", z=z, variables={}, attrs={}, gains={"L": _gain()})
    with xr.open_dataset(tmp_path / "d.nc") as ds:
        broken = ds.load().drop_vars("L_term_side")
    broken.to_netcdf(tmp_path / "broken.nc", engine="h5netcdf")
    with pytest.raises(ValueError, match="L_term_side"):
        read_design(tmp_path / "broken.nc")
