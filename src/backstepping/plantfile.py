"""The plant file (``plant-file.md``): load, save, lossless round trip, clear errors.

A plant file is TOML.  Every entry is a number or an expression string of the safe language in
:mod:`backstepping.expressions`; matrices are lists of rows; diagonal quantities are lists of their
diagonal entries.  Errors name the file, the key and, for an expression, the offending token.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from .expressions import Expression, ExpressionError, parse_expression
from .plant import BLOCKS, MatrixFunction, Plant, PlantError

__all__ = ["PlantFileError", "load_plant", "loads_plant", "save_plant", "dumps_plant"]

_TOP = {"name", "parameters", "parabolic", "hyperbolic", "coupling", "initial"}
_SECTIONS = {
    "parabolic": {"theta", "Phi", "F", "Q0"},
    "hyperbolic": {"lambda", "A", "Qplus", "Qminus"},
    "initial": {"w", "x"},
}
_Z = frozenset({"z"})
_ZZETA = frozenset({"z", "zeta"})


class PlantFileError(PlantError):
    """A plant file that cannot be read; the message names the file and the key."""

    def __init__(self, message: str, *, path: str, key: str, token: str | None = None) -> None:
        self.path = path
        super().__init__(f"{path}: {key}: {message}", key=key, token=token)


class _Reader:
    def __init__(self, path: str, parameters: Mapping[str, float] | None = None) -> None:
        self.path = path
        self.parameters: Mapping[str, float] = parameters or {}

    def fail(self, key: str, message: str, token: str | None = None) -> PlantFileError:
        return PlantFileError(message, path=self.path, key=key, token=token)

    def expr(self, key: str, value: Any, variables: frozenset[str]) -> Expression:
        try:
            return parse_expression(value, variables=variables, parameters=self.parameters)
        except ExpressionError as exc:
            tok = f" (offending token: {exc.token!r})" if exc.token else ""
            raise self.fail(key, f"{exc}{tok}", exc.token) from None

    def number(self, key: str, value: Any) -> float:
        e = self.expr(key, value, frozenset())
        return float(e())

    def vector(self, key: str, value: Any, length: int | None = None) -> list[Any]:
        if not isinstance(value, list):
            raise self.fail(key, f"must be a list, found {type(value).__name__}")
        if length is not None and len(value) != length:
            raise self.fail(key, f"must have {length} entries, has {len(value)}")
        for i, v in enumerate(value):
            if isinstance(v, list):
                raise self.fail(f"{key}[{i + 1}]", "must be a number or an expression, found a list")
        return value

    def matrix(self, key: str, value: Any, shape: tuple[int, int]) -> list[list[Any]]:
        rows, cols = shape
        if not isinstance(value, list) or any(not isinstance(r, list) for r in value):
            raise self.fail(key, f"must be a matrix written as a list of {rows} rows")
        if len(value) != rows or any(len(r) != cols for r in value):
            got = f"{len(value)} x {'/'.join(sorted({str(len(r)) for r in value})) or 0}"
            raise self.fail(key, f"must be {rows} x {cols} (a list of {rows} rows of {cols}), is {got}")
        return value

    def matrix_function(self, key: str, value: Any, shape: tuple[int, int], args: tuple[str, ...]) -> MatrixFunction:
        rows = self.matrix(key, value, shape)
        variables = frozenset(args) | (_Z if args == ("zeta",) else frozenset())
        entries = tuple(
            tuple(self.expr(f"{key}[{i + 1}][{j + 1}]", v, variables) for j, v in enumerate(row))
            for i, row in enumerate(rows)
        )
        return MatrixFunction(entries=entries, args=args)

    def section(self, data: Mapping[str, Any], name: str) -> Mapping[str, Any]:
        sec = data.get(name, {})
        if not isinstance(sec, dict):
            raise self.fail(name, "must be a table")
        allowed = _SECTIONS.get(name)
        if allowed is not None:
            for k in sec:
                if k not in allowed:
                    raise self.fail(f"{name}.{k}", f"unknown key (allowed in [{name}]: {', '.join(sorted(allowed))})")
        return sec


def loads_plant(text: str, *, path: str = "<string>", parameters: Mapping[str, float] | None = None) -> Plant:
    """Parse the text of a plant file; ``parameters`` overrides values of its ``[parameters]``
    (``--set NAME=VALUE``; a name the file does not declare is an error)."""
    r = _Reader(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise r.fail("(file)", f"not valid TOML: {exc}") from None
    for k in data:
        if k not in _TOP:
            raise r.fail(k, f"unknown key (allowed at top level: {', '.join(sorted(_TOP))})")
    from .parameters import apply_overrides, read_parameters

    declared = read_parameters(data.get("parameters", {}), fail=r.fail)
    values = apply_overrides(declared, parameters or {}, fail=r.fail)
    r = _Reader(path, values)
    if values != declared:  # the plant's text records the values used (results attribute ``plant``)
        text = tomli_w.dumps({**data, "parameters": dict(values)})
    name = data.get("name", "")
    if not isinstance(name, str):
        raise r.fail("name", "must be a string")
    par = r.section(data, "parabolic")
    hyp = r.section(data, "hyperbolic")
    coup = r.section(data, "coupling")
    init = r.section(data, "initial")
    if "theta" not in par:
        raise r.fail("parabolic.theta", "is required")
    if "lambda" not in hyp:
        raise r.fail("hyperbolic.lambda", "is required")
    theta_raw = r.vector("parabolic.theta", par["theta"])
    m = len(theta_raw)
    if m < 1:
        raise r.fail("parabolic.theta", "must have at least one entry (n_- >= 1)")
    lam_raw = r.vector("hyperbolic.lambda", hyp["lambda"])
    n = len(lam_raw)
    if n < m:
        raise r.fail("hyperbolic.lambda", f"must have at least n_- = {m} entries (n_- positive speeds, then n_+ negative), has {n}")
    p = n - m
    theta = tuple(r.expr(f"parabolic.theta[{i + 1}]", v, _Z) for i, v in enumerate(theta_raw))
    lam = tuple(r.expr(f"hyperbolic.lambda[{i + 1}]", v, _Z) for i, v in enumerate(lam_raw))
    F = r.matrix_function("parabolic.F", par.get("F", [[0] * m for _ in range(m)]), (m, m), ("z",))
    A = r.matrix_function("hyperbolic.A", hyp.get("A", [[0] * n for _ in range(n)]), (n, n), ("z",))
    Q0 = [r.number(f"parabolic.Q0[{i + 1}]", v) for i, v in enumerate(r.vector("parabolic.Q0", par.get("Q0", [0] * m), m))]

    def const_matrix(key: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
        if shape[0] == 0 or shape[1] == 0:
            if value not in ([], [[]]) and not (isinstance(value, list) and all(r_ == [] for r_ in value)):
                raise r.fail(key, f"must be empty ({shape[0]} x {shape[1]}) for this plant")
            return np.zeros(shape)
        rows = r.matrix(key, value, shape)
        return np.array([[r.number(f"{key}[{i + 1}][{j + 1}]", v) for j, v in enumerate(row)] for i, row in enumerate(rows)])

    Qplus = const_matrix("hyperbolic.Qplus", hyp.get("Qplus", [[0] * m for _ in range(p)]), (p, m))
    Qminus = const_matrix("hyperbolic.Qminus", hyp.get("Qminus", [[0] * p for _ in range(m)]), (m, p))
    coupling: dict[str, MatrixFunction] = {}
    for bname, value in coup.items():
        spec = BLOCKS.get(bname)
        if spec is None:
            raise r.fail(f"coupling.{bname}", f"unknown coupling block (known: {', '.join(BLOCKS)})")
        shape = spec.shape(m, p)
        if 0 in shape:
            raise r.fail(f"coupling.{bname}", f"is {shape[0]} x {shape[1]} for this plant (n_+ = {p}); leave it out")
        coupling[bname] = r.matrix_function(f"coupling.{bname}", value, shape, spec.args)
    Phi = None
    if "Phi" in par:  # the diagonal of the advection Phi(z) (issue 12); left out: Phi = 0
        Phi = tuple(r.expr(f"parabolic.Phi[{i + 1}]", v, _Z) for i, v in enumerate(r.vector("parabolic.Phi", par["Phi"], m)))
    w0 = x0 = None
    if "w" in init:
        w0 = tuple(r.expr(f"initial.w[{i + 1}]", v, _Z) for i, v in enumerate(r.vector("initial.w", init["w"], m)))
    if "x" in init:
        x0 = tuple(r.expr(f"initial.x[{i + 1}]", v, _Z) for i, v in enumerate(r.vector("initial.x", init["x"], n)))
    try:
        plant = Plant(
            theta=theta,
            F=F,
            Q0=np.array(Q0),
            lam=lam,
            A=A,
            Qplus=Qplus,
            Qminus=Qminus,
            n_minus=m,
            coupling=coupling,
            w0=w0,
            x0=x0,
            Phi=Phi,
            name=name,
            source=text,
        )
    except PlantFileError:
        raise
    except PlantError as exc:
        raise PlantFileError(str(exc), path=path, key=exc.key, token=exc.token) from None
    return plant


def load_plant(path: str | Path, *, parameters: Mapping[str, float] | None = None) -> Plant:
    """Load and validate the plant file at ``path`` (``parameters``: overrides of its
    ``[parameters]``, as ``--set``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise PlantFileError(f"cannot read: {exc.strerror}", path=str(p), key="(file)") from None
    return loads_plant(text, path=str(p), parameters=parameters)


def _raw(f: Any, key: str) -> Any:
    if isinstance(f, Expression):
        return f.raw
    raise PlantError(f"{key} is a Python callable, which a plant file cannot hold", key=key)


def _raw_matrix(mf: MatrixFunction, key: str) -> list[list[Any]]:
    return [[_raw(f, f"{key}[{i + 1}][{j + 1}]") for j, f in enumerate(row)] for i, row in enumerate(mf.entries)]


def _num(v: float) -> int | float:
    return int(v) if float(v).is_integer() and abs(v) < 2**53 else float(v)


def plant_to_dict(plant: Plant) -> dict[str, Any]:
    """The plant-file content of ``plant`` as a dict (entries as they were written)."""
    data: dict[str, Any] = {}
    if plant.name:
        data["name"] = plant.name
    from .parameters import used_parameters

    params = used_parameters(plant)
    if params:
        data["parameters"] = {k: _num(v) for k, v in params.items()}
    data["parabolic"] = {
        "theta": [_raw(f, f"parabolic.theta[{i + 1}]") for i, f in enumerate(plant.theta)],
        "F": _raw_matrix(plant.F, "parabolic.F"),
        "Q0": [_num(v) for v in plant.Q0],
    }
    if plant.Phi is not None:
        data["parabolic"]["Phi"] = [_raw(f, f"parabolic.Phi[{i + 1}]") for i, f in enumerate(plant.Phi)]
    hyp: dict[str, Any] = {
        "lambda": [_raw(f, f"hyperbolic.lambda[{i + 1}]") for i, f in enumerate(plant.lam)],
        "A": _raw_matrix(plant.A, "hyperbolic.A"),
    }
    if plant.n_plus:
        hyp["Qplus"] = [[_num(v) for v in row] for row in plant.Qplus]
        hyp["Qminus"] = [[_num(v) for v in row] for row in plant.Qminus]
    data["hyperbolic"] = hyp
    if plant.coupling:
        data["coupling"] = {k: _raw_matrix(v, f"coupling.{k}") for k, v in plant.coupling.items()}
    init: dict[str, Any] = {}
    if plant.w0 is not None:
        init["w"] = [_raw(f, f"initial.w[{i + 1}]") for i, f in enumerate(plant.w0)]
    if plant.x0 is not None:
        init["x"] = [_raw(f, f"initial.x[{i + 1}]") for i, f in enumerate(plant.x0)]
    if init:
        data["initial"] = init
    return data


def dumps_plant(plant: Plant) -> str:
    """The plant-file text of ``plant``."""
    return tomli_w.dumps(plant_to_dict(plant))


def save_plant(plant: Plant, path: str | Path) -> None:
    """Write ``plant`` to ``path`` atomically (whole or not at all)."""
    from .io import atomic_write_text

    atomic_write_text(Path(path), dumps_plant(plant))
