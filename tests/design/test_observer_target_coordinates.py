"""End to end (issue requirement): the simulated observer error of example 2, seen in target coordinates.

"e~_+ vanishes for t >= D_+, and epsilon_w follows (parasysoet3), (obsprb), to tolerances that
shrink under refinement."  The compensator of Section V on the paper's example 2 (mu_o = 6,
mu_c = 3) is simulated, and its error (e_w, e) = (w - w_hat, x - x_hat) of (obse) is mapped by
``backstepping.design.transforms`` (product integration against the P1 interpolant of the
simulated states) into the coordinates of Section IV:

* e~ = T-bar_x[e] (bcoordobs), all n rows: the P1 collocation solution of e~ - int_0^z K-bar e~ = e
  (K-bar with all columns, its jump lines respected), i.e. the discrete reciprocity relation;
* e~_w = T-bar_w[e_w] = e_w + int_z^1 P-bar_I e_w (P-bar_I from the design's grid values);
* eps_w = e~_w - int_0^1 N-bar e~_- and e~_- = e-bar_- - int_0^z Q-bar e-bar_- (obsfinaltraf).

The target (obset3) says: e~_+ is transported with zero inflow (hypsysot33), (hyprfref3ot3), so it
vanishes for t >= D_+; for example 2 (H couplings: H_3^1 only) H-bar_i^+[e~_+] = 0 for i = 2, 3
at all times and H-bar_1^+[e~_+] = 0 once e~_+ = 0, so for t >= D_+ eps_w obeys
eps_t = Theta eps'' - mu_o eps, eps'(0) = -int_0^1 F-bar_0 eps, eps(1) = 0, which an independent
Chebyshev solver integrates here from eps_w(t0); e-bar_- is transported, (hypsysot3), with the
inflow (obsfinendrb) e-bar_-(1) = -int A-hat_0 e-bar_- + G_3^2 P-bar(1, 1) eps_w(1) + G_3^2 eps_w'(1).
e-bar_- does NOT vanish for t >= D: (obsfinendrb) drives it by eps_w'(1), which only decays
exponentially (||e-bar_-(D)|| = 8.6e-3, |eps_w'(1, D)| ~ 2e-3; both decay like e^{-8.3 t}).

Measured (2026-12-18, t_end = 1.5, 301 outputs, levels (n, n_w, n_x); the third level
(400, 128, 512), 92 s, only for the orders; norms L2 in z; SMEAR = 0.05):

=============================================  =========  =========  =========  ==========
quantity                                       (100,32,   (200,64,   (400,128,  ratios
                                               128)       256)       512)
=============================================  =========  =========  =========  ==========
max_{t<D_+} ||e~_+||                           0.998      0.998      0.998
max_{D_+<=t<D_++SMEAR} ||e~_+|| (smear)        1.76e-3    8.04e-4    3.04e-4    2.2, 2.6
max_{t>=D_++SMEAR} ||e~_+||                    1.75e-5    6.15e-6    2.18e-6    2.8, 2.8
max_{t>=D_++SMEAR} ||e~_+|| / ||e||            3.07e-4    1.07e-4    3.79e-5    2.9, 2.8
max_t |eps_w(1)|                               3.19e-6    7.66e-7    2.23e-7    4.2, 3.4
max_{t>=D_+} |eps_w'(0) + int F-bar_0 eps_w|   1.12e-3    2.65e-4    6.06e-5    4.2, 4.4
eps_w vs target solver, max rel. to t0         1.58e-3    3.93e-4    9.74e-5    4.0, 4.0
eps_w vs target solver, rel. at t_end          1.33e-2    3.46e-3    9.26e-4    3.8, 3.7
e-bar_- vs characteristics (lag 0.1), rel.     2.24e-4    5.56e-5    1.27e-5    4.0, 4.4
max_{t>=D_++SMEAR} |(obsfinendrb) residual|    1.55e-3    4.01e-4    1.14e-4    3.9, 3.5
resolvent route - collocation, max_t ||.||     2.71e-4    1.26e-4    5.97e-5    2.1, 2.1
=============================================  =========  =========  =========  ==========

The eps_w comparison starts at t0, the first output >= D_+ + SMEAR (||eps_w(t0)|| = 0.0268);
"max rel. to t0" is max_t ||eps_sim - eps_ref|| / ||eps_w(t0)||, "rel. at t_end" the same
difference at t = 1.5 over ||eps_w(1.5)|| (eps_w has decayed by 3e-5 by then: this one measures the
decay rate, error ~ 2.9e-3 / unit time at level 2).  The wrong targets fail clearly at level 2:
F-bar_0 = 0 gives 2.6e-2 (end 0.43), mu_o = 0 gives 0.33 (end 1.2e3).  |eps_w'(0)| <= 9.2e-3 and
|e-bar_-(1)| <= 0.036 over the windows of the two boundary residuals.

Orders.  Everything converges at order 2 except e~_+ (order 1.5, ratio 2.85).  The e~_+ residual
is not the transforms': K-bar of n = 100, 200, 400 gives the same e~_+ to 3 digits (and the
quadrature contributes < 3e-7 relative), and reading e near z = 0 with its sqrt(z) term (the
response to the z^{-1/2} gain) instead of P1 changes it by <= 15 %.  Its profile is a defect entering
at z = 0+ and transported (e~_+(1)/e~_+(0+) = e^{|alpha_o| D_+} = 9.2), i.e. it is in the simulated
error itself, at the sensor end where L ~ z^{-1/2}.  Splitting it (simulate_observer, t = 0.75,
||e~_+|| / ||e||): with the design fixed at n = 400 the simulation grids (32, 128) -> (64, 256) ->
(128, 512) give 5.40e-5, 1.95e-5, 7.56e-6 (ratios 2.77, 2.58; less the design's part, ~1.3e-6
extrapolated from the differences below, 2.89, 2.89: order 1.53), and the design at fixed grids
adds 3.4e-6 (n = 100 -> 200) and 1.6e-6 (200 -> 400) at all three grids: this part
sits in the gain L on [0, 0.05) (exchanging L there, and only there, reproduces it), where the
bounded part of L behaves like b0 + b1 sqrt(z) and is graded only inside the first cell of the
design grid (its P1 error peaks at z = 1.5 h: 2.8e-4, 2.0e-4, 1.5e-4 in L_32 (1-based) for
n = 100, 200, 400).  The nodal simulated e itself converges at order 2 (ratios 4.0).

Checked once, not here: T-bar_w by P-bar_I agrees with the P1 collocation of
e_w = e~_w - int_z^1 P-bar e~_w to 2.4e-4, 6.0e-5 (P-bar against its resolvent, order 2); the
quadrature of N-bar changes eps_w by < 2e-11 (5 Gauss points, 1600 panels), that of Q-bar
e-bar_- by < 2e-7 (4 vs 12 Gauss points).  The resolvent route of the issue (K-bar_I by
``volterra_resolvent``, Nystrom trapezoid on the uniform grid, as ``controller_kernels`` computes
K_I) is first order because the jump lines of K-bar cross its cells (last row of the table); the
transforms use the collocation route.  eps_w(1) = -int N-bar(1, .) e~_- is not exactly 0:
N-bar(1, zeta) = H-bar_{3,-} = 0 holds at the time levels of N~ (x = 1 - zeta) but not between
them, where N~'s exact corner layer meets its linearly interpolated remainder (max over
zeta < 0.999: 3.9e-6, 1.6e-6, 4.9e-7 for n = 100, 200, 400, near zeta = 0.75).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import cumulative_trapezoid, quad
from scipy.interpolate import BarycentricInterpolator, CubicSpline

from backstepping import Plant
from backstepping.design.observer import design_observer
from backstepping.design.state_feedback import design_state_feedback
from backstepping.design.transforms import (
    ObserverTargetCoordinates,
    ObserverTargetTransforms,
    _sqrt_end_integration,
    observer_hyperbolic_transform,
    observer_target_transforms,
)
from backstepping.kernels.hyperbolic import solve_observer_hyperbolic_kernel_for
from backstepping.plantfile import load_plant
from backstepping.simulate import SimulationOptions
from backstepping.simulate.observer import simulate_compensator

EXAMPLES = Path(__file__).resolve().parents[2] / "src" / "backstepping" / "examples"
LEVELS = ((100, 32, 128), (200, 64, 256))
T_END = 1.5
N_OUT = 301
MU_O = 6.0
MU_C = 3.0
SMEAR = 0.05  # the jumps launched at t = 0 (inconsistent data) leave e~_+ through z = 1 within this time after D_+
LAG = 20  # outputs (0.1) between the compared e-bar_- profiles


@dataclass(frozen=True)
class Run:
    level: tuple[int, int, int]
    design: object
    K_full: object
    t: np.ndarray
    z_w: np.ndarray
    z_x: np.ndarray
    e_w: np.ndarray
    e: np.ndarray
    transforms: ObserverTargetTransforms
    tc: ObserverTargetCoordinates


def l2(f: np.ndarray, z: np.ndarray) -> np.ndarray:
    """L2 norm in z of (..., components, len(z)) (trapezoid rule on the grid)."""
    return np.sqrt(np.trapezoid(np.sum(f**2, axis=-2), z, axis=-1))


def make_run(plant: Plant, level: tuple[int, int, int]) -> Run:
    n, n_w, n_x = level
    obs = design_observer(plant, mu_o=MU_O, n=n)
    sf = design_state_feedback(plant, mu_c=MU_C, n=n)
    res = simulate_compensator(plant, gains=obs.gains, k_w=sf.k_w, k_x=sf.k_x, t_end=T_END,
                               options=SimulationOptions(n_w=n_w, n_x=n_x, n_out=N_OUT))
    K_full = solve_observer_hyperbolic_kernel_for(plant, n=n, columns="all")
    e_w = res.w - res.w_hat
    e = res.x - res.x_hat
    tr = observer_target_transforms(obs, res.z_w, res.z_x, K_full=K_full)
    return Run(level, obs, K_full, res.t, res.z_w, res.z_x, e_w, e, tr, tr.apply(e_w, e))


@pytest.fixture(scope="module")
def example2() -> Plant:
    return load_plant(EXAMPLES / "paper-example-2.toml")


@pytest.fixture(scope="module")
def runs(example2: Plant) -> dict[tuple[int, int, int], Run]:
    return {lev: make_run(example2, lev) for lev in LEVELS}


# ------------------------------------------------------------------------------ e~_+


def e_plus_numbers(plant: Plant, r: Run) -> SimpleNamespace:
    Dp = plant.D_plus
    ep = l2(r.tc.e_tilde_plus, r.z_x)
    en = l2(r.e, r.z_x)
    late = r.t >= Dp + SMEAR
    return SimpleNamespace(before=ep[r.t < Dp].max(), smear=ep[(r.t >= Dp) & ~late].max(), after=ep[late].max(),
                           rel=(ep[late] / en[late]).max())


def test_e_tilde_plus_vanishes_after_D_plus(example2: Plant, runs: dict) -> None:
    """||e~_+(t)|| is O(1) before D_+ and vanishes after it, to a residual of order 1.5 (see the
    module docstring: the simulated error at the sensor end z = 0, not the transforms)."""
    res = [e_plus_numbers(example2, runs[lev]) for lev in LEVELS]
    for lev, c in zip(LEVELS, res, strict=True):
        print(lev, f"before {c.before:.4f}, smear {c.smear:.3e}, after {c.after:.3e}, after/||e|| {c.rel:.3e}")
    a, b = res
    print("ratios: smear", a.smear / b.smear, "after", a.after / b.after, "rel", a.rel / b.rel)
    assert min(c.before for c in res) > 0.9  # 0.998: e~_+ of the initial error
    assert a.after < 2.5e-5 and b.after < 9e-6  # 1.75e-5, 6.15e-6
    assert a.after / b.after > 2.5  # 2.84 (order 1.5)
    assert a.rel < 4.3e-4 and b.rel < 1.5e-4  # 3.07e-4, 1.07e-4
    assert a.rel / b.rel > 2.5  # 2.87
    # the smeared jumps of the initial error leaving through z = 1 (first order, like the controller's)
    assert a.smear < 2.5e-3 and b.smear < 1.2e-3  # 1.76e-3, 8.04e-4
    assert a.smear / b.smear > 1.8  # 2.19


def test_e_tilde_plus_residual_does_not_depend_on_the_transform(example2: Plant, runs: dict) -> None:
    """The e~_+ residual after D_+ is the simulated error's: the transform built from K-bar of twice
    the resolution (and a differently placed kernel grid) gives the same e~_+ to < 1 % of it."""
    r = runs[LEVELS[-1]]
    K2 = solve_observer_hyperbolic_kernel_for(example2, n=2 * r.level[0], columns="all")
    late = r.t >= example2.D_plus + SMEAR
    fine = observer_hyperbolic_transform(K2, r.z_x).apply(r.e[late])
    d = l2(fine[:, 2:] - r.tc.e_tilde_plus[late], r.z_x).max()
    size = l2(r.tc.e_tilde_plus[late], r.z_x).max()
    print(f"K-bar n = {r.level[0]} vs {2 * r.level[0]}: max_t ||d e~_+|| = {d:.3e}, residual {size:.3e}")
    assert d < 0.01 * size  # 2.6e-9 vs 6.15e-6


# ------------------------------------------------------------------------------ eps_w


def _cheb(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev points on [0, 1] (ascending) and the differentiation matrix d/dz."""
    j = np.arange(N + 1)
    x = np.cos(np.pi * j / N)
    c = np.where((j == 0) | (j == N), 2.0, 1.0) * (-1.0) ** j
    X = x[:, None] - x[None, :]
    D = np.outer(c, 1.0 / c) / (X + np.eye(N + 1))
    D -= np.diag(D.sum(axis=1))
    return 0.5 * (1.0 - x), -2.0 * D


def _functional_weights(zc: np.ndarray, F0, breaks) -> np.ndarray:  # type: ignore[no-untyped-def]
    """W[i, k, j] = int_0^1 F0_ik(s) l_j(s) ds, l_j the Lagrange basis on the Chebyshev points zc
    (6-point Gauss on 64 panels per piece, pieces cut at ``breaks``, where F0 kinks)."""
    edges = np.unique(np.concatenate([[0.0, 1.0], np.asarray(breaks, dtype=float)]))
    gx, gw = np.polynomial.legendre.leggauss(6)
    S, Wt = [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        e = np.linspace(a, b, 65)
        half = 0.5 * np.diff(e)
        S.append(((0.5 * (e[1:] + e[:-1]))[:, None] + half[:, None] * gx).ravel())
        Wt.append((half[:, None] * gw).ravel())
    s, w = np.concatenate(S), np.concatenate(Wt)
    basis = np.stack([BarycentricInterpolator(zc, np.eye(zc.size)[j])(s) for j in range(zc.size)], axis=1)
    return np.einsum("s,sik,sj->ikj", w, np.asarray(F0(s), dtype=float), basis)


def target_parabolic_solver(theta, F0, mu: float, *, breaks=(), N: int = 64):  # type: ignore[no-untyped-def]
    """Own solver of (parasysoet3)-(obsprb) with e~_+ = 0:
    eps_t = Theta eps'' - mu eps, eps'(0) = -int_0^1 F0(s) eps(s) ds, eps(1) = 0.

    Chebyshev collocation (the Dirichlet node removed, the values at z = 0 eliminated by the
    nonlocal Robin rows, their integral exact on the interpolant), exact in time (matrix
    exponential).  Returns (z, advance(u0 on z, dt, steps) -> (steps+1, m, N+1))."""
    z, D = _cheb(N)
    D2 = D @ D
    inner = np.arange(1, N)
    th = theta(z[inner])  # (N-1, m)
    m, k = th.shape[1], N - 1
    W = _functional_weights(z, F0, breaks)  # (m, m, N+1)
    # Robin rows: D[0, 0] b_i + D[0, inner] u_i + sum_k (W[i, k, 0] b_k + W[i, k, inner] u_k) = 0
    Bm = D[0, 0] * np.eye(m) + W[:, :, 0]
    Cm = np.zeros((m, m * k))
    for i in range(m):
        Cm[i, i * k:(i + 1) * k] += D[0, inner]
        for kk in range(m):
            Cm[i, kk * k:(kk + 1) * k] += W[i, kk, inner]
    Bmap = -np.linalg.solve(Bm, Cm)  # eps(0) = Bmap u
    A = np.zeros((m * k, m * k))
    for i in range(m):
        blk = slice(i * k, (i + 1) * k)
        A[blk, blk] += th[:, i, None] * D2[np.ix_(inner, inner)] - mu * np.eye(k)
        A[blk, :] += th[:, i, None] * np.outer(D2[inner, 0], Bmap[i])

    def advance(u0: np.ndarray, dt: float, steps: int) -> np.ndarray:
        E = sla.expm(A * dt)
        u = np.concatenate([u0[i, inner] for i in range(m)])
        out = np.zeros((steps + 1, m, N + 1))
        for s in range(steps + 1):
            b = Bmap @ u
            for i in range(m):
                out[s, i, inner] = u[i * k:(i + 1) * k]
                out[s, i, 0] = b[i]
            u = E @ u
        return out

    return z, advance


def _F0_breaks(design) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Where F-bar_0 kinks: the z* of the dual parabolic kernel (start of its artificial region)."""
    zs = np.asarray(design.kernels.P.dual.z_star, dtype=float).ravel()
    return zs[np.isfinite(zs)]


def compare_with_target(r: Run, plant: Plant, *, F0=None, mu: float = MU_O) -> SimpleNamespace:  # type: ignore[no-untyped-def]
    """From eps_w(t0), t0 the first output >= D_+ + SMEAR, the own solver's eps against the simulated one."""
    k0 = int(np.flatnonzero(r.t >= plant.D_plus + SMEAR)[0])
    dt = float(r.t[1] - r.t[0])
    assert np.allclose(np.diff(r.t), dt)
    F0 = r.design.kernels.P.F0_bar if F0 is None else F0
    zc, advance = target_parabolic_solver(plant.Theta, F0, mu, breaks=_F0_breaks(r.design))
    eps = r.tc.eps_w
    u0 = np.stack([CubicSpline(r.z_w, eps[k0, i])(zc) for i in range(eps.shape[1])])
    ref = advance(u0, dt, len(r.t) - 1 - k0)  # (steps+1, m, N+1) at t[k0:]
    ref_w = np.stack([np.stack([BarycentricInterpolator(zc, ref[s, i])(r.z_w) for i in range(ref.shape[1])])
                      for s in range(ref.shape[0])])
    diff = l2(ref_w - eps[k0:], r.z_w)
    size = l2(eps[k0:], r.z_w)
    return SimpleNamespace(t0=r.t[k0], size=size[0], rel=diff.max() / size[0], rel_end=diff[-1] / size[-1])


def test_eps_w_follows_its_target_after_D_plus(example2: Plant, runs: dict) -> None:
    """For t >= D_+ (+ SMEAR) the simulated eps_w is the solution of (parasysoet3)-(obsprb) with
    e~_+ = 0 from eps_w(t0), computed by an own Chebyshev solver, to a difference of order 2."""
    res = [compare_with_target(runs[lev], example2) for lev in LEVELS]
    for lev, c in zip(LEVELS, res, strict=True):
        print(lev, f"t0 = {c.t0:.4f}, ||eps(t0)|| = {c.size:.4f}, max rel diff {c.rel:.3e}, at t_end {c.rel_end:.3e}")
    a, b = res
    print("ratios", a.rel / b.rel, a.rel_end / b.rel_end)
    assert min(c.size for c in res) > 0.02  # 0.0268: not a trivially small state
    assert a.rel < 2.2e-3 and b.rel < 5.5e-4  # 1.58e-3, 3.93e-4
    assert a.rel / b.rel > 3.3  # 4.0
    assert a.rel_end < 1.9e-2 and b.rel_end < 4.9e-3  # 1.33e-2, 3.46e-3
    assert a.rel_end / b.rel_end > 3.2  # 3.8
    # the comparison has teeth: without F-bar_0 (or with mu_o = 0) the target does not fit
    r = runs[LEVELS[-1]]
    no_f0 = compare_with_target(r, example2, F0=lambda s: np.zeros(np.shape(s) + (2, 2)))
    no_mu = compare_with_target(r, example2, mu=0.0)
    print(f"wrong targets: F0 = 0: {no_f0.rel:.3e} (end {no_f0.rel_end:.3e}), mu_o = 0: {no_mu.rel:.3e} (end {no_mu.rel_end:.3e})")
    assert no_f0.rel > 30 * b.rel and no_mu.rel > 300 * b.rel  # 2.6e-2, 0.33
    assert no_f0.rel_end > 50 * b.rel_end and no_mu.rel_end > 1e4 * b.rel_end  # 0.43, 1.2e3


def robin_residual(r: Run) -> np.ndarray:
    """|eps_w'(0) + int_0^1 F-bar_0 eps_w| per output (eps_w'(0) by the one-sided 3-point rule on z_w,
    the integral exact for the P1 eps_w, 4-point Gauss on panels cut at the kinks of F-bar_0)."""
    eps = r.tc.eps_w
    h = r.z_w[1] - r.z_w[0]
    d0 = (-3.0 * eps[..., 0] + 4.0 * eps[..., 1] - eps[..., 2]) / (2.0 * h)
    gx, gw = np.polynomial.legendre.leggauss(4)
    edges = np.unique(np.concatenate([r.z_w, _F0_breaks(r.design), np.linspace(0.0, 1.0, 257)]))
    half = 0.5 * np.diff(edges)
    s = ((0.5 * (edges[1:] + edges[:-1]))[:, None] + half[:, None] * gx).ravel()
    w = (half[:, None] * gw).ravel()
    ev = np.stack([np.stack([np.interp(s, r.z_w, eps[k, i]) for i in range(eps.shape[1])]) for k in range(len(r.t))])
    integ = np.einsum("s,sik,tks->ti", w, r.design.kernels.P.F0_bar(s), ev)
    return np.abs(d0 + integ).max(axis=1)


def test_eps_w_boundary_lines(example2: Plant, runs: dict) -> None:
    """(obsprb) for example 2: eps_w(1) = H-bar_3^+[e~_+] = 0 at all t (e_w(1) = 0 exactly there,
    so this is -int N-bar(1, .) e~_-, N-bar(1, .) = H-bar_{3,-} = 0), and the nonlocal Robin line
    eps_w'(0) = -int F-bar_0 eps_w (H-bar_2 = 0) for t >= D_+ (before, the smoothing of the
    inconsistent initial error is not resolved by the 3-point derivative on z_w)."""
    ends, robs = [], []
    for lev in LEVELS:
        r = runs[lev]
        ends.append(np.abs(r.tc.eps_w[..., -1]).max())
        robs.append(robin_residual(r)[r.t >= example2.D_plus].max())
    print("max_t |eps_w(1)|", ends, "ratio", ends[0] / ends[1])
    print("max_{t>=D_+} |eps_w'(0) + int F0 eps_w|", robs, "ratio", robs[0] / robs[1])
    assert ends[0] < 4.5e-6 and ends[1] < 1.1e-6  # 3.19e-6, 7.66e-7
    assert ends[0] / ends[1] > 3.3  # 4.2
    assert robs[0] < 1.6e-3 and robs[1] < 3.8e-4  # 1.12e-3, 2.65e-4 (|eps_w'(0)| <= 9.2e-3 there)
    assert robs[0] / robs[1] > 3.3  # 4.2


# ------------------------------------------------------------------------------ e-bar_-


def ebar_numbers(plant: Plant, r: Run) -> SimpleNamespace:
    """e-bar_- against its characteristics over LAG outputs (both ends >= D_+ + SMEAR), relative
    to ||e-bar_-(t - lag)||, and the residual of the inflow condition (obsfinendrb) for
    t >= D_+ + SMEAR (e~_+ = 0; eps_w'(1) by the one-sided 3-point rule)."""
    eb = r.tc.e_bar_minus
    m = eb.shape[1]
    zf = np.linspace(0.0, 1.0, 20001)
    lam = plant.Lambda(zf)[:, :m]
    Phi = [cumulative_trapezoid(1.0 / lam[:, i], zf, initial=0.0) for i in range(m)]
    tau = float(r.t[LAG] - r.t[0])
    nb = l2(eb, r.z_x)
    worst = 0.0
    for k in range(LAG, len(r.t)):
        if r.t[k - LAG] < plant.D_plus + SMEAR:
            continue
        d = np.zeros((m, r.z_x.size))
        for i in range(m):  # e-bar_i(z, t) = e-bar_i(Z, t - tau), Phi_i(Z) = Phi_i(z) + tau
            Z = np.interp(np.interp(r.z_x, zf, Phi[i]) + tau, Phi[i], zf, right=np.nan)
            ok = np.isfinite(Z)
            d[i, ok] = eb[k, i, ok] - np.interp(Z[ok], r.z_x, eb[k - LAG, i])
        worst = max(worst, float(l2(d, r.z_x) / nb[k - LAG]))
    # inflow: e-bar_-(1) = -int A-hat_0 e-bar_- + G_3^2 P-bar(1, 1) eps_w(1) + G_3^2 eps_w'(1)
    obs = r.design
    eps = r.tc.eps_w
    h = r.z_w[1] - r.z_w[0]
    d1 = (3.0 * eps[..., -1] - 4.0 * eps[..., -2] + eps[..., -3]) / (2.0 * h)
    gx, gw = np.polynomial.legendre.leggauss(3)
    half = 0.5 * np.diff(r.z_x)
    s = ((0.5 * (r.z_x[1:] + r.z_x[:-1]))[:, None] + half[:, None] * gx).ravel()
    w = (half[:, None] * gw).ravel()
    ev = np.stack([np.stack([np.interp(s, r.z_x, eb[k, i]) for i in range(m)]) for k in range(len(r.t))])
    integ = np.einsum("s,sij,tjs->ti", w, obs.Q.A0_hat(s), ev)
    G = plant.block("G3_2").value()
    P11 = obs.kernels.P.P_bar_11
    rhs = -integ + np.einsum("ij,tj->ti", G @ P11, eps[..., -1]) + np.einsum("ij,tj->ti", G, d1)
    late = r.t >= plant.D_plus + SMEAR
    kD = int(np.flatnonzero(r.t >= plant.D)[0])
    return SimpleNamespace(transport=worst, inflow=np.abs(eb[late, :, -1] - rhs[late]).max(),
                           inflow_size=np.abs(eb[late, :, -1]).max(), at_D=nb[kD], d1_at_D=np.abs(d1[kD]).max())


def test_e_bar_minus_is_transported_with_the_inflow_of_the_target(example2: Plant, runs: dict) -> None:
    """(hypsysot3): after D_+ e-bar_- = T_Q^{-1}[e~_-] is pure transport (Q-bar removes the
    injection ^-L~ e~_-(0)), and its inflow is (obsfinendrb); it does not vanish at t = D, being
    driven by eps_w'(1)."""
    res = [ebar_numbers(example2, runs[lev]) for lev in LEVELS]
    for lev, c in zip(LEVELS, res, strict=True):
        print(lev, f"transport {c.transport:.3e}, inflow residual {c.inflow:.3e} (|e-bar(1)| <= {c.inflow_size:.3e}),"
              f" ||e-bar(D)|| = {c.at_D:.3e}, |eps'(1, D)| = {c.d1_at_D:.3e}")
    a, b = res
    print("ratios", a.transport / b.transport, a.inflow / b.inflow)
    assert a.transport < 3.2e-4 and b.transport < 8e-5  # 2.24e-4, 5.56e-5
    assert a.transport / b.transport > 3.3  # 4.0
    assert a.inflow < 2.2e-3 and b.inflow < 5.6e-4  # 1.55e-3, 4.01e-4 (|e-bar(1)| <= 0.036)
    assert a.inflow / b.inflow > 3.2  # 3.9
    assert min(c.at_D for c in res) > 5e-3  # 8.6e-3: driven by eps_w'(1) (~2e-3 at t = D)


# ------------------------------------------------------------------------------ the transforms


def test_resolvent_route_is_first_order(runs: dict) -> None:
    """e~ = e + int K-bar_I e with K-bar_I from ``volterra_resolvent`` of K-bar on the uniform grid
    differs from the collocation route by O(h): the jump lines of K-bar cross the grid cells."""
    d = []
    for lev in LEVELS:
        r = runs[lev]
        res = observer_hyperbolic_transform(r.K_full, r.z_x, method="resolvent").apply(r.e)
        d.append(l2(res - r.tc.e_tilde, r.z_x).max())
    print("max_t ||resolvent - collocation||", d, "ratio", d[0] / d[1])
    assert d[0] < 4e-4 and d[1] < 1.8e-4  # 2.71e-4, 1.26e-4
    assert 1.7 < d[0] / d[1] < 2.8  # 2.1: order 1


def test_sqrt_end_integration_against_quad() -> None:
    """int_0^{z_k} K(z_k, zeta) f(zeta) dzeta with K ~ (z_k - zeta)^{-1/2} (the diagonal of Q-bar),
    f P1 on a non-uniform grid: the substitution zeta = z_k - u^2 against adaptive quadrature with
    the algebraic weight."""
    z = np.sort(np.concatenate([[0.0, 1.0], np.random.default_rng(5).uniform(0, 1, 14)]))
    f = np.cos(3 * z)

    def kern(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return ((1.0 + a * b) / np.sqrt(np.maximum(a - b, 1e-300)) + np.exp(b))[:, None, None]

    op = _sqrt_end_integration(kern, z, lambda k, zk: [0.5 * zk], gauss=6)
    got = op.apply(f[None, :])[0]
    for k in range(1, z.size):
        zk = z[k]

        def sing(s: float, zk: float = zk) -> float:
            return (1.0 + zk * s) * np.interp(s, z, f)

        def reg(s: float) -> float:
            return np.exp(s) * np.interp(s, z, f)

        pts = z[:k + 1]
        ref = quad(sing, pts[-2], zk, weight="alg", wvar=(0.0, -0.5), limit=200)[0]  # last panel: the weight
        ref += sum(quad(lambda s: sing(s) / np.sqrt(zk - s), a, b, limit=200)[0]
                   for a, b in zip(pts[:-2], pts[1:-1], strict=True))
        ref += sum(quad(reg, a, b, limit=200)[0] for a, b in zip(pts[:-1], pts[1:], strict=True))
        assert abs(got[k] - ref) < 1e-9 * max(1.0, abs(ref)), (k, got[k], ref)
