"""Open-loop simulation benchmark: accuracy per second of the two schemes (issue 11, item 4a).

Plant: paper example 1 with G3_2 removed (a well-posed open loop), t in [0, 3], u = 0.  The initial
data violate (hyprfref3) at (z, t) = (1, 0): jumps leave there into x_- and are reflected for ever
between x_- and x_+ (Q_+ = I, Q_- = -2 I), and x_-(0) feeds them into w(1) = H_3^1 x_-(0).
Error: max over the stored times (n_out = 301) of the relative error of the norm trajectory
(||w||_w^2 + ||x||^2)^{1/2} against a reference from the characteristic scheme, Richardson-
extrapolated in n_w and dt (both second order there):
    R = N(256, 1/8192) + [N(256, 1/8192) - N(128, 1/8192)] / 3 + [N(128, 1/8192) - N(128, 1/4096)] / 3
(with n_w = 512 instead it changes by 1e-8; it agrees with the FD run n_w = 256, n_x = 1024, CFL 1/2
to 5e-7 at t = 3, and by 6e-4 at most, which is that run's own error: FD converges to R like
1.5e-3, 1.0e-3, 6e-4 for n_x = 256, 512, 1024).  See docs/simulation-numerics.md.

Wall clock per run; the first run (numba loading the compiled step loop of the characteristic
scheme, once per process) is not timed.  The machine is shared: figures vary by up to 2x with the load.

Run:  python benchmarks/simulate_open_loop.py            (about 2 minutes; wall clock per run)
      OPENBLAS_NUM_THREADS=1 python benchmarks/simulate_open_loop.py   (on a loaded machine)

Measured with the second command on the shared 2-core machine (load average 1.4-2.8):
    fd               32  128 CFL 1     0.45 s  3.60e-03      characteristics  32 dt 1/1024   0.14 s  2.23e-03
    fd               64  256 CFL 2     1.15 s  2.85e-03      characteristics  64 dt 1/1024   0.18 s  6.66e-04
    fd               64  256 CFL 1     2.40 s  1.87e-03      characteristics  64 dt 1/1536   0.28 s  4.39e-04
    fd              128  512 CFL 1    12.1 s   1.22e-03      characteristics  64 dt 1/2048   0.44 s  5.85e-04
                                                             characteristics 128 dt 1/4096   1.62 s  1.18e-04
Target of item 4a (1e-3 in under 2 s): met, 4.4e-4 in 0.28 s.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from backstepping import Plant
from backstepping.simulate import SimulationOptions, simulate_open_loop

ROOT = Path(__file__).resolve().parents[1]
T_END = 3.0
LAM_MAX = 8.0  # max |lambda| of example 1: the FD CFL step is h_x / 8


def run(plant: Plant, options: SimulationOptions) -> tuple[np.ndarray, float, int]:
    """(norm trajectory, wall clock seconds, steps) of one simulation."""
    t0 = time.perf_counter()
    res = simulate_open_loop(plant, t_end=T_END, options=options)
    return res.norm, time.perf_counter() - t0, res.steps


def reference(plant: Plant) -> np.ndarray:
    """The Richardson-extrapolated characteristic reference of the module docstring."""
    n = {
        (nw, inv): run(plant, SimulationOptions(n_w=nw, dt=1.0 / inv, scheme="characteristics"))[0]
        for nw, inv in ((128, 4096), (128, 8192), (256, 8192))
    }
    return n[256, 8192] + (n[256, 8192] - n[128, 8192]) / 3.0 + (n[128, 8192] - n[128, 4096]) / 3.0


def main() -> None:
    plant = Plant.from_toml(ROOT / "examples" / "paper-example-1.toml").without("G3_2")
    run(plant, SimulationOptions(n_w=16, dt=1.0 / 256, scheme="characteristics"))  # numba warm-up
    ref = reference(plant)
    print(f"{'scheme':>16} {'n_w':>5} {'n_x':>5} {'dt':>10} {'steps':>6} {'time [s]':>9} {'max rel. err':>12} {'at t':>5}")
    cases: list[tuple[str, int, int, float]] = [
        ("fd", 32, 128, 1.0 / 128 / LAM_MAX),
        ("fd", 64, 256, 2.0 / 256 / LAM_MAX),
        ("fd", 64, 256, 1.0 / 256 / LAM_MAX),
        ("fd", 128, 512, 1.0 / 512 / LAM_MAX),
        ("characteristics", 32, 256, 1.0 / 1024),
        ("characteristics", 64, 256, 1.0 / 1024),
        ("characteristics", 64, 256, 1.0 / 1536),
        ("characteristics", 64, 256, 1.0 / 2048),
        ("characteristics", 128, 256, 1.0 / 4096),
    ]
    for scheme, n_w, n_x, dt in cases:
        norm, seconds, steps = run(plant, SimulationOptions(n_w=n_w, n_x=n_x, dt=dt, scheme=scheme))
        err = np.abs(norm - ref) / ref
        k = int(np.argmax(err))
        print(f"{scheme:>16} {n_w:5d} {n_x:5d} {dt:10.3e} {steps:6d} {seconds:9.3f} {err[k]:12.2e} {k * T_END / (ref.size - 1):5.2f}")
    print(f"reference norm at t = 3: {ref[-1]:.6f}")


if __name__ == "__main__":
    main()
