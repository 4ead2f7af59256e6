"""The command line ``backstepping`` (``cli-and-results.md``): a thin layer over the Python API.

Commands::

    backstepping check PLANT.toml [--json]
    backstepping design PLANT.toml [--mu-c MU] [--mu-o MU] --out DESIGN.nc [--n N] [--json] [--format netcdf|mat]
    backstepping export DESIGN.nc --mat OUT.mat
    backstepping simulate PLANT.toml --mode MODE --t-end T --out RUN.nc
                          [--design DESIGN.nc | --mu-c MU --mu-o MU] [--input EXPR ...]
                          [--plot FIG.png] [--n-w N] [--n-x N] [--dt DT] [--n-out N] [--n N]
                          [--scheme fd|characteristics]
    backstepping paper [--out DIR]

MODE is ``open-loop``, ``state-feedback`` (sff1), (sfb2), ``observer`` (obs) or ``compensator``
(Section V).

Every command takes ``--quiet`` (no progress output; otherwise tqdm bars on a terminal, one line
per stage elsewhere).

Exit status: 0 done, 2 bad input (the message on stderr says what and where), 3 a design that
fails its own verification (written all the same, to be inspected), 1 anything else.
Nothing is written where a command fails: every output file appears whole or not at all.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import threading
import time
from collections.abc import Callable, Sequence
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

import numpy as np

from . import __version__
from .expressions import Expression, ExpressionError, parse_expression
from .plant import FormReport, Plant, PlantError
from .plantfile import load_plant

__all__ = ["main", "build_parser", "MODES", "UsageError", "check_facts"]

#: The simulation modes ``simulate --mode`` accepts (one place: add a mode here and in
#: :func:`_simulate`).
MODES: tuple[str, ...] = ("open-loop", "state-feedback", "observer", "compensator")

#: Which design each mode needs: (state feedback, observer).
_MODE_NEEDS: dict[str, tuple[bool, bool]] = {
    "open-loop": (False, False),
    "state-feedback": (True, False),
    "observer": (False, True),
    "compensator": (True, True),
}

#: Exit statuses of the contract.
EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT, EXIT_VERIFICATION = 0, 1, 2, 3

PROG = "backstepping"


class UsageError(ValueError):
    """A bad option value; ``option`` names it (for example ``--t-end``), where the message
    does not already."""

    def __init__(self, option: str | None, message: str) -> None:
        self.option = option
        super().__init__(f"{option}: {message}" if option else message)


class _ArgumentParser(argparse.ArgumentParser):
    """An argparse parser whose errors raise :class:`UsageError` instead of exiting."""

    def error(self, message: str) -> Any:  # noqa: D102 - argparse API
        self.print_usage(sys.stderr)
        raise UsageError(None, message)  # argparse's message names the argument


# ------------------------------------------------------------------------------- progress
#: ``--quiet`` of the command running (set by :func:`main`): no progress output at all
_QUIET: ContextVar[bool] = ContextVar("backstepping_quiet", default=False)


class _Progress:
    """Progress on stderr that appears only once the work has lasted ``delay`` seconds.

    On a terminal a tqdm bar; elsewhere (a log, CI, a pipe) one line per stage, no carriage
    returns; with ``--quiet`` nothing.  Call it with the fraction done in [0, 1] (the simulator's
    ``progress`` callback; the bar shows it, the lines do not).  With ``fractions=False`` the bar
    shows the running stage (:meth:`stage`) and the elapsed time only, for work that cannot tell
    how far it is; a heartbeat thread keeps the display alive either way.  ``style``: ``"bar"``,
    ``"lines"`` or ``"off"``; by default ``"off"`` under ``--quiet``, else ``"bar"`` where the
    stream is a terminal and ``"lines"`` where it is not.
    """

    _TOTAL = 1000

    def __init__(
        self, desc: str, *, fractions: bool = True, stream: TextIO | None = None, delay: float | None = None,
        style: str | None = None,
    ) -> None:
        self._desc = desc
        self._fractions = fractions
        self._stream = stream if stream is not None else sys.stderr
        self._delay = _PROGRESS_DELAY if delay is None else delay
        if style is None:
            isatty = getattr(self._stream, "isatty", None)
            style = "off" if _QUIET.get() else ("bar" if callable(isatty) and isatty() else "lines")
        if style not in ("bar", "lines", "off"):
            raise ValueError(f"progress style must be 'bar', 'lines' or 'off', not {style!r}")
        self._style = style
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._bar: Any = None
        self._thread: threading.Thread | None = None
        self._started = 0.0
        self._pending: str | None = None  # the stage line not yet written (lines: before the delay)
        self._shown = False  # lines: something was written

    @property
    def style(self) -> str:
        return self._style

    def __enter__(self) -> _Progress:
        self._started = time.perf_counter()
        if self._style == "off":
            return self
        if self._style == "lines":
            self._pending = self._desc
            if self._delay <= 0.0:
                with self._lock:
                    self._flush()
            self._thread = threading.Thread(target=self._heartbeat, name="backstepping-progress", daemon=True)
            self._thread.start()
            return self
        from tqdm import tqdm

        self._bar = tqdm(
            total=self._TOTAL,
            desc=self._desc,
            file=self._stream,
            delay=self._delay,
            miniters=0,
            mininterval=0.2,
            leave=False,
            dynamic_ncols=True,
            bar_format=(
                "{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]"
                if self._fractions
                else "{desc} [{elapsed}]"
            ),
        )
        self._thread = threading.Thread(target=self._heartbeat, name="backstepping-progress", daemon=True)
        self._thread.start()
        return self

    def _elapsed(self) -> float:
        return time.perf_counter() - self._started

    def _flush(self) -> None:
        """Write the pending stage line (lines style; the lock is held)."""
        if self._pending is not None:
            self._stream.write(f"[{self._elapsed():6.1f} s] {self._pending}\n")
            self._stream.flush()
            self._pending = None
            self._shown = True

    def _heartbeat(self) -> None:
        while not self._stop.wait(0.25):
            with self._lock:
                if self._style == "bar":
                    self._bar.update(0)
                elif self._elapsed() >= self._delay:
                    self._flush()

    def __call__(self, fraction: float) -> None:
        if self._style != "bar" or not math.isfinite(fraction):
            return
        target = round(min(max(fraction, 0.0), 1.0) * self._TOTAL)
        with self._lock:
            delta = target - self._bar.n
            self._bar.update(max(delta, 0))

    def stage(self, desc: str) -> None:
        """Name the stage now running."""
        if self._style == "off":
            return
        with self._lock:
            if self._style == "lines":
                self._pending = f"{self._desc}: {desc}"
                if self._shown or self._elapsed() >= self._delay:
                    self._flush()
                return
            self._bar.set_description_str(f"{self._desc}: {desc}", refresh=False)
            self._bar.update(0)

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            if self._style == "bar":
                self._bar.close()
            elif self._style == "lines" and self._shown:
                state = "done" if exc_type is None else "stopped"
                self._stream.write(f"[{self._elapsed():6.1f} s] {self._desc}: {state}\n")
                self._stream.flush()


#: seconds of work before the progress output appears (``_Progress``)
_PROGRESS_DELAY = 1.0


# ---------------------------------------------------------------------------------- check
def _form_fact(report: FormReport) -> tuple[bool, list[str]]:
    return bool(report.holds), list(report.failures)


def plant_transform_of(plant: Plant) -> Any:
    """The transform of ``plant`` to the paper's form (issue 12, ``plant_transform.py``), or None
    where the plant is in that form already (Phi = 0, a_ii = 0, states in the paper's order)."""
    from .plant_transform import transform_plant

    tr = transform_plant(plant)
    return None if tr.is_identity else tr


def _transform_note(tr: Any) -> str:
    """What the spectrum of ``check`` is computed on for a plant out of the paper's form."""
    p = tr.permutation
    w = ", ".join(f"w_{int(k) + 1}" for k in p.w)
    x = ", ".join(f"x_{int(k) + 1}" for k in p.x)
    note = (f"computed on the paper-form plant (docs/methods-transform.md: the same spectrum; its states in the "
            f"paper's order are {w}; {x} of the plant file)")
    if tr.dropped:
        note += (f"; not exact for this plant: the paper-form plant leaves out the w(1) terms of "
                 f"{', '.join(tr.dropped)} (Phi(1) != 0 with H_3 != 0)")
    return note + ": "


def check_facts(plant: Plant, *, progress: _Progress | None = None) -> dict[str, Any]:
    """The facts ``check`` reports, as the JSON object of the contract (plus the reasons).

    A plant out of the paper's form (Phi != 0, a_ii != 0, states out of order) is judged on its
    paper-form plant (``plant_transform.py``): the forms (Definition 1, 2, Assumption 3) are stated
    for it, and its open-loop spectrum is the plant's (the permutation and the scalings are bounded
    with bounded inverses).  D_-, D_+ are the plant's own (any order)."""
    from .spectrum import open_loop_spectrum

    tr = plant_transform_of(plant)
    form_plant = plant if tr is None else tr.paper
    sf, sf_fail = _form_fact(form_plant.strict_feedback())
    ff, ff_fail = _form_fact(form_plant.strict_feedforward())
    cf, cf_fail = _form_fact(form_plant.compensator_form())
    if progress is not None:
        progress.stage("transport times")
    d_minus, d_plus = plant.D_minus, plant.D_plus
    if progress is not None:
        progress.stage("open-loop spectrum")
    spectrum = open_loop_spectrum(form_plant)
    bounded = bool(spectrum.bounded)
    rate = spectrum.growth_rate
    note = "" if tr is None else _transform_note(tr)
    return {
        "name": plant.name,
        "n_minus": plant.n_minus,
        "n_plus": plant.n_plus,
        "strict_feedback": sf,
        "strict_feedforward": ff,
        "compensator_form": cf,
        "D_minus": d_minus,
        "D_plus": d_plus,
        "D": d_minus + d_plus,
        "open_loop_bounded": bounded,
        "open_loop_growth_rate": float(rate) if bounded and rate is not None else None,
        "open_loop_reason": note + str(spectrum.reason),
        "strict_feedback_failures": sf_fail,
        "strict_feedforward_failures": ff_fail,
        "compensator_form_failures": cf_fail,
        **_delay_robustness_facts(form_plant, spectrum),
    }


def _delay_robustness_facts(plant: Plant, spectrum: Any) -> dict[str, Any]:
    """What the plant admits in delay robustness (issue 13, ``docs/robustness.md``)."""
    from .robustness import delay_robustness

    return delay_robustness(plant, high_frequency=spectrum.high_frequency).as_json()


def _yes_no(holds: bool, failures: Sequence[str]) -> str:
    return "yes" if holds else "no (fails: " + "; ".join(failures) + ")"


def _human_check(path: str, facts: dict[str, Any]) -> str:
    name = f" ({facts['name']})" if facts["name"] else ""
    lines = [
        f"plant: {path}{name}",
        f"  n_- = {facts['n_minus']}, n_+ = {facts['n_plus']}",
        "  strict feedback form (Definition 1):    "
        + _yes_no(facts["strict_feedback"], facts["strict_feedback_failures"]),
        "  strict feedforward form (Definition 2): "
        + _yes_no(facts["strict_feedforward"], facts["strict_feedforward_failures"]),
        "  compensator form (Assumption 3):        "
        + _yes_no(facts["compensator_form"], facts["compensator_form_failures"]),
        f"  transport times: D_- = {facts['D_minus']:.4f}, D_+ = {facts['D_plus']:.4f}, D = {facts['D']:.4f}",
    ]
    if facts["open_loop_bounded"]:
        rate = facts["open_loop_growth_rate"]
        rate_text = f"{rate:.4f}" if rate is not None else "unknown"
        lines.append(f"  open loop (u = 0): growth rate {rate_text} (largest real part of the spectrum)")
        if facts["open_loop_reason"]:
            lines.append(f"    {facts['open_loop_reason']}")
    else:
        lines.append(f"  open loop (u = 0): not bounded to the right: {facts['open_loop_reason']}")
    lines.append(f"  delay robustness: {facts['delay_robustness']}")
    return "\n".join(lines)


def load_plant_args(args: argparse.Namespace) -> Plant:
    """The plant file ``args.plant`` with the ``--set NAME=VALUE`` overrides of its [parameters]."""
    from .parameters import SetOptionError, parse_set_options

    try:
        overrides = parse_set_options(getattr(args, "set", None))
    except SetOptionError as exc:
        raise UsageError(None, str(exc)) from None
    return load_plant(args.plant, parameters=overrides)


def _check(args: argparse.Namespace, out: TextIO) -> int:
    plant = load_plant_args(args)
    with _Progress("check", fractions=False) as progress:
        facts = check_facts(plant, progress=progress)
    if args.json:
        out.write(json.dumps(facts, allow_nan=False) + "\n")
    else:
        out.write(_human_check(str(args.plant), facts) + "\n")
    return EXIT_OK


# ------------------------------------------------------------------------------- simulate
def _positive_finite(option: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(option, f"must be a positive number, is {value!r}")


def _at_least(option: str, value: int | None, minimum: int) -> None:
    if value is not None and value < minimum:
        raise UsageError(option, f"must be at least {minimum}, is {value}")


@dataclass(frozen=True)
class InputSignal:
    """u(t) from ``--input``: one expression in t per component of u."""

    expressions: tuple[Expression, ...]

    def __call__(self, t: float | np.ndarray) -> np.ndarray:
        """u(t): shape ``(n_-,)`` for a scalar t (``(n_-,) + t.shape`` for an array)."""
        return np.stack([np.asarray(e(t=t), dtype=float) for e in self.expressions])


def _not_finite_at(e: Expression, *, t_end: float, dt: float | None, n_out: int | None) -> float | None:
    """The first time at which ``e`` is not finite: on the times the simulation evaluates u at
    (the output times and :func:`~backstepping.simulate.integrate.forcing_times`, in chunks) where
    ``dt`` and ``n_out`` are given, else on 4001 points of [0, t_end]; None where it is finite
    everywhere there."""
    if dt is None or n_out is None:
        t = np.linspace(0.0, t_end, 4001)
        bad = ~np.isfinite(e(t=t))
        return float(t[np.argmax(bad)]) if np.any(bad) else None
    from .simulate.integrate import forcing_times

    t = np.linspace(0.0, t_end, max(n_out, 2))  # the output times (the results file's u)
    bad = ~np.isfinite(e(t=t))
    if np.any(bad):
        return float(t[np.argmax(bad)])
    chunk, start = 1 << 20, 0
    while True:
        t = forcing_times(t_end=t_end, dt=dt, n_out=n_out, start=start, count=chunk)
        if t.size == 0:
            return None
        bad = ~np.isfinite(e(t=t))
        if np.any(bad):
            return float(t[np.argmax(bad)])
        start += chunk


def parse_inputs(
    sources: Sequence[str] | None, *, n_minus: int, t_end: float, dt: float | None = None, n_out: int | None = None
) -> InputSignal:
    """The input of ``--input``: none (u = 0), one expression for every component of u, or one
    per component (n_- of them).  Raises :class:`UsageError` or :class:`ExpressionError`-based
    :class:`UsageError` naming the option, the occurrence and the offending token.  An expression
    that is not finite at a time the simulation evaluates it at (the step ``dt`` and ``n_out``
    outputs given; else on 4001 points of [0, t_end]) is bad input too."""
    sources = list(sources) if sources else ["0"]
    if len(sources) not in (1, n_minus):
        raise UsageError(
            "--input",
            f"given {len(sources)} times; give it once (one expression for every component of u) "
            f"or n_- = {n_minus} times (one per component)",
        )
    exprs: list[Expression] = []
    for k, src in enumerate(sources):
        where = "--input" if len(sources) == 1 else f"--input (occurrence {k + 1}, u_{k + 1})"
        try:
            e = parse_expression(src, variables=frozenset({"t"}))
        except ExpressionError as exc:
            tok = f" (offending token: {exc.token!r})" if exc.token else ""
            raise UsageError(where, f"{exc}{tok}") from None
        bad = _not_finite_at(e, t_end=t_end, dt=dt, n_out=n_out)
        if bad is not None:
            raise UsageError(where, f"{src!r} is not finite at t = {bad:.6g} (a time of [0, {t_end:g}] at which the "
                             "simulation evaluates u)")
        exprs.append(e)
    if len(exprs) == 1:
        exprs *= n_minus
    return InputSignal(tuple(exprs))


def _validate_simulate_options(args: argparse.Namespace) -> None:
    _positive_finite("--t-end", args.t_end)
    _positive_finite("--dt", args.dt)
    _at_least("--n-w", args.n_w, 1)
    _at_least("--n-x", args.n_x, 1)
    _at_least("--n-out", args.n_out, 2)
    _at_least("--n", args.n, 20)
    for option, value in (("--mu-c", args.mu_c), ("--mu-o", args.mu_o)):
        if value is not None and not math.isfinite(value):
            raise UsageError(option, f"must be a finite number, is {value!r}")
    if args.dt is not None and args.dt > args.t_end:
        raise UsageError("--dt", f"{args.dt:g} is longer than --t-end {args.t_end:g}")
    out = Path(args.out)
    if out.exists() and out.is_dir():
        raise UsageError("--out", f"{out} is a directory")
    if args.plot is not None:
        from .plotting import supported_formats

        plot = Path(args.plot)
        fmt = plot.suffix.lstrip(".").lower()
        if fmt not in supported_formats():
            raise UsageError(
                "--plot",
                f"{plot}: cannot write figures of type {plot.suffix or '(no suffix)'!r} "
                f"(supported: {', '.join(sorted(supported_formats()))})",
            )
        if plot.exists() and plot.is_dir():
            raise UsageError("--plot", f"{plot} is a directory")
        if plot.resolve() == out.resolve():
            raise UsageError("--plot", "must differ from --out")
    if Path(args.plant).resolve() == out.resolve() or (
        args.plot is not None and Path(args.plant).resolve() == Path(args.plot).resolve()
    ):
        raise UsageError("--out", "would overwrite the plant file")


def _simulation_options(args: argparse.Namespace) -> Any:
    from .simulate import SimulationOptions

    default = SimulationOptions()
    try:
        return SimulationOptions(
            n_w=args.n_w if args.n_w is not None else default.n_w,
            n_x=args.n_x if args.n_x is not None else default.n_x,
            dt=args.dt if args.dt is not None else default.dt,
            n_out=args.n_out if args.n_out is not None else default.n_out,
            scheme=args.scheme if args.scheme is not None else default.scheme,
        )
    except ValueError as exc:  # the simulator's own limits on the grids
        raise UsageError("--n-w/--n-x/--dt/--n-out", str(exc)) from None


def _check_finite(result: Any) -> None:
    """A run whose state is not finite failed: nothing of it is written."""
    names = ["w", "x", "u", "y", "norm"]
    names += [k for k in ("w_hat", "x_hat", "error_norm") if getattr(result, k, None) is not None]
    for name in names:
        values = np.asarray(getattr(result, name), dtype=float)
        if not np.all(np.isfinite(values)):
            bad = np.argwhere(~np.isfinite(values.reshape(values.shape[0], -1)))[0, 0]
            raise ArithmeticError(
                f"the simulation diverged: {name} is not finite at t = {float(result.t[bad]):.6g} "
                "(try a smaller --dt or finer grids)"
            )


def _write_run(
    result: Any, *, plant: Plant, out: Path, plot: Path | None, attrs: dict[str, float | None] | None = None
) -> None:
    """Write the results file (and the figure) so that either every file appears or none.

    ``attrs``: the design parameters and predicted rates ``mu_c``, ``mu_o``, ``alpha_c``,
    ``alpha_o`` that apply to the run (None or missing: left out)."""
    from .results import ENGINE, results_dataset, write_atomically

    extra = {k: v for k, v in (attrs or {}).items() if k not in ("mu_c", "mu_o", "alpha_c", "alpha_o")}
    dataset = results_dataset(result, plant=plant, **{k: v for k, v in (attrs or {}).items() if k not in extra})
    dataset.attrs.update({k: v for k, v in extra.items() if v is not None})  # e.g. simulate --delay
    figure: bytes | None = None
    if plot is not None:
        from .plotting import render_simulation

        figure = render_simulation(result, fmt=plot.suffix.lstrip("."), title=plant.name or None)

    def write(tmp: Path) -> None:
        dataset.to_netcdf(tmp, engine=ENGINE)
        if plot is not None and figure is not None:
            data = figure

            def write_figure(tmp_plot: Path) -> None:
                tmp_plot.write_bytes(data)

            # the figure is renamed into place just before the results file
            write_atomically(plot, write_figure)

    write_atomically(out, write)


@dataclass
class _Gains:
    """What a closed-loop or observer mode runs with: the gains and the attributes of the run."""

    k_w: Any = None
    k_x: Any = None
    observer: Any = None  # ObserverGains
    attrs: dict[str, float | None] | None = None
    verifications: list[Any] = field(default_factory=list)  # of designs made here (not of a design file)


def _attr(attrs: Any, key: str) -> float | None:
    value = attrs.get(key)
    return float(value) if value is not None else None


def _read_design_file(path: str) -> Any:
    """The design file of ``--design`` (a missing or unreadable file is bad input)."""
    from .results import read_design

    p = Path(path)
    if not p.is_file():
        raise UsageError("--design", f"{path}: no such file")
    try:
        return read_design(p)
    except Exception as exc:  # noqa: BLE001 - whatever the NetCDF reader raises
        raise UsageError("--design", f"{path}: not a design file ({exc})") from None


def _gains_from_file(args: argparse.Namespace, plant: Plant, *, feedback: bool, observer: bool) -> _Gains:
    """The gains the mode needs from the design file of ``--design``."""
    d = _read_design_file(args.design)
    from .results import plant_text

    stored = d.attrs.get("plant")
    if stored is not None and str(stored) != plant_text(plant):
        sys.stderr.write(
            f"{PROG}: warning: {args.design} was designed for another plant file than {args.plant} "
            "(its stored plant text differs)\n"
        )
    g = _Gains(attrs={})
    m, n = plant.n_minus, plant.n
    if (feedback or observer) and not d.gains:
        sys.stderr.write(
            f"{PROG}: warning: {args.design} is a design file of the older layout (its gains on the common grid "
            "only): the gains are rebuilt from the grid samples and lose their jumps (O(h)); design it again "
            "for the exact gains\n"
        )
    if feedback:
        from .design.export import feedback_gains_from_file

        for name in ("k_w", "k_x"):
            if name not in d.variables:
                raise UsageError("--design", f"{args.design} has no {name} (a design of the state feedback, --mu-c)")
        if d["k_x"].shape[:2] != (m, n):
            raise UsageError("--design", f"{args.design}: k_x is {d['k_x'].shape[0]} x {d['k_x'].shape[1]}, "
                             f"the plant needs n_- x n = {m} x {n} (a design of another plant)")
        try:
            g.k_w, g.k_x = feedback_gains_from_file(d)
        except KeyError as exc:
            raise UsageError("--design", f"{args.design}: the exact gain {exc.args[0]} is missing") from None
        except ValueError as exc:
            raise UsageError("--design", f"{args.design}: {exc}") from None
        if g.k_x.values.shape[1:] != (m, n) or g.k_w.values.shape[1:] != (m, m):
            raise UsageError("--design", f"{args.design}: its exact gains k_w, k_x do not fit the plant "
                             f"(n_- = {m}, n = {n})")
        g.attrs.update(mu_c=_attr(d.attrs, "mu_c"), alpha_c=_attr(d.attrs, "alpha_c"))
    if observer:
        from .design.export import OBSERVER_GAIN_VARIABLES, observer_gains_from_file

        for name in OBSERVER_GAIN_VARIABLES:
            if name not in d.variables:
                raise UsageError("--design", f"{args.design} has no {name} (a design of the observer, --mu-o)")
        if d["L"].shape[:2] != (n, m):
            raise UsageError("--design", f"{args.design}: L is {d['L'].shape[0]} x {d['L'].shape[1]}, "
                             f"the plant needs n x n_- = {n} x {m} (a design of another plant)")
        try:
            g.observer = observer_gains_from_file(d)
        except KeyError as exc:
            raise UsageError("--design", f"{args.design}: the exact gain {exc.args[0]} is missing") from None
        except ValueError as exc:
            raise UsageError("--design", f"{args.design}: {exc}") from None
        if g.observer.L.values.shape[1:] != (n, m) or g.observer.L_w.values.shape[1:] != (m, m):
            raise UsageError("--design", f"{args.design}: its exact gains L_w, L do not fit the plant "
                             f"(n_- = {m}, n = {n})")
        g.attrs.update(mu_o=_attr(d.attrs, "mu_o"), alpha_o=_attr(d.attrs, "alpha_o"))
    return g


def _mode_gains(args: argparse.Namespace, plant: Plant, progress: _Progress) -> _Gains:
    """The gains of the mode: from ``--design``, or designed here with ``--mu-c`` / ``--mu-o``."""
    feedback, observer = _MODE_NEEDS[args.mode]
    if not (feedback or observer):
        return _Gains()
    if args.design is not None:
        return _gains_from_file(args, plant, feedback=feedback, observer=observer)
    missing = [opt for opt, need, value in (("--mu-c", feedback, args.mu_c), ("--mu-o", observer, args.mu_o))
               if need and value is None]
    if missing:
        what = {"state-feedback": "the state feedback needs", "observer": "the observer needs",
                "compensator": "the compensator needs both designs:"}[args.mode]
        wanted = " and ".join(f"{opt} MU" for opt in ("--mu-c", "--mu-o")
                              if (opt == "--mu-c" and feedback) or (opt == "--mu-o" and observer))
        raise UsageError(missing[0], f"{what} --design DESIGN.nc or {wanted}")
    _require_design_memory("--n", plant, n_grid=args.n, loops=int(feedback) + int(observer))
    g = _Gains(attrs={})
    if feedback:
        progress.stage("designing the state feedback")
        # the very design a design file holds (``_state_feedback_design``: inverse_hyperbolic, and for a plant
        # out of the paper's form the gains mapped back to the plant file's order and coordinates)
        tr = plant_transform_of(plant)
        design = _designed("--mu-c", args.mu_c, args.n, lambda: _state_feedback_design(plant, tr, args))
        g.k_w, g.k_x = design.k_w, design.k_x
        g.attrs.update(mu_c=float(args.mu_c), alpha_c=float(design.alpha_c))
        g.verifications.append(design.verification)
    if observer:
        progress.stage("designing the observer")
        tr = plant_transform_of(plant)
        obs = _designed("--mu-o", args.mu_o, args.n, lambda: _observer_design(plant, tr, args))
        g.observer = obs.gains
        g.attrs.update(mu_o=float(obs.mu_o), alpha_o=float(obs.alpha_o))
        g.verifications.append(obs.verification)
    progress.stage("simulating")
    return g


def _refuse_options_of_other_modes(args: argparse.Namespace) -> None:
    """Options that do not apply to the mode are bad input, not silently ignored."""
    feedback, observer = _MODE_NEEDS[args.mode]
    if args.input and feedback:
        setter = "the compensator" if observer else "the state feedback"
        raise UsageError("--input", f"is for the modes open-loop and observer; in mode {args.mode} {setter} sets u")
    if args.design is not None and not (feedback or observer):
        raise UsageError("--design", f"mode {args.mode} uses no design")
    if args.mu_c is not None and not feedback:
        raise UsageError("--mu-c", f"mode {args.mode} uses no state feedback (the modes state-feedback, compensator do)")
    if args.mu_o is not None and not observer:
        raise UsageError("--mu-o", f"mode {args.mode} uses no observer (the modes observer, compensator do)")
    if args.design is not None and (args.mu_c is not None or args.mu_o is not None):
        raise UsageError("--design", "give either --design DESIGN.nc or --mu-c/--mu-o, not both")
    if args.scheme not in (None, "fd"):
        if observer:
            raise UsageError("--scheme", f"mode {args.mode} is simulated by the scheme fd only (--scheme "
                             f"{args.scheme} is for the modes open-loop and state-feedback)")
        if args.mode == "state-feedback" and (args.delay is not None or args.keep_reflection is not None):
            raise UsageError("--scheme", f"--delay/--keep-reflection are simulated by the scheme fd only, not {args.scheme}")


def _require_form(mode: str, plant: Plant, *, path: str) -> None:
    """Refuse a plant outside the form ``mode`` needs: a PlantError naming the plant file, the mode
    and the failing conditions (Definition 1, Definition 2, Assumption 3)."""
    from .design.state_feedback import require_strict_feedback
    from .simulate.observer import require_compensator_form, require_strict_feedforward

    check = {
        "state-feedback": require_strict_feedback,
        "observer": require_strict_feedforward,
        "compensator": require_compensator_form,
    }.get(mode)
    if check is None:
        return
    try:
        check(plant)
    except PlantError as exc:
        raise PlantError(f"{path}: --mode {mode}: {exc}", key=exc.key) from None


@dataclass(frozen=True)
class _OrderedInput:
    """u of the plant file's order as the input of ``tr.ordered``: its component k is u_{minus[k]}."""

    u: Any
    minus: np.ndarray

    def __call__(self, t: float | np.ndarray) -> np.ndarray:
        return np.asarray(self.u(t))[self.minus]


def _pick(a: Any, rows: np.ndarray, cols: np.ndarray) -> Any:
    """a[..., rows, :][..., :, cols] (None stays None)."""
    return None if a is None else np.asarray(a)[..., rows, :][..., :, cols]


def _ordered_gains(g: _Gains, tr: Any) -> _Gains:
    """Gains of the plant file's order (a design file, ``_state_feedback_design``) as gains of
    ``tr.ordered`` (new entry (i, j) = old (rows[i], cols[j]); a pure relabelling, no scaling)."""
    from dataclasses import replace

    from .simulate.feedback import GainFunction
    from .simulate.observer import ObserverGains

    p = tr.permutation

    def gain(k: Any, rows: np.ndarray, cols: np.ndarray) -> Any:
        return GainFunction(zeta=k.zeta, values=_pick(k.values, rows, cols), singular=_pick(k.singular, rows, cols),
                            singular_points=tuple((b, _pick(c, rows, cols)) for b, c in k.singular_points))

    out = replace(g)
    if g.k_w is not None:
        out.k_w, out.k_x = gain(g.k_w, p.minus, p.w), gain(g.k_x, p.minus, p.x)
    if g.observer is not None:
        o = g.observer
        out.observer = ObserverGains(
            L_w=gain(o.L_w, p.w, p.minus), L_0=_pick(o.L_0, p.w, p.minus), L_1=_pick(o.L_1, p.w, p.minus),
            L=gain(o.L, p.x, p.minus), L_singular=_pick(o.L_singular, p.x, p.minus),
            L_singular_points=tuple((b, _pick(c, p.x, p.minus)) for b, c in o.L_singular_points))
    return out


def _user_order_result(result: Any, tr: Any) -> Any:
    """A simulation of ``tr.ordered`` in the plant file's order: the rows of w, w_hat (by theta), of
    x, x_hat (by lambda) and of u, y (the plant file's x_-: its entries with lambda > 0 as listed)."""
    from dataclasses import replace

    p = tr.permutation
    iw, ix, im = np.argsort(p.w), np.argsort(p.x), np.argsort(p.minus)

    def rows(a: Any, idx: np.ndarray) -> Any:
        return None if a is None else np.asarray(a)[:, idx]

    return replace(result, w=rows(result.w, iw), x=rows(result.x, ix), u=rows(result.u, im), y=rows(result.y, im),
                   w_hat=rows(result.w_hat, iw), x_hat=rows(result.x_hat, ix))


def _simulate(args: argparse.Namespace, out: TextIO) -> int:
    if args.mode not in MODES:  # pragma: no cover - argparse enforces the choices
        raise UsageError("--mode", f"unknown mode {args.mode!r}")
    _validate_simulate_options(args)
    _refuse_options_of_other_modes(args)
    from .cli_robustness import validate_delay_options

    validate_delay_options(args)
    user_plant = load_plant_args(args)
    # a plant out of the paper's form (issue 12): its forms are those of its paper-form plant; the
    # simulator runs the plant itself with its states relabelled to the paper's order (tr.ordered: Phi
    # and a_ii kept, x_- first), and the results are put back into the plant file's order
    tr = plant_transform_of(user_plant)
    _require_form(args.mode, user_plant if tr is None else tr.paper, path=str(args.plant))
    plant = user_plant if tr is None else tr.ordered
    from . import simulate as sim
    from .simulate.loop import time_step

    options = _simulation_options(args)
    if options.scheme == "characteristics":  # the blocks the scheme does not discretise: bad input
        from .simulate.characteristics import require_supported

        try:
            require_supported(plant, closed_loop=args.mode == "state-feedback")
        except NotImplementedError as exc:
            raise UsageError("--scheme", f"{args.plant}: {exc}") from None
    u = parse_inputs(args.input, n_minus=plant.n_minus, t_end=args.t_end, dt=time_step(plant, options),
                     n_out=options.n_out)
    if tr is not None:
        u = _OrderedInput(u, tr.permutation.minus)  # type: ignore[assignment]
    if args.mode in ("open-loop", "observer"):  # the plant runs open loop (u from --input)
        from .spectrum import high_frequency_analysis

        hf = high_frequency_analysis(plant if tr is None else tr.paper)
        if hf.unbounded:
            sys.stderr.write(
                f"{PROG}: warning: {args.plant}: the open loop is not exponentially bounded: {hf.reason}; a "
                f"simulation of it (mode {args.mode}) depends on the grids (compare finer --n-w/--n-x) and the "
                "results file records open_loop_bounded = 0\n"
            )
    started = time.perf_counter()
    with _Progress(f"simulate ({args.mode})") as progress:
        g = _mode_gains(args, user_plant, progress)
        if tr is not None:
            g = _ordered_gains(g, tr)
        if args.delay is not None or args.keep_reflection is not None:
            from .cli_robustness import simulate_perturbed

            result = simulate_perturbed(args, plant, g, u, options, progress)
        elif args.mode == "state-feedback":
            result = sim.simulate_state_feedback(
                plant, k_w=g.k_w, k_x=g.k_x, t_end=args.t_end, options=options, progress=progress
            )
        elif args.mode == "observer":
            result = sim.simulate_observer(
                plant, gains=g.observer, t_end=args.t_end, options=options, u=u, progress=progress
            )
        elif args.mode == "compensator":
            result = sim.simulate_compensator(
                plant, gains=g.observer, k_w=g.k_w, k_x=g.k_x, t_end=args.t_end, options=options, progress=progress
            )
        else:
            result = sim.simulate_open_loop(plant, t_end=args.t_end, u=u, options=options, progress=progress)
        progress(1.0)
        _check_finite(result)
        if tr is not None:
            result = _user_order_result(result, tr)
        progress.stage("writing")
        plot = Path(args.plot) if args.plot is not None else None
        _write_run(result, plant=user_plant, out=Path(args.out), plot=plot, attrs=g.attrs)
    elapsed = time.perf_counter() - started
    norm = np.asarray(result.norm, dtype=float)
    written = f"{args.out}" + (f" and {args.plot}" if args.plot is not None else "")
    error = ""
    if getattr(result, "error_norm", None) is not None:
        e = np.asarray(result.error_norm, dtype=float)
        error = f", estimation error {e[0]:.4g} -> {e[-1]:.4g}"
    rates = "".join(
        f", {k} = {v:.4f}" for k, v in (g.attrs or {}).items() if k.startswith("alpha") and v is not None
    )
    out.write(
        f"simulated {args.mode} to t = {args.t_end:g} ({len(result.t)} time points, {elapsed:.1f} s): "
        f"norm {norm[0]:.4g} -> {norm[-1]:.4g}{error}{rates}; wrote {written}\n"
    )
    for v in g.verifications:
        out.write(v.summary() + "\n")
    return _verification_status(g.verifications, written=written)


def _verification_status(verifications: Sequence[Any], *, written: str) -> int:
    """EXIT_VERIFICATION (with the failure named on stderr) where a design failed its spectrum
    check (``design/verification.py``); the output was written all the same, to be inspected."""
    failed = [v for v in verifications if v is not None and not v.passed]
    for v in failed:
        what = {"controller": "the state feedback", "observer": "the observer"}[v.loop]
        lead = f"{v.rightmost[0].real:.6g}{v.rightmost[0].imag:+.3g}j" if v.rightmost.size else "none found"
        finer = (f"; a design on a finer kernel grid may pass (--n {2 * v.kernel_grid}: a right design's error "
                 f"falls with N, a wrong or ill-conditioned one's does not, docs/verification.md)"
                 if getattr(v, "kernel_grid", None) else "")
        _error(f"{what} failed its verification: rightmost eigenvalue {lead} against the target {v.target[0]:.6g} "
               f"(relative error {v.relative_error:.2e} > tolerance {v.tolerance:.0e}); {written} was written "
               f"for inspection{finer}", sys.stderr)
    return EXIT_VERIFICATION if failed else EXIT_OK


# --------------------------------------------------------------------------------- design
def _require_design_memory(option: str, plant: Plant, *, n_grid: int, loops: int) -> None:
    """Refuse a kernel grid whose design would not fit into the memory available now
    (``resources.py``: the estimate, the sources of the available memory), saying what it needs."""
    from .resources import BYTES_PER_POINT, FIXED_BYTES, available_memory, design_memory_bytes, format_bytes

    need = design_memory_bytes(n_minus=plant.n_minus, n=plant.n, n_grid=n_grid, loops=loops)
    budget = available_memory()
    if need <= budget.bytes:
        return
    entries = (plant.n_minus + plant.n) ** 2
    room = max(budget.bytes - FIXED_BYTES, 0) / (loops * BYTES_PER_POINT * entries)
    largest = max(int(math.isqrt(int(room))) - 1, 0)
    raise UsageError(
        option,
        f"{n_grid} cells would need about {format_bytes(need)} of memory for the kernels of this plant "
        f"(n_- = {plant.n_minus}, n = {plant.n}, {'both designs' if loops > 1 else 'one design'}), and "
        f"{format_bytes(budget.bytes)} are available ({budget.source}); the largest that fits is about {largest}",
    )


def _designed(option: str, mu: float, n_grid: int, run: Callable[[], Any]) -> Any:
    """Run a design with floating-point overflow and invalid operations raising: a design parameter
    whose kernels or gains are not finite is bad input naming ``option`` (for example --mu-c 1e308,
    kernels growing like exp(sqrt(mu_c / theta))); a kernel solver that does not converge is named
    with the remedies (exit status 1)."""
    from .kernels._base import ConvergenceError

    def refuse(detail: str) -> UsageError:
        return UsageError(
            option,
            f"{mu:g} gives kernels or gains that are not finite in double precision ({detail}); "
            f"the kernels grow like exp(sqrt(|mu| / theta)): choose a smaller |mu|",
        )

    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            return run()
    except (FloatingPointError, OverflowError) as exc:
        raise refuse(str(exc) or "overflow") from None
    except ValueError as exc:
        text = str(exc)
        if re.search(r"\b(finite|nans?|infs?|infinity)\b", text, flags=re.IGNORECASE):
            raise refuse(text) from None
        raise
    except ConvergenceError as exc:
        raise ConvergenceError(
            f"{exc} ({option.lstrip('-').replace('-', '_')} = {mu:g} on --n {n_grid} cells: a finer --n or a "
            "smaller |mu| may converge)"
        ) from None


#: the attribute ``plant_transform`` (not ``coordinates``: a CF name netCDF readers decode) of a design file of a plant out of the paper's form (issue 12)
TRANSFORMED_COORDINATES = (
    "paper form (transformed): see docs/methods-transform.md; the kernels are those of the paper-form plant "
    "(states in the paper's order, Phi and a_ii scaled away); the gains k_w, k_x, L_w, L_0, L_1, L act on the "
    "plant file's w, x in its order"
)


def _state_feedback_design(plant: Plant, tr: Any, args: argparse.Namespace) -> Any:
    """The state feedback of ``design`` and ``simulate --mu-c``: on the plant itself, or (``tr`` not
    None) on its paper-form plant with k_w, k_x mapped back to the plant file's order and coordinates
    and the verification on the plant (``design_state_feedback_any``)."""
    from .design.state_feedback import design_state_feedback

    # inverse_hyperbolic: the abscissae of k_x include the jumps of every row of ^-K(1, .) (the very
    # design a design file holds and simulate --mu-c runs)
    if tr is None:
        return design_state_feedback(plant, mu_c=args.mu_c, n=args.n, inverse_hyperbolic=True)
    from dataclasses import replace

    from .plant_transform import design_state_feedback_any

    d = design_state_feedback_any(plant, mu_c=args.mu_c, n=args.n, inverse_hyperbolic=True)
    # the kernels stay those of the paper-form plant; the gains and the verification are the user's
    return replace(d.design, k_w=d.k_w, k_x=d.k_x, verification=d.verification)


def _observer_design(plant: Plant, tr: Any, args: argparse.Namespace) -> Any:
    """The observer of ``design`` and ``simulate --mu-o`` (as :func:`_state_feedback_design`)."""
    from .design.observer import design_observer

    if tr is None:
        return design_observer(plant, mu_o=args.mu_o, n=args.n)
    from dataclasses import replace

    from .plant_transform import design_observer_any

    d = design_observer_any(plant, mu_o=args.mu_o, n=args.n)
    return replace(d.design, gains=d.gains, verification=d.verification)


def _design(args: argparse.Namespace, out: TextIO) -> int:
    if args.mu_c is None and args.mu_o is None:
        raise UsageError("--mu-c/--mu-o", "give --mu-c MU (the state feedback), --mu-o MU (the observer) or both")
    if args.n < 20:
        raise UsageError("--n", f"must be at least 20, got {args.n}")
    for option, value in (("--mu-c", args.mu_c), ("--mu-o", args.mu_o)):
        if value is not None and not math.isfinite(value):
            raise UsageError(option, f"must be a finite number, is {value!r}")
    target = Path(args.out)
    if target.exists() and target.is_dir():
        raise UsageError("--out", f"{target} is a directory")
    if Path(args.plant).resolve() == target.resolve():
        raise UsageError("--out", "would overwrite the plant file")
    plant = load_plant_args(args)
    # a plant out of the paper's form is designed on its paper-form plant (issue 12): the forms are
    # those of that plant, the gains written are mapped back to the plant file's order and coordinates
    tr = plant_transform_of(plant)
    form_plant = plant if tr is None else tr.paper
    # refuse a plant outside the forms first (before any lengthy work), naming the condition
    if args.mu_c is not None:
        from .design.state_feedback import require_strict_feedback

        require_strict_feedback(form_plant)
        if tr is not None:
            tr.require_designable(loop="controller")
    if args.mu_o is not None:
        from .design.observer import require_strict_feedforward

        require_strict_feedforward(form_plant)
        if tr is not None:
            tr.require_designable(loop="observer")
    _require_design_memory("--n", plant, n_grid=args.n, loops=(args.mu_c is not None) + (args.mu_o is not None))
    from .results import plant_text, write_design

    variables: dict[str, Any] = {}
    gains: dict[str, Any] = {}  # the exact gains (design layout 2)
    attrs: dict[str, Any] = {"mode": "design"}
    grid: np.ndarray | None = None
    facts_design: dict[str, Any] = {"mu_c": None, "alpha_c": None, "mu_o": None, "alpha_o": None}
    summary: list[str] = []
    verifications: dict[str, Any] = {"controller": None, "observer": None}
    with _Progress("design", fractions=False) as progress:
        if args.mu_c is not None:
            from .design.export import state_feedback_gains, state_feedback_variables

            progress.stage("state feedback: (app:k1), (Ke:fs), (app:k2), gains")
            design = _designed("--mu-c", args.mu_c, args.n, lambda: _state_feedback_design(plant, tr, args))
            kernels = design.kernels
            variables.update(state_feedback_variables(design))
            gains.update(state_feedback_gains(design))
            grid = kernels.grid
            facts_design.update(mu_c=float(kernels.mu_c), alpha_c=float(kernels.alpha_c))
            verifications["controller"] = design.verification
            summary.append(
                f"mu_c = {kernels.mu_c:g}, predicted decay rate alpha_c = {kernels.alpha_c:.4f} "
                f"(mu_max = {kernels.mu_max:.4f})"
            )
        if args.mu_o is not None:
            from .design.export import observer_gains, observer_variables

            progress.stage("observer: (app:k1o), (Ke:fso), (app:k2o), gains")
            obs = _designed("--mu-o", args.mu_o, args.n, lambda: _observer_design(plant, tr, args))
            variables.update(observer_variables(obs))
            gains.update(observer_gains(obs.gains))  # type: ignore[arg-type]
            z = np.asarray(obs.kernels.grid, dtype=float)
            if grid is not None and not np.array_equal(z, grid):  # pragma: no cover - both are linspace(0, 1, n + 1)
                raise RuntimeError("the state feedback and the observer were designed on different grids")
            grid = z
            facts_design.update(mu_o=float(obs.mu_o), alpha_o=float(obs.alpha_o))
            verifications["observer"] = obs.verification
            summary.append(
                f"mu_o = {obs.mu_o:g}, predicted decay rate alpha_o = {obs.alpha_o:.4f} "
                f"(mu_max = {obs.kernels.mu_max:.4f})"
            )
        progress.stage("open-loop facts")
        facts = check_facts(plant)
        progress.stage("writing")
        attrs.update({k: v for k, v in facts_design.items() if v is not None})
        attrs["plant"] = plant_text(plant)
        if tr is not None:
            attrs["plant_transform"] = TRANSFORMED_COORDINATES
        assert grid is not None
        if args.format == "mat":
            from .design.export import mat_contents
            from .results import Design, write_mat

            attrs.setdefault("version", __version__)
            write_mat(target, mat_contents(Design(z=grid, variables=variables, attrs=attrs, gains=gains)))
        else:
            write_design(target, z=grid, variables=variables, attrs=attrs, gains=gains)
    facts.update(facts_design)
    facts["verification"] = {k: (v.as_json() if v is not None else None) for k, v in verifications.items()}
    if args.json:
        out.write(json.dumps(facts, allow_nan=False) + "\n")
    else:
        out.write(f"designed {args.plant}: " + "; ".join(summary) + f"; wrote {args.out}\n")
        if args.mu_c is not None:
            out.write(f"delay robustness: {facts['delay_robustness']}\n")
        for v in verifications.values():
            if v is not None:
                out.write(v.summary() + "\n")
    return _verification_status(list(verifications.values()), written=str(args.out))


# --------------------------------------------------------------------------------- export
def _export(args: argparse.Namespace, out: TextIO) -> int:
    from .design.export import mat_contents
    from .results import read_design, write_mat

    source, target = Path(args.design), Path(args.mat)
    if not source.is_file():
        raise UsageError("DESIGN.nc", f"{source}: no such file")
    if target.exists() and target.is_dir():
        raise UsageError("--mat", f"{target} is a directory")
    if target.resolve() == source.resolve():
        raise UsageError("--mat", "would overwrite the design file")
    try:
        design = read_design(source)
    except Exception:  # noqa: BLE001 - whatever the NetCDF reader raises
        raise UsageError("DESIGN.nc", f"{source}: not a design file (NetCDF written by `backstepping design`)") from None
    try:
        contents = mat_contents(design)
    except ValueError as exc:
        raise UsageError("DESIGN.nc", f"{source}: cannot be exported: {exc}") from None
    write_mat(target, contents)
    out.write(f"wrote {target} (gains {', '.join(design.gains)}) from {source}\n")
    return EXIT_OK


# ---------------------------------------------------------------------------------- paper
def _paper(args: argparse.Namespace, out: TextIO) -> int:
    from .paper import run_paper

    started = time.perf_counter()
    with _Progress("paper", fractions=False, delay=0.0) as progress:
        res = run_paper(Path(args.out), progress=progress.stage)
    out.write("\n".join(res.lines) + "\n")
    out.write(f"wrote {args.out}/ in {time.perf_counter() - started:.1f} s\n")
    return _verification_status(list(res.verifications.values()), written=f"{args.out}/")


# --------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = _ArgumentParser(
        prog=PROG,
        description="Backstepping control of coupled hyperbolic-parabolic PDE-PDE systems.",
        epilog="Exit status: 0 done, 2 bad input, 3 a design that fails its own verification (written), 1 anything else.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_ArgumentParser)
    sub.required = True

    check = sub.add_parser(
        "check",
        help="load and validate a plant; print its sizes, forms, transport times and open-loop growth rate",
        description="Load and validate a plant file; print n_-, n_+, which forms it is in (Definition 1, "
        "Definition 2, Assumption 3), the transport times D_-, D_+, D and the growth rate of the open loop.",
    )
    check.add_argument("plant", metavar="PLANT.toml", help="the plant file")
    check.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    check.set_defaults(handler=_check)

    simulate = sub.add_parser(
        "simulate",
        help="simulate a plant and write the results file",
        description="Simulate the plant and write the results file (NetCDF).",
    )
    simulate.add_argument("plant", metavar="PLANT.toml", help="the plant file")
    simulate.add_argument(
        "--mode",
        required=True,
        choices=MODES,
        help="open-loop (u from --input), state-feedback (sff1), (sfb2), observer (open loop with the observer "
        "(obs) on y and u; strict feedforward form) or compensator (the state feedback on the estimates; "
        "Assumption 3)",
    )
    simulate.add_argument("--t-end", required=True, type=float, metavar="T", help="final time")
    simulate.add_argument("--out", required=True, metavar="RUN.nc", help="the results file to write")
    simulate.add_argument(
        "--input",
        action="append",
        metavar="EXPR",
        help="open-loop input: an expression in t for every component of u, or the option repeated "
        "once per component (n_- times); default 0",
    )
    simulate.add_argument("--plot", metavar="FIG.png", help="also write a figure of the run")
    simulate.add_argument("--n-w", type=int, metavar="N", help="elements of the parabolic grid")
    simulate.add_argument("--n-x", type=int, metavar="N", help="cells of the hyperbolic grid")
    simulate.add_argument("--dt", type=float, metavar="DT", help="time step")
    simulate.add_argument("--n-out", type=int, metavar="N", help="number of stored time points")
    simulate.add_argument(
        "--scheme", choices=("fd", "characteristics"),
        help="fd (default: upwind FD + SDIRK2) or characteristics (exact transport along the characteristics + "
        "BDF2; modes open-loop, state-feedback; --dt sets its hyperbolic resolution, --n-x only the output grid "
        "of x; docs/simulation-numerics.md)",
    )
    from .cli_robustness import add_delay_arguments, add_robustness_parser

    add_delay_arguments(simulate)
    simulate.add_argument(
        "--design",
        metavar="DESIGN.nc",
        help="gains from a design file (modes state-feedback, observer, compensator; the compensator needs "
        "a file with both designs)",
    )
    simulate.add_argument(
        "--mu-c", type=float, metavar="MU", help="design the state feedback here with this mu_c (modes state-feedback, compensator)"
    )
    simulate.add_argument(
        "--mu-o", type=float, metavar="MU", help="design the observer here with this mu_o (modes observer, compensator)"
    )
    simulate.add_argument(
        "--n", type=int, default=200, metavar="N",
        help="cells of the kernel grids of a design made here with --mu-c/--mu-o (default 200)",
    )
    simulate.set_defaults(handler=_simulate)

    design = sub.add_parser(
        "design",
        help="compute the kernels and gains of the state feedback and/or the observer and write the design file",
        description="Compute every kernel and gain of the state feedback (--mu-c) and of the observer (--mu-o), "
        "one or both; print the predicted decay rates alpha_c, alpha_o of Theorems 1 and 2.",
    )
    design.add_argument("plant", metavar="PLANT.toml", help="the plant file")
    design.add_argument("--mu-c", type=float, metavar="MU", help="the controller design parameter mu_c (Theorem 1)")
    design.add_argument("--mu-o", type=float, metavar="MU", help="the observer design parameter mu_o (Theorem 2)")
    design.add_argument("--out", required=True, metavar="DESIGN.nc", help="the design file to write")
    design.add_argument("--n", type=int, default=200, metavar="N", help="cells of the kernel grids (default 200)")
    design.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    design.add_argument(
        "--format", choices=("netcdf", "mat"), default="netcdf",
        help="netcdf: the design file (default); mat: a MATLAB file of the gains, their abscissae and singular "
        "terms, alpha_c/alpha_o and the plant text (docs/design-file.md)",
    )
    design.set_defaults(handler=_design)

    paper = sub.add_parser(
        "paper",
        help="design and simulate the examples of Section VI; write figures and a report",
        description="The main job: designs and simulates the examples of Section VI of the paper and writes "
        "its figures and a short report of the figures' numbers into DIR.",
    )
    paper.add_argument("--out", default="paper-results", metavar="DIR", help="output folder (default paper-results/)")
    paper.set_defaults(handler=_paper)
    add_robustness_parser(sub)
    from .cli_sweep import add_sweep_parser

    add_sweep_parser(sub)

    export = sub.add_parser(
        "export",
        help="write a design file's gains as a MATLAB file",
        description="Write the exact gains of a design file (their abscissae, values and singular terms), "
        "L_0, L_1, alpha_c/alpha_o, mu_c/mu_o and the plant text as a MATLAB file (docs/design-file.md).",
    )
    export.add_argument("design", metavar="DESIGN.nc", help="a design file written by `backstepping design`")
    export.add_argument("--mat", required=True, metavar="OUT.mat", help="the MATLAB file to write")
    export.set_defaults(handler=_export)

    for command in sub.choices.values():  # every command: --quiet
        if "--quiet" not in command._option_string_actions:
            command.add_argument("--quiet", action="store_true", help="no progress output on stderr")
        if "plant" in {a.dest for a in command._actions} and "--set" not in command._option_string_actions:
            command.add_argument(  # every command that reads a plant file (docs/parameters.md)
                "--set", action="append", metavar="NAME=VALUE",
                help="override a value of the plant file's [parameters] (repeatable)")
    return parser


def _error(message: str, err: TextIO) -> None:
    err.write(f"{PROG}: error: {message}\n")


def _join_expression_values(argv: Sequence[str], options: frozenset[str]) -> list[str]:
    """``--input -exp(-t)`` as ``--input=-exp(-t)``: argparse would take an expression that
    starts with ``-`` for an option (it accepts only negative numbers there)."""
    args = list(argv)
    out: list[str] = []
    k = 0
    while k < len(args):
        arg = args[k]
        if arg in _EXPRESSION_OPTIONS and k + 1 < len(args):
            value = args[k + 1]
            if value.startswith("-") and value != "--" and value.split("=", 1)[0] not in options:
                out.append(f"{arg}={value}")
                k += 2
                continue
        out.append(arg)
        k += 1
    return out


#: Options whose value is an expression (which may start with a minus sign).
_EXPRESSION_OPTIONS = frozenset({"--input"})


def _option_strings(parser: argparse.ArgumentParser) -> frozenset[str]:
    names: set[str] = set()
    for action in parser._actions:
        names.update(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                names |= _option_strings(sub)
    return frozenset(names)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    out, err = sys.stdout, sys.stderr
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(_join_expression_values(argv, _option_strings(parser)))
    except UsageError as exc:
        _error(str(exc), err)
        return EXIT_BAD_INPUT
    except SystemExit as exc:  # --help, --version
        return int(exc.code) if isinstance(exc.code, int) else EXIT_OK
    handler: Callable[[argparse.Namespace, TextIO], int] = args.handler
    quiet = _QUIET.set(bool(getattr(args, "quiet", False)))
    try:
        return handler(args, out)
    except (UsageError, PlantError, ExpressionError) as exc:
        # PlantFileError is a PlantError; its message already names the file and the key
        _error(str(exc), err)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        _error("interrupted", err)
        return EXIT_FAILURE
    except Exception as exc:  # noqa: BLE001 - the contract: 1 for anything else
        _error(_describe_failure(exc), err)
        return EXIT_FAILURE
    finally:
        _QUIET.reset(quiet)


def _describe_failure(exc: BaseException) -> str:
    """The message of an unexpected failure (exit status 1), without the exception's class name."""
    from .kernels._base import ConvergenceError

    text = str(exc).strip()
    if isinstance(exc, MemoryError):
        return f"out of memory{': ' + text if text else ''}"
    if isinstance(exc, ConvergenceError):
        return f"a kernel solver did not converge: {text}"
    if isinstance(exc, KeyError):
        return f"missing entry {text}: an internal failure, please report it with the command line"
    return text or "an internal failure without a message: please report it with the command line"


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
