"""The two examples of Section VI, reproduced: designs, simulations, figures and a report.

``backstepping paper`` (the README's main command) runs :func:`run_paper`:

* example 1 (strict feedback form): the state feedback (sff1), (sfb2) with mu_c = 3, the closed
  loop from the paper's initial state, Fig. 4's counterpart (``fig4-states.png``, ``fig4-norm.png``);
* example 2 (Assumption 3): the state feedback with mu_c = 3 and the observer (obs) with mu_o = 6,
  the observer-based compensator of Section V from a zero initial estimate with the plant starting
  from example 1's initial state, Fig. 5's counterpart (``fig5-norms.png``: the observer error
  against alpha_o of Theorem 2, left; the closed-loop norm of Theorem 3 against the slower of
  alpha_c and alpha_o, right) and ``fig5-states.png``.  The observer error does not depend on u, so
  the left panel is taken from the same compensator run (example 2's open loop is not bounded,
  and is never simulated).

The decay rates are fitted (:func:`~backstepping.analysis.fit_rate`) over windows after the
transport time D and reported next to the predicted ones in ``report.md``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .analysis import fit_rate
from .plant import Plant

__all__ = ["PaperResults", "run_paper", "example_plant", "closed_loop_norm"]


def example_plant(k: int) -> Plant:
    """Example ``k`` (1 or 2) of Section VI, from the plant files shipped with the package."""
    from .plantfile import loads_plant

    text = resources.files("backstepping").joinpath("examples", f"paper-example-{k}.toml").read_text()
    return loads_plant(text, path=f"paper-example-{k}.toml")


@dataclass
class PaperResults:
    """What ``paper`` measured; ``lines`` is the Markdown report."""

    out: Path
    numbers: dict[str, float] = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)
    verifications: dict[str, object] = field(default_factory=dict)  # SpectrumVerification per design


def closed_loop_norm(plant: Plant, result: object) -> tuple[np.ndarray, np.ndarray]:
    """The norm ||x_cl|| of Theorem 3 of a compensator run and the estimate's part of it.

    x_cl = col(e_w, e, w_hat, x_hat): ||x_cl||^2 = ||e_w||_w^2 + ||e||_n^2 + ||w_hat||_w^2 +
    ||x_hat||_n^2 = error_norm^2 + ||(w_hat, x_hat)||^2, every part weighted as the norm of
    Theorem 1 (Theta^{-1/2}) on the simulation grids.  Returns (||x_cl||, ||(w_hat, x_hat)||)."""
    from .simulate import discretise

    w_hat = np.asarray(result.w_hat, dtype=float)  # type: ignore[attr-defined]
    x_hat = np.asarray(result.x_hat, dtype=float)  # type: ignore[attr-defined]
    error = np.asarray(result.error_norm, dtype=float)  # type: ignore[attr-defined]
    disc = discretise(plant, n_w=w_hat.shape[2] - 1, n_x=x_hat.shape[2] - 1)
    X_hat = np.concatenate([w_hat.reshape(w_hat.shape[0], -1), x_hat.reshape(x_hat.shape[0], -1)], axis=1)
    hat = disc.norm(X_hat)
    return np.sqrt(hat**2 + error**2), hat


def delay_margin_line(plant: Plant) -> str:
    """The report's line on the delay margin of the design (``docs/robustness.md``)."""
    from .robustness import delay_robustness

    rob = delay_robustness(plant)
    if rob.possible:
        return f"delay robustness: {rob.reason}"
    return f"delay margin: 0 (the loop with u(t - delta) is unstable for every delta > 0): {rob.reason}"


def _example_1(res: PaperResults, *, say: Callable[[str], None], n: int, n_w: int, n_x: int, t_end: float) -> None:
    """Example 1: the state feedback of Theorem 1 (mu_c = 3) and Fig. 4's counterpart."""
    from .design.state_feedback import design_state_feedback
    from .plotting import plot_norms_against_rates, plot_simulation
    from .simulate import SimulationOptions, simulate_state_feedback

    out = res.out
    plant = example_plant(1)
    say("example 1: state feedback design (mu_c = 3)")
    t0 = time.perf_counter()
    design = design_state_feedback(plant, mu_c=3.0, n=n)
    t_design = time.perf_counter() - t0
    res.verifications["example 1, state feedback"] = design.verification
    say("example 1: closed-loop simulation")
    t0 = time.perf_counter()
    sim = simulate_state_feedback(
        plant, k_w=design.k_w, k_x=design.k_x, t_end=t_end, options=SimulationOptions(n_w=n_w, n_x=n_x, n_out=301)
    )
    t_sim = time.perf_counter() - t0
    say("example 1: figures")
    plot_simulation(sim, out / "fig4-states.png", title="example 1, state feedback (Fig. 4)")
    alpha_c = design.alpha_c
    plot_norms_against_rates([(sim.t, sim.norm, "||x_sf(t)||", alpha_c)], out / "fig4-norm.png",
                             title="example 1: closed-loop norm")
    fitted = fit_rate(sim.t, sim.norm, window=(1.0, t_end))
    res.numbers.update({"alpha_c": alpha_c, "fitted_rate_c": fitted, "design_time_s": t_design, "simulation_time_s": t_sim,
                        "norm_0": float(sim.norm[0]), "norm_end": float(sim.norm[-1])})
    res.lines += [
        "## Example 1: state feedback (Fig. 4)",
        "",
        f"- design: mu_c = 3, mu_max = {design.kernels.mu_max:.6f}, predicted decay rate alpha_c = {alpha_c:.6f} "
        f"(kernel grid N = {n}; {t_design:.2f} s)",
        f"- simulation: n_w = {n_w}, n_x = {n_x}, t in [0, {t_end:g}] ({t_sim:.2f} s)",
        f"- closed-loop norm: {sim.norm[0]:.4f} at t = 0, {sim.norm[-1]:.3e} at t = {t_end:g}",
        f"- fitted decay rate of the norm on t in [1, {t_end:g}]: {fitted:.4f} (predicted {alpha_c:.4f})",
        f"- {design.verification.summary()}",
        "- figures: `fig4-states.png` (w_1, w_2, x_1..x_4 over (z, t)), `fig4-norm.png` (norm against the predicted rate)",
        f"- {delay_margin_line(plant)}",
        "",
    ]


def _example_2(res: PaperResults, *, say: Callable[[str], None], n: int, n_w: int, n_x: int, t_end: float) -> None:
    """Example 2: state feedback (mu_c = 3), observer (mu_o = 6), the compensator of Theorem 3 and
    Fig. 5's counterpart."""
    from .design.observer import design_observer
    from .design.state_feedback import design_state_feedback
    from .plotting import NormCurve, plot_norm_panels, plot_simulation
    from .simulate import SimulationOptions, simulate_compensator

    out = res.out
    plant = example_plant(2)
    D = plant.D
    say("example 2: state feedback design (mu_c = 3)")
    t0 = time.perf_counter()
    sf = design_state_feedback(plant, mu_c=3.0, n=n)
    t_design_c = time.perf_counter() - t0
    say("example 2: observer design (mu_o = 6)")
    t0 = time.perf_counter()
    ob = design_observer(plant, mu_o=6.0, n=n)
    t_design_o = time.perf_counter() - t0
    res.verifications["example 2, state feedback"] = sf.verification
    res.verifications["example 2, observer"] = ob.verification
    say("example 2: compensator simulation")
    t0 = time.perf_counter()
    sim = simulate_compensator(
        plant, gains=ob.gains, k_w=sf.k_w, k_x=sf.k_x, t_end=t_end,
        options=SimulationOptions(n_w=n_w, n_x=n_x, n_out=301),
    )  # the observer from zero (w_hat0 = x_hat0 = 0), the plant from the plant file's initial state
    t_sim = time.perf_counter() - t0
    alpha_c, alpha_o = float(sf.alpha_c), float(ob.alpha_o)
    slower = max(alpha_c, alpha_o)
    error = np.asarray(sim.error_norm, dtype=float)
    cl, hat = closed_loop_norm(plant, sim)
    # windows after the transport time D: the observer error as example 1's norm, [1, t_end]; the
    # closed loop is the alpha_c mode plus the part the observer error drives, which decays like
    # exp(alpha_o t), relative exp((alpha_o - alpha_c) t) = exp(-3 t): fitted over the last time unit
    window_o = (max(1.0, D), t_end)
    window_cl = (max(t_end - 1.0, D), t_end)
    window_early = (max(1.0, D), t_end)
    fitted_o = fit_rate(sim.t, error, window=window_o)
    fitted_cl = fit_rate(sim.t, cl, window=window_cl)
    fitted_cl_early = fit_rate(sim.t, cl, window=window_early)
    fitted_plant = fit_rate(sim.t, sim.norm, window=window_cl)
    say("example 2: figures")
    plot_norm_panels(
        [
            ("observer error ||(e_w, e)(t)|| (Theorem 2)",
             [NormCurve(t=sim.t, norm=error, label="||(e_w, e)||", rate=alpha_o, rate_label="alpha_o =",
                        anchor=window_o[0], fitted=fitted_o, window=window_o)]),
            ("compensator: closed loop ||x_cl(t)|| (Theorem 3)",
             [NormCurve(t=sim.t, norm=cl, label="||x_cl|| = ||col(e_w, e, w_hat, x_hat)||", rate=slower,
                        rate_label="max(alpha_c, alpha_o) =", anchor=window_cl[0], fitted=fitted_cl, window=window_cl),
              NormCurve(t=sim.t, norm=np.asarray(sim.norm, dtype=float), label="plant ||(w, x)||", style=":")]),
        ],
        out / "fig5-norms.png",
        title="example 2: observer (mu_o = 6) and observer-based compensator (mu_c = 3) (Fig. 5)",
    )
    plot_simulation(sim, out / "fig5-states.png", title="example 2, observer-based compensator")
    res.numbers.update({
        "alpha_c_2": alpha_c, "alpha_o": alpha_o, "alpha_cl": slower,
        "fitted_rate_o": fitted_o, "fitted_rate_cl": fitted_cl, "fitted_rate_cl_early": fitted_cl_early,
        "fitted_rate_plant_2": fitted_plant,
        "design_time_c_2_s": t_design_c, "design_time_o_s": t_design_o, "simulation_time_2_s": t_sim,
        "error_norm_0": float(error[0]), "error_norm_end": float(error[-1]),
        "cl_norm_0": float(cl[0]), "cl_norm_end": float(cl[-1]),
    })
    gains = ob.gains
    sing = "none" if gains.L_singular is None else np.array2string(np.asarray(gains.L_singular)[:plant.n_minus].diagonal(), precision=4)
    res.lines += [
        "## Example 2: observer and observer-based compensator (Fig. 5)",
        "",
        f"- state feedback design: mu_c = 3, mu_max = {sf.kernels.mu_max:.6f}, predicted decay rate alpha_c = {alpha_c:.6f} "
        f"(kernel grid N = {n}; {t_design_c:.2f} s)",
        f"- observer design: mu_o = 6, predicted decay rate alpha_o = {alpha_o:.6f} "
        f"(Theorem 2; kernel grid N = {n}; {t_design_o:.2f} s); the gain L has the z^(-1/2) part "
        f"diag(L_singular) = {sing} at z = 0",
        f"- state feedback: {sf.verification.summary()}",
        f"- observer: {ob.verification.summary()}",
        f"- {delay_margin_line(plant)}",
        f"- compensator simulation (Section V): the plant from example 1's initial state, the observer from zero; "
        f"n_w = {n_w}, n_x = {n_x}, t in [0, {t_end:g}] ({t_sim:.2f} s); transport time D = {D:.4f}",
        f"- observer error (left panel): {error[0]:.4f} at t = 0, {error[-1]:.3e} at t = {t_end:g}; "
        f"fitted decay rate on t in [{window_o[0]:g}, {window_o[1]:g}]: {fitted_o:.4f} (predicted alpha_o = {alpha_o:.4f})",
        f"- closed loop (right panel), the norm of Theorem 3, ||x_cl|| = (||e_w||_w^2 + ||e||_n^2 + ||w_hat||_w^2 + "
        f"||x_hat||_n^2)^(1/2): {cl[0]:.4f} at t = 0, {cl[-1]:.3e} at t = {t_end:g}; fitted decay rate on "
        f"t in [{window_cl[0]:g}, {window_cl[1]:g}]: {fitted_cl:.4f} (predicted: the slower of alpha_c and alpha_o, "
        f"{slower:.4f}); on [{window_early[0]:g}, {window_early[1]:g}]: {fitted_cl_early:.4f} (the part driven by the "
        f"observer error still decays, relative to the alpha_c mode, like exp((alpha_o - alpha_c) t))",
        f"- the plant's own norm ||(w, x)|| (also drawn, right panel) decays at {fitted_plant:.4f} on "
        f"[{window_cl[0]:g}, {window_cl[1]:g}]",
        "- figures: `fig5-norms.png` (observer error against alpha_o, left; ||x_cl|| against max(alpha_c, alpha_o), "
        "right; dashed lines through the curves at the start of the fitted windows, shaded), `fig5-states.png` "
        "(w, x and the estimation errors over (z, t))",
        "",
    ]


def run_paper(out: Path, *, progress: Callable[[str], None] | None = None, n: int = 200,
              n_w: int = 48, n_x: int = 192, t_end: float = 3.0, t_end_2: float = 3.0,
              examples: tuple[int, ...] = (1, 2), parallel: bool | None = None) -> PaperResults:
    """Design and simulate the examples of Section VI (``examples``) and write their figures and
    ``report.md`` into ``out``: example 1 (state feedback, mu_c = 3, to ``t_end``; Fig. 4) and
    example 2 (state feedback mu_c = 3, observer mu_o = 6, compensator to ``t_end_2``; Fig. 5).
    ``n`` is the kernel grid of the designs, ``n_w``, ``n_x`` the simulation grids.

    ``parallel`` (default: where both examples run and the machine has two cores or more): example
    1 runs in a second process (:func:`_in_process`) while this one runs example 2; the two share
    nothing, so the report is the same as run one after the other (``tests/test_paper.py``), and
    BLAS runs one thread per process meanwhile.  Measured (2 cores): 10.3 s one after the other
    (example 1 4.5 s, example 2 5.4 s, ``docs/performance.md``)."""
    say = progress or (lambda s: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = PaperResults(out=out)
    res.lines += ["# backstepping paper: Section VI reproduced", ""]
    started = time.perf_counter()
    if parallel is None:
        parallel = set(examples) == {1, 2} and (os.cpu_count() or 1) >= 2
    if parallel and set(examples) == {1, 2}:
        first, second = _both_examples(out, say=say, n=n, n_w=n_w, n_x=n_x, t_end=t_end, t_end_2=t_end_2)
        for part in (first, second):
            res.lines += part.lines
            res.numbers.update(part.numbers)
            res.verifications.update(part.verifications)
    else:
        if 1 in examples:
            _example_1(res, say=say, n=n, n_w=n_w, n_x=n_x, t_end=t_end)
        if 2 in examples:
            _example_2(res, say=say, n=n, n_w=n_w, n_x=n_x, t_end=t_end_2)
    res.numbers["total_time_s"] = time.perf_counter() - started
    res.lines += [f"Total: {res.numbers['total_time_s']:.1f} s.", ""]
    from .io import atomic_write

    text = "\n".join(res.lines) + "\n"
    atomic_write(out / "report.md", lambda p: p.write_text(text, encoding="utf-8"))
    return res


#: the progress queue of a second process of :func:`_both_examples` (set by its initializer)
_CHILD_QUEUE: Any = None


def _child_init(queue: Any) -> None:
    """A second process of ``paper``: its progress goes to ``queue``, its BLAS runs one thread."""
    global _CHILD_QUEUE
    _CHILD_QUEUE = queue
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)


def _in_process(out: Path, n: int, n_w: int, n_x: int, t_end: float) -> PaperResults:
    """Example 1 in the second process of :func:`_both_examples`."""
    res = PaperResults(out=out)
    _example_1(res, say=_CHILD_QUEUE.put, n=n, n_w=n_w, n_x=n_x, t_end=t_end)
    return res


def _both_examples(out: Path, *, say: Callable[[str], None], n: int, n_w: int, n_x: int, t_end: float,
                   t_end_2: float) -> tuple[PaperResults, PaperResults]:
    """Example 1 in a second process (spawned: nothing of this one is shared), example 2 here;
    the second process's progress lines are passed on to ``say`` as they come."""
    import multiprocessing
    import threading
    from concurrent.futures import ProcessPoolExecutor

    from threadpoolctl import threadpool_limits

    ctx = multiprocessing.get_context("spawn")
    queue = ctx.SimpleQueue()

    def relay() -> None:
        while (msg := queue.get()) is not None:
            say(msg)

    relay_thread = threading.Thread(target=relay, name="backstepping-paper-progress", daemon=True)
    relay_thread.start()
    second = PaperResults(out=out)
    try:
        with ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_child_init, initargs=(queue,)) as pool:
            job = pool.submit(_in_process, out, n, n_w, n_x, t_end)
            with threadpool_limits(limits=1):
                _example_2(second, say=say, n=n, n_w=n_w, n_x=n_x, t_end=t_end_2)
            first = job.result()
    finally:
        queue.put(None)
        relay_thread.join(timeout=5.0)
    return first, second
