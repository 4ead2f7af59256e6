"""The safe expression language of the plant file (``plant-file.md``, section "Expressions").

An expression is arithmetic in a few named variables: numbers, ``+ - * / ^ **``, parentheses,
the constants ``pi`` and ``e`` and the functions ``sin cos tan exp log sqrt sinh cosh tanh abs``.
It is parsed with :mod:`ast` and checked against a whitelist of node types; the accepted tree is
compiled into a closure that evaluates vectorised on numpy arrays.  Nothing in a file is ever passed
to ``eval``: a call, an attribute, a subscript, a comprehension or an unknown name is refused with
an :class:`ExpressionError` that names the offending token.
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Expression", "ExpressionError", "parse_expression", "FUNCTIONS", "CONSTANTS"]

FUNCTIONS: Mapping[str, Callable[[np.ndarray], np.ndarray]] = {
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "exp": np.exp,
    "log": np.log,
    "sqrt": np.sqrt,
    "sinh": np.sinh,
    "cosh": np.cosh,
    "tanh": np.tanh,
    "abs": np.abs,
}
CONSTANTS: Mapping[str, float] = {"pi": float(np.pi), "e": float(np.e)}

_Evaluator = Callable[[Mapping[str, np.ndarray]], np.ndarray | float]


class ExpressionError(ValueError):
    """An expression that is not in the language; ``token`` is the offending piece of text."""

    def __init__(self, message: str, *, source: str, token: str | None = None) -> None:
        self.source = source
        self.token = token
        super().__init__(message)


_BINOPS: Mapping[type, Callable[[object, object], object]] = {
    ast.Add: lambda a, b: a + b,  # type: ignore[operator]
    ast.Sub: lambda a, b: a - b,  # type: ignore[operator]
    ast.Mult: lambda a, b: a * b,  # type: ignore[operator]
    ast.Div: lambda a, b: a / b,  # type: ignore[operator]
    ast.Pow: lambda a, b: np.power(a, b),
    ast.BitXor: lambda a, b: np.power(a, b),  # ``^`` is power in the plant file
}
_UNARY: Mapping[type, Callable[[object], object]] = {
    ast.USub: lambda a: -a,  # type: ignore[operator]
    ast.UAdd: lambda a: +a,  # type: ignore[operator]
}


def _token(node: ast.AST, source: str) -> str:
    seg = ast.get_source_segment(source, node)
    return seg if seg is not None else type(node).__name__


def _compile(node: ast.AST, source: str, variables: frozenset[str], used: set[str],
             parameters: Mapping[str, float], bound: set[str]) -> _Evaluator:
    if isinstance(node, ast.Expression):
        return _compile(node.body, source, variables, used, parameters, bound)
    if isinstance(node, ast.Constant):
        value = node.value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ExpressionError(
                f"only numbers are allowed as literals, found {_token(node, source)!r}",
                source=source,
                token=_token(node, source),
            )
        try:
            v = np.float64(value)  # numpy arithmetic: 1/0 is inf (then refused as not finite), not ZeroDivisionError
        except OverflowError:
            raise ExpressionError(f"the number {_token(node, source)} is too large", source=source,
                                  token=_token(node, source)) from None
        return lambda env: v
    if isinstance(node, ast.Name):
        name = node.id
        if name in variables:
            used.add(name)
            return lambda env: env[name]
        if name in parameters:  # a number of the plant file's [parameters], bound now
            bound.add(name)
            pv = np.float64(parameters[name])
            return lambda env: pv
        if name in CONSTANTS:
            c = np.float64(CONSTANTS[name])
            return lambda env: c
        if name in FUNCTIONS:
            raise ExpressionError(
                f"function {name!r} must be called with one argument", source=source, token=name
            )
        allowed = ", ".join(sorted(variables)) or "none"
        params = f"; parameters: {', '.join(sorted(parameters))}" if parameters else ""
        raise ExpressionError(
            f"unknown name {name!r} (variables allowed here: {allowed}; constants: pi, e{params})",
            source=source,
            token=name,
        )
    if isinstance(node, ast.BinOp):
        op = _BINOPS.get(type(node.op))
        if op is None:
            raise ExpressionError(
                f"operator not allowed in {_token(node, source)!r}",
                source=source,
                token=_token(node, source),
            )
        left = _compile(node.left, source, variables, used, parameters, bound)
        right = _compile(node.right, source, variables, used, parameters, bound)
        return lambda env: op(left(env), right(env))  # type: ignore[return-value]
    if isinstance(node, ast.UnaryOp):
        uop = _UNARY.get(type(node.op))
        if uop is None:
            raise ExpressionError(
                f"operator not allowed in {_token(node, source)!r}",
                source=source,
                token=_token(node, source),
            )
        operand = _compile(node.operand, source, variables, used, parameters, bound)
        return lambda env: uop(operand(env))  # type: ignore[return-value]
    if isinstance(node, ast.Call):
        func = node.func
        if not isinstance(func, ast.Name):
            raise ExpressionError(
                f"only the functions {', '.join(FUNCTIONS)} may be called; "
                f"refused {_token(func, source)!r}",
                source=source,
                token=_token(func, source),
            )
        if func.id not in FUNCTIONS:
            raise ExpressionError(
                f"unknown function {func.id!r} (allowed: {', '.join(FUNCTIONS)})",
                source=source,
                token=func.id,
            )
        if node.keywords or len(node.args) != 1:
            raise ExpressionError(
                f"function {func.id!r} takes exactly one positional argument, "
                f"found {_token(node, source)!r}",
                source=source,
                token=_token(node, source),
            )
        f = FUNCTIONS[func.id]
        arg = _compile(node.args[0], source, variables, used, parameters, bound)
        return lambda env: f(arg(env))
    raise ExpressionError(
        f"construct not allowed: {_token(node, source)!r} ({type(node).__name__})",
        source=source,
        token=_token(node, source),
    )


@dataclass(frozen=True)
class Expression:
    """A compiled expression; ``source`` is kept verbatim for a lossless round trip.

    Calling it with keyword arrays evaluates it vectorised; the result is broadcast to the
    broadcast shape of the arguments, so a constant expression still returns an array.
    """

    source: str
    raw: str | float
    variables: frozenset[str]
    used: frozenset[str]
    _eval: _Evaluator = field(repr=False, compare=False)
    #: the plant-file parameters the expression uses, with the values bound into it (name, value)
    parameters: tuple[tuple[str, float], ...] = ()

    def __call__(self, **values: np.ndarray | float) -> np.ndarray:
        missing = self.used - values.keys()
        if missing:
            raise TypeError(f"expression {self.source!r} needs {sorted(missing)}")
        env = {k: np.asarray(v, dtype=float) for k, v in values.items()}
        if len(env) == 1:
            shape = next(iter(env.values())).shape
        else:
            shape = np.broadcast_shapes(*(a.shape for a in env.values())) if env else ()
        with np.errstate(all="ignore"):
            out = self._eval(env)
        if (type(out) is np.ndarray and out.dtype == np.float64 and out.shape == shape
                and all(out is not a for a in env.values())):
            return out  # a fresh array of the right shape (every operation allocates its result)
        return np.broadcast_to(np.asarray(out, dtype=float), shape).copy()

    @property
    def is_constant(self) -> bool:
        return not self.used


def parse_expression(
    source: str | int | float, *, variables: frozenset[str] | set[str], parameters: Mapping[str, float] | None = None
) -> Expression:
    """Parse ``source`` (a number or an expression string) in the given variables.

    ``parameters``: named numbers (the plant file's ``[parameters]``) the expression may use like a
    constant; their values are bound at parsing and recorded in :attr:`Expression.parameters`."""
    variables = frozenset(variables)
    params: Mapping[str, float] = parameters if parameters is not None else {}
    if isinstance(source, bool):
        raise ExpressionError("a boolean is not a number", source=str(source), token=str(source))
    if isinstance(source, (int, float)):
        try:
            v = np.float64(source)
        except OverflowError:
            raise ExpressionError(f"the number {source} is too large", source=str(source), token=str(source)) from None
        return Expression(
            source=repr(source), raw=source, variables=variables, used=frozenset(), _eval=lambda env: v
        )
    if not isinstance(source, str):
        raise ExpressionError(
            f"expected a number or an expression string, found {type(source).__name__}",
            source=str(source),
            token=str(source),
        )
    text = source.strip()
    if not text:
        raise ExpressionError("empty expression", source=source, token="")
    # ``^`` is power.  Python would parse it as XOR: below ``+`` and ``*`` in precedence and
    # left-associative, so ``1 + z^2*s`` would read (1 + z)^(2*s).  Rewrite it as ``**`` (right-
    # associative, above ``*`` and unary minus) and quote the user's spelling in errors.
    py_text = text.replace("^", "**")
    restore = "^" in text and "**" not in text

    def spelled(piece: str) -> str:
        return piece.replace("**", "^") if restore else piece

    try:
        tree = ast.parse(py_text, mode="eval")
    except SyntaxError as exc:
        tok = spelled(py_text[exc.offset - 1 :] if exc.offset else py_text)
        raise ExpressionError(
            f"syntax error in expression {text!r} near {tok!r}", source=source, token=tok
        ) from None
    except (ValueError, RecursionError, MemoryError) as exc:  # null bytes, absurd nesting
        raise ExpressionError(f"cannot parse expression {text!r}: {exc}", source=source, token=text) from None
    used: set[str] = set()
    bound: set[str] = set()
    try:
        ev = _compile(tree, py_text, variables, used, params, bound)
    except ExpressionError as exc:
        raise ExpressionError(
            spelled(str(exc)), source=source, token=spelled(exc.token) if exc.token is not None else None
        ) from None
    except RecursionError:
        raise ExpressionError(f"expression {text!r} is nested too deeply", source=source, token=text) from None
    return Expression(source=source, raw=source, variables=variables, used=frozenset(used), _eval=ev,
                      parameters=tuple((k, float(params[k])) for k in sorted(bound)))
