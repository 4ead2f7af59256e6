"""Random plants of the whole class: does every design verify itself?

Draws plants with ``backstepping.random_plants.random_plant`` (n_- in 1..4, n_+ in 0..3, every
admissible block of (HGmat) present with probability 1/2, full invertible H_3^1 / G_3^2 of any sign
pattern), designs the state feedback (strict feedback form) and the observer (strict feedforward
form) at kernel grid N, and prints, per plant, the design's own spectrum check
(``design.verification``): the relative error of the rightmost eigenvalues against the target
spectrum, then the worst error, the failures, the largest plants and the time taken.  A design
whose check fails is redone on 2N, up to twice (``--refine``, default 2: ``refine=`` of the design
functions; N = 800 needs ~3 GB for a 4x2 observer); the grid each design ended on is printed.

    python benchmarks/random_plants.py                      # 100 of each kind, N = 200
    python benchmarks/random_plants.py --count 20 --n 100 --kind feedback
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback

import numpy as np

from backstepping.random_plants import random_plant


def run(kind: str, *, count: int, n: int, seed0: int, refine: int = 2) -> list[dict]:
    from backstepping.design.observer import design_observer
    from backstepping.design.state_feedback import design_state_feedback

    rows = []
    for k in range(count):
        seed = seed0 + k
        rp = random_plant(seed, form="feedback" if kind == "feedback" else "feedforward")
        started = time.perf_counter()
        row = {"seed": seed, "m": rp.plant.n_minus, "p": rp.plant.n_plus, "blocks": rp.blocks}
        try:
            # (a non-finite gain raises inside the design: reported below as the exception)
            if kind == "feedback":
                v = design_state_feedback(rp.plant, mu_c=rp.mu, n=n, refine=refine).verification
            else:
                v = design_observer(rp.plant, mu_o=rp.mu, n=n, refine=refine).verification
            row.update(error=v.relative_error, passed=v.passed, lead=v.rightmost[0], target=v.target[0],
                       verify_s=v.seconds, n_used=v.kernel_grid)
        except Exception as exc:  # noqa: BLE001 - a benchmark reports every failure and goes on
            row.update(error=np.inf, passed=False, lead=np.nan, target=np.nan, verify_s=np.nan,
                       exception=f"{type(exc).__name__}: {exc}")
            traceback.print_exc(file=sys.stderr)
        row["seconds"] = time.perf_counter() - started
        rows.append(row)
        lead = row["lead"]
        print(f"{kind:8s} seed {seed:4d}  {row['m']}x{row['p']}  rel. error {row['error']:.2e}  "
              f"{'ok  ' if row['passed'] else 'FAIL'}  lambda_1 {np.real(lead):9.4f} vs {row['target']:9.4f}  "
              f"N {row.get('n_used') or n:4d}  design {row['seconds']:5.1f} s (check {row['verify_s']:.2f} s)  {' '.join(row['blocks'])}"
              + (f"  {row['exception']}" if "exception" in row else ""), flush=True)
    return rows


def report(kind: str, rows: list[dict], n: int) -> None:
    errs = np.array([r["error"] for r in rows])
    fails = [r for r in rows if not r["passed"]]
    worst = int(np.argmax(errs))
    largest = max(rows, key=lambda r: (r["m"] + r["p"], r["m"]))
    total = sum(r["seconds"] for r in rows)
    print(f"\n{kind}: {len(rows) - len(fails)} of {len(rows)} verified (designed at N = {n}, refined where the check "
          f"failed: see the count at the end); worst relative error "
          f"{errs[worst]:.2e} (seed {rows[worst]['seed']}, {rows[worst]['m']}x{rows[worst]['p']}); "
          f"median {np.median(errs):.1e}; largest plant {largest['m']}x{largest['p']} "
          f"(error {largest['error']:.1e}); {total:.0f} s in all, {total / len(rows):.1f} s per design, "
          f"check {np.nanmean([r['verify_s'] for r in rows]):.2f} s per design; "
          f"{sum(1 for r in rows if (r.get('n_used') or n) > n)} refined to a finer grid")
    for r in fails:
        print(f"  FAILED: seed {r['seed']} {r['m']}x{r['p']} error {r['error']:.2e} {r.get('exception', '')}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", choices=("feedback", "feedforward", "both"), default="both")
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--n", type=int, default=200, help="kernel grid")
    ap.add_argument("--seed", type=int, default=1000, help="first seed")
    ap.add_argument("--refine", type=int, default=2, help="grid doublings a design may make when its check fails")
    args = ap.parse_args()
    kinds = ("feedback", "feedforward") if args.kind == "both" else (args.kind,)
    results = {k: run(k, count=args.count, n=args.n, seed0=args.seed, refine=args.refine) for k in kinds}
    for k, rows in results.items():
        report(k, rows, args.n)
    return 0 if all(r["passed"] for rows in results.values() for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
