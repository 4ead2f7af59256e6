"""Parameter studies: ``backstepping sweep`` and :func:`sweep` (issue 14, ``docs/sweep.md``).

A study is a set of *points*: plant parameters (``[parameters]`` of a plant file, ``docs/parameters.md``),
mu_c and mu_o, on a grid (a dimension per varied name) or drawn (Monte Carlo, or random plants from
:mod:`backstepping.random_plants`: a dimension ``sample``).  At each point the design is made with its
own verification, and optionally a closed-loop simulation, the robustness figures and the kernels and
gains on a fixed grid; the results form one :class:`xarray.Dataset`.  A point that cannot be designed
is recorded (``status``: ``"ok"``, ``"refused: <reason>"``, ``"failed: <message>"``) and the study goes
on.

Execution: the points are tasks on a dask.distributed cluster (a local one by default).  The client
writes each finished point into a zarr store ``OUT.partial`` (chunks of one point, so a point is one
set of chunk files; its ``status`` is written last: a point is in the store once its status is set)
and, once every point is there, renames it to ``OUT`` (``.zarr``) or converts it to ``OUT`` (``.nc``).
``resume=True`` continues an interrupted study from ``OUT.partial``, computing only the points
without status.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "SCALARS",
    "Distribution",
    "MonteCarlo",
    "PointTask",
    "RandomPlants",
    "RobustnessSpec",
    "SaveSpec",
    "SimulationSpec",
    "SweepRun",
    "SweepSpec",
    "SweepSpecError",
    "compute_point",
    "parse_spec",
    "read_spec",
    "run_sweep",
    "sweep",
]

DISTRIBUTIONS = ("uniform", "normal", "lognormal")
SAVE_CONTROLLER = ("P", "P_I", "F0_tilde", "K", "K_I", "A0_tilde", "N", "Q")
SAVE_OBSERVER = ("P_bar", "F0_bar", "K_bar", "A0_bar", "M_w", "N_bar", "Q_bar")
GAINS_CONTROLLER = ("k_w", "k_x", "k_x_singular")
GAINS_OBSERVER = ("L_w", "L", "L_singular", "L_0", "L_1")

#: the scalar figures per point and what they mean (``docs/sweep.md``); which of them a study has
#: depends on what it computes
SCALARS: Mapping[str, str] = {
    "alpha_c": "predicted decay rate of the state feedback (Theorem 1)",
    "mu_max_c": "mu_max of the controller kernels",
    "verification_c_relative_error": "relative error of the closed loop's rightmost eigenvalues against the target",
    "verification_c_passed": "1 where the state feedback passed its verification, 0 where not",
    "kernel_grid_c": "kernel grid cells the state feedback ended on (refinements)",
    "k_w_max": "max |k_w| on the design grid",
    "k_x_max": "max |k_x| (bounded part) on the design grid",
    "alpha_o": "predicted decay rate of the observer error (Theorem 2)",
    "mu_max_o": "mu_max of the observer kernels",
    "verification_o_relative_error": "relative error of the error system's rightmost eigenvalues against the target",
    "verification_o_passed": "1 where the observer passed its verification, 0 where not",
    "kernel_grid_o": "kernel grid cells the observer ended on",
    "L_w_max": "max |L_w| on its abscissae",
    "L_max": "max |L| (bounded part) on its abscissae",
    "delay_margin": "delay margin of the state-feedback loop (backstepping.robustness)",
    "gain_margin_low": "lower gain margin (inf where none)",
    "gain_margin_high": "upper gain margin (inf where none)",
    "rightmost_real_part": "rightmost real part of the discretised closed loop (robustness grids)",
    "sensitivity_max": "largest |change of the rightmost real part| under the coefficient mismatches",
    "simulated_rate": "decay rate fitted to log norm(t) on [t_end/2, t_end] (state feedback)",
    "norm_final": "norm(t_end) / norm(0) of the simulated closed loop",
    "seconds": "wall-clock seconds of the point on its worker",
}


class SweepSpecError(ValueError):
    """A study specification that cannot be used; the message names the file and the key."""


# ----------------------------------------------------------------------------- the spec
@dataclass(frozen=True, kw_only=True)
class Distribution:
    """``uniform`` on [low, high]; ``normal`` (mean, std); ``lognormal``: exp of a normal (mean, std of the log)."""

    kind: str
    a: float
    b: float

    def draw(self, rng: np.random.Generator, size: int) -> np.ndarray:
        if self.kind == "uniform":
            return rng.uniform(self.a, self.b, size)
        if self.kind == "normal":
            return rng.normal(self.a, self.b, size)
        return np.exp(rng.normal(self.a, self.b, size))


@dataclass(frozen=True, kw_only=True)
class MonteCarlo:
    samples: int
    seed: int
    distributions: tuple[tuple[str, Distribution], ...]


@dataclass(frozen=True, kw_only=True)
class RandomPlants:
    """Plants drawn by :func:`backstepping.random_plants.random_plant` (seeds seed, seed+1, ...)."""

    count: int
    seed: int = 0
    form: str = "feedback"
    n_minus: int | None = None
    n_plus: int | None = None
    max_n_minus: int = 2
    max_n_plus: int = 2

    @property
    def sizes(self) -> tuple[int, int]:
        """The largest n_-, n_+ drawn (the saved arrays are padded with NaN to them)."""
        return (self.n_minus or self.max_n_minus, self.n_plus if self.n_plus is not None else self.max_n_plus)


@dataclass(frozen=True, kw_only=True)
class SimulationSpec:
    t_end: float
    n_w: int = 32
    n_x: int = 64
    n_out: int = 101
    dt: float | None = None


@dataclass(frozen=True, kw_only=True)
class RobustnessSpec:
    n_w: int = 16
    n_x: int = 64
    n_omega: int = 300
    refine: int = 1


@dataclass(frozen=True, kw_only=True)
class SaveSpec:
    """Kernels (names of the design file) and gains resampled on a grid of ``grid`` points (a
    subsampling of the design grid: (grid - 1) divides n; default the design grid itself)."""

    kernels: tuple[str, ...] = ()
    gains: bool = True
    grid: int | None = None


@dataclass(frozen=True, kw_only=True)
class SweepSpec:
    """A parameter study (``docs/sweep.md``)."""

    plant: str | None = None  # the plant file's path (resolved against the spec's folder)
    plant_text: str | None = None
    mu_c: tuple[float, ...] | None = None
    mu_c_dim: bool = False  # mu_c was a list: a dimension
    mu_o: tuple[float, ...] | None = None
    mu_o_dim: bool = False
    grid: tuple[tuple[str, tuple[float, ...]], ...] = ()
    monte_carlo: MonteCarlo | None = None
    random_plants: RandomPlants | None = None
    n: int = 100
    verify: bool = True
    refine: int = 0
    simulate: SimulationSpec | None = None
    robustness: RobustnessSpec | None = None
    save: SaveSpec | None = None
    path: str = "<spec>"

    # ------------------------------------------------------------------ derived
    @property
    def axes(self) -> list[tuple[str, np.ndarray]]:
        """(dimension, coordinate) in order: mu_c, mu_o (where lists), the grid names, ``sample``."""
        out: list[tuple[str, np.ndarray]] = []
        if self.mu_c is not None and self.mu_c_dim:
            out.append(("mu_c", np.array(self.mu_c, dtype=float)))
        if self.mu_o is not None and self.mu_o_dim:
            out.append(("mu_o", np.array(self.mu_o, dtype=float)))
        out += [(k, np.array(v, dtype=float)) for k, v in self.grid]
        n_samples = (self.monte_carlo.samples if self.monte_carlo is not None
                     else self.random_plants.count if self.random_plants is not None else 0)
        if n_samples:
            out.append(("sample", np.arange(n_samples)))
        return out

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(c) for _, c in self.axes)

    def samples(self) -> dict[str, np.ndarray]:
        """The Monte Carlo draws: parameter -> values over ``sample`` (the same seed, the same draws)."""
        if self.monte_carlo is None:
            return {}
        rng = np.random.default_rng(self.monte_carlo.seed)
        return {k: d.draw(rng, self.monte_carlo.samples) for k, d in self.monte_carlo.distributions}

    def identity(self) -> str:
        """Canonical JSON of everything that determines the results (``resume`` checks it)."""
        d = asdict(self)
        d.pop("path")
        d.pop("plant")
        return json.dumps(d, sort_keys=True)


def _fail(path: str, key: str, message: str) -> SweepSpecError:
    return SweepSpecError(f"{path}: {key}: {message}")


def _number(path: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise _fail(path, key, f"must be a finite number, is {v!r}")
    return float(v)


def _integer(path: str, key: str, v: Any, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise _fail(path, key, f"must be an integer >= {minimum}, is {v!r}")
    return int(v)


def _numbers(path: str, key: str, v: Any) -> tuple[tuple[float, ...], bool]:
    if isinstance(v, list):
        if not v:
            raise _fail(path, key, "must not be an empty list")
        vals = tuple(_number(path, f"{key}[{i + 1}]", x) for i, x in enumerate(v))
        if len(set(vals)) != len(vals):
            raise _fail(path, key, "has repeated values")
        return vals, True
    return (_number(path, key, v),), False


def _table(path: str, key: str, v: Any, allowed: set[str]) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise _fail(path, key, "must be a table")
    for k in v:
        if k not in allowed:
            raise _fail(path, f"{key}.{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})")
    return v


_TOP = {"plant", "mu_c", "mu_o", "grid", "monte_carlo", "random_plants", "n", "verify", "refine", "simulate",
        "robustness", "save"}


def parse_spec(data: Mapping[str, Any], *, path: str = "<spec>", base: Path | None = None) -> SweepSpec:
    """A :class:`SweepSpec` from the parsed TOML of a SPEC file (``base``: the folder the plant's
    path is relative to)."""
    from .parameters import read_parameters
    from .plant import PlantError

    for k in data:
        if k not in _TOP:
            raise _fail(path, k, f"unknown key (allowed at top level: {', '.join(sorted(_TOP))})")
    kw: dict[str, Any] = {"path": path}
    rp = data.get("random_plants")
    if ("plant" in data) == (rp is not None):
        raise _fail(path, "plant", 'give the plant file (plant = "PATH") or a [random_plants] table, one of them')
    declared: dict[str, float] = {}
    if "plant" in data:
        if not isinstance(data["plant"], str):
            raise _fail(path, "plant", "must be a path (a string)")
        p = Path(data["plant"])
        if not p.is_absolute():
            p = (base or Path.cwd()) / p
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise _fail(path, "plant", f"cannot read {p}: {exc.strerror}") from None
        kw.update(plant=str(p), plant_text=text)
        try:
            table = tomllib.loads(text).get("parameters", {})
        except tomllib.TOMLDecodeError as exc:
            raise _fail(path, "plant", f"{p} is not valid TOML: {exc}") from None

        def fail(key: str, message: str) -> PlantError:
            return PlantError(f"{p}: {key}: {message}", key=key)

        try:
            declared = read_parameters(table, fail=fail)
        except PlantError as exc:
            raise _fail(path, "plant", str(exc)) from None
    for name in ("mu_c", "mu_o"):
        if name in data:
            vals, is_dim = _numbers(path, name, data[name])
            kw[name], kw[f"{name}_dim"] = vals, is_dim
    if "mu_c" not in kw and "mu_o" not in kw and rp is None:
        raise _fail(path, "mu_c", "give mu_c (the state feedback), mu_o (the observer) or both")
    names_used: set[str] = set()

    def parameter(key: str, name: str) -> None:
        if name in ("mu_c", "mu_o", "sample"):
            raise _fail(path, key, f"{name!r} is not a plant parameter (give mu_c/mu_o at top level)")
        if name not in declared:
            known = ", ".join(sorted(declared)) or "none: it has no [parameters] table"
            raise _fail(path, key, f"unknown parameter (the plant file declares: {known})")
        if name in names_used:
            raise _fail(path, key, "is varied twice")
        names_used.add(name)

    if "grid" in data:
        grid = data["grid"]
        if not isinstance(grid, dict):
            raise _fail(path, "grid", "must be a table of name = [values]")
        items = []
        for name, values in grid.items():
            parameter(f"grid.{name}", name)
            if not isinstance(values, list):
                raise _fail(path, f"grid.{name}", "must be a list of values")
            items.append((name, _numbers(path, f"grid.{name}", values)[0]))
        kw["grid"] = tuple(items)
    if "monte_carlo" in data:
        mc = data["monte_carlo"]
        if not isinstance(mc, dict):
            raise _fail(path, "monte_carlo", "must be a table")
        samples = _integer(path, "monte_carlo.samples", mc.get("samples"), 1)
        seed = _integer(path, "monte_carlo.seed", mc.get("seed"), 0)
        dists = []
        for name, d in mc.items():
            if name in ("samples", "seed"):
                continue
            key = f"monte_carlo.{name}"
            parameter(key, name)
            if not isinstance(d, dict):
                raise _fail(path, key, 'must be a table, for example {uniform = [1.8, 2.2]} or {normal = [2.0, 0.1]}')
            if len(d) != 1 or next(iter(d)) not in DISTRIBUTIONS:
                raise _fail(path, key, f"must name one distribution ({', '.join(DISTRIBUTIONS)}) with its two numbers")
            kind, ab = next(iter(d.items()))
            if not isinstance(ab, list) or len(ab) != 2:
                raise _fail(path, f"{key}.{kind}", "must be a list of two numbers")
            a, b = (_number(path, f"{key}.{kind}[{i + 1}]", x) for i, x in enumerate(ab))
            if (kind == "uniform" and not a < b) or (kind != "uniform" and not b > 0):
                raise _fail(path, f"{key}.{kind}", "needs low < high" if kind == "uniform" else "needs a positive std")
            dists.append((name, Distribution(kind=kind, a=a, b=b)))
        if not dists:
            raise _fail(path, "monte_carlo", "names no parameter (name = {uniform = [low, high]})")
        kw["monte_carlo"] = MonteCarlo(samples=samples, seed=seed, distributions=tuple(dists))
    if rp is not None:
        t = _table(path, "random_plants", rp, {"count", "seed", "form", "n_minus", "n_plus", "max_n_minus", "max_n_plus"})
        rkw: dict[str, Any] = {"count": _integer(path, "random_plants.count", t.get("count"), 1)}
        if "seed" in t:
            rkw["seed"] = _integer(path, "random_plants.seed", t["seed"], 0)
        form = t.get("form", "feedback")
        if form not in ("feedback", "feedforward"):
            raise _fail(path, "random_plants.form", f"must be 'feedback' or 'feedforward', is {form!r}")
        rkw["form"] = form
        for k, lo, hi in (("n_minus", 1, 4), ("n_plus", 0, 3), ("max_n_minus", 1, 4), ("max_n_plus", 0, 3)):
            if k in t:
                v = _integer(path, f"random_plants.{k}", t[k], lo)
                if v > hi:
                    raise _fail(path, f"random_plants.{k}", f"must be at most {hi}")
                rkw[k] = v
        kw["random_plants"] = RandomPlants(**rkw)
        if kw.get("mu_c_dim") or kw.get("mu_o_dim"):
            raise _fail(path, "mu_c", "random plants take one mu_c/mu_o (or none: each plant's own drawn mu)")
        if "mu_c" in kw and "mu_o" in kw:
            raise _fail(path, "mu_o", "random plants are drawn in one form: give mu_c or mu_o, not both")
        if form == "feedforward" and "mu_c" in kw:
            raise _fail(path, "mu_c", "feedforward random plants have an observer design: give mu_o")
        if form == "feedback" and "mu_o" in kw:
            raise _fail(path, "mu_o", "feedback random plants have a state-feedback design: give mu_c")
        if "grid" in data or "monte_carlo" in data:
            raise _fail(path, "random_plants", "cannot be combined with [grid] or [monte_carlo]")
    if "monte_carlo" in data and "grid" in data and set(dict(kw["grid"])) & {k for k, _ in kw["monte_carlo"].distributions}:
        raise _fail(path, "monte_carlo", "varies a name of [grid]")  # pragma: no cover - parameter() refuses it
    if "n" in data:
        kw["n"] = _integer(path, "n", data["n"], 20)
    if "refine" in data:
        kw["refine"] = _integer(path, "refine", data["refine"], 0)
    if "verify" in data:
        if not isinstance(data["verify"], bool):
            raise _fail(path, "verify", "must be true or false")
        kw["verify"] = data["verify"]
    if "simulate" in data:
        t = _table(path, "simulate", data["simulate"], {"t_end", "n_w", "n_x", "n_out", "dt"})
        if "t_end" not in t:
            raise _fail(path, "simulate.t_end", "is required")
        skw: dict[str, Any] = {"t_end": _number(path, "simulate.t_end", t["t_end"])}
        if skw["t_end"] <= 0:
            raise _fail(path, "simulate.t_end", "must be positive")
        for k, lo in (("n_w", 4), ("n_x", 8), ("n_out", 6)):
            if k in t:
                skw[k] = _integer(path, f"simulate.{k}", t[k], lo)
        if "dt" in t:
            skw["dt"] = _number(path, "simulate.dt", t["dt"])
            if skw["dt"] <= 0:
                raise _fail(path, "simulate.dt", "must be positive")
        kw["simulate"] = SimulationSpec(**skw)
    if "robustness" in data:
        r = data["robustness"]
        if r is True:
            kw["robustness"] = RobustnessSpec()
        elif r is not False:
            t = _table(path, "robustness", r, {"n_w", "n_x", "n_omega", "refine"})
            kw["robustness"] = RobustnessSpec(**{k: _integer(path, f"robustness.{k}", v, {"n_w": 4, "n_x": 8, "n_omega": 10,
                                                                                       "refine": 1}[k])
                                                 for k, v in t.items()})
    if "save" in data:
        t = _table(path, "save", data["save"], {"kernels", "gains", "grid"})
        kernels = t.get("kernels", [])
        allowed = SAVE_CONTROLLER + SAVE_OBSERVER
        if not isinstance(kernels, list) or any(k not in allowed for k in kernels):
            raise _fail(path, "save.kernels", f"must be a list of names among {', '.join(allowed)}")
        gains = t.get("gains", True)
        if not isinstance(gains, bool):
            raise _fail(path, "save.gains", "must be true or false")
        grid_pts = None
        if "grid" in t:
            grid_pts = _integer(path, "save.grid", t["grid"], 2)
            n = kw.get("n", 100)
            if n % (grid_pts - 1):
                raise _fail(path, "save.grid", f"{grid_pts} points need (grid - 1) to divide n = {n} (a subsampling "
                                               "of the design grid)")
        if kw.get("refine"):
            raise _fail(path, "save", "cannot be combined with refine (the design grid would vary between points)")
        kw["save"] = SaveSpec(kernels=tuple(kernels), gains=gains, grid=grid_pts)
    if "simulate" in kw and "mu_c" not in kw and not (rp is not None and kw["random_plants"].form == "feedback"):
        raise _fail(path, "simulate", "simulates the state feedback: give mu_c")
    if "robustness" in kw and "mu_c" not in kw and not (rp is not None and kw["random_plants"].form == "feedback"):
        raise _fail(path, "robustness", "is of the state-feedback loop: give mu_c")
    return SweepSpec(**kw)


def read_spec(path: str | Path) -> SweepSpec:
    """Read a SPEC file (TOML)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SweepSpecError(f"{p}: cannot read: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepSpecError(f"{p}: not valid TOML: {exc}") from None
    return parse_spec(data, path=str(p), base=p.resolve().parent)


# --------------------------------------------------------------------------- one point
@dataclass(frozen=True, kw_only=True)
class PointTask:
    """What a worker needs for one point (picklable)."""

    index: tuple[int, ...]
    plant_text: str | None
    plant_path: str
    parameters: dict[str, float]
    mu_c: float | None
    mu_o: float | None
    random_seed: int | None
    spec: SweepSpec


@dataclass
class PointResult:
    index: tuple[int, ...]
    status: str
    values: dict[str, Any] = field(default_factory=dict)


def _gain_max(values: np.ndarray) -> float:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.max(np.abs(v))) if v.size else float("nan")


def _nonfinite(exc: BaseException) -> bool:
    import re

    if isinstance(exc, (FloatingPointError, OverflowError)):
        return True
    return isinstance(exc, ValueError) and bool(re.search(r"\b(finite|nans?|infs?|infinity)\b", str(exc), re.IGNORECASE))


def _saved(variables: Mapping[str, Any], names: Sequence[str], stride: int) -> dict[str, np.ndarray]:
    out = {}
    for name in names:
        v = variables.get(name)
        if v is None:
            continue
        a = np.asarray(v.values, dtype=float)
        for k in range(len(v.args)):
            a = np.take(a, np.arange(0, a.shape[2 + k], stride), axis=2 + k)
        out[name] = a
    return out


def compute_point(task: PointTask) -> PointResult:
    """Design (and simulate, analyse, save) at one point; never raises: the status says what happened."""
    started = time.perf_counter()
    try:
        res = _compute(task)
    except Exception as exc:  # noqa: BLE001 - one failing point never stops the study
        from .cli import _describe_failure

        res = PointResult(index=task.index, status=f"failed: {_describe_failure(exc)}")
    res.values["seconds"] = time.perf_counter() - started
    return res


def _compute(task: PointTask) -> PointResult:
    from .plant import PlantError
    from .plantfile import loads_plant

    spec = task.spec
    refused = lambda why: PointResult(index=task.index, status=f"refused: {why}")
    values: dict[str, Any] = {}
    mu_c, mu_o = task.mu_c, task.mu_o
    try:
        if task.random_seed is not None:
            from .random_plants import random_plant

            rp_spec = spec.random_plants
            assert rp_spec is not None
            rp = random_plant(task.random_seed, form=rp_spec.form, n_minus=rp_spec.n_minus, n_plus=rp_spec.n_plus,  # type: ignore[arg-type]
                              max_n_minus=rp_spec.max_n_minus, max_n_plus=rp_spec.max_n_plus)
            plant = rp.plant
            values.update(plant=rp.text, n_minus=plant.n_minus, n_plus=plant.n_plus)
            if rp_spec.form == "feedback" and mu_c is None:
                mu_c = rp.mu
            if rp_spec.form == "feedforward" and mu_o is None:
                mu_o = rp.mu
            values.update(mu_c_used=mu_c if mu_c is not None else np.nan, mu_o_used=mu_o if mu_o is not None else np.nan)
        else:
            assert task.plant_text is not None
            plant = loads_plant(task.plant_text, path=task.plant_path, parameters=task.parameters)
        off = plant.paper_form_failures()
        if off:  # Phi, a_ii, states out of order: designed by `design` through plant_transform, not here yet
            return refused(f"the plant is not in the paper's form ({'; '.join(off)}); a study designs "
                           f"paper-form plants only (`backstepping design` transforms such a plant: "
                           f"docs/methods-transform.md)")
        if mu_c is not None:
            from .design.state_feedback import require_strict_feedback

            require_strict_feedback(plant)
        if mu_o is not None:
            from .design.observer import require_strict_feedforward

            require_strict_feedforward(plant)
    except PlantError as exc:
        return refused(str(exc))
    stride = (spec.n // (spec.save.grid - 1)) if spec.save is not None and spec.save.grid else 1
    design = None
    if mu_c is not None:
        from .design.state_feedback import design_state_feedback

        try:
            with np.errstate(over="raise", invalid="raise", divide="raise"):
                design = design_state_feedback(plant, mu_c=mu_c, n=spec.n, inverse_hyperbolic=True, verify=spec.verify,
                                               refine=spec.refine)
        except Exception as exc:
            if _nonfinite(exc):
                return refused(f"mu_c = {mu_c:g} gives kernels or gains that are not finite in double precision")
            raise
        k = design.kernels
        values.update(alpha_c=float(k.alpha_c), mu_max_c=float(k.mu_max), k_w_max=_gain_max(design.k_w.values),
                      k_x_max=_gain_max(design.k_x_on_grid()))
        v = design.verification
        if v is not None:
            values.update(verification_c_relative_error=float(v.relative_error), verification_c_passed=float(v.passed),
                          kernel_grid_c=float(v.kernel_grid or spec.n))
        if spec.save is not None:
            from .design.export import state_feedback_variables

            names = [x for x in spec.save.kernels if x in SAVE_CONTROLLER] + (list(GAINS_CONTROLLER) if spec.save.gains else [])
            values.update(_saved(state_feedback_variables(design, kernels_only=names), names, stride))
    if mu_o is not None:
        from .design.observer import design_observer

        try:
            with np.errstate(over="raise", invalid="raise", divide="raise"):
                obs = design_observer(plant, mu_o=mu_o, n=spec.n, verify=spec.verify, refine=spec.refine)
        except Exception as exc:
            if _nonfinite(exc):
                return refused(f"mu_o = {mu_o:g} gives kernels or gains that are not finite in double precision")
            raise
        g: Any = obs.gains
        values.update(alpha_o=float(obs.alpha_o), mu_max_o=float(obs.kernels.mu_max), L_w_max=_gain_max(g.L_w.values),
                      L_max=_gain_max(g.L.values))
        v = obs.verification
        if v is not None:
            values.update(verification_o_relative_error=float(v.relative_error), verification_o_passed=float(v.passed),
                          kernel_grid_o=float(v.kernel_grid or spec.n))
        if spec.save is not None:
            from .design.export import observer_variables

            names = [x for x in spec.save.kernels if x in SAVE_OBSERVER] + (list(GAINS_OBSERVER) if spec.save.gains else [])
            values.update(_saved(observer_variables(obs), names, stride))
    if spec.simulate is not None and design is not None:
        from .analysis import fit_rate
        from .simulate import simulate_state_feedback
        from .simulate.loop import SimulationOptions

        s = spec.simulate
        run = simulate_state_feedback(plant, k_w=design.k_w, k_x=design.k_x, t_end=s.t_end,
                                      options=SimulationOptions(n_w=s.n_w, n_x=s.n_x, n_out=s.n_out, dt=s.dt))
        norm = np.asarray(run.norm, dtype=float)
        values.update(norm=norm, norm_final=float(norm[-1] / norm[0]) if norm[0] > 0 else float("nan"))
        with np.errstate(divide="ignore", invalid="ignore"):
            values["simulated_rate"] = (fit_rate(run.t, norm, window=(s.t_end / 2, s.t_end))
                                        if np.all(norm > 0) and np.all(np.isfinite(norm)) else float("nan"))
    if spec.robustness is not None and design is not None:
        from .robustness import RobustnessOptions, robustness_report

        r = spec.robustness
        rep = robustness_report(plant, k_w=design.k_w, k_x=design.k_x, alpha_c=float(design.kernels.alpha_c),  # type: ignore[arg-type]
                                options=RobustnessOptions(n_w=r.n_w, n_x=r.n_x, n_omega=r.n_omega, refine=r.refine))
        ch = [abs(x) for x in rep.sensitivity.change.values() if math.isfinite(x)]
        values.update(delay_margin=float(rep.delay.margin), gain_margin_low=float(rep.gain.low),
                      gain_margin_high=float(rep.gain.high), rightmost_real_part=float(rep.alpha),
                      sensitivity_max=max(ch) if ch else float("nan"))
    return PointResult(index=task.index, status="ok", values=values)


# ------------------------------------------------------------------------------ the store
@dataclass(frozen=True)
class _Var:
    name: str
    dims: tuple[str, ...]  # after the point dimensions
    shape: tuple[int, ...]
    dtype: str  # "f8" or "str"
    long_name: str = ""


def _sizes(spec: SweepSpec) -> tuple[int, int]:
    """(n_-, n) of the saved arrays (the largest for random plants)."""
    if spec.random_plants is not None:
        m, p = spec.random_plants.sizes
        return m, m + p
    from .plantfile import loads_plant

    assert spec.plant_text is not None
    plant = loads_plant(spec.plant_text, path=spec.plant or "<plant>")
    return plant.n_minus, plant.n


_SHAPES: Mapping[str, tuple[str, str, tuple[str, ...]]] = {
    "P": ("m", "m", ("z", "zeta")), "P_I": ("m", "m", ("z", "zeta")), "F0_tilde": ("m", "m", ("z",)),
    "K": ("n", "n", ("z", "zeta")), "K_I": ("n", "n", ("z", "zeta")), "A0_tilde": ("n", "m", ("z",)),
    "N": ("m", "m", ("z", "zeta")), "Q": ("m", "m", ("z", "zeta")), "k_w": ("m", "m", ("zeta",)),
    "k_x": ("m", "n", ("zeta",)), "k_x_singular": ("m", "n", ()),
    "P_bar": ("m", "m", ("z", "zeta")), "F0_bar": ("m", "m", ("zeta",)), "K_bar": ("n", "m", ("z", "zeta")),
    "A0_bar": ("m", "m", ("zeta",)), "M_w": ("m", "m", ("z",)), "N_bar": ("m", "m", ("z", "zeta")),
    "Q_bar": ("m", "m", ("z", "zeta")), "L_w": ("m", "m", ("z",)), "L": ("n", "m", ("z",)),
    "L_singular": ("n", "m", ()), "L_0": ("m", "m", ()), "L_1": ("m", "m", ()),
}


def _has_controller(spec: SweepSpec) -> bool:
    return spec.mu_c is not None or (spec.random_plants is not None and spec.random_plants.form == "feedback")


def _has_observer(spec: SweepSpec) -> bool:
    return spec.mu_o is not None or (spec.random_plants is not None and spec.random_plants.form == "feedforward")


def _variables(spec: SweepSpec) -> tuple[list[_Var], int]:
    out = [_Var("status", (), (), "str", "ok, refused: <reason> or failed: <message>")]
    names = ["seconds"]
    if _has_controller(spec):
        names += ["alpha_c", "mu_max_c", "k_w_max", "k_x_max"]
        if spec.verify:
            names += ["verification_c_relative_error", "verification_c_passed", "kernel_grid_c"]
    if _has_observer(spec):
        names += ["alpha_o", "mu_max_o", "L_w_max", "L_max"]
        if spec.verify:
            names += ["verification_o_relative_error", "verification_o_passed", "kernel_grid_o"]
    if spec.simulate is not None:
        names += ["simulated_rate", "norm_final"]
        out.append(_Var("norm", ("t",), (spec.simulate.n_out,), "f8", "norm of Theorem 1 of the simulated closed loop"))
    if spec.robustness is not None:
        names += ["delay_margin", "gain_margin_low", "gain_margin_high", "rightmost_real_part", "sensitivity_max"]
    out += [_Var(k, (), (), "f8", SCALARS[k]) for k in names]
    if spec.random_plants is not None:
        out += [_Var("plant", (), (), "str", "the plant file's text"), _Var("n_minus", (), (), "f8", "n_-"),
                _Var("n_plus", (), (), "f8", "n_+"), _Var("mu_c_used" if spec.random_plants.form == "feedback" else "mu_o_used",
                                                          (), (), "f8", "the design parameter used")]
    n_save = 0
    if spec.save is not None:
        m, n = _sizes(spec)
        n_save = (spec.save.grid or spec.n + 1)
        wanted = [x for x in spec.save.kernels if (x in SAVE_CONTROLLER and _has_controller(spec))
                  or (x in SAVE_OBSERVER and _has_observer(spec))]
        if spec.save.gains:
            wanted += list(GAINS_CONTROLLER) * _has_controller(spec) + list(GAINS_OBSERVER) * _has_observer(spec)
        size = {"m": m, "n": n}
        for name in wanted:
            r, c, args = _SHAPES[name]
            out.append(_Var(name, (f"{name}_row", f"{name}_col") + args, (size[r], size[c]) + (n_save,) * len(args), "f8",
                            f"{name} on the save grid (NaN: outside its domain, or padding)"))
    out.append(_Var("run", (), (), "f8", "the run (1 = first, 2 = first resume, ...) that computed the point"))
    return out, n_save


def _create_store(path: Path, spec: SweepSpec) -> None:
    import zarr

    variables, n_save = _variables(spec)
    axes = spec.axes
    dims = tuple(d for d, _ in axes)
    shape = spec.shape
    g = zarr.open_group(str(path), mode="w-")
    for d, c in axes:
        g.create_array(d, data=np.asarray(c), dimension_names=[d])
    if n_save:
        zs = np.linspace(0.0, 1.0, n_save)
        g.create_array("z", data=zs, dimension_names=["z"])
        g.create_array("zeta", data=zs, dimension_names=["zeta"])
    if spec.simulate is not None:
        g.create_array("t", data=np.linspace(0.0, spec.simulate.t_end, spec.simulate.n_out), dimension_names=["t"])
    for name, vals in spec.samples().items():
        g.create_array(name, data=vals, dimension_names=["sample"], attributes={"long_name": f"{name} (drawn)"})
    for v in variables:
        kw: dict[str, Any] = dict(shape=shape + v.shape, chunks=(1,) * len(shape) + v.shape,
                                  dimension_names=list(dims + v.dims), attributes={"long_name": v.long_name})
        if v.dtype == "str":
            g.create_array(v.name, dtype=str, fill_value="", **kw)
        else:
            g.create_array(v.name, dtype="f8", fill_value=np.nan, **kw)
    g.attrs.update(_attrs(spec) | {"runs": 0, "complete": 0})


def _attrs(spec: SweepSpec) -> dict[str, Any]:
    from . import __version__

    a: dict[str, Any] = {"spec": spec.identity(), "n": spec.n, "version": __version__, "kind": "backstepping sweep"}
    if spec.plant_text is not None:
        a["plant"] = spec.plant_text
    for name in ("mu_c", "mu_o"):
        vals = getattr(spec, name)
        if vals is not None and not getattr(spec, f"{name}_dim"):
            a[name] = vals[0]
    return a


def _tasks(spec: SweepSpec, skip: np.ndarray) -> Iterator[PointTask]:
    axes = spec.axes
    draws = spec.samples()
    for idx in np.ndindex(*spec.shape):
        if skip[idx]:
            continue
        at = {d: c[i] for (d, c), i in zip(axes, idx, strict=True)}
        params = {k: float(at[k]) for k, _ in spec.grid}
        s = int(at["sample"]) if "sample" in at else None
        params.update({k: float(v[s]) for k, v in draws.items()} if s is not None else {})
        mu_c = float(at["mu_c"]) if "mu_c" in at else (spec.mu_c[0] if spec.mu_c is not None else None)
        mu_o = float(at["mu_o"]) if "mu_o" in at else (spec.mu_o[0] if spec.mu_o is not None else None)
        seed = spec.random_plants.seed + s if spec.random_plants is not None and s is not None else None
        yield PointTask(index=tuple(int(i) for i in idx), plant_text=spec.plant_text, plant_path=spec.plant or "<plant>",
                        parameters=params, mu_c=mu_c, mu_o=mu_o, random_seed=seed, spec=spec)


def _encoded(arr: Any, value: Any, points: int) -> Any:
    """``value`` as it is stored in ``arr`` at one point (``points``: the number of point
    dimensions): floats padded with NaN to the array's trailing shape (random plants of smaller
    sizes), everything else as a string."""
    if arr.dtype.kind in "fc" or str(arr.dtype).startswith("float"):
        a = np.asarray(value, dtype=float)
        shape = tuple(arr.shape[points:])
        if a.shape != shape:
            full = np.full(shape, np.nan)
            full[tuple(slice(0, s) for s in a.shape)] = a
            a = full
        return a
    return str(value)


def _point_values(res: PointResult, run: int, arrays: Mapping[str, Any]) -> tuple[list[tuple[str, Any]], list[tuple[str, Any]]]:
    """What one point stores, (name, value as stored): its values (those ``arrays`` has), then the
    marks written last, its run and its status."""
    values = [(name, _encoded(arrays[name], value, len(res.index))) for name, value in res.values.items() if name in arrays]
    return values, [("run", float(run)), ("status", res.status)]


def _write_points(g: Mapping[str, Any], results: Sequence[PointResult], run: int) -> None:
    """Points' results: every variable's chunk of every point, then their statuses (last: a point is
    in the store once its status is set, so a kill between the two leaves it to be computed again).
    ``g``: the store's arrays by name, opened once per run (opening one reads its metadata).

    The chunks are written concurrently, in two requests to zarr's I/O loop (one per step): written
    one by one, each waited for zarr's loop (~1.5 ms a chunk, 18 chunks a point: 20 ms per point in
    the client, which shares the cores with the workers)."""
    import asyncio

    from zarr.core.sync import sync

    def step(pairs: list[tuple[Any, tuple[int, ...], Any]]) -> None:
        async def go() -> None:
            await asyncio.gather(*(arr.async_array.setitem(idx, value) for arr, idx, value in pairs))
        sync(go())

    stored = [(res.index, _point_values(res, run, g)) for res in results]
    step([(g[name], idx, v) for idx, (values, _) in stored for name, v in values])
    step([(g[name], idx, v) for idx, (_, marks) in stored for name, v in marks])


# ------------------------------------------------------------------------------ running
@dataclass(frozen=True, kw_only=True)
class SweepRun:
    """What a run did: points computed now, points found done, the store's path, the seconds."""

    dataset: Any
    computed: int
    skipped: int
    seconds: float
    workers: int
    path: Path | None


def partial_path(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def _open_group(path: Path) -> Any:
    import zarr

    return zarr.open_group(str(path), mode="r+")


def _load(path: Path, *, fresh: Sequence[PointResult] | None = None, run: int = 0) -> Any:
    """The store as an in-memory Dataset.  ``fresh``: every point's result, all computed in this
    run (``run``): the point variables are then filled from them, as ``_write_points`` stored them,
    instead of read back chunk by chunk (one chunk per point and variable: 18 000 chunks, ~6 s, for
    1000 random plants; ``tests/test_sweep.py`` checks that the two Datasets are equal)."""
    import xarray as xr

    ds = xr.open_zarr(str(path), consolidated=False, chunks=None)
    if fresh is None:
        ds = ds.load()
    else:
        ds = ds.copy()
        points = len(fresh[0].index) if fresh else 0
        produced = {"status", "run"}.union(*(res.values.keys() for res in fresh))
        filled: dict[str, np.ndarray] = {}
        for name in list(ds.data_vars):
            var = ds[name].variable
            if not points or name not in produced or tuple(var.encoding.get("chunks", ()))[:points] != (1,) * points:
                ds[name] = var.load()
            else:
                filled[name] = np.full(var.shape, np.nan if var.dtype.kind == "f" else "", dtype=var.dtype)
        variables = {name: ds[name].variable for name in filled}
        for res in fresh:
            values, marks = _point_values(res, run, variables)
            for name, v in values + marks:
                if name in filled:
                    filled[name][res.index] = v
        for name, data in filled.items():
            ds[name] = variables[name].copy(data=data)
        for name in list(ds.coords):
            ds.coords[name] = ds.coords[name].variable.load()
    for name in ("status", "plant"):
        if name in ds:
            ds[name] = ds[name].astype(object)
    order = ["status", *SCALARS, "run"]
    names = sorted(ds.data_vars, key=lambda k: (order.index(k) if k in order else len(order), str(k)))
    return ds[names]


def _client(*, workers: int | None, scheduler: str | None) -> tuple[Any, Any, int]:
    import logging

    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise SweepSpecError(f"--scheduler {scheduler}: cannot connect to a dask.distributed scheduler there "
                                 f"({exc})") from None
        return client, None, len(client.scheduler_info().get("workers", {}))
    import dask

    n = workers if workers is not None else (os.cpu_count() or 1)
    # the workers' statistical profiler (a dashboard feature) samples the task thread's stack every
    # 10 ms: for a study's many short numpy-bound tasks it cost ~10 % of the wall time (measured:
    # 200 random plants on 2 workers, 53.8 -> 48.2 s)
    # dask's nannies set MALLOC_TRIM_THRESHOLD_ = 65536 in their workers (to hand freed memory back
    # to the OS).  Setting it switches off glibc's dynamic mmap threshold, so every numpy array over
    # 128 kB is mmap'ed and unmapped afresh, its pages faulted in again: a study's point then took
    # 0.273 s instead of 0.222 s (random plants at n = 30, in one process with and without the
    # variable; 5.5 s against 0.9 s of system time per 100 points).  The workers of a study are
    # short-lived and small (tens of MB), so the local cluster's workers keep glibc's default.
    environ = {k: v for k, v in dict(dask.config.get("distributed.nanny.pre-spawn-environ", {})).items()
               if k != "MALLOC_TRIM_THRESHOLD_"}
    with dask.config.set({"distributed.worker.profile.enabled": False, "distributed.nanny.pre-spawn-environ": environ}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=logging.ERROR)
    return Client(cluster), cluster, n


def run_sweep(
    spec: SweepSpec, *, out: Path | None = None, workers: int | None = None, scheduler: str | None = None,
    resume: bool = False, progress: Callable[[int, int], None] | None = None,
) -> SweepRun:
    """Run the study; ``out`` (``.zarr`` or ``.nc``) or None (a temporary store, the Dataset returned).

    ``workers = 0`` computes in this process (no cluster: for debugging)."""
    import tempfile

    started = time.perf_counter()
    tmpdir = None
    if out is None:
        tmpdir = tempfile.mkdtemp(prefix="backstepping-sweep-")
        target = Path(tmpdir) / "study.zarr"
    else:
        target = Path(out)
    staging = partial_path(target)
    if staging.exists() and not resume:
        raise SweepSpecError(f"{staging} holds an interrupted study: --resume to continue it, or remove it")
    # an existing cluster is connected to before anything is written (a wrong address writes nothing)
    connected = _client(workers=None, scheduler=scheduler) if scheduler is not None else None
    try:
        if resume and not staging.exists() and target.suffix == ".zarr" and target.exists():
            g = _open_group(target)
            if g.attrs.get("spec") != spec.identity():
                raise SweepSpecError(f"{target}: was made from a different SPEC (or plant file); cannot resume it")
            ds = _load(target)
            return SweepRun(dataset=ds, computed=0, skipped=int(np.prod(spec.shape)), seconds=time.perf_counter() - started,
                            workers=0, path=target)
        if staging.exists():
            g = _open_group(staging)
            if g.attrs.get("spec") != spec.identity():
                raise SweepSpecError(f"{staging}: was started from a different SPEC (or plant file); cannot resume it")
        else:
            _create_store(staging, spec)
            g = _open_group(staging)
        run = int(g.attrs.get("runs", 0)) + 1
        g.attrs["runs"] = run
        done = np.asarray(g["status"][...]) != ""
        total = int(done.size)
        skipped = int(done.sum())
        tasks = list(_tasks(spec, done))
        arrays = {name: g[name] for name in g.array_keys()}
        count = skipped
        fresh: list[PointResult] = []
        if progress is not None:
            progress(count, total)
        n_workers = 0
        if tasks and workers == 0 and scheduler is None:
            for t in tasks:
                res = compute_point(t)
                _write_points(arrays, [res], run)
                fresh.append(res)
                count += 1
                if progress is not None:
                    progress(count, total)
        elif tasks:
            from distributed import as_completed

            client, cluster, n_workers = connected if connected is not None else _client(workers=workers, scheduler=None)
            connected = None
            try:
                futures = client.map(compute_point, tasks, pure=False)
                # the points finished since the last write, written together
                for batch in as_completed(futures, with_results=True).batches():
                    results = [res for _, res in batch]
                    _write_points(arrays, results, run)
                    fresh.extend(results)
                    for fut, _ in batch:
                        fut.release()
                    count += len(batch)
                    if progress is not None:
                        progress(count, total)
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
        g.attrs["complete"] = 1
        ds = _load(staging, fresh=fresh if skipped == 0 else None, run=run)
        if target.suffix == ".nc":
            from .io import atomic_write

            def write(tmp: Path) -> None:
                ds.to_netcdf(tmp, engine="h5netcdf")

            atomic_write(target, write)
            shutil.rmtree(staging)
        else:
            if target.exists():
                shutil.rmtree(target) if target.is_dir() else target.unlink()
            staging.rename(target)
        return SweepRun(dataset=ds, computed=len(tasks), skipped=skipped, seconds=time.perf_counter() - started,
                        workers=n_workers, path=None if tmpdir else target)
    finally:
        if connected is not None:
            connected[0].close()
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)


def sweep(spec: SweepSpec | str | Path | Mapping[str, Any], *, out: str | Path | None = None, workers: int | None = None,
          scheduler: str | None = None, resume: bool = False) -> Any:
    """The study ``spec`` (a :class:`SweepSpec`, a SPEC file's path or its parsed TOML, whose plant
    path is then relative to the current folder) as an :class:`xarray.Dataset`."""
    if isinstance(spec, (str, Path)):
        spec = read_spec(spec)
    elif isinstance(spec, Mapping):
        spec = parse_spec(spec)
    return run_sweep(spec, out=Path(out) if out is not None else None, workers=workers, scheduler=scheduler,
                     resume=resume).dataset
