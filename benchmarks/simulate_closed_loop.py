"""Closed-loop simulation benchmark: accuracy per second of the two schemes (issue 11, item 4b).

Plant: paper example 1 under its state feedback (sff1), (sfb2), designed with mu_c = 3 on the kernel
grid n = 200 (``design_state_feedback``; its time is not counted), t in [0, 3].  The closed-loop
BC x_-(1, 0+) = int k_w w_0 + int k_x x_0 != x_-(1, 0) launches a jump; it leaves the target
coordinates by t = D = 0.634, and the norm then decays like exp(-5.32 t) (4e-7 at t = 3).
Error: max over the stored times (n_out = 301) of the relative error of the norm trajectory against
    R = N(256, 1/8192) + [N(256, 1/8192) - N(128, 1/8192)] / 3 + [N(128, 1/8192) - N(128, 1/4096)] / 3
of the characteristic scheme (see docs/simulation-numerics.md for the checks of R: n_w = 512 and
dt = 1/16384 in place of 256 and 1/8192 move it by less than the errors below).  The largest errors
sit at t = 0.41..0.42 (the n_w part, x_+ fed by G_1[w] while the jump in w(1) diffuses) and at
t = 3 (the decay rate).

Wall clock per run; the first run (numba loading its compiled step loop, about 0.5 s once per
process) is not timed.  The machine is shared: figures vary by up to 2x with the load.

Run:  OPENBLAS_NUM_THREADS=1 python benchmarks/simulate_closed_loop.py          (about 2 minutes)

Measured with that command on the shared 2-core machine (load average 1.4-2.8; design 2.2 s):
    fd               64  256 CFL 1      2.28 s  1.07e-03      characteristics  128 dt 1/2048  0.56 s  8.06e-05
    fd               64  256 CFL 1/2    4.31 s  1.23e-03      characteristics  160 dt 1/2048  0.62 s  7.48e-05
    characteristics  64 dt 1/1024       0.18 s  4.74e-04      characteristics  192 dt 1/2560  0.89 s  4.62e-05
    characteristics 128 dt 1/1024       0.21 s  2.57e-04      characteristics  128 dt 1/3072  1.16 s  7.85e-05
    characteristics  96 dt 1/2048       0.54 s  1.40e-04
Target of item 4b (1e-4 in under 1 s): met, 8.1e-5 in 0.56 s (before: 1.7e-4 in 1.9 s).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from backstepping import Plant
from backstepping.design.state_feedback import design_state_feedback
from backstepping.simulate import (
    GainFunction,
    SimulationOptions,
    simulate_state_feedback,
)

ROOT = Path(__file__).resolve().parents[1]
T_END = 3.0
LAM_MAX = 8.0


def run(plant: Plant, k_w: GainFunction, k_x: GainFunction, options: SimulationOptions) -> tuple[np.ndarray, float, int]:
    """(norm trajectory, wall clock seconds, steps) of one closed-loop simulation."""
    t0 = time.perf_counter()
    res = simulate_state_feedback(plant, k_w=k_w, k_x=k_x, t_end=T_END, options=options)
    return res.norm, time.perf_counter() - t0, res.steps


def main() -> None:
    plant = Plant.from_toml(ROOT / "examples" / "paper-example-1.toml")
    t0 = time.perf_counter()
    design = design_state_feedback(plant, mu_c=3.0, n=200)
    print(f"design (not counted): {time.perf_counter() - t0:.2f} s")
    k_w, k_x = design.k_w, design.k_x
    run(plant, k_w, k_x, SimulationOptions(n_w=16, dt=1.0 / 256, scheme="characteristics"))  # numba warm-up
    n = {
        (nw, inv): run(plant, k_w, k_x, SimulationOptions(n_w=nw, dt=1.0 / inv, scheme="characteristics"))[0]
        for nw, inv in ((128, 4096), (128, 8192), (256, 8192))
    }
    ref = n[256, 8192] + (n[256, 8192] - n[128, 8192]) / 3.0 + (n[128, 8192] - n[128, 4096]) / 3.0
    print(f"{'scheme':>16} {'n_w':>5} {'n_x':>5} {'dt':>10} {'steps':>6} {'time [s]':>9} {'max rel. err':>12} {'at t':>5} {'t >= 0.6':>9}")
    cases: list[tuple[str, int, int, float]] = [
        ("fd", 64, 256, 1.0 / 256 / LAM_MAX),
        ("fd", 64, 256, 0.5 / 256 / LAM_MAX),
        ("characteristics", 64, 256, 1.0 / 1024),
        ("characteristics", 128, 256, 1.0 / 1024),
        ("characteristics", 96, 256, 1.0 / 2048),
        ("characteristics", 128, 256, 1.0 / 2048),
        ("characteristics", 160, 256, 1.0 / 2048),
        ("characteristics", 192, 256, 1.0 / 2560),
        ("characteristics", 128, 256, 1.0 / 3072),
    ]
    late = round(0.6 / T_END * (ref.size - 1))
    for scheme, n_w, n_x, dt in cases:
        norm, seconds, steps = run(plant, k_w, k_x, SimulationOptions(n_w=n_w, n_x=n_x, dt=dt, scheme=scheme))
        err = np.abs(norm - ref) / ref
        k = int(np.argmax(err))
        print(f"{scheme:>16} {n_w:5d} {n_x:5d} {dt:10.3e} {steps:6d} {seconds:9.3f} {err[k]:12.2e} "
              f"{k * T_END / (ref.size - 1):5.2f} {err[late:].max():9.2e}")
    print(f"reference norm at t = 3: {ref[-1]:.6e}")


if __name__ == "__main__":
    main()
