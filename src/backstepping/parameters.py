"""Parametrised plant files (issue 14; ``docs/parameters.md``).

A plant file may declare a table ``[parameters]`` of named numbers::

    [parameters]
    a = 0.8
    k = 2

Every expression of the file may use the names like ``z``; their values are bound when the file is
read (the expression language stays what it is: a parameter is a number, never an expression).
``check``, ``design``, ``simulate`` and ``robustness`` take ``--set NAME=VALUE`` (repeatable), and
:func:`backstepping.plantfile.loads_plant` takes ``parameters=`` to override the defaults; a name
the file does not declare is an error that names it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from .expressions import (
    CONSTANTS,
    FUNCTIONS,
    Expression,
    ExpressionError,
    parse_expression,
)
from .plant import Plant, PlantError

__all__ = [
    "RESERVED",
    "SetOptionError",
    "apply_overrides",
    "parse_set_options",
    "read_parameters",
    "used_parameters",
]

#: names a parameter cannot take: the variables of the expressions, their constants and functions
RESERVED: frozenset[str] = frozenset({"z", "zeta", "t"}) | frozenset(CONSTANTS) | frozenset(FUNCTIONS)
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

Fail = Callable[[str, str], PlantError]


def _check_name(name: str, *, key: str, fail: Fail) -> None:
    if not _NAME.match(name):
        raise fail(key, "a parameter name must be a letter or _ followed by letters, digits or _")
    if name in RESERVED:
        raise fail(key, f"{name!r} is reserved (variables z, zeta, t; constants pi, e; the functions)")


def _check_value(value: Any, *, key: str, fail: Fail) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(key, f"a parameter must be a number, found {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise fail(key, f"must be a finite number, is {value!r}")
    return v


def read_parameters(table: Any, *, fail: Fail) -> dict[str, float]:
    """The ``[parameters]`` table of a parsed plant file: name -> default (checked)."""
    if not isinstance(table, dict):
        raise fail("parameters", "must be a table of name = number")
    out: dict[str, float] = {}
    for name, value in table.items():
        key = f"parameters.{name}"
        _check_name(name, key=key, fail=fail)
        out[name] = _check_value(value, key=key, fail=fail)
    return out


def apply_overrides(declared: Mapping[str, float], overrides: Mapping[str, float], *, fail: Fail) -> dict[str, float]:
    """``declared`` with ``overrides`` applied; an override of an undeclared name is refused."""
    out = dict(declared)
    for name, value in overrides.items():
        key = f"--set {name}"
        if name not in declared:
            known = ", ".join(sorted(declared)) or "none: the file has no [parameters] table"
            raise fail(key, f"unknown parameter (the plant file declares: {known})")
        out[name] = _check_value(value, key=key, fail=fail)
    return out


def _expressions(plant: Plant) -> Iterator[Any]:
    yield from plant.theta
    yield from plant.lam
    if plant.Phi is not None:
        yield from plant.Phi
    for mf in (plant.F, plant.A, *plant.coupling.values()):
        for row in mf.entries:
            yield from row
    for init in (plant.w0, plant.x0):
        if init is not None:
            yield from init


def used_parameters(plant: Plant) -> dict[str, float]:
    """The parameters the plant's expressions use, with their bound values (name order)."""
    found: dict[str, float] = {}
    for f in _expressions(plant):
        if isinstance(f, Expression):
            found.update(f.parameters)
    return dict(sorted(found.items()))


class SetOptionError(ValueError):
    """A ``--set`` option that is not NAME=NUMBER; the message names it."""


def parse_set_options(values: Sequence[str] | None, *, option: str = "--set") -> dict[str, float]:
    """``["a=0.8", "k=-2"]`` -> ``{"a": 0.8, "k": -2.0}``.  A value is a number or arithmetic of
    numbers and the constants pi, e (``pi/2``); a name given twice is refused."""
    out: dict[str, float] = {}
    for item in values or ():
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise SetOptionError(f"{option} {item!r}: expected NAME=VALUE, for example {option} a=0.8")
        if not _NAME.match(name):
            raise SetOptionError(f"{option} {item!r}: {name!r} is not a parameter name")
        if name in out:
            raise SetOptionError(f"{option} {name}: given twice")
        try:
            e = parse_expression(text, variables=frozenset())
            v = float(e())
        except ExpressionError as exc:
            raise SetOptionError(f"{option} {name}: the value {text!r} is not a number ({exc})") from None
        if not math.isfinite(v):
            raise SetOptionError(f"{option} {name}: the value {text!r} is not a finite number")
        out[name] = v
    return out
