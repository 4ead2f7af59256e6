"""The plant (plant) of the paper: a coupled hyperbolic-parabolic PDE-PDE system.

    w_t = Theta(z) w'' + F(z) w + H_1[x](z)                                   (parasys)
    w'(0) = Q_0 w(0) + H_2[x],   w(1) = H_3[x]                                (parasys3)
    x_t = Lambda(z) x' + A(z) x + G_1[w](z)                                   (hypsys)
    x_+(0) = Q_+ x_-(0) + G_2[w]                                              (Bcp)
    x_-(1) = Q_- x_+(1) + u + G_3[w]                                          (hyprfref3)
    y = x_-(0)                                                                (hypout)

with the coupling operators of (HGmat), whose blocks ``H{i}_{j}``, ``G{i}_{j}`` are named as in
``plant-file.md``.  Coefficients are vectorised functions of ``z`` (and ``zeta`` for kernels):
evaluating a matrix function at an array of points returns an array of shape
``points.shape + (rows, cols)``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy import integrate

from .expressions import Expression

if TYPE_CHECKING:  # pragma: no cover
    pass

__all__ = [
    "Plant",
    "MatrixFunction",
    "PlantError",
    "FormReport",
    "BLOCKS",
    "BlockSpec",
]


class PlantError(ValueError):
    """A plant that violates the conditions of the paper (or of the plant file).

    ``key`` names the offending quantity (a plant-file key such as ``parabolic.theta``).
    """

    def __init__(self, message: str, *, key: str, token: str | None = None) -> None:
        self.key = key
        self.token = token
        super().__init__(message)


ScalarFunction = Callable[..., np.ndarray]


@dataclass(frozen=True)
class BlockSpec:
    """Shape and arguments of one coupling block of (HGmat) (``plant-file.md`` table)."""

    name: str
    rows: str  # "m", "p" or "n"
    cols: str
    args: tuple[str, ...]  # () constant, ("z",), ("zeta",) or ("z", "zeta")
    multiplies: str

    def shape(self, m: int, p: int) -> tuple[int, int]:
        size = {"m": m, "p": p, "n": m + p}
        return size[self.rows], size[self.cols]


def _spec(name: str, rows: str, cols: str, args: tuple[str, ...], mult: str) -> BlockSpec:
    return BlockSpec(name, rows, cols, args, mult)


#: The coupling blocks of (HGmat), in the order of the plant-file contract.
BLOCKS: Mapping[str, BlockSpec] = {
    s.name: s
    for s in (
        _spec("H1_1", "m", "m", ("z",), "x_-(0)"),
        _spec("H1_2", "m", "p", ("z",), "x_+(1)"),
        _spec("H1_3", "m", "n", ("z",), "x(z)"),
        _spec("H1_4", "m", "n", ("z", "zeta"), "x(zeta), Volterra"),
        _spec("H1_5", "m", "n", ("z", "zeta"), "x(zeta), Fredholm"),
        _spec("H2_1", "m", "m", (), "x_-(0)"),
        _spec("H2_2", "m", "p", (), "x_+(1)"),
        _spec("H2_3", "m", "n", ("zeta",), "x(zeta), integral"),
        _spec("H3_1", "m", "m", (), "x_-(0)"),
        _spec("H3_2", "m", "p", (), "x_+(1)"),
        _spec("H3_3", "m", "n", ("zeta",), "x(zeta), integral"),
        _spec("G1_1", "n", "m", ("z",), "w(0)"),
        _spec("G1_2", "n", "m", ("z",), "w'(1)"),
        _spec("G1_3", "n", "m", ("z",), "w(z)"),
        _spec("G1_4", "n", "m", ("z", "zeta"), "w(zeta), Volterra"),
        _spec("G1_5", "n", "m", ("z", "zeta"), "w(zeta), Fredholm"),
        _spec("G2_1", "p", "m", (), "w(0)"),
        _spec("G2_2", "p", "m", (), "w'(1)"),
        _spec("G2_3", "p", "m", ("zeta",), "w(zeta), integral"),
        _spec("G3_1", "m", "m", (), "w(0)"),
        _spec("G3_2", "m", "m", (), "w'(1)"),
        _spec("G3_3", "m", "m", ("zeta",), "w(zeta), integral"),
    )
}

# points on which conditions "on [0, 1]" are checked
_CHECK_POINTS = np.linspace(0.0, 1.0, 2001)
_CHECK_POINTS_2D = np.linspace(0.0, 1.0, 161)


@dataclass(frozen=True)
class MatrixFunction:
    """A matrix whose entries are scalar functions of ``args`` (vectorised).

    ``args`` is ``()`` for a constant matrix, ``("z",)`` for a function of one variable and
    ``("z", "zeta")`` for a kernel.  The entries are :class:`~backstepping.expressions.Expression`
    objects (from a plant file) or any callables taking the arguments as keywords.
    Call with positional arrays in the order of ``args``.
    """

    entries: tuple[tuple[ScalarFunction, ...], ...]
    args: tuple[str, ...]
    #: the column count of a matrix without rows (n_+ = 0), which ``entries`` cannot carry
    empty_cols: int = 0

    @property
    def shape(self) -> tuple[int, int]:
        return (len(self.entries), len(self.entries[0]) if self.entries else self.empty_cols)

    def __call__(self, *points: np.ndarray | float) -> np.ndarray:
        if len(points) != len(self.args):
            raise TypeError(f"matrix function of {self.args} called with {len(points)} arguments")
        arrays = [np.asarray(p, dtype=float) for p in points]
        shape = np.broadcast_shapes(*(a.shape for a in arrays)) if arrays else ()
        kw = dict(zip(self.args, arrays, strict=True))
        # an integration variable may be written z or zeta (plant-file.md)
        if self.args == ("zeta",):
            kw["z"] = kw["zeta"]
        rows, cols = self.shape
        out = np.empty(shape + (rows, cols))
        constants = self._constant_entries
        for i, row in enumerate(self.entries):
            for j, f in enumerate(row):
                c = constants.get((i, j))
                out[..., i, j] = c if c is not None else np.broadcast_to(np.asarray(f(**kw), dtype=float), shape)
        return out

    @cached_property
    def _constant_entries(self) -> dict[tuple[int, int], float]:
        """The entries that are constant expressions, by value (filled without evaluating them:
        most entries of a plant's matrices are constants, often 0)."""
        return {(i, j): float(f()) for i, row in enumerate(self.entries) for j, f in enumerate(row)
                if isinstance(f, Expression) and f.is_constant}

    @property
    def is_constant(self) -> bool:
        return not self.args

    def value(self) -> np.ndarray:
        """The matrix of a constant block."""
        if self.args:
            raise TypeError("value() is for constant matrices")
        return self()

    def is_zero(self) -> bool:
        """True where every entry vanishes identically (checked on a grid of [0, 1])."""
        if all(
            isinstance(f, Expression) and f.is_constant and f() == 0.0 for row in self.entries for f in row
        ):
            return True
        return not np.any(self.sample())

    def sample(self) -> np.ndarray:
        """Values on the check grid of [0, 1] (or [0, 1]^2 for a kernel)."""
        if not self.args:
            return self()
        if len(self.args) == 1:
            return self(_CHECK_POINTS)
        zz, ss = np.meshgrid(_CHECK_POINTS_2D, _CHECK_POINTS_2D, indexing="ij")
        return self(zz, ss)

    @staticmethod
    def constant(matrix: np.ndarray | Sequence[Sequence[float]]) -> MatrixFunction:
        a = np.atleast_2d(np.asarray(matrix, dtype=float))
        return MatrixFunction(
            entries=tuple(tuple(_const(float(v)) for v in row) for row in a), args=()
        )

    @staticmethod
    def zeros(rows: int, cols: int, args: tuple[str, ...]) -> MatrixFunction:
        return MatrixFunction(
            entries=tuple(tuple(_const(0.0) for _ in range(cols)) for _ in range(rows)), args=args, empty_cols=cols
        )


def _const(v: float) -> Expression:
    from .expressions import parse_expression

    return parse_expression(v, variables=frozenset())


def _first_sign_change(col: np.ndarray, z: np.ndarray) -> float:
    """The first z where ``col`` vanishes or changes sign (linear interpolation between samples)."""
    zero = np.flatnonzero(col == 0)
    flips = np.flatnonzero(np.sign(col[:-1]) * np.sign(col[1:]) < 0)
    if zero.size and (not flips.size or zero[0] <= flips[0]):
        return float(z[zero[0]])
    k = int(flips[0])
    return float(z[k] - col[k] * (z[k + 1] - z[k]) / (col[k + 1] - col[k]))


def _refuse_crossing(vals: np.ndarray, z: np.ndarray, *, key: str, what: str,
                     labels: tuple[int, ...] | None = None) -> None:
    """Refuse two columns of ``vals`` (samples on ``z``) that are equal or cross somewhere on [0, 1]."""
    cols = vals.shape[1]
    labels = labels or tuple(range(1, cols + 1))
    for a in range(cols):
        for b in range(a + 1, cols):
            d = vals[:, a] - vals[:, b]
            if np.any(d == 0) or (np.any(d > 0) and np.any(d < 0)):
                at = _first_sign_change(d, z)
                raise PlantError(
                    f"{key}[{labels[a]}] and {key}[{labels[b]}] cross (are equal) at z = {at:.6g}: the paper "
                    f"needs {what} entries (of one sign) strictly decreasing on [0, 1], in some order",
                    key=key,
                )


@dataclass(frozen=True)
class FormReport:
    """Whether a structural condition of the paper holds, and which parts of it fail."""

    name: str
    holds: bool
    failures: tuple[str, ...] = ()

    def __bool__(self) -> bool:
        return self.holds

    def reason(self) -> str:
        return "holds" if self.holds else "; ".join(self.failures)


@dataclass(frozen=True)
class Plant:
    """A plant of the class (plant), with every coupling block of (HGmat).

    Parameters are keyword-only.  ``theta`` and ``lam`` are the diagonals of Theta(z) and
    Lambda(z) (``lam`` lists the n_- positive speeds first, then the n_+ negative ones);
    ``F``, ``A`` are matrix functions of z; ``Q0`` is the diagonal of Q_0; ``Qplus`` (n_+ x n_-)
    and ``Qminus`` (n_- x n_+) are constant; ``coupling`` maps block names of :data:`BLOCKS` to
    matrix functions (a block left out is zero); ``w0``, ``x0`` are the initial states; ``Phi`` the
    diagonal of the advection Phi(z) (None: zero).
    The constructor validates the plant and raises :class:`PlantError` naming the offending key.
    The class of the paper's Section II is accepted as stated (issue 12): any Phi, any diagonal of A,
    theta and lambda entries in any order (no crossing, no sign change; the entries with lambda > 0
    are x_-, in the order listed).  The kernels need the paper's form (Phi = 0, a_ii = 0, ordered):
    :meth:`paper_form_failures`; :mod:`backstepping.plant_transform` maps any plant of the class to it.
    """

    theta: tuple[ScalarFunction, ...]
    F: MatrixFunction
    Q0: np.ndarray
    lam: tuple[ScalarFunction, ...]
    A: MatrixFunction
    Qplus: np.ndarray
    Qminus: np.ndarray
    n_minus: int
    coupling: Mapping[str, MatrixFunction] = field(default_factory=dict)
    w0: tuple[ScalarFunction, ...] | None = None
    x0: tuple[ScalarFunction, ...] | None = None
    #: the diagonal of the advection Phi(z) of (parasys) (None: Phi = 0); see ``plant_transform``
    Phi: tuple[ScalarFunction, ...] | None = None
    name: str = ""
    source: str | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "Q0", np.asarray(self.Q0, dtype=float).reshape(-1))
        for key, attr, shape in (
            ("hyperbolic.Qplus", "Qplus", (self.n_plus, self.n_minus)),
            ("hyperbolic.Qminus", "Qminus", (self.n_minus, self.n_plus)),
        ):
            value = np.asarray(getattr(self, attr), dtype=float)
            if min(shape) < 0:
                break  # fewer speeds than n_-: validate() names hyperbolic.lambda
            if value.size != shape[0] * shape[1]:
                raise PlantError(f"{key} must be {shape[0]} x {shape[1]}, has {value.size} entries", key=key)
            object.__setattr__(self, attr, value.reshape(shape))
        object.__setattr__(self, "coupling", dict(self.coupling))
        self.validate()

    # ------------------------------------------------------------------ sizes
    @property
    def n_plus(self) -> int:
        return len(self.lam) - self.n_minus

    @property
    def n(self) -> int:
        return len(self.lam)

    # ------------------------------------------------------------ coefficients
    def Theta(self, z: np.ndarray | float) -> np.ndarray:
        """Diagonal of Theta(z): shape ``z.shape + (n_-,)``."""
        z = np.asarray(z, dtype=float)
        return np.stack([np.broadcast_to(f(z=z), z.shape) for f in self.theta], axis=-1)

    def Phi_diagonal(self, z: np.ndarray | float) -> np.ndarray:
        """Diagonal of Phi(z) (advection of (parasys)): shape ``z.shape + (n_-,)`` (zero without Phi)."""
        z = np.asarray(z, dtype=float)
        if self.Phi is None:
            return np.zeros(z.shape + (self.n_minus,))
        return np.stack([np.broadcast_to(f(z=z), z.shape) for f in self.Phi], axis=-1)

    def has_advection(self) -> bool:
        """True where Phi is given and not identically zero."""
        return self.Phi is not None and bool(np.any(self.Phi_diagonal(_CHECK_POINTS)))

    def paper_form_failures(self) -> tuple[str, ...]:
        """What keeps the plant from the paper's form (Phi = 0, a_ii = 0, theta decreasing, lambda
        > 0 decreasing then lambda < 0 decreasing); empty where it is in that form."""
        fails: list[str] = []
        if self.has_advection():
            fails.append("Phi != 0")
        diag = np.diagonal(self.A.sample(), axis1=-2, axis2=-1)
        if np.any(diag != 0):
            fails.append("a_ii != 0 in hyperbolic.A")
        z = _CHECK_POINTS
        th = self.Theta(z)
        if self.n_minus > 1 and np.any(np.diff(th[0]) >= 0):
            fails.append("parabolic.theta not listed in decreasing order")
        lam = self.Lambda(z)[0]
        m = self.n_minus
        if np.any(lam[:m] <= 0) or np.any(np.diff(lam[:m]) >= 0) or np.any(lam[m:] >= 0) or np.any(np.diff(lam[m:]) >= 0):
            fails.append("hyperbolic.lambda not listed as lambda > 0 decreasing, then lambda < 0 decreasing")
        return tuple(fails)

    def Lambda(self, z: np.ndarray | float) -> np.ndarray:
        """Diagonal of Lambda(z): shape ``z.shape + (n,)``."""
        z = np.asarray(z, dtype=float)
        return np.stack([np.broadcast_to(f(z=z), z.shape) for f in self.lam], axis=-1)

    def block(self, name: str) -> MatrixFunction:
        """The coupling block ``name`` of (HGmat) (zero where the plant leaves it out)."""
        spec = BLOCKS[name]
        got = self.coupling.get(name)
        if got is not None:
            return got
        return MatrixFunction.zeros(*spec.shape(self.n_minus, self.n_plus), spec.args)

    def has(self, name: str) -> bool:
        """True where the block ``name`` is present and not identically zero."""
        got = self.coupling.get(name)
        return got is not None and not got.is_zero()

    def initial_w(self, z: np.ndarray) -> np.ndarray:
        """w(z, 0) with shape ``(n_-, len(z))`` (zero where the plant gives none)."""
        z = np.asarray(z, dtype=float)
        if self.w0 is None:
            return np.zeros((self.n_minus,) + z.shape)
        return np.stack([np.broadcast_to(f(z=z), z.shape) for f in self.w0])

    def initial_x(self, z: np.ndarray) -> np.ndarray:
        """x(z, 0) with shape ``(n, len(z))`` (zero where the plant gives none)."""
        z = np.asarray(z, dtype=float)
        if self.x0 is None:
            return np.zeros((self.n,) + z.shape)
        return np.stack([np.broadcast_to(f(z=z), z.shape) for f in self.x0])

    # ------------------------------------------------------------- validation
    def validate(self) -> None:
        """Check the conditions of Section II (and ``plant-file.md``); raise :class:`PlantError`."""
        m, p = self.n_minus, self.n_plus
        if m < 1:
            raise PlantError("n_- must be at least 1 (parabolic.theta is empty)", key="parabolic.theta")
        if len(self.theta) != m:
            raise PlantError(
                f"parabolic.theta has {len(self.theta)} entries, n_- = {m}", key="parabolic.theta"
            )
        if p < 0:
            raise PlantError(
                f"hyperbolic.lambda has {len(self.lam)} entries, fewer than n_- = {m}",
                key="hyperbolic.lambda",
            )
        n = m + p
        checks: list[tuple[str, tuple[int, int], MatrixFunction | None]] = [
            ("parabolic.F", (m, m), self.F),
            ("hyperbolic.A", (n, n), self.A),
        ]
        for key, shape, mf in checks:
            if mf is None or mf.shape != shape:
                raise PlantError(f"{key} must be {shape[0]} x {shape[1]}, is {mf.shape if mf else None}", key=key)
        if self.Q0.shape != (m,):
            raise PlantError(f"parabolic.Q0 must have {m} entries", key="parabolic.Q0")
        for name, mf in self.coupling.items():
            spec = BLOCKS.get(name)
            if spec is None:
                raise PlantError(f"unknown coupling block {name!r}", key=f"coupling.{name}")
            if mf.shape != spec.shape(m, p):
                r, c = spec.shape(m, p)
                raise PlantError(
                    f"coupling.{name} must be {r} x {c} ({spec.multiplies}), is {mf.shape[0]} x {mf.shape[1]}",
                    key=f"coupling.{name}",
                )
        if self.w0 is not None and len(self.w0) != m:
            raise PlantError(f"initial.w must have {m} entries", key="initial.w")
        if self.x0 is not None and len(self.x0) != n:
            raise PlantError(f"initial.x must have {n} entries", key="initial.x")

        z = _CHECK_POINTS
        th = self.Theta(z)
        lam = self.Lambda(z)
        for key, vals in (("parabolic.theta", th), ("hyperbolic.lambda", lam)):
            if not np.all(np.isfinite(vals)):
                raise PlantError(f"{key} is not finite on [0, 1]", key=key)
        if np.any(th <= 0):
            i = int(np.argwhere(np.any(th <= 0, axis=0))[0, 0])
            raise PlantError(f"parabolic.theta[{i + 1}] is not positive on [0, 1]", key="parabolic.theta")
        _refuse_crossing(th, z, key="parabolic.theta", what="theta")
        for k in range(lam.shape[1]):
            col = lam[:, k]
            if np.any(col == 0) or (np.any(col > 0) and np.any(col < 0)):
                at = _first_sign_change(col, z)
                raise PlantError(
                    f"hyperbolic.lambda[{k + 1}] changes sign or vanishes at z = {at:.6g} (a speed must be "
                    "positive (x_-) or negative (x_+) on all of [0, 1])",
                    key="hyperbolic.lambda",
                )
        positive = lam[0] > 0
        if int(np.count_nonzero(positive)) != m:
            raise PlantError(
                f"hyperbolic.lambda has {int(np.count_nonzero(positive))} positive entries, n_- = {m} needed "
                f"(n_- positive speeds for x_-, the other {p} negative for x_+)",
                key="hyperbolic.lambda",
            )
        _refuse_crossing(lam[:, positive], z, key="hyperbolic.lambda", what="lambda",
                         labels=tuple(int(k) + 1 for k in np.flatnonzero(positive)))
        _refuse_crossing(lam[:, ~positive], z, key="hyperbolic.lambda", what="lambda",
                         labels=tuple(int(k) + 1 for k in np.flatnonzero(~positive)))
        for key, mf in (("parabolic.F", self.F), ("hyperbolic.A", self.A), *((f"coupling.{k}", v) for k, v in self.coupling.items())):
            vals = mf.sample()
            if not np.all(np.isfinite(vals)):
                raise PlantError(f"{key} is not finite on [0, 1]", key=key)
        if self.Phi is not None:
            if len(self.Phi) != m:
                raise PlantError(f"parabolic.Phi has {len(self.Phi)} entries, n_- = {m}", key="parabolic.Phi")
            if not np.all(np.isfinite(self.Phi_diagonal(z))):
                raise PlantError("parabolic.Phi is not finite on [0, 1]", key="parabolic.Phi")
        for key, vec in (("parabolic.Q0", self.Q0), ("hyperbolic.Qplus", self.Qplus), ("hyperbolic.Qminus", self.Qminus)):
            if not np.all(np.isfinite(vec)):
                raise PlantError(f"{key} is not finite", key=key)
        for key, fs in (("initial.w", self.w0), ("initial.x", self.x0)):
            if fs is not None:
                vals = np.stack([np.broadcast_to(f(z=z), z.shape) for f in fs])
                if not np.all(np.isfinite(vals)):
                    raise PlantError(f"{key} is not finite on [0, 1]", key=key)

    # ------------------------------------------------------------------ forms
    def _zero_failures(self, names: Sequence[str]) -> list[str]:
        return [f"{name} != 0" for name in names if self.has(name)]

    def strict_feedback(self) -> FormReport:
        """Definition 1: det H_3^1 != 0, H_3^2 = H_3^3 = 0, H_1 = 0, H_2 = 0."""
        fails: list[str] = []
        if abs(np.linalg.det(self.block("H3_1").value())) < 1e-12:
            fails.append("det H3_1 = 0")
        fails += self._zero_failures(["H3_2", "H3_3"])
        fails += self._zero_failures([f"H1_{j}" for j in range(1, 6)] + [f"H2_{j}" for j in range(1, 4)])
        return FormReport("strict feedback form (Definition 1)", not fails, tuple(fails))

    def strict_feedforward(self) -> FormReport:
        """Definition 2: det G_3^2 != 0, G_3^1 = G_3^3 = 0, G_1 = 0, G_2 = 0."""
        fails: list[str] = []
        if abs(np.linalg.det(self.block("G3_2").value())) < 1e-12:
            fails.append("det G3_2 = 0")
        fails += self._zero_failures(["G3_1", "G3_3"])
        fails += self._zero_failures([f"G1_{j}" for j in range(1, 6)] + [f"G2_{j}" for j in range(1, 4)])
        return FormReport("strict feedforward form (Definition 2)", not fails, tuple(fails))

    def compensator_form(self) -> FormReport:
        """Assumption 3: both Definition 1 and Definition 2 hold."""
        a, b = self.strict_feedback(), self.strict_feedforward()
        fails = a.failures + tuple(f for f in b.failures if f not in a.failures)
        return FormReport("Assumption 3", not fails, fails)

    # -------------------------------------------------------- transport times
    def transit_time(self, k: int) -> float:
        """|integral_0^1 1/lambda_k|, the transit time of component k (0-based)."""
        f = self.lam[k]
        val, _ = integrate.quad(lambda s: 1.0 / float(f(z=np.array(s))), 0.0, 1.0, epsabs=1e-13, epsrel=1e-13, limit=200)
        return abs(val)

    @property
    def D_minus(self) -> float:
        """D_- = sum_i integral_0^1 dzeta / lambda_i^- (Section II; the entries with lambda > 0, in any order)."""
        lam0 = self.Lambda(np.array(0.0))
        return float(sum(self.transit_time(int(k)) for k in np.flatnonzero(lam0 > 0)))

    @property
    def D_plus(self) -> float:
        """D_+ = integral_0^1 dzeta / |lambda_1^+| (0 where n_+ = 0); lambda_1^+ is the largest negative entry."""
        lam0 = self.Lambda(np.array(0.0))
        neg = np.flatnonzero(lam0 < 0)
        return self.transit_time(int(neg[np.argmax(lam0[neg])])) if neg.size else 0.0

    @property
    def D(self) -> float:
        """D = D_- + D_+."""
        return self.D_minus + self.D_plus

    # --------------------------------------------------------------- file I/O
    @classmethod
    def from_toml(cls, path: str | Path) -> Plant:
        """Load a plant file (``plant-file.md``)."""
        from .plantfile import load_plant

        return load_plant(path)

    def to_toml(self, path: str | Path) -> None:
        """Write the plant file (lossless for plants loaded from a file)."""
        from .plantfile import save_plant

        save_plant(self, path)

    def without(self, *blocks: str) -> Plant:
        """The same plant with the named coupling blocks removed."""
        from dataclasses import replace

        return replace(self, coupling={k: v for k, v in self.coupling.items() if k not in blocks}, source=None)
