"""Where a design's time goes (issue 11): stage by stage, and the hottest functions.

For example 1 (state feedback, mu_c = 3) and example 2 (state feedback mu_c = 3, observer
mu_o = 6): the wall-clock seconds of each stage (``design.stage_seconds``: kernels, couplings,
decoupling, cascade, gains, verification) at N = 100, 200, 400, the exponent of the total time
fitted over N, and the ten functions with the largest own time (cProfile) at N = 200.

Run:  python benchmarks/profile_design.py            (``--top 0`` skips the profile)
Timings depend on the machine's load: run it alone.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time
from pathlib import Path

import numpy as np

from backstepping import Plant
from backstepping.design.observer import design_observer
from backstepping.design.state_feedback import design_state_feedback

ROOT = Path(__file__).resolve().parents[1]
CASES = (
    ("example 1, state feedback", "paper-example-1.toml", lambda p, n: design_state_feedback(p, mu_c=3.0, n=n)),
    ("example 2, state feedback", "paper-example-2.toml", lambda p, n: design_state_feedback(p, mu_c=3.0, n=n)),
    ("example 2, observer", "paper-example-2.toml", lambda p, n: design_observer(p, mu_o=6.0, n=n)),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[100, 200, 400])
    ap.add_argument("--top", type=int, default=10, help="functions listed from the profile at N = 200")
    args = ap.parse_args()
    for label, fname, run in CASES:
        plant = Plant.from_toml(ROOT / "examples" / fname)
        run(plant, 50)  # imports and caches
        print(f"\n{label}")
        totals = []
        for n in args.n:
            t0 = time.perf_counter()
            d = run(plant, n)
            total = time.perf_counter() - t0
            totals.append(total)
            stages = "  ".join(f"{k} {v:5.2f}" for k, v in d.stage_seconds.items())
            print(f"  N = {n:4d}: total {total:6.2f} s   {stages}")
        if len(args.n) >= 2:
            slope = np.polyfit(np.log(args.n), np.log(totals), 1)[0]
            print(f"  time ~ N^{slope:.2f} over N = {args.n[0]}..{args.n[-1]}")
        if args.top:
            pr = cProfile.Profile()
            pr.enable()
            run(plant, 200)
            pr.disable()
            out = io.StringIO()
            pstats.Stats(pr, stream=out).sort_stats("tottime").print_stats(args.top)
            lines = [ln for ln in out.getvalue().splitlines() if ln.strip()]
            start = next(i for i, ln in enumerate(lines) if ln.lstrip().startswith("ncalls"))
            print("  hottest functions at N = 200 (own time):")
            for ln in lines[start:start + args.top + 1]:
                print("   ", ln.replace(str(ROOT) + "/", "").replace("/work/venv/lib/python3.11/site-packages/", ""))


if __name__ == "__main__":
    main()
