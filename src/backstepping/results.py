"""The results file and the design file of ``cli-and-results.md`` (NetCDF, engine h5netcdf).

The results file of ``simulate`` holds the variables

======================  ===================  ==============================================
variable                dimensions           meaning
======================  ===================  ==============================================
``w``                   ``t, i, z_w``        parabolic state, i = 1..n_-
``x``                   ``t, j, z_x``        hyperbolic state, j = 1..n
``u``                   ``t, i``             input
``y``                   ``t, i``             output y = x_-(0)
``norm``                ``t``                the norm of Theorem 1
``w_hat``, ``x_hat``    as ``w``, ``x``      estimates (modes ``observer``, ``compensator``)
``error_norm``          ``t``                the norm of the estimation error
======================  ===================  ==============================================

and the attributes ``mode``, ``mu_c``, ``mu_o``, ``alpha_c``, ``alpha_o`` (where they apply),
``plant`` (the plant file's text), ``open_loop_bounded`` (1 where the plant's open loop is
exponentially bounded, 0 where ``check`` finds it is not; an extension of the contract, written
where the plant is given as a :class:`~backstepping.plant.Plant`) and ``version``.  The design file holds one variable per kernel
or matrix function ``X`` with dimensions ``(X_row, X_col[, z][, zeta])`` on one common uniform
grid of [0, 1], rows and columns numbered from 1, NaN outside the kernel's domain.  A function
of one argument that jumps carries the variable attribute ``breakpoints`` (the points where it
jumps; an extension of the contract, for example the observer gain L), so that a reader can
rebuild the jumps instead of interpolating across them.

The design file of layout 2 (attribute ``design_layout = 2``, ``docs/design-file.md``) also holds
every gain exactly (:class:`DesignGain`): its own abscissae (both sides of every jump, the graded
points), the values of its bounded part there (linear in between) and its singular terms
c (+-(s - b))^{-1/2}; the attribute ``exact_gains`` names them.  Reading such a file gives back
the gains the design computed, bit for bit.

Both files are written atomically (:func:`backstepping.io.atomic_write`): they appear whole or
not at all.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Final, Literal, Protocol

import numpy as np

from .io import atomic_write

if TYPE_CHECKING:  # pragma: no cover
    import xarray as xr

    from .plant import Plant

__all__ = [
    "ENGINE",
    "SimulationData",
    "Results",
    "results_dataset",
    "write_results",
    "read_results",
    "DesignVariable",
    "DesignGain",
    "DESIGN_LAYOUT",
    "Design",
    "design_dataset",
    "write_design",
    "read_design",
    "plant_text",
    "open_loop_bounded",
    "write_atomically",
    "write_mat",
]

#: The NetCDF engine of every file of the package.
ENGINE: Final[Literal["h5netcdf"]] = "h5netcdf"

#: Attributes that apply only to some modes; they are left out where they do not apply.
_OPTIONAL_ATTRS = ("mu_c", "mu_o", "alpha_c", "alpha_o")

AttrValue = str | float | int


class SimulationData(Protocol):
    """What a simulation result provides (the simulator's result object, or :class:`Results`).

    ``w_hat``, ``x_hat`` and ``error_norm`` are optional: an object without them (or with
    ``None``) is a run without observer.
    """

    @property
    def t(self) -> np.ndarray: ...  # (nt,)
    @property
    def z_w(self) -> np.ndarray: ...  # (Nw+1,)
    @property
    def z_x(self) -> np.ndarray: ...  # (Nx+1,)
    @property
    def w(self) -> np.ndarray: ...  # (nt, n_-, Nw+1)
    @property
    def x(self) -> np.ndarray: ...  # (nt, n, Nx+1)
    @property
    def u(self) -> np.ndarray: ...  # (nt, n_-)
    @property
    def y(self) -> np.ndarray: ...  # (nt, n_-)
    @property
    def norm(self) -> np.ndarray: ...  # (nt,)
    @property
    def mode(self) -> str: ...


@dataclass(frozen=True, kw_only=True)
class Results:
    """A results file read back (:func:`read_results`); it satisfies :class:`SimulationData`."""

    t: np.ndarray
    z_w: np.ndarray
    z_x: np.ndarray
    w: np.ndarray
    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    norm: np.ndarray
    mode: str
    w_hat: np.ndarray | None = None
    x_hat: np.ndarray | None = None
    error_norm: np.ndarray | None = None
    attrs: Mapping[str, AttrValue] = field(default_factory=dict)

    @property
    def plant(self) -> str:
        """The plant file's text stored with the run."""
        return str(self.attrs["plant"])

    @property
    def version(self) -> str:
        return str(self.attrs["version"])


def write_atomically(path: str | Path, write: Callable[[Path], None]) -> None:
    """:func:`backstepping.io.atomic_write` for a path given as a string or a Path."""
    atomic_write(Path(path), write)


def plant_text(plant: Plant) -> str:
    """The plant file's text: verbatim where the plant was loaded from a file."""
    if plant.source is not None:
        return plant.source
    from .plantfile import dumps_plant

    return dumps_plant(plant)


def _version() -> str:
    from . import __version__

    return __version__


def _attrs(
    *,
    mode: str | None,
    plant: Plant | str,
    mu_c: float | None,
    mu_o: float | None,
    alpha_c: float | None,
    alpha_o: float | None,
) -> dict[str, AttrValue]:
    attrs: dict[str, AttrValue] = {}
    if mode is not None:
        attrs["mode"] = str(mode)
    for key, value in zip(_OPTIONAL_ATTRS, (mu_c, mu_o, alpha_c, alpha_o), strict=True):
        if value is not None:
            attrs[key] = float(value)
    attrs["plant"] = plant if isinstance(plant, str) else plant_text(plant)
    if not isinstance(plant, str):
        attrs["open_loop_bounded"] = int(open_loop_bounded(plant))
    attrs["version"] = _version()
    return attrs


def open_loop_bounded(plant: Plant) -> bool:
    """Whether the open loop (u = 0) of ``plant`` is exponentially bounded, as ``check`` finds it:
    False where the algebraic high-frequency test finds root chains with Re s ~ log|s|
    (:func:`backstepping.spectrum.high_frequency_analysis`; both paper examples)."""
    from .spectrum import high_frequency_analysis

    return not high_frequency_analysis(plant).unbounded


def _array(name: str, value: object, ndim: int) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim != ndim:
        raise ValueError(f"results: {name} must have {ndim} dimensions, has shape {a.shape}")
    return a


def results_dataset(
    result: SimulationData,
    *,
    plant: Plant | str,
    mu_c: float | None = None,
    mu_o: float | None = None,
    alpha_c: float | None = None,
    alpha_o: float | None = None,
) -> xr.Dataset:
    """The results file's content as an :class:`xarray.Dataset` (not written)."""
    import xarray as xr

    t = _array("t", result.t, 1)
    z_w = _array("z_w", result.z_w, 1)
    z_x = _array("z_x", result.z_x, 1)
    w = _array("w", result.w, 3)
    x = _array("x", result.x, 3)
    u = _array("u", result.u, 2)
    y = _array("y", result.y, 2)
    norm = _array("norm", result.norm, 1)
    nt, m, n = t.size, w.shape[1], x.shape[1]
    expected = {
        "w": (w.shape, (nt, m, z_w.size)),
        "x": (x.shape, (nt, n, z_x.size)),
        "u": (u.shape, (nt, m)),
        "y": (y.shape, (nt, m)),
        "norm": (norm.shape, (nt,)),
    }
    for name, (got, want) in expected.items():
        if got != want:
            raise ValueError(f"results: {name} has shape {got}, expected {want}")
    coords = {
        "t": ("t", t, {"long_name": "time"}),
        "i": ("i", np.arange(1, m + 1), {"long_name": "component of w, u and y (1..n_-)"}),
        "j": ("j", np.arange(1, n + 1), {"long_name": "component of x (1..n)"}),
        "z_w": ("z_w", z_w, {"long_name": "grid of the parabolic state"}),
        "z_x": ("z_x", z_x, {"long_name": "grid of the hyperbolic state"}),
    }
    data: dict[str, tuple[tuple[str, ...], np.ndarray, dict[str, str]]] = {
        "w": (("t", "i", "z_w"), w, {"long_name": "parabolic state w(z, t)"}),
        "x": (("t", "j", "z_x"), x, {"long_name": "hyperbolic state x(z, t)"}),
        "u": (("t", "i"), u, {"long_name": "input u(t)"}),
        "y": (("t", "i"), y, {"long_name": "output y(t) = x_-(0, t)"}),
        "norm": (("t",), norm, {"long_name": "(||w||_w^2 + ||x||_n^2)^(1/2), the norm of Theorem 1"}),
    }
    w_hat = getattr(result, "w_hat", None)
    x_hat = getattr(result, "x_hat", None)
    error_norm = getattr(result, "error_norm", None)
    if w_hat is not None:
        a = _array("w_hat", w_hat, 3)
        if a.shape != w.shape:
            raise ValueError(f"results: w_hat has shape {a.shape}, expected {w.shape}")
        data["w_hat"] = (("t", "i", "z_w"), a, {"long_name": "estimate of w"})
    if x_hat is not None:
        a = _array("x_hat", x_hat, 3)
        if a.shape != x.shape:
            raise ValueError(f"results: x_hat has shape {a.shape}, expected {x.shape}")
        data["x_hat"] = (("t", "j", "z_x"), a, {"long_name": "estimate of x"})
    if error_norm is not None:
        a = _array("error_norm", error_norm, 1)
        if a.shape != (nt,):
            raise ValueError(f"results: error_norm has shape {a.shape}, expected {(nt,)}")
        data["error_norm"] = (("t",), a, {"long_name": "the norm of (w - w_hat, x - x_hat)"})
    attrs = _attrs(mode=result.mode, plant=plant, mu_c=mu_c, mu_o=mu_o, alpha_c=alpha_c, alpha_o=alpha_o)
    return xr.Dataset(data_vars=data, coords=coords, attrs=attrs)


def write_results(
    path: str | Path,
    result: SimulationData,
    *,
    plant: Plant | str,
    mu_c: float | None = None,
    mu_o: float | None = None,
    alpha_c: float | None = None,
    alpha_o: float | None = None,
) -> None:
    """Write the results file of ``cli-and-results.md`` to ``path`` atomically.

    ``plant`` is the simulated plant (its file text is stored) or that text itself.
    """
    ds = results_dataset(result, plant=plant, mu_c=mu_c, mu_o=mu_o, alpha_c=alpha_c, alpha_o=alpha_o)
    write_atomically(path, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))


def read_results(path: str | Path) -> Results:
    """Read a results file (the file is closed on return)."""
    import xarray as xr

    with xr.open_dataset(Path(path), engine=ENGINE) as ds:
        ds.load()

        def opt(name: str) -> np.ndarray | None:
            return ds[name].values if name in ds else None

        return Results(
            t=ds["t"].values,
            z_w=ds["z_w"].values,
            z_x=ds["z_x"].values,
            w=ds["w"].values,
            x=ds["x"].values,
            u=ds["u"].values,
            y=ds["y"].values,
            norm=ds["norm"].values,
            mode=str(ds.attrs["mode"]),
            w_hat=opt("w_hat"),
            x_hat=opt("x_hat"),
            error_norm=opt("error_norm"),
            attrs=dict(ds.attrs),
        )


# ---------------------------------------------------------------------------- the design file

#: The layout of the design files this version writes: 2 = the gains also stored exactly
#: (:class:`DesignGain`); a file without the attribute ``design_layout`` is of layout 1 (gains on the
#: common grid only).
DESIGN_LAYOUT: Final[int] = 2

Depends = Literal["", "z", "zeta", "z,zeta"]
Domain = Literal["square", "lower", "upper"]


@dataclass(frozen=True, kw_only=True)
class DesignVariable:
    """One kernel, gain or matrix of the design file.

    ``values`` has shape ``(rows, cols)`` followed by one axis of the common grid per argument in
    ``args`` (``()`` a constant matrix, ``("z",)``, ``("zeta",)`` or ``("z", "zeta")``).
    ``domain`` masks a kernel with NaN outside its domain: ``"lower"`` keeps zeta <= z (for
    example P and K), ``"upper"`` keeps zeta >= z (for example P_bar), ``"square"`` keeps all.
    NaN already in ``values`` (a singular end point) is kept.  ``breakpoints`` (a function of one
    argument only) lists the points where the function jumps (written as the variable's attribute
    ``breakpoints``): the samples at the grid points on either side belong to the pieces on
    either side, so that a reader can rebuild the jumps instead of interpolating across them.
    """

    values: np.ndarray
    args: tuple[str, ...] = ()
    domain: Domain = "square"
    long_name: str = ""
    breakpoints: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        values = np.asarray(self.values, dtype=float)
        object.__setattr__(self, "values", values)
        if self.args not in ((), ("z",), ("zeta",), ("z", "zeta")):
            raise ValueError(f"design variable args must be (), ('z',), ('zeta',) or ('z', 'zeta'), not {self.args}")
        if values.ndim != 2 + len(self.args):
            raise ValueError(
                f"design variable with args {self.args} needs {2 + len(self.args)} dimensions "
                f"(rows, cols, {', '.join(self.args) or 'nothing else'}), has shape {values.shape}"
            )
        if self.domain != "square" and self.args != ("z", "zeta"):
            raise ValueError(f"domain {self.domain!r} applies only to kernels of (z, zeta)")
        bps = tuple(float(b) for b in self.breakpoints)
        object.__setattr__(self, "breakpoints", bps)
        if bps and len(self.args) != 1:
            raise ValueError("breakpoints apply only to functions of one argument (z or zeta)")
        if any(not 0.0 < b < 1.0 for b in bps) or list(bps) != sorted(set(bps)):
            raise ValueError(f"breakpoints must be increasing and inside (0, 1), are {bps}")


#: The file variables of an exact gain ``G``: ``G_abscissa`` (its own dimension and coordinate),
#: ``G_values`` (``G_row``, ``G_col``, ``G_abscissa``), ``G_term_at`` and ``G_term_side`` (``G_term``),
#: ``G_term_coefficient`` (``G_row``, ``G_col``, ``G_term``).
_GAIN_PARTS: tuple[str, ...] = ("values", "term_at", "term_side", "term_coefficient")


@dataclass(frozen=True, kw_only=True, eq=False)
class DesignGain:
    """A gain stored exactly: G(s) = the linear interpolant of ``values`` on ``abscissa`` plus
    sum_k ``term_coefficient[:, :, k]`` |s - b_k|^{-1/2} for side_k (s - b_k) > 0 (b_k = ``term_at[k]``).

    ``abscissa``: (K,), strictly increasing in [0, 1], K >= 2; a jump at b is the pair b and the next
    float above b (the value from below, then the value from above).  ``values``: (rows, cols, K),
    the bounded part at the abscissae (finite).  ``term_at``: (T,) in [0, 1]; ``term_side``: (T,),
    -1 (the term lives below b: (b - s)^{-1/2} for s < b, for example k_x at zeta = 1) or +1 (above
    b: (s - b)^{-1/2} for s > b, for example L at z = 0); ``term_coefficient``: (rows, cols, T).
    At s = b_k itself the term counts as 0 (the value there is the bounded part's).
    """

    abscissa: np.ndarray
    values: np.ndarray
    term_at: np.ndarray = field(default_factory=lambda: np.zeros(0))
    term_side: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))
    term_coefficient: np.ndarray | None = None
    long_name: str = ""

    def __post_init__(self) -> None:
        a = np.asarray(self.abscissa, dtype=float)
        v = np.asarray(self.values, dtype=float)
        at = np.asarray(self.term_at, dtype=float).reshape(-1)
        side = np.asarray(self.term_side).reshape(-1)
        if a.ndim != 1 or a.size < 2:
            raise ValueError(f"gain abscissa must be one-dimensional with at least 2 points, has shape {a.shape}")
        if not (np.all(np.isfinite(a)) and a[0] >= 0.0 and a[-1] <= 1.0 and np.all(np.diff(a) > 0.0)):
            raise ValueError("gain abscissa must be strictly increasing inside [0, 1]")
        if v.ndim != 3 or v.shape[2] != a.size:
            raise ValueError(f"gain values must be (rows, cols, {a.size}), are {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("gain values must be finite")
        coef = np.zeros(v.shape[:2] + (0,)) if self.term_coefficient is None else np.asarray(
            self.term_coefficient, dtype=float)
        if side.size != at.size or coef.shape != v.shape[:2] + (at.size,):
            raise ValueError(f"gain terms: term_at {at.shape}, term_side {side.shape} and term_coefficient "
                             f"{coef.shape} must agree ((T,), (T,), ({v.shape[0]}, {v.shape[1]}, T))")
        if not (np.all(np.isfinite(at)) and np.all((at >= 0.0) & (at <= 1.0))):
            raise ValueError("gain term_at must lie in [0, 1]")
        if not np.all(np.isin(side, (-1, 1))):
            raise ValueError("gain term_side must be -1 (below b) or +1 (above b)")
        if not np.all(np.isfinite(coef)):
            raise ValueError("gain term_coefficient must be finite")
        object.__setattr__(self, "abscissa", a)
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "term_at", at)
        object.__setattr__(self, "term_side", side.astype(np.int8))
        object.__setattr__(self, "term_coefficient", coef)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the gain."""
        return (int(self.values.shape[0]), int(self.values.shape[1]))

    def __call__(self, s: np.ndarray | float) -> np.ndarray:
        """G(s): shape ``s.shape + (rows, cols)``."""
        s = np.asarray(s, dtype=float)
        rows, cols = self.shape
        flat = self.values.reshape(rows * cols, -1)
        out = np.stack([np.interp(s, self.abscissa, flat[c]) for c in range(rows * cols)], axis=-1)
        out = out.reshape(s.shape + (rows, cols))
        assert self.term_coefficient is not None
        for b, side, k in zip(self.term_at, self.term_side, range(self.term_at.size), strict=True):
            with np.errstate(divide="ignore", invalid="ignore"):
                live = s < b if side < 0 else s > b
                sing = np.where(live, np.abs(b - s) ** -0.5, 0.0)
            out = out + self.term_coefficient[:, :, k] * sing[..., None, None]
        return out


@dataclass(frozen=True, kw_only=True)
class Design:
    """A design file read back: variables with their arrays (shape as :class:`DesignVariable`) and,
    in a file of layout 2, the exact gains (:class:`DesignGain`)."""

    z: np.ndarray
    variables: Mapping[str, DesignVariable]
    attrs: Mapping[str, AttrValue]
    gains: Mapping[str, DesignGain] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.variables[name].values

    @property
    def layout(self) -> int:
        """The file's ``design_layout`` (1 where the attribute is missing: gains on the grid only)."""
        value = self.attrs.get("design_layout", 1)
        return int(value)  # type: ignore[arg-type]


def _check_grid(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z, dtype=float)
    if z.ndim != 1 or z.size < 2 or z[0] != 0.0 or z[-1] != 1.0:
        raise ValueError("the design grid must be one-dimensional, from 0 to 1")
    if not np.allclose(np.diff(z), 1.0 / (z.size - 1), rtol=1e-9, atol=1e-12):
        raise ValueError("the design grid must be uniform")
    return z


def _gain_data(
    name: str, gain: DesignGain, coords: dict[str, tuple[str, np.ndarray]]
) -> dict[str, xr.Variable]:
    """The file variables of the exact gain ``name`` (see ``_GAIN_PARTS``); adds its coordinates."""
    import xarray as xr

    rows, cols = gain.shape
    for axis, size in (("row", rows), ("col", cols)):
        key = f"{name}_{axis}"
        if key in coords and coords[key][1].size != size:
            raise ValueError(f"design gain {name}: {size} {axis}s, the variable {name} has {coords[key][1].size}")
        coords[key] = (key, np.arange(1, size + 1))
    arg = f"{name}_abscissa"
    term = f"{name}_term"
    coords[arg] = (arg, gain.abscissa.copy())
    what = gain.long_name or name
    assert gain.term_coefficient is not None
    return {
        f"{name}_values": xr.Variable(
            (f"{name}_row", f"{name}_col", arg), gain.values.copy(),
            attrs={"long_name": f"{what}: bounded part at {arg} (linear in between)", "gain": name,
                   "gain_long_name": gain.long_name}),
        f"{name}_term_at": xr.Variable(
            (term,), gain.term_at.copy(), attrs={"long_name": f"{what}: point b of each singular term", "gain": name}),
        f"{name}_term_side": xr.Variable(
            (term,), gain.term_side.astype(np.int32),
            attrs={"long_name": f"{what}: -1 the term (b - s)^(-1/2) lives below b, +1 (s - b)^(-1/2) above b",
                   "gain": name}),
        f"{name}_term_coefficient": xr.Variable(
            (f"{name}_row", f"{name}_col", term), gain.term_coefficient.copy(),
            attrs={"long_name": f"{what}: coefficient c of each singular term c |s - b|^(-1/2)", "gain": name}),
    }


def design_dataset(
    *,
    z: np.ndarray,
    variables: Mapping[str, DesignVariable],
    attrs: Mapping[str, AttrValue | None],
    gains: Mapping[str, DesignGain] | None = None,
) -> xr.Dataset:
    """The design file's content as an :class:`xarray.Dataset` (not written).

    With ``gains`` (the exact gains, :class:`DesignGain`) the file is of layout 2: attributes
    ``design_layout = 2`` and ``exact_gains`` (their names, separated by spaces)."""
    import xarray as xr

    z = _check_grid(z)
    data: dict[str, xr.Variable] = {}
    coords: dict[str, tuple[str, np.ndarray]] = {"z": ("z", z), "zeta": ("zeta", z.copy())}
    for name, var in variables.items():
        rows, cols = var.values.shape[:2]
        for k, arg in enumerate(var.args):
            if var.values.shape[2 + k] != z.size:
                raise ValueError(
                    f"design variable {name}: axis {arg} has {var.values.shape[2 + k]} points, the grid {z.size}"
                )
        values = var.values.copy()
        if var.domain != "square":
            zz, ss = np.meshgrid(z, z, indexing="ij")
            outside = ss > zz if var.domain == "lower" else ss < zz
            values[..., outside] = np.nan
        coords[f"{name}_row"] = (f"{name}_row", np.arange(1, rows + 1))
        coords[f"{name}_col"] = (f"{name}_col", np.arange(1, cols + 1))
        var_attrs: dict[str, str] = {"domain": var.domain}
        if var.long_name:
            var_attrs["long_name"] = var.long_name
        if var.breakpoints:
            var_attrs["breakpoints"] = np.asarray(var.breakpoints, dtype=float)  # type: ignore[assignment]
        data[name] = xr.Variable((f"{name}_row", f"{name}_col", *var.args), values, attrs=var_attrs)
    clean: dict[str, AttrValue] = {k: v for k, v in attrs.items() if v is not None}
    clean.setdefault("version", _version())
    if gains:
        for name, gain in gains.items():
            parts = _gain_data(name, gain, coords)
            clash = sorted(set(parts) & set(data))
            if clash:
                raise ValueError(f"design gain {name}: the variables {', '.join(clash)} exist already")
            data.update(parts)
        clean["design_layout"] = DESIGN_LAYOUT
        clean["exact_gains"] = " ".join(gains)
    return xr.Dataset(data_vars=data, coords=coords, attrs=clean)


def write_design(
    path: str | Path,
    *,
    z: np.ndarray,
    variables: Mapping[str, DesignVariable],
    attrs: Mapping[str, AttrValue | None],
    gains: Mapping[str, DesignGain] | None = None,
) -> None:
    """Write the design file of ``cli-and-results.md`` to ``path`` atomically.

    ``z`` is the common uniform grid of [0, 1] (``zeta`` is the same grid); ``attrs`` are the
    file's attributes (``mu_c``, ``mu_o``, ``alpha_c``, ``alpha_o``, ``plant``; entries that are
    ``None`` are left out; ``version`` is added where missing); ``gains`` the exact gains (layout 2,
    ``docs/design-file.md``).
    """
    ds = design_dataset(z=z, variables=variables, attrs=attrs, gains=gains)
    write_atomically(path, lambda tmp: ds.to_netcdf(tmp, engine=ENGINE))


def read_design(path: str | Path) -> Design:
    """Read a design file (the file is closed on return)."""
    import xarray as xr

    with xr.open_dataset(Path(path), engine=ENGINE) as ds:
        ds.load()
        gain_names = str(ds.attrs.get("exact_gains", "")).split()
        layout = int(ds.attrs.get("design_layout", 1))
        if layout > DESIGN_LAYOUT:
            raise ValueError(f"design file layout {layout} is newer than this version reads ({DESIGN_LAYOUT}); "
                             "update backstepping")
        gains: dict[str, DesignGain] = {}
        parts: set[str] = set()
        for g in gain_names:
            names = [f"{g}_{part}" for part in _GAIN_PARTS]
            missing = [v for v in names + [f"{g}_abscissa"] if v not in ds.variables]
            if missing:
                raise ValueError(f"the exact gain {g} lacks the variable{'s' if len(missing) > 1 else ''} "
                                 f"{', '.join(missing)}")
            gains[g] = DesignGain(
                abscissa=ds[f"{g}_abscissa"].values,
                values=ds[f"{g}_values"].transpose(f"{g}_row", f"{g}_col", f"{g}_abscissa").values,
                term_at=ds[f"{g}_term_at"].values,
                term_side=ds[f"{g}_term_side"].values,
                term_coefficient=ds[f"{g}_term_coefficient"].transpose(f"{g}_row", f"{g}_col", f"{g}_term").values,
                long_name=str(ds[f"{g}_values"].attrs.get("gain_long_name", "")),
            )
            parts.update(names)
        variables: dict[str, DesignVariable] = {}
        for name, da in ds.data_vars.items():
            if name in parts:
                continue
            args = tuple(d for d in da.dims if d in ("z", "zeta"))
            bps = da.attrs.get("breakpoints")
            variables[str(name)] = DesignVariable(
                values=da.values,
                args=args,
                domain=da.attrs.get("domain", "square"),
                long_name=str(da.attrs.get("long_name", "")),
                breakpoints=() if bps is None else tuple(np.atleast_1d(np.asarray(bps, dtype=float)).tolist()),
            )
        return Design(z=ds["z"].values, variables=variables, attrs=dict(ds.attrs), gains=gains)


def write_mat(path: str | Path, contents: Mapping[str, object]) -> None:
    """Write a MATLAB file (``scipy.io.savemat``, format 5) of ``contents`` to ``path`` atomically."""
    import scipy.io

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            scipy.io.savemat(fh, dict(contents), oned_as="column", do_compression=True)

    write_atomically(path, write)
