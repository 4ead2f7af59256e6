"""State-feedback design benchmark (issues 4, 11): time, stage times and gain accuracy against N.

For paper examples 1 and 2 (mu_c = 3): per kernel grid N the wall-clock time of the design (min
of ``--repeat`` runs, verification included), the time of each stage (``design.stage_seconds``),
and the relative L1 error of k_w and of the regular part of k_x against the design at ``--ref``;
then the exponent of the time fitted over N, the N that gives both gains to 1e-4 (log-log
interpolation of the error) and the time there.  Last, the growth with the plant's size: random
plants in strict feedback form (``backstepping.random_plants``, seed 1, a lower-triangular H_3^1
and a diagonal G_1^1 as in issue 11's 4 x 1 plant) for n_- = 1..4, n_+ = 0..3 at N = 200.

Run:  python benchmarks/design.py                 (``--quick``: N = 50, 100, 200 against 400;
      the default: N = 50 .. 800, errors against N = 800, the time fitted over N = 100 .. 800)
Timings depend on the machine's load: run it alone.
"""

from __future__ import annotations

import argparse
import time
import tomllib
from pathlib import Path

import numpy as np
import tomli_w

from backstepping import Plant
from backstepping.design.state_feedback import design_state_feedback
from backstepping.plantfile import loads_plant
from backstepping.random_plants import random_plant
from backstepping.simulate.feedback import GainFunction

ROOT = Path(__file__).resolve().parents[1]
ZETA = np.linspace(0.0, 1.0, 4001)[:-1]  # the gains' singular end point excluded


def l1_rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sum(np.abs(a - b)) / np.sum(np.abs(b)))


def timed(run, repeat: int):  # type: ignore[no-untyped-def]
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        d = run()
        t = time.perf_counter() - t0
        if t < best:
            best, out = t, d
    return best, out


def gains(d) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    return d.k_w(ZETA), GainFunction(d.k_x.zeta, d.k_x.values)(ZETA)


def example_table(name: str, ns: list[int], ref_n: int, repeat: int) -> None:
    plant = Plant.from_toml(ROOT / "examples" / name)
    run = lambda n: design_state_feedback(plant, mu_c=3.0, n=n)  # noqa: E731
    run(50)  # imports, compiled code, caches
    kw_ref, kx_ref = gains(design_state_feedback(plant, mu_c=3.0, n=ref_n, verify=False))
    print(f"\n{name}, state feedback, mu_c = 3 (gain errors against N = {ref_n})")
    print(f"{'N':>5} {'time [s]':>9} {'k_w rel L1':>11} {'k_x rel L1':>11}   stages [s]")
    times, errs = [], []
    for n in ns:
        t, d = timed(lambda n=n: run(n), repeat)
        times.append(t)
        stages = "  ".join(f"{k} {v:.3f}" for k, v in d.stage_seconds.items())
        if n >= ref_n:  # the reference itself: its time only
            print(f"{n:5d} {t:9.3f} {'-':>11} {'-':>11}   {stages}")
            continue
        kw, kx = gains(d)
        errs.append(max(l1_rel(kw, kw_ref), l1_rel(kx, kx_ref)))
        print(f"{n:5d} {t:9.3f} {l1_rel(kw, kw_ref):11.2e} {l1_rel(kx, kx_ref):11.2e}   {stages}")
    big = [i for i, n in enumerate(ns) if n >= 100]
    slope = np.polyfit(np.log(np.array(ns)[big]), np.log(np.array(times)[big]), 1)[0]
    ne = ns[: len(errs)]
    order = -np.polyfit(np.log(ne), np.log(errs), 1)[0]
    print(f"time ~ N^{slope:.2f} over N = {ns[big[0]]}..{ns[-1]}; gain error ~ N^-{order:.2f} (max of k_w, k_x)")
    le, lt, ln = np.log(errs), np.log(times[: len(errs)]), np.log(ne)
    if errs[-1] <= 1e-4 <= errs[0]:
        i = int(np.nonzero(np.array(errs) <= 1e-4)[0][0])
        f = (np.log(1e-4) - le[i - 1]) / (le[i] - le[i - 1])
        n4 = float(np.exp(ln[i - 1] + f * (ln[i] - ln[i - 1])))
        t4 = float(np.exp(lt[i - 1] + f * (lt[i] - lt[i - 1])))
        print(f"gains to 1e-4 (relative L1): N ~ {n4:.0f}, about {t4:.2f} s")


def sized_plant(n_minus: int, n_plus: int) -> Plant:
    """Issue 11's plant class: a random plant with H_3^1 made lower triangular, only G_1^1, diagonal."""
    rp = random_plant(1, form="feedback", n_minus=n_minus, n_plus=n_plus, blocks=("G1_1",))
    data = tomllib.loads(rp.text)
    H = np.array(data["coupling"]["H3_1"], dtype=float)
    data["coupling"]["H3_1"] = np.tril(H).tolist()
    G = data["coupling"]["G1_1"]
    data["coupling"]["G1_1"] = [[e if i == j else "0" for j, e in enumerate(row)] for i, row in enumerate(G)]
    return loads_plant(tomli_w.dumps(data), path=f"<{n_minus}x{n_plus}>")


def size_table(n: int, repeat: int) -> None:
    print(f"\ngrowth with the plant's size (random plants, lower-triangular H_3^1, diagonal G_1^1, N = {n})")
    print(f"{'n_-':>4} {'n_+':>4} {'time [s]':>9} {'verified':>9}   stages [s]")
    for m in (1, 2, 3, 4):
        for p in (0, 1, 3):
            plant = sized_plant(m, p)
            from backstepping.design.target import mu_max

            mu = mu_max(plant) + 2.0
            t, d = timed(lambda plant=plant, mu=mu: design_state_feedback(plant, mu_c=mu, n=n), repeat)
            stages = "  ".join(f"{k} {v:.3f}" for k, v in d.stage_seconds.items())
            print(f"{m:4d} {p:4d} {t:9.3f} {str(d.verification.passed):>9}   {stages}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="N = 50, 100, 200 against N = 400")
    ap.add_argument("--repeat", type=int, default=3, help="runs per timing (the minimum is printed)")
    args = ap.parse_args()
    ns, ref = ([50, 100, 200], 400) if args.quick else ([50, 100, 200, 400, 800], 800)
    for name in ("paper-example-1.toml", "paper-example-2.toml"):
        example_table(name, ns, ref, args.repeat)
    size_table(200, 1 if args.quick else args.repeat)


if __name__ == "__main__":
    main()
