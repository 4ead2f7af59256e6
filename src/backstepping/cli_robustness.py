"""``backstepping robustness PLANT.toml (--design D.nc | --mu-c MU) [--json] [--plot FIG]``: the
delay margin, gain margin and mismatch sensitivities of the state-feedback loop
(:mod:`backstepping.robustness`, ``docs/robustness.md``).  A thin layer, registered by
:func:`add_robustness_parser` in :func:`backstepping.cli.build_parser`."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, TextIO

import numpy as np

__all__ = ["add_robustness_parser", "robustness_facts"]


def add_robustness_parser(sub: Any) -> None:
    """Add the ``robustness`` subcommand to the subparsers ``sub``."""
    p = sub.add_parser(
        "robustness",
        help="delay margin, gain margin and model-mismatch sensitivity of the state-feedback loop",
        description="Delay margin (the largest delta for which the loop with u(t - delta) is exponentially "
        "stable, or 0 and why), gain margin (the scalings 1 + eps of u that keep the loop stable) and the change of "
        "the rightmost real part of the closed-loop spectrum under a relative mismatch of each plant coefficient.",
    )
    p.add_argument("plant", metavar="PLANT.toml", help="the plant file")
    p.add_argument("--design", metavar="DESIGN.nc", help="the gains from a design file (state feedback)")
    p.add_argument("--mu-c", type=float, metavar="MU", help="design the state feedback here with this mu_c")
    p.add_argument("--n", type=int, default=200, metavar="N", help="cells of the kernel grids of a design made here")
    p.add_argument(
        "--keep-reflection", type=float, default=0.0, metavar="KAPPA",
        help="the delay-robust option: the controller cancels only (1 - KAPPA) of the reflection Q_- x_+(1) "
        "(default 0: the paper's design)",
    )
    p.add_argument("--mismatch", type=float, default=0.05, metavar="R",
                   help="relative mismatch of each coefficient (default 0.05)")
    p.add_argument("--n-x", type=int, default=256, metavar="N", help="cells of the hyperbolic grid of the analysis")
    p.add_argument("--n-w", type=int, default=32, metavar="N", help="elements of the parabolic grid of the analysis")
    p.add_argument("--plot", metavar="FIG.png", help="also draw the rightmost real part against the delay")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    p.set_defaults(handler=_robustness)


def _validate(args: argparse.Namespace) -> None:
    from .cli import UsageError

    if (args.design is None) == (args.mu_c is None):
        raise UsageError("--design/--mu-c", "give either --design DESIGN.nc or --mu-c MU (one of them)")
    for option, value in (("--mu-c", args.mu_c), ("--keep-reflection", args.keep_reflection),
                          ("--mismatch", args.mismatch)):
        if value is not None and not math.isfinite(value):
            raise UsageError(option, f"must be a finite number, is {value!r}")
    if args.mismatch == 0.0 or abs(args.mismatch) >= 1.0:
        raise UsageError("--mismatch", f"must be nonzero and of modulus below 1, is {args.mismatch!r}")
    if args.n < 20:
        raise UsageError("--n", f"must be at least 20, is {args.n}")
    if args.n_x < 16:
        raise UsageError("--n-x", f"must be at least 16, is {args.n_x}")
    if args.n_w < 8:
        raise UsageError("--n-w", f"must be at least 8, is {args.n_w}")
    if args.plot is not None:
        from .plotting import supported_formats

        plot = Path(args.plot)
        if plot.suffix.lstrip(".").lower() not in supported_formats():
            raise UsageError("--plot", f"{plot}: cannot write figures of type {plot.suffix or '(no suffix)'!r} "
                                       f"(supported: {', '.join(sorted(supported_formats()))})")
        if plot.exists() and plot.is_dir():
            raise UsageError("--plot", f"{plot} is a directory")
        if plot.resolve() == Path(args.plant).resolve():
            raise UsageError("--plot", "would overwrite the plant file")


def _gains(args: argparse.Namespace, plant: Any, progress: Any) -> tuple[Any, Any, float | None]:
    """k_w, k_x and alpha_c: from ``--design`` (as ``simulate --design`` reads them) or designed here."""
    from .design.state_feedback import require_strict_feedback

    if args.design is not None:
        from .cli import _gains_from_file

        g = _gains_from_file(args, plant, feedback=True, observer=False)
        alpha = (g.attrs or {}).get("alpha_c")
        return g.k_w, g.k_x, float(alpha) if alpha is not None else None
    require_strict_feedback(plant)
    from .design.state_feedback import design_state_feedback

    progress.stage("designing the state feedback")
    design = design_state_feedback(plant, mu_c=args.mu_c, n=args.n, verify=False)
    return design.k_w, design.k_x, float(design.alpha_c)


def robustness_facts(report: Any) -> dict[str, Any]:
    """The JSON object of ``robustness --json``."""
    return report.as_json()


def _fmt(v: float | None, spec: str = ".4g") -> str:
    if v is None:
        return "none"
    if not math.isfinite(v):
        return "inf" if v > 0 else "-inf"
    return format(v, spec)


def _human(path: str, facts: dict[str, Any], report: Any) -> str:
    lo, hi = facts["gain_margin"]
    kappa = facts["reflection_kept"]
    design = "the paper's design (full cancellation of Q_- x_+(1))" if kappa == 0 else (
        f"the delay-robust option: {kappa:g} of the reflection Q_- x_+(1) kept")
    lines = [
        f"robustness of the state feedback of {path}: {design}",
        f"  delay margin: {_fmt(report.delay.margin, '.5g')}  ({facts['delay_margin_reason']})",
        f"  gain margin: g = 1 + eps in ({_fmt(lo if lo is not None else -math.inf, '.5g')}, "
        f"{_fmt(hi if hi is not None else math.inf, '.5g')})  ({facts['gain_margin_reason']})",
        f"  rightmost real part of the loop: {_fmt(facts['rightmost_real_part'])}"
        + (f" (alpha_c = {_fmt(facts['alpha_c'])})" if facts["alpha_c"] is not None else ""),
    ]
    if kappa != 0:
        lines.append(f"  decay rate given up by the kept reflection: {_fmt(facts['decay_rate_price'])} "
                     f"(full cancellation: {_fmt(facts['rightmost_real_part_full_cancellation'])})")
    lines.append(f"  change of the rightmost real part under a {100 * facts['sensitivity_mismatch']:g} % mismatch:")
    for k, v in report.sensitivity.change.items():
        why = report.sensitivity.reasons.get(k)
        lines.append(f"    {k:8s} {_fmt(v, '+.4g')}" + (f"  ({why})" if why else ""))
    lines.append(f"  {facts['compensator']}")
    lines.append(f"  plant: {facts['delay_robustness']}")
    return "\n".join(lines)


#: the plant-file key of each reason ``Plant.paper_form_failures`` gives
_FAILURE_KEYS = (("Phi", "parabolic.Phi"), ("hyperbolic.A", "hyperbolic.A"), ("theta", "parabolic.theta"),
                 ("lambda", "hyperbolic.lambda"))


def _refuse_out_of_paper_form(args: argparse.Namespace, plant: Any) -> None:
    """robustness perturbs the plant's own coefficients and discretises it as the paper states it
    (Phi = 0, a_ii = 0, states in the paper's order): a plant out of that form (issue 12) is refused,
    naming the key, rather than analysed in the wrong coordinates."""
    from .plant import PlantError

    fails = plant.paper_form_failures()
    if not fails:
        return
    key = next((k for word, k in _FAILURE_KEYS if any(word in f for f in fails)), "parabolic.Phi")
    raise PlantError(
        f"{args.plant}: {key}: robustness needs a plant in the paper's form (Phi = 0, a_ii = 0, theta decreasing, "
        f"lambda > 0 decreasing then lambda < 0 decreasing); this plant has: {'; '.join(fails)}. check, design and "
        "simulate transform such a plant (docs/methods-transform.md); robustness does not yet",
        key=key,
    )


def _robustness(args: argparse.Namespace, out: TextIO) -> int:
    from .cli import EXIT_OK, _Progress, load_plant_args
    from .robustness import RobustnessOptions, rightmost_against_delay, robustness_report

    _validate(args)
    plant = load_plant_args(args)
    _refuse_out_of_paper_form(args, plant)
    options = RobustnessOptions(n_w=args.n_w, n_x=args.n_x, mismatch=args.mismatch)
    figure: bytes | None = None
    with _Progress("robustness", fractions=False) as progress:
        k_w, k_x, alpha_c = _gains(args, plant, progress)
        report = robustness_report(plant, k_w=k_w, k_x=k_x, alpha_c=alpha_c, reflection_kept=args.keep_reflection,
                                   options=options, progress=progress.stage)
        if args.plot is not None:
            progress.stage("rightmost real part against the delay")
            figure = _figure(plant, k_w, k_x, report, args, rightmost_against_delay)
    facts = robustness_facts(report)
    if figure is not None:
        from .results import write_atomically

        data = figure
        write_atomically(Path(args.plot), lambda tmp: tmp.write_bytes(data))
    if args.json:
        out.write(json.dumps(facts, allow_nan=False) + "\n")
    else:
        out.write(_human(str(args.plant), facts, report) + "\n")
        if args.plot is not None:
            out.write(f"wrote {args.plot}\n")
    return EXIT_OK


def _figure(plant: Any, k_w: Any, k_x: Any, report: Any, args: argparse.Namespace, curve: Any, *,
            grids: tuple[int, int] = (48, 96), n_delays: int = 13) -> bytes:
    """Rightmost real part against delta on two hyperbolic grids ``grids`` (a resolved curve agrees;
    an unbounded one grows with the grid), the neutral chains' supremum and the margin."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    margin = report.delay.margin
    top = 3.0 * margin if margin > 0 and math.isfinite(margin) else 0.1
    delays = np.linspace(0.0, top, n_delays)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    neut = np.full(delays.size, np.nan)
    for g, (nx, style) in enumerate(zip(grids, ("--", "-"), strict=True)):
        d, disc, nt = curve(plant, k_w=k_w, k_x=k_x, delays=delays, reflection_kept=args.keep_reflection,
                            n_w=max(8, nx // 4), n_x=nx, n_delay=32, neutral=g == 0)
        neut = nt if g == 0 else neut
        ax.plot(d, disc, style, marker="o", ms=3, label=f"rightmost eigenvalue, n_x = {nx}")
    finite = np.isfinite(neut)
    if np.any(finite):
        ax.plot(d[finite], neut[finite], ":", color="k", label="neutral chains (sup, analytic)")
    if np.any(np.isposinf(neut)):
        ax.text(0.02, 0.95, "neutral chains unbounded for delta > 0 (w'(1) path)", transform=ax.transAxes, va="top")
    ax.axhline(0.0, color="grey", lw=0.8)
    if margin > 0 and math.isfinite(margin):
        ax.axvline(margin, color="r", lw=0.8, label=f"delay margin {margin:.4g}")
    ax.set_xlabel("delay delta")
    ax.set_ylabel("rightmost real part")
    ax.set_title(plant.name or "state-feedback loop with u(t - delta)")
    ax.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(args.plot).suffix.lstrip(".").lower(), dpi=120)
    plt.close(fig)
    return buf.getvalue()


# ------------------------------------------------------------------- simulate --delay
def add_delay_arguments(simulate: Any) -> None:
    """``simulate --delay DELTA`` and ``--keep-reflection KAPPA``."""
    simulate.add_argument(
        "--delay", type=float, metavar="DELTA",
        help="input delay: the plant receives u(t - DELTA) (u = 0 for t < DELTA; modes open-loop, state-feedback)",
    )
    simulate.add_argument(
        "--keep-reflection", type=float, metavar="KAPPA",
        help="mode state-feedback: the delay-robust option, the controller cancels only (1 - KAPPA) of Q_- x_+(1)",
    )


def validate_delay_options(args: argparse.Namespace) -> None:
    """Bad values or modes of ``--delay`` / ``--keep-reflection`` are bad input (before any work)."""
    from .cli import UsageError

    if args.delay is not None:
        if not (math.isfinite(args.delay) and args.delay >= 0.0):
            raise UsageError("--delay", f"must be a number >= 0, is {args.delay!r}")
        if args.mode not in ("open-loop", "state-feedback"):
            raise UsageError("--delay", f"applies to the modes open-loop and state-feedback, not {args.mode}")
    if args.keep_reflection is not None:
        if not math.isfinite(args.keep_reflection):
            raise UsageError("--keep-reflection", f"must be a finite number, is {args.keep_reflection!r}")
        if args.mode != "state-feedback":
            raise UsageError("--keep-reflection", f"applies to the mode state-feedback, not {args.mode}")


def simulate_perturbed(args: argparse.Namespace, plant: Any, g: Any, u: Any, options: Any, progress: Any) -> Any:
    """The run of ``simulate --delay`` / ``--keep-reflection``; records ``delay`` and
    ``reflection_kept`` in the run's attributes (``g.attrs``)."""
    from . import simulate as sim
    from .simulate.delay import ActuatorPerturbation, simulate_perturbed_state_feedback

    delay = float(args.delay) if args.delay is not None else 0.0
    if g.attrs is None:
        g.attrs = {}
    g.attrs["delay"] = delay
    if args.mode == "open-loop":
        def delayed(t: float) -> np.ndarray:
            return u(t - delay) if t >= delay else np.zeros(plant.n_minus)

        return sim.simulate_open_loop(plant, t_end=args.t_end, u=delayed, options=options, progress=progress)
    kappa = float(args.keep_reflection) if args.keep_reflection is not None else 0.0
    g.attrs["reflection_kept"] = kappa
    return simulate_perturbed_state_feedback(
        plant, k_w=g.k_w, k_x=g.k_x, t_end=args.t_end, options=options, progress=progress,
        perturbation=ActuatorPerturbation(delay=delay, reflection_kept=kappa),
    )
