"""Observer design benchmark (issues 5, 11): design time, stage times, peak memory and gain accuracy against N.

Example 2, mu_o = 6 (and the state feedback, mu_c = 3, for the combined time; example 1 is in
strict feedback form only and has no observer, its state feedback is in ``benchmarks/design.py``).
Times are the minimum of three runs (verification included), then one run under tracemalloc for
the peak; the stage times are those of ``design.stage_seconds``.  Gain error:
relative L1 error of L_w and of the bounded part of L against the design at N_ref = 400, the
coefficient of L's z^{-1/2} term, and lambda_1 of the discretised error system (n_w = 24/48
extrapolated, n_x = 96) against alpha_o.  Also times all of ``backstepping paper``.

Run:  python benchmarks/observer.py
"""

from __future__ import annotations

import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import scipy.linalg as sla

from backstepping import Plant
from backstepping.design.observer import design_observer
from backstepping.design.state_feedback import design_state_feedback
from backstepping.simulate.feedback import GainFunction
from backstepping.simulate.observer import observer_error_system
from backstepping.simulate.system import discretise

ROOT = Path(__file__).resolve().parents[1]


def l1_rel(a: np.ndarray, b: np.ndarray, z: np.ndarray) -> float:
    w = np.gradient(z)
    return float(np.einsum("z,zij->", w, np.abs(a - b)) / np.einsum("z,zij->", w, np.abs(b)))


def lambda_1(plant: Plant, gains) -> float:  # type: ignore[no-untyped-def]
    evs = []
    for n_w in (24, 48):
        M, A = observer_error_system(discretise(plant, n_w=n_w, n_x=96), gains)
        ev = sla.eig(A.toarray(), M.toarray(), right=False)
        ev = ev[np.isfinite(ev)]
        evs.append(ev[np.argmax(ev.real)].real)
    return float((4 * evs[1] - evs[0]) / 3)


def main() -> None:
    plant = Plant.from_toml(ROOT / "examples" / "paper-example-2.toml")
    ref = design_observer(plant, mu_o=6.0, n=400)
    z = np.linspace(0.0, 1.0, 2001)[1:]  # the singular end point z = 0 excluded
    bounded = lambda g: GainFunction(g.L.zeta, g.L.values)(z)  # noqa: E731
    Lw_ref, L_ref = ref.gains.L_w(z), bounded(ref.gains)
    print(f"alpha_o = {ref.alpha_o:.6f}")
    print(f"{'N':>5} {'observer [s]':>12} {'+ controller [s]':>16} {'peak [MB]':>10} {'L_w rel L1':>11} "
          f"{'L rel L1':>9} {'sing. coef err':>14} {'lambda_1 rel err':>16}")
    rows = []
    for n in (50, 100, 200):
        t_obs = t_ctrl = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            d = design_observer(plant, mu_o=6.0, n=n)
            t_obs = min(t_obs, time.perf_counter() - t0)
            t0 = time.perf_counter()
            c = design_state_feedback(plant, mu_c=3.0, n=n)
            t_ctrl = min(t_ctrl, time.perf_counter() - t0)
        tracemalloc.start()
        design_observer(plant, mu_o=6.0, n=n)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        t_both = t_obs + t_ctrl
        e_lw = l1_rel(d.gains.L_w(z), Lw_ref, z)
        e_l = l1_rel(bounded(d.gains), L_ref, z)
        e_s = float(np.max(np.abs(d.gains.L_singular - ref.gains.L_singular)))
        lam = lambda_1(plant, d.gains)
        print(f"{n:5d} {t_obs:12.2f} {t_both:16.2f} {peak:10.1f} {e_lw:11.2e} {e_l:9.2e} {e_s:14.2e} "
              f"{abs(lam - ref.alpha_o) / abs(ref.alpha_o):16.2e}")
        rows.append((n, d.stage_seconds, c.stage_seconds))
    print("stage times [s] (observer | state feedback):")
    for n, so, sc in rows:
        fmt = lambda st: "  ".join(f"{k} {v:.3f}" for k, v in st.items())  # noqa: E731
        print(f"  N = {n:3d}: {fmt(so)}\n           | {fmt(sc)}")
    from backstepping.paper import run_paper

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_paper(Path(tmp))
        print(f"backstepping paper (both examples): {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
