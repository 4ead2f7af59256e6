"""Parameter studies on Dask (issue 14): random-plant kernel data sets and a Monte Carlo.

    python benchmarks/sweep.py --random 1000 --workers 1,2 --n 30     # kernels + gains of random plants
    python benchmarks/sweep.py --monte-carlo 200 --workers 2 --n 30    # three uncertain coefficients of example 1
    python benchmarks/sweep.py --monte-carlo 200 --workers 2 --out mc.zarr [--resume]   # kept, resumable

``--random COUNT``: COUNT random plants (``backstepping.random_plants``, strict feedback form, n_- <= 2,
n_+ <= 2, each with its own drawn mu_c), their state feedback designed without the spectrum check
(the learning use: kernels and gains), the kernel K and the gains k_w, k_x saved on 31 points; run
once per worker count, printing the time per plant and the speed-up against the first count.
``--monte-carlo SAMPLES``: example 1 with theta1 ~ U(1.8, 2.2), c ~ N(0.75, 0.05), f22 ~ U(1.9, 2.5),
mu_c = 2, every design verified; prints the share of verified designs.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from backstepping.sweep import parse_spec, run_sweep

ROOT = Path(__file__).resolve().parents[1]


def random_study(count: int, workers: list[int], n: int) -> None:
    spec = parse_spec({"random_plants": {"count": count, "seed": 0, "max_n_minus": 2, "max_n_plus": 2},
                       "n": n, "verify": False, "save": {"kernels": ["K"], "gains": True, "grid": 31 if n % 30 == 0 else n + 1}})
    first = None
    for w in workers:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "plants.zarr"
            started = time.perf_counter()
            res = run_sweep(spec, out=out, workers=w)
            wall = time.perf_counter() - started
            ds = res.dataset
            ok = int(np.sum(ds["status"].values == "ok"))
            size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
            worker_s = float(np.nansum(ds["seconds"].values))
        first = first or wall
        print(f"random plants: {count} on {w} worker(s), kernel grid n = {n}: {wall:.1f} s wall "
              f"({wall / count:.3f} s per plant; {worker_s / count:.3f} s of worker time per plant), {ok} ok, "
              f"store {size / 1e6:.1f} MB; speed-up against {workers[0]} worker(s): {first / wall:.2f}", flush=True)


def monte_carlo(samples: int, workers: int, n: int, out: Path | None, resume: bool) -> None:
    spec = parse_spec({
        "plant": str(ROOT / "examples" / "paper-example-1-parametrised.toml"), "mu_c": 2.0, "n": n,
        "monte_carlo": {"samples": samples, "seed": 2026, "theta1": {"uniform": [1.8, 2.2]},
                        "c": {"normal": [0.75, 0.05]}, "f22": {"uniform": [1.9, 2.5]}},
    })
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        res = run_sweep(spec, out=out or Path(tmp) / "mc.zarr", workers=workers, resume=resume)
        ds = res.dataset
        wall = time.perf_counter() - started
    if res.skipped:
        print(f"(resumed: {res.skipped} points were in the store, {res.computed} computed now)")
    status = ds["status"].values.astype(str)
    passed = ds["verification_c_passed"].values
    err = ds["verification_c_relative_error"].values
    print(f"Monte Carlo: {samples} samples of example 1 (theta1 ~ U(1.8, 2.2), c ~ N(0.75, 0.05), f22 ~ U(1.9, 2.5)), "
          f"mu_c = 2, n = {n}, {workers} workers: {wall:.1f} s; {np.sum(status == 'ok')} ok, "
          f"{np.sum(np.char.startswith(status, 'refused'))} refused, {np.sum(np.char.startswith(status, 'failed'))} failed; "
          f"verified {int(np.nansum(passed))} of {samples} ({100 * np.nansum(passed) / samples:.1f} %); "
          f"relative error median {np.nanmedian(err):.2e}, max {np.nanmax(err):.2e}; "
          f"alpha_c in [{np.nanmin(ds['alpha_c'].values):.4f}, {np.nanmax(ds['alpha_c'].values):.4f}]", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--random", type=int, default=0, metavar="COUNT")
    ap.add_argument("--monte-carlo", type=int, default=0, metavar="SAMPLES")
    ap.add_argument("--workers", default="1,2", help="worker counts, comma-separated (default 1,2)")
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--out", type=Path, help="the Monte Carlo's store (default: a temporary one)")
    ap.add_argument("--resume", action="store_true", help="continue the Monte Carlo in --out")
    args = ap.parse_args()
    workers = [int(w) for w in args.workers.split(",")]
    if args.random:
        random_study(args.random, workers, args.n)
    if args.monte_carlo:
        monte_carlo(args.monte_carlo, workers[-1], args.n, args.out, args.resume)


if __name__ == "__main__":
    main()
