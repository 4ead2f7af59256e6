"""Stage-wise commutation of the state feedback transformations (Section III).

For a smooth state and any input, each transformation stage must map the right-hand side and the
boundary conditions of its source system onto those of its target, with residuals that fall
under refinement of the design grid n:

* stage 1, (bcoord) w~ = T_w[w], x~ = T_x[x] (kernels P, ^-K), maps (plant) onto (plantt);
* stage 2, (firstdecouplp) eps_- = x~_- - int N w~, eps~_- = eps_- - int_0^z Q eps_- (kernels N
  of (Ke:fs) and Q of (app:k2)), maps (plantt) onto (plantttf);
* the feedback (sff1), (sfb2) (the gains k_w, k_x) closes (hyprfref3ttf) eps~_-(1) = 0.

How each line is measured (manufactured states: seeded sums of sines plus polynomials, corrected
so that the boundary conditions a line relies on hold exactly; "RHS" means the plant's
right-hand side evaluated analytically and then transformed by the stage):

* Transforms are evaluated *exactly for the design's own interpolants*: T_w by Gauss rules on
  panels cut wherever the P1-on-triangles interpolant of P kinks (its nodes and the diagonal
  crossings, in the characteristic coordinates of each row), T_x on panels cut at the jump and
  kink lines of ^-K (its interpolant is cubic), int N w~ on panels cut at N's nodes, at zeta = z
  (the delta source) and graded into the sqrt(z) corner layers.  The quadrature error is then
  far below the kernel error, so the residuals measure the design.
* (parasyst) in the weak sense: the FD second difference of w~ amplifies the O(h^3) local (non
  smooth) node errors of P by h^-2 (measured: max residual order 0.7, isolated spikes at single
  P levels), so the line is tested against sin(k pi z) (PDE) and cos((k - 1/2) pi z) (PDE plus the
  natural Neumann condition w~'(0) = 0), twice integrated by parts.
* (hypsyst), decoupled eps_- equation: strongly, at design nodes (the interpolants of ^-K and of N
  in z are cubic and linear between levels: a centred difference is second order there).
* (hypsysttf): weakly against sin(k pi z) (eps_- has sqrt(z) corner behaviour and Q its
  (z - zeta)^{-1/2} singularity, so eps~_-' is not needed pointwise).

Measured (2026-12-18; n = 50, 100, 200; order = log-log slope over the three grids; the 1x1
plant of tests/design/test_other_plants.py adds G_1^5, G_2^3, G_3^1, G_3^3 and n_- = n_+ = 1):

=====================================  ==========  ======================  =====  =======
line (max abs residual)                case        n = 50, 100, 200        order  assert
=====================================  ==========  ======================  =====  =======
(parasyst) weak, sin tests             example 1   9.9e-4  2.4e-4  6.3e-5  2.00   >= 1.85
                                       1x1         6.4e-4  1.6e-4  4.0e-5  2.01   >= 1.85
(parasyst) + w~'(0) = 0 weak, cos      example 1   8.1e-4  2.3e-4  5.6e-5  1.93   >= 1.85
                                       1x1         5.4e-4  1.4e-4  3.4e-5  2.01   >= 1.85
(parasys3t) w~'(0) = 0 (pointwise)     both        <= 2e-10 (exact: P(0,0) = Q_0)  < 1e-8
(parasys3t) Dirichlet at z = 1         example 1   1.6e-5  4.2e-6  9.0e-7  2.08   >= 1.85
                                       1x1         2.7e-5  7.8e-6  1.6e-6  2.03   >= 1.85
(hypsyst), nodes in 0.1 < z < 0.9      example 1   4.7e-5  1.0e-5  2.9e-6  1.99   >= 1.85
                                       1x1         1.3e-4  3.2e-5  8.0e-6  2.00   >= 1.85
(hypsyst), all nodes k/25              example 1   7.3e-4  2.2e-5  2.9e-6  3.97   >= 1.85
                                       1x1         1.3e-4  3.3e-5  8.3e-6  2.01   >= 1.85
(hyprfref3t) x~_-(1) = u~              example 1   1.3e-6  2.6e-7  7.8e-8  2.03   >= 1.85
                                       1x1         1.2e-6  2.9e-7  7.3e-8  2.00   >= 1.85
decoupled eps_- eq., 0.1 <= z < 1      example 1   4.4e-2  1.1e-2  2.8e-3  1.99   >= 1.85
  (max |eps_-,t| = 15.4, 7.3)          1x1         1.2e-3  2.9e-4  7.3e-5  2.00   >= 1.85
(parasys3ttf) w~(1) = H eps_-(0)       both        <= 6e-10 (exact by (feqic))     < 1e-8
(hypsysttf) weak, the whole stage      example 1   2.9e-3  7.2e-4  1.8e-4  2.02   >= 1.85
                                       1x1         8.8e-4  2.2e-4  5.6e-5  1.99   >= 1.85
(hypsysttf) weak, Q alone              example 1   3.5e-5  3.2e-6  6.1e-7  2.92   >= 2.5
                                       1x1         1.9e-6  1.7e-7  1.2e-8  3.62   >= 2.5
(hyprfref3ttf) closed loop             example 1   7.2e-5  2.5e-5  7.1e-6  1.67   >= 1.5
  (|x~_-(1)| = 0.27, 0.58)             1x1         3.2e-4  8.5e-5  3.2e-5  1.65   >= 1.5
=====================================  ==========  ======================  =====  =======

The rows that are not a clean second order are explained where they are asserted: (hypsyst) at
all nodes falls faster than second order from n = 50 (spurious discontinuities of the
interpolant of K near the corners, :func:`test_stage1_hyperbolic_pde`), the closed loop more
slowly (two representations inside the gains, :func:`test_closed_loop_actuated_boundary`).
Runtime about 20 s (the six designs take half of it).

The whole class (issue 9): ``3x2-all``, n_- = 3, n_+ = 2 with every admissible block non-zero
(w'(1) couplings G_1^2, G_2^2 included: w~'(1) from the kernel's trace P_z(1, .)) and a full
H_3^1, is checked line by line in ``test_whole_class_plant_*`` (measured orders in their
docstrings), and (hypsyst) and the decoupled line also weakly for all three plants: on 3x2-all the
nodal lines have isolated spikes from difference quotients across kinks in z, which the weak forms
(no derivative of the transformed state) do not see.  Its closed-loop line is order 1.2 only
(strict xfail at 1.85): README limits.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np
import pytest

from backstepping import Plant
from backstepping.design import state_feedback as sf
from backstepping.design.state_feedback import design_state_feedback
from backstepping.plantfile import loads_plant

from .test_other_plants import PLANT_1X1  # n_- = n_+ = 1; G_1^5, G_2^3, G_3^{1,2,3}

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
NS = (50, 100, 200)

#: n_- = 3, n_+ = 2 with every block of (HGmat) that Definition 1 admits non-zero (G_1^1 ... G_1^5,
#: G_2^1 ... G_2^3, G_3^1 ... G_3^3, the w'(1) couplings G_1^2, G_2^2 among them) and a full H_3^1
#: of mixed signs: ``backstepping.random_plants.random_plant(31, form="feedback", n_minus=3,
#: n_plus=2, blocks=FEEDBACK_BLOCKS)``, written out so that the test does not depend on the generator
PLANT_3X2_ALL = """name = "n_- = 3, n_+ = 2, every admissible block"
[parabolic]
theta = ["1.94856*(1 + 0.01752*sin(3.019*z + 0.4914))", "0.993352*(1 + -0.00648*sin(2.062*z + 4.2714))", "0.552722*(1 + 0.04728*sin(1.117*z + 1.1592))"]
F = [["0.304 + -0.076*cos(pi*z)", "0.1836 + -0.397*cos(pi*z)", "0.0564 + -0.215*cos(pi*z)"], ["-0.5952 + -0.198*cos(pi*z)", "0.931 + -0.481*cos(pi*z)", "0.2532 + 0.343*cos(pi*z)"], ["0.5448 + 0.397*cos(pi*z)", "0.42 + 0.018*cos(pi*z)", "0.424 + 0.136*cos(pi*z)"]]
Q0 = [0.001, -0.4385, -0.0635]
[hyperbolic]
lambda = ["4.05216*(1 + 0.11496*cos(2.212*z))", "2.12645*(1 + -0.04752*cos(1.604*z))", "1.27302*(1 + 0.0216*cos(2.64*z))", "-3.65461*(1 + -0.09264*z)", "-5.9424*(1 + -0.0696*z)"]
A = [["0", "-0.5532 + 0.076*z", "0.1068 + 0.1288*z", "-0.3576 + 0.396*z", "0.1416 + 0.0624*z"], ["-0.144 + -0.2864*z", "0", "0.3504 + 0.1544*z", "0.0912 + 0.1528*z", "0.498 + 0.284*z"], ["0.1992 + 0.144*z", "-0.4272 + -0.1416*z", "0", "-0.1632 + -0.368*z", "-0.126 + -0.0416*z"], ["0.3828 + 0.1024*z", "0.5856 + 0.1872*z", "0.2976 + 0.1368*z", "0", "-0.3684 + 0.0784*z"], ["-0.012 + 0.084*z", "-0.0408 + -0.2136*z", "-0.1932 + -0.0856*z", "0.1848 + -0.0656*z", "0"]]
Qplus = [[0.906, -0.554, -0.834], [0.48, 0.942, -0.596]]
Qminus = [[0.586, 0.496], [-0.556, 0.714], [-0.274, -0.02]]
[coupling]
H3_1 = [[-0.8976, -0.6688, -0.7504], [0.2624, -1.11, -0.6448], [-0.072, 0.008, 1.3536]]
G1_1 = [["0.582 + 0.1536*z", "0.3024 + 0.438*z", "0.1236 + 0.2112*z"], ["0.3504 + 0.4776*z", "-0.1548 + 0.4092*z", "-0.2544 + 0.0024*z"], ["0.0396 + -0.1008*z", "-0.012 + 0.2388*z", "-0.5952 + 0.2184*z"], ["-0.2412 + -0.2196*z", "0.03 + 0.1488*z", "0.0996 + -0.132*z"], ["0.528 + 0.576*z", "-0.2292 + -0.3204*z", "-0.0588 + -0.096*z"]]
G1_2 = [["-0.0765*(1 - z/2)", "0.1755*(1 - z/2)", "-0.222*(1 - z/2)"], ["-0.013*(1 - z/2)", "-0.0385*(1 - z/2)", "-0.1195*(1 - z/2)"], ["0.0005*(1 - z/2)", "-0.137*(1 - z/2)", "-0.224*(1 - z/2)"], ["0.113*(1 - z/2)", "0.046*(1 - z/2)", "0.083*(1 - z/2)"], ["0.134*(1 - z/2)", "-0.0915*(1 - z/2)", "0.219*(1 - z/2)"]]
G1_3 = [["-0.228*sin(pi*z)", "0.1584*sin(pi*z)", "0.0252*sin(pi*z)"], ["0.1224*sin(pi*z)", "0.4428*sin(pi*z)", "-0.402*sin(pi*z)"], ["0.192*sin(pi*z)", "-0.0252*sin(pi*z)", "-0.5316*sin(pi*z)"], ["0.3612*sin(pi*z)", "0.1524*sin(pi*z)", "0.1932*sin(pi*z)"], ["0.5304*sin(pi*z)", "0.1368*sin(pi*z)", "-0.1008*sin(pi*z)"]]
G1_4 = [["0.3696*exp(0.744*(z - zeta))", "-0.222*exp(0.802*(z - zeta))", "0.1188*exp(-0.556*(z - zeta))"], ["-0.4644*exp(-0.294*(z - zeta))", "0.4992*exp(-0.558*(z - zeta))", "-0.0336*exp(-0.016*(z - zeta))"], ["0.3888*exp(0.364*(z - zeta))", "0.0108*exp(0.542*(z - zeta))", "0.3804*exp(-0.872*(z - zeta))"], ["-0.5676*exp(0.858*(z - zeta))", "0.126*exp(-0.864*(z - zeta))", "-0.3288*exp(0.842*(z - zeta))"], ["0.354*exp(-0.048*(z - zeta))", "-0.3672*exp(-0.864*(z - zeta))", "-0.1692*exp(-0.976*(z - zeta))"]]
G1_5 = [["-0.5016*cos(z + -0.734*zeta)", "-0.192*cos(z + -0.974*zeta)", "-0.5856*cos(z + 0.892*zeta)"], ["-0.5544*cos(z + 0.174*zeta)", "0.5616*cos(z + -0.522*zeta)", "0.1524*cos(z + -0.83*zeta)"], ["-0.3612*cos(z + 0.112*zeta)", "0.1224*cos(z + -0.22*zeta)", "-0.1248*cos(z + -0.672*zeta)"], ["-0.372*cos(z + -0.42*zeta)", "-0.2868*cos(z + 0.514*zeta)", "0.3564*cos(z + -0.93*zeta)"], ["0.2724*cos(z + 0.618*zeta)", "-0.594*cos(z + 0.83*zeta)", "0.6*cos(z + 0.748*zeta)"]]
G2_1 = [[-0.0072, -0.4548, -0.0936], [0.3612, -0.4224, 0.2364]]
G2_2 = [[0.0795, -0.221, 0.049], [-0.1775, 0.215, -0.056]]
G2_3 = [["-0.0336*(1 + zeta)", "-0.078*(1 + zeta)", "-0.4092*(1 + zeta)"], ["0.2016*(1 + zeta)", "0.2424*(1 + zeta)", "0.1464*(1 + zeta)"]]
G3_1 = [[-0.132, 0.1236, 0.0912], [-0.3144, -0.1752, 0.576], [-0.4404, 0.4752, 0.0804]]
G3_2 = [[-0.2808, 0.1968, 0.4836], [0.1596, 0.3612, -0.2208], [-0.2112, 0.1668, 0.4092]]
G3_3 = [["0.18*zeta^2", "0.1812*zeta^2", "-0.4092*zeta^2"], ["0.1104*zeta^2", "-0.4968*zeta^2", "-0.1836*zeta^2"], ["-0.0732*zeta^2", "-0.5712*zeta^2", "0.5496*zeta^2"]]
"""

MU_C = {"example1": 3.0, "1x1": 2.0, "3x2-all": 1.3996210728482013}
SEEDS = {"example1": 20261218, "1x1": 4, "3x2-all": 11}


@lru_cache(maxsize=None)
def plant_of(name: str) -> Plant:
    if name == "example1":
        return Plant.from_toml(EXAMPLES / "paper-example-1.toml")
    if name == "3x2-all":
        return loads_plant(PLANT_3X2_ALL, path="<3x2-all>")
    return loads_plant(PLANT_1X1, path="<1x1>")


@lru_cache(maxsize=None)
def design_of(name: str, n: int):  # type: ignore[no-untyped-def]
    return design_state_feedback(plant_of(name), mu_c=MU_C[name], n=n)


def observed_order(ns, errs) -> float:  # type: ignore[no-untyped-def]
    return float(np.polyfit(np.log(1.0 / np.asarray(ns, dtype=float)), np.log(np.asarray(errs)), 1)[0])


# ------------------------------------------------------------------------ manufactured functions

_TRIG = (np.sin, np.cos, lambda a: -np.sin(a), lambda a: -np.cos(a))


@dataclass(frozen=True)
class Smooth:
    """A vector function z -> R^c: per component sum_t amp sin(om z + ph) + a polynomial."""

    amp: np.ndarray  # (c, T)
    om: np.ndarray
    ph: np.ndarray
    poly: tuple[np.ndarray, ...]  # ascending coefficients, per component

    @staticmethod
    def random(rng: np.random.Generator, c: int, terms: int = 2) -> Smooth:
        amp = rng.uniform(0.5, 1.0, (c, terms)) * rng.choice([-1.0, 1.0], (c, terms))
        return Smooth(amp, rng.uniform(0.5, 3.0, (c, terms)), rng.uniform(0.0, 2 * np.pi, (c, terms)),
                      tuple(rng.uniform(-0.5, 0.5, 2) for _ in range(c)))

    def plus_poly(self, extra) -> Smooth:  # type: ignore[no-untyped-def]
        poly = []
        for p, e in zip(self.poly, extra, strict=True):
            q = np.zeros(max(len(p), len(e)))
            q[: len(p)] += p
            q[: len(e)] += np.asarray(e, dtype=float)
            poly.append(q)
        return Smooth(self.amp, self.om, self.ph, tuple(poly))

    def __call__(self, z, d: int = 0) -> np.ndarray:  # type: ignore[no-untyped-def]
        """The d-th derivative at z: shape z.shape + (c,)."""
        z = np.asarray(z, dtype=float)
        out = np.sum(self.amp * self.om**d * _TRIG[d % 4](self.om * z[..., None, None] + self.ph), axis=-1)
        P = np.polynomial.polynomial
        for c, p in enumerate(self.poly):
            out[..., c] += P.polyval(z, P.polyder(p, d) if d else p)
        return out


def cheb_scalar(f, deg: int = 48):  # type: ignore[no-untyped-def]
    """Chebyshev interpolant on [0, 1] of a smooth scalar coefficient, with exact derivatives."""
    C = np.polynomial.chebyshev
    x = np.cos(np.pi * (np.arange(deg + 1) + 0.5) / (deg + 1))
    c = C.chebfit(x, np.broadcast_to(f(0.5 * (x + 1.0)), x.shape), deg)
    return lambda z, d=0: C.chebval(2.0 * np.asarray(z, dtype=float) - 1.0, C.chebder(c, d) * 2.0**d if d else c)


# --------------------------------------------------------------------------------- quadrature

_GAUSS = {k: np.polynomial.legendre.leggauss(k) for k in (2, 3, 4, 8, 16)}


def panel_rule(edges: list[np.ndarray], gauss: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss points and weights on the panels between consecutive ``edges[k]`` (sorted, any
    length), with the owner k of every point."""
    gx, gw = _GAUSS[gauss]
    lo = np.concatenate([e[:-1] for e in edges])
    hi = np.concatenate([e[1:] for e in edges])
    own = np.concatenate([np.full(max(e.size - 1, 0), k) for k, e in enumerate(edges)])
    keep = hi - lo > 1e-13
    lo, hi, own = lo[keep], hi[keep], own[keep]
    half = 0.5 * (hi - lo)
    pts = (0.5 * (lo + hi))[:, None] + half[:, None] * gx[None, :]
    return pts.ravel(), (half[:, None] * gw[None, :]).ravel(), np.repeat(own, gx.size)


def clean_edges(values, lo: float, hi: float) -> np.ndarray:  # type: ignore[no-untyped-def]
    e = np.concatenate([np.atleast_1d(np.asarray(v, dtype=float)).ravel() for v in values] + [[lo, hi]])
    e = np.unique(e[np.isfinite(e) & (e >= lo) & (e <= hi)])
    return e


def endpoint_rule(lo: float, hi: float, *, at: str, panels: int = 8, gauss: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights for int_lo^hi g where g ~ |s - end|^{-1/2} or sqrt(|s - end|) at ``at``
    ("lo", "hi" or "both"): s = end -+ L v^2 (both: split at the midpoint), Gauss in v."""
    if hi <= lo:
        return np.zeros(0), np.zeros(0)
    if at == "both":
        mid = 0.5 * (lo + hi)
        a = endpoint_rule(lo, mid, at="lo", panels=panels, gauss=gauss)
        b = endpoint_rule(mid, hi, at="hi", panels=panels, gauss=gauss)
        return np.concatenate([a[0], b[0]]), np.concatenate([a[1], b[1]])
    v, wv, _ = panel_rule([np.linspace(0.0, 1.0, panels + 1)], gauss)
    L = hi - lo
    s = lo + L * v**2 if at == "lo" else hi - L * v**2
    return s, 2.0 * L * v * wv


# ------------------------------------------------------------------------ the plant, analytically

class PlantOps:
    """The right-hand side and boundary operators of (plant) on analytic states (strict feedback
    form: H_1 = H_2 = 0, H_3 = H_3^1 x_-(0))."""

    def __init__(self, plant: Plant) -> None:
        assert plant.strict_feedback().holds
        self.p = plant
        self.m, self.np_, self.n = plant.n_minus, plant.n_plus, plant.n
        self.s16, self.w16 = 0.5 * (_GAUSS[16][0] + 1.0), 0.5 * _GAUSS[16][1]
        self.theta = [cheb_scalar(lambda z, f=f: f(z=z)) for f in plant.theta]

    def blk(self, name: str):  # type: ignore[no-untyped-def]
        return self.p.block(name)

    def G1(self, w: Smooth, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float).ravel()
        out = np.einsum("sij,j->si", self.blk("G1_1")(z), w(0.0)) + np.einsum("sij,j->si", self.blk("G1_2")(z), w(1.0, 1))
        out += np.einsum("sij,sj->si", self.blk("G1_3")(z), w(z))
        t = z[:, None] * self.s16[None, :]
        out += z[:, None] * np.einsum("g,sgij,sgj->si", self.w16, self.blk("G1_4")(np.broadcast_to(z[:, None], t.shape), t), w(t))
        S = np.broadcast_to(self.s16, t.shape)
        out += np.einsum("g,sgij,gj->si", self.w16, self.blk("G1_5")(np.broadcast_to(z[:, None], t.shape), S), w(self.s16))
        return out

    def boundary_functional(self, k: int, w: Smooth) -> np.ndarray:
        """G_k[w] for k = 2, 3 (constant blocks G_k^1, G_k^2 and the integral kernel G_k^3)."""
        s, ws = self.s16, self.w16
        return (self.blk(f"G{k}_1").value() @ w(0.0) + self.blk(f"G{k}_2").value() @ w(1.0, 1)
                + np.einsum("g,gij,gj->i", ws, self.blk(f"G{k}_3")(s), w(s)))

    def w_dot(self, w: Smooth, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        return self.p.Theta(z) * w(z, 2) + np.einsum("...ij,...j->...i", self.p.F(z), w(z))

    def x_dot(self, w: Smooth, x: Smooth, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float).ravel()
        return self.p.Lambda(z) * x(z, 1) + np.einsum("sij,sj->si", self.p.A(z), x(z)) + self.G1(w, z)

    def state(self, rng: np.random.Generator) -> tuple[Smooth, Smooth]:
        """Smooth (w, x) with w'(0) = Q_0 w(0), w(1) = H_3^1 x_-(0) (parasys3) and
        x_+(0) = Q_+ x_-(0) + G_2[w] (Bcp); the input u is then whatever (hyprfref3) makes it."""
        m, p = self.m, self.np_
        x = Smooth.random(rng, self.n)
        wb = Smooth.random(rng, m)
        q = self.p.Q0
        # w = wb + a z^2 + b (z - z^2/2): w'(0) - q w(0) gains b, w(1) gains a + b/2
        b = q * wb(0.0) - wb(0.0, 1)
        a = self.blk("H3_1").value() @ x(0.0)[:m] - wb(1.0) - b / 2
        w = wb.plus_poly([[0.0, b[i], a[i] - b[i] / 2] for i in range(m)])
        c = self.p.Qplus @ x(0.0)[:m] + self.boundary_functional(2, w) - x(0.0)[m:]
        x = x.plus_poly([[0.0]] * m + [[c[i]] for i in range(p)])
        np.testing.assert_allclose(w(0.0, 1), q * w(0.0), atol=1e-13)
        np.testing.assert_allclose(w(1.0), self.blk("H3_1").value() @ x(0.0)[:m], atol=1e-13)
        if p:
            np.testing.assert_allclose(x(0.0)[m:], self.p.Qplus @ x(0.0)[:m] + self.boundary_functional(2, w), atol=1e-13)
        return w, x


# ----------------------------------------------------- the transforms, exact for the interpolants

def transform_w(P, z: np.ndarray, fns, rows=None) -> np.ndarray:  # type: ignore[no-untyped-def]
    """T_w[f](z) = f - int_0^z P(z, .) f for each f in ``fns``: (len(fns), len(z), n_-).

    P is P1 on the triangles of the characteristic grid of each row i (x = phi_i(z) = k h,
    y = phi_j(zeta) = l h, cells split along x - y = const): along a level z its restriction
    kinks at y = l h and y = (l + frac(x / h)) h.  The zeta-panels are cut there (for all entries
    of the row) and 2-point Gauss is exact up to the smooth factors.  (Uses the characteristic
    coordinates ``P._comps``.)"""
    z = np.asarray(z, dtype=float)
    m = P.m
    out = np.stack([np.asarray(f(z), dtype=float) for f in fns])
    comps = P._comps
    for i in range(m) if rows is None else rows:
        h = P.entry(i, i).h
        x = comps[i].phi(z)
        fu = x / h - np.floor(x / h)
        per_entry = []
        for j in range(m):
            yz = comps[j].phi(z)
            ys = []
            for k in range(z.size):
                ly = np.arange(0, int(yz[k] / h) + 2) * h
                yb = np.concatenate([ly, ly + fu[k] * h])
                ys.append(yb[(yb > 0.0) & (yb < yz[k])])
            flat = comps[j].phi_inv(np.concatenate(ys))
            per_entry.append(np.split(flat, np.cumsum([y.size for y in ys])[:-1]))
        edges = [clean_edges([per_entry[j][k] for j in range(m)], 0.0, zk) if zk > 0.0 else np.zeros(1)
                 for k, zk in enumerate(z)]
        sq, wq, kq = panel_rule(edges, 2)
        if sq.size == 0:
            continue
        Pv = P.P(z[kq], sq)[:, i, :]
        for a, f in enumerate(fns):
            out[a, :, i] -= np.bincount(kq, weights=wq * np.einsum("qj,qj->q", Pv, f(sq)), minlength=z.size)
    return out


class RowReader:
    """w~ = T_w[f] read exactly: on every panel between consecutive levels of row i of P the
    transform is smooth (the kinks of the interpolant move with z inside the level strip), so a
    cubic interpolant on 4 Chebyshev-Lobatto points per panel reproduces it to O(h^4)."""

    T = 0.5 * (1.0 - np.cos(np.pi * np.arange(4) / 3))

    def __init__(self, P, fns) -> None:  # type: ignore[no-untyped-def]
        self.m = P.m
        self.levels = [P.entry(i, i).z for i in range(P.m)]
        self.values = []  # per row: (len(fns), panels, 5)
        for i in range(P.m):
            e = self.levels[i]
            pts = (e[:-1, None] + np.diff(e)[:, None] * self.T[None, :]).ravel()
            pts[self.T.size - 1::self.T.size][:-1] = pts[self.T.size::self.T.size]  # shared ends: the same float
            uniq, inv = np.unique(pts, return_inverse=True)
            v = transform_w(P, uniq, fns, rows=[i])[:, :, i][:, inv]
            self.values.append(v.reshape(len(fns), e.size - 1, self.T.size))
        # barycentric weights of the 5 nodes
        t = self.T
        self.bw = np.array([1.0 / np.prod([t[a] - t[b] for b in range(t.size) if b != a]) for a in range(t.size)])

    def __call__(self, z: np.ndarray, a: int = 0) -> np.ndarray:
        """Function ``a`` at z: z.shape + (n_-,)."""
        z = np.asarray(z, dtype=float)
        out = np.empty(z.shape + (self.m,))
        for i in range(self.m):
            e = self.levels[i]
            k = np.clip(np.searchsorted(e, z, side="right") - 1, 0, e.size - 2)
            t = (z - e[k]) / (e[k + 1] - e[k])
            diff = t[..., None] - self.T
            hit = np.abs(diff) < 1e-14
            L = np.prod(diff, axis=-1)[..., None] * self.bw / np.where(hit, 1.0, diff)
            L = np.where(hit.any(axis=-1, keepdims=True), hit.astype(float), L)
            out[..., i] = np.sum(L * self.values[i][a][k], axis=-1)
        return out

    def edges(self, i: int) -> np.ndarray:
        return self.levels[i]


def transform_x(K, z: np.ndarray, fns, n: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    """^-T_x[f](z) = f_- - int_0^z ^-K(z, .) f for each f: (len(fns), len(z), n_-).  Panels of
    width 1/n, cut at the jump lines of ^-K and at its kink lines (``K._entries[.].breaks``);
    the interpolant of K is cubic between its nodes, 3-point Gauss."""
    z = np.asarray(z, dtype=float)
    m = K.n_minus
    tr = K._transit
    kinks = sorted({(e.i, pp, kap) for ents in K._entries for e in ents for (pp, kap) in e.breaks})
    uni = np.linspace(0.0, 1.0, n + 1)
    edges = []
    for zk in z:
        b = [uni[uni < zk], np.asarray([float(jl.zeta(zk)) for jl in K.jump_lines])]
        for (i, pp, kap) in kinks:
            s = abs(float(tr[i](zk))) - kap
            if 0.0 <= s <= abs(tr[pp].total):
                b.append(np.atleast_1d(tr[pp].inv(tr[pp].sign * s)))
        edges.append(clean_edges(b, 0.0, zk) if zk > 0 else np.zeros(1))
    sq, wq, kq = panel_rule(edges, 3)
    Kv = np.nan_to_num(K.K(z[kq], sq)[:, :m])
    out = np.stack([np.asarray(f(z), dtype=float)[:, :m] for f in fns])
    for a, f in enumerate(fns):
        val = np.einsum("qij,qj->qi", Kv, f(sq)) * wq[:, None]
        for i in range(m):
            out[a, :, i] -= np.bincount(kq, weights=val[:, i], minlength=z.size)
    return out


def _layer_points(zk: float, levels: int = 8) -> np.ndarray:
    L = min(0.5, 4.0 * np.sqrt(max(zk, 1e-14)))
    g = L * 0.5 ** np.arange(levels)
    return np.concatenate([g, 1.0 - g])


def n_integral(N, z: np.ndarray, fns) -> np.ndarray:  # type: ignore[no-untyped-def]
    """int_0^1 N(z, zeta) f(zeta) dzeta for each f (callable of zeta): (len(fns), len(z), n_-).
    N is P1 in zeta on its nodes with a kink at zeta = z and corner layers of width sqrt(z): the
    panels are cut at the nodes, at zeta = z and at points graded into the layers (2-point Gauss;
    3 points or twice the grading change the residuals below by < 1e-6 relative)."""
    z = np.asarray(z, dtype=float)
    base = N.zeta
    edges = [clean_edges([base, [zk], _layer_points(zk)], 0.0, 1.0) for zk in z]
    sq, wq, kq = panel_rule(edges, 2)
    Nv = N(z[kq], sq)
    out = np.zeros((len(fns), z.size, N.m))
    for a, f in enumerate(fns):
        val = np.einsum("qij,qj->qi", Nv, f(sq)) * wq[:, None]
        for i in range(N.m):
            out[a, :, i] = np.bincount(kq, weights=val[:, i], minlength=z.size)
    return out


class CouplingReader:
    """^-G~_1[v] of (plantt) from the design's grid operator (``design.couplings``) at design nodes,
    read as the decoupling equations (Ke:fs) read it: the Volterra kernel as its continuous part
    (bicubic, ``_lower_kernel``) plus the exact jump part J across the jump lines of ^-K, the
    Fredholm kernel bilinearly (``_grid_kernel``)."""

    def __init__(self, d) -> None:  # type: ignore[no-untyped-def]
        k = d.kernels
        self.c = d.couplings
        self.z = k.grid
        self.J = sf._coupling_jump(k)
        Z, S = np.meshgrid(self.z, self.z, indexing="ij")
        Vc = self.c.V if self.J is None else self.c.V - self.J(Z, S, nodes=True) * (S <= Z)[:, :, None, None]
        self.V = sf._lower_kernel(self.z, Vc) if np.any(self.c.V) else None
        self.F = sf._grid_kernel(self.z, self.c.F) if np.any(self.c.F) else None
        self.lines = list(k.K.jump_lines)

    def __call__(self, idx: np.ndarray, v, v1: np.ndarray, dv1: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
        """At the design nodes idx, for v (callable), v(1) = v1, v'(1) = dv1: (len(idx), n_-)."""
        c, z = self.c, self.z
        zk = z[idx]
        out = (np.einsum("kij,j->ki", c.c0[idx], v(np.zeros(1))[0]) + np.einsum("kij,j->ki", c.d1[idx], dv1)
               + np.einsum("kij,j->ki", c.c1[idx], v1) + np.einsum("kij,kj->ki", c.L[idx], v(zk)))
        if self.V is not None:
            edges = [clean_edges([z] + [float(jl.zeta(t)) for jl in self.lines], 0.0, t) if t > 0 else np.zeros(1)
                     for t in zk]
            sq, wq, kq = panel_rule(edges, 4)
            Vv = self.V(zk[kq], sq)
            if self.J is not None:
                Vv = Vv + self.J(zk[kq], sq)
            val = np.einsum("qij,qj->qi", Vv, v(sq)) * wq[:, None]
            out += np.stack([np.bincount(kq, weights=val[:, i], minlength=idx.size) for i in range(out.shape[1])], axis=1)
        if self.F is not None:
            sq, wq, kq = panel_rule([z] * idx.size, 4)
            val = np.einsum("qij,qj->qi", self.F(zk[kq], sq), v(sq)) * wq[:, None]
            out += np.stack([np.bincount(kq, weights=val[:, i], minlength=idx.size) for i in range(out.shape[1])], axis=1)
        return out


def gamma0(d, z: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Gamma_0 = ^-A~0 + ((N Theta)_zeta(z, 1) + ^-G~_1^2 P_I(1, 1)) H_3^1 of (app:k2), with the
    design's split of the flux into c z^{-1/2} + regular part."""
    m = d.plant.n_minus
    H = d.plant.block("H3_1").value()
    P11 = d.kernels.P_I.at_1(np.array([1.0]))[0]
    d1 = sf._grid_function(d.kernels.grid, d.couplings.d1)(z)
    flux = d.N.flux_regular(z) + d.N.flux_singular_coefficient[None] / np.sqrt(z)[:, None, None]
    return d.kernels.K.A0_tilde(z)[:, :m, :] + (flux + d1 @ P11) @ H


def p1_integral(zeta: np.ndarray, values: np.ndarray, f) -> np.ndarray:  # type: ignore[no-untyped-def]
    """int of the P1 function (zeta, values) (duplicated abscissae: a jump) times f: values
    (len(zeta), r, c), f callable -> (r,)."""
    gx, gw = _GAUSS[4]
    a, b = zeta[:-1], zeta[1:]
    ok = b - a > 0
    a, b, va, vb = a[ok], b[ok], values[:-1][ok], values[1:][ok]
    t = 0.5 * (gx + 1.0)
    s = a[:, None] + (b - a)[:, None] * t[None, :]
    val = va[:, None] * (1 - t)[None, :, None, None] + vb[:, None] * t[None, :, None, None]
    fs = f(s.ravel()).reshape(s.shape + (-1,))
    return np.einsum("pg,pgrc,pgc->r", 0.5 * (b - a)[:, None] * gw[None, :], val, fs)


def gain_integral(g, f) -> np.ndarray:  # type: ignore[no-untyped-def]
    """int_0^1 k(zeta) f(zeta) dzeta for a GainFunction k (P1 part and its (b - zeta)^{-1/2} terms)."""
    out = p1_integral(g.zeta, g.values, f)
    for b, c in g.terms():
        s, w = endpoint_rule(0.0, b, at="hi", panels=16)  # zeta = b - b v^2: the weight is smooth in v
        out = out + np.einsum("rc,q,qc->r", c, w / np.sqrt(b - s), f(s))
    return out


def zeta_rule(levels: np.ndarray, *, graded_below: float, singular_ends=(), gauss: int = 4, reach: float = 0.3):  # type: ignore[no-untyped-def]
    """A rule on [0, 1] with panels between ``levels`` (sorted; 0, 1 and the ``singular_ends``
    added), Gauss in a variable that removes square-root behaviour: s = sqrt(zeta) on the panels
    below ``graded_below`` (integrands ~ zeta^{+-1/2} at 0), t = sqrt(b - zeta) on the panels within
    ``reach`` below a singular end b ((b - zeta)^{-1/2} or sqrt(b - zeta) there), zeta otherwise."""
    ends = np.asarray(sorted(singular_ends), dtype=float)
    levels = np.unique(np.concatenate([levels, ends, [0.0, 1.0]]))
    pts, wts = [], []
    gx, gw = _GAUSS[gauss]
    for a, b in zip(levels[:-1], levels[1:], strict=True):
        if b - a <= 1e-13:
            continue
        above = ends[ends >= b - 1e-13]
        e = float(above[0]) if above.size else np.inf
        if e - a <= reach and (b > graded_below or e - a < a):
            ta, tb = np.sqrt(max(e - b, 0.0)), np.sqrt(e - a)
            t = 0.5 * (ta + tb) + 0.5 * (tb - ta) * gx
            s, w = e - t**2, 2.0 * t * 0.5 * (tb - ta) * gw
        elif b <= graded_below + 1e-13:
            sa, sb = np.sqrt(a), np.sqrt(b)
            u = 0.5 * (sa + sb) + 0.5 * (sb - sa) * gx
            s, w = u**2, 2.0 * u * 0.5 * (sb - sa) * gw
        else:
            s, w = 0.5 * (a + b) + 0.5 * (b - a) * gx, 0.5 * (b - a) * gw
        pts.append(s)
        wts.append(w)
    return np.concatenate(pts), np.concatenate(wts)


# ------------------------------------------------------------------------------ the residuals

#: design nodes (multiples of 1/25: nodes of every grid in NS) where the hyperbolic lines are checked
Z_EVAL = np.arange(1, 25) / 25.0
#: the decoupled eps_- equation is checked at the design nodes in [Z_DECOUPLE, 1): below, N's
#: corner layers make the terms grow like z^{-1/2} and cancel
Z_DECOUPLE = 0.1
DELTA = 1e-5  # step of the centred difference of T_x[x] (its interpolant is cubic in z)
TESTS = 4  # test functions per family in the weak forms


@lru_cache(maxsize=None)
def stage1_state(name: str):  # type: ignore[no-untyped-def]
    ops = PlantOps(plant_of(name))
    w, x = ops.state(np.random.default_rng(SEEDS[name]))
    return ops, w, x


@lru_cache(maxsize=None)
def w_tilde(name: str, n: int) -> RowReader:
    """T_w[w] and T_w[w_t] (w_t the plant's right-hand side) of the stage-1 state."""
    ops, w, _ = stage1_state(name)
    return RowReader(design_of(name, n).kernels.P, [w, lambda z: ops.w_dot(w, z)])


def _test_functions(family: str, z: np.ndarray, d: int) -> np.ndarray:
    """sin(k pi z) or cos((k - 1/2) pi z), k = 1..TESTS, d-th derivative: z.shape + (TESTS,)."""
    k = np.arange(1, TESTS + 1) - (0.5 if family == "cos" else 0.0)
    shift = 0 if family == "sin" else 1
    return (k * np.pi) ** d * _TRIG[(d + shift) % 4](np.pi * np.asarray(z, dtype=float)[..., None] * k)


@lru_cache(maxsize=None)
def parabolic_weak_residual(name: str, n: int, family: str) -> float:
    """max_{k, i} |R_i(phi_k)|, R_i(phi) = int phi (T_w[w_t] + mu_c w~ - F~0 w~(0))_i
    - int (theta_i phi)'' w~_i + [(theta_i phi)' w~_i]_0^1 (phi(1) = 0), which is
    int phi r_i - phi(0) theta_i(0) w~_i'(0) for the strong residual r of (parasyst)."""
    d = design_of(name, n)
    ops, w, _ = stage1_state(name)
    rd = w_tilde(name, n)
    P = d.kernels.P
    wt0 = w(0.0)  # w~(0) = w(0)
    wt1 = rd(np.ones(1))[0]
    worst = 0.0
    for i in range(P.m):
        sq, wq, _ = panel_rule([rd.edges(i)], 4)
        wt, wtd = rd(sq, 0)[:, i], rd(sq, 1)[:, i]
        src = wtd + d.mu_c * wt - P.F0_tilde(sq)[:, i, :] @ wt0
        th = [ops.theta[i](sq, k) for k in range(3)]
        ph = [_test_functions(family, sq, k) for k in range(3)]
        tp2 = th[2][:, None] * ph[0] + 2 * th[1][:, None] * ph[1] + th[0][:, None] * ph[2]

        def tp1(s: float) -> np.ndarray:
            a = np.array([s])
            return (ops.theta[i](a, 1)[:, None] * _test_functions(family, a, 0) + ops.theta[i](a)[:, None] * _test_functions(family, a, 1))[0]

        R = wq @ (ph[0] * src[:, None] - tp2 * wt[:, None]) + tp1(1.0) * wt1[i] - tp1(0.0) * wt0[i]
        worst = max(worst, float(np.abs(R).max()))
    return worst


@lru_cache(maxsize=None)
def neumann_residual(name: str, n: int) -> float:
    """|w~'(0)| of the computed T_w (Richardson difference quotient at 1e-5, 5e-6)."""
    ops, w, _ = stage1_state(name)
    P = design_of(name, n).kernels.P
    e = np.array([1e-5, 5e-6])
    v = transform_w(P, e, [w])[0]
    D = (v - w(0.0)[None]) / e[:, None]
    return float(np.abs(2 * D[1] - D[0]).max())


@lru_cache(maxsize=None)
def dirichlet_residual(name: str, n: int) -> float:
    """|w~(1) + int_0^1 P_I(1, .) w~ - H_3^1 x~_-(0)| of (parasys3t) (x~_-(0) = x_-(0))."""
    d = design_of(name, n)
    _, _, x = stage1_state(name)
    rd = w_tilde(name, n)
    m = d.plant.n_minus
    out = rd(np.ones(1))[0] - d.plant.block("H3_1").value() @ x(0.0)[:m]
    for j in range(m):
        sq, wq, _ = panel_rule([clean_edges([d.kernels.grid, rd.edges(j)], 0.0, 1.0)], 4)
        out = out + np.einsum("q,qi,q->i", wq, d.kernels.P_I.at_1(sq)[:, :, j], rd(sq)[:, j])
    return float(np.abs(out).max())


@lru_cache(maxsize=None)
def hyperbolic_residual(name: str, n: int) -> tuple[np.ndarray, float]:
    """|T_x[x_t]_- - Lambda^- x~_-' - ^-A~0 x~_-(0) - ^-G~_1[w~]| of (hypsyst) at the nodes Z_EVAL
    (max over the rows), and max |T_x[x_t]_-| for scale."""
    d = design_of(name, n)
    ops, w, x = stage1_state(name)
    rd = w_tilde(name, n)
    m = d.plant.n_minus
    idx = np.round(Z_EVAL * n).astype(int)
    zk = d.kernels.grid[idx]
    M = zk.size
    T = transform_x(d.kernels.K, np.concatenate([zk, zk - DELTA, zk + DELTA]), [x, lambda s: ops.x_dot(w, x, s)], n)
    dxt = (T[0, 2 * M:] - T[0, M:2 * M]) / (2 * DELTA)
    G = CouplingReader(d)(idx, rd, rd(np.ones(1))[0], w_tilde_flux_at_1(name, n))
    A0 = d.kernels.K.A0_tilde(zk)[:, :m, :]
    r = T[1, :M] - d.plant.Lambda(zk)[:, :m] * dxt - A0 @ x(0.0)[:m] - G
    return np.abs(r).max(axis=1), float(np.abs(T[1, :M]).max())


@lru_cache(maxsize=None)
def hyperbolic_weak_residual(name: str, n: int) -> float:
    """(hypsyst) weakly: for psi_k = sin(k pi z), k = 1..TESTS, and each x_- row i,
    R_ki = int psi_k (T_x[x_t] - ^-A~0 x~_-(0) - ^-G~_1[w~])_i + int (psi_k lambda_i)' x~_i
    (x~_-' integrated by parts: psi_k vanishes at both ends), by the composite Simpson rule over the
    design nodes (the design's coupling operator lives there).  No derivative of x~ is taken, so
    the isolated O(h^2)-small discontinuities of the derivative of K's interpolant in z (the
    nodal check's spikes, :func:`test_stage1_hyperbolic_pde`) do not enter."""
    d = design_of(name, n)
    ops, w, x = stage1_state(name)
    rd = w_tilde(name, n)
    m = d.plant.n_minus
    z = d.kernels.grid
    idx = np.arange(n + 1)
    T = transform_x(d.kernels.K, z, [x, lambda s: ops.x_dot(w, x, s)], n)
    G = CouplingReader(d)(idx, rd, rd(np.ones(1))[0], w_tilde_flux_at_1(name, n))
    A0 = d.kernels.K.A0_tilde(z)[:, :m, :]
    lam = [cheb_scalar(lambda s, f=f: f(z=s)) for f in d.plant.lam[:m]]
    psi, dpsi = _test_functions("sin", z, 0), _test_functions("sin", z, 1)  # (n+1, TESTS)
    wS = np.full(n + 1, 2.0)
    wS[1::2] = 4.0
    wS[0] = wS[-1] = 1.0
    wS *= 1.0 / (3.0 * n)
    worst = 0.0
    for i in range(m):
        f = T[1, :, i] - (A0 @ x(0.0)[:m])[:, i] - G[:, i]
        dpl = dpsi * lam[i](z)[:, None] + psi * lam[i](z, 1)[:, None]
        R = wS @ (psi * f[:, None]) + wS @ (dpl * T[0, :, i][:, None])
        worst = max(worst, float(np.abs(R).max()))
    return worst


@lru_cache(maxsize=None)
def w_tilde_flux_at_1(name: str, n: int) -> np.ndarray:
    """w~'(1) of the stage-1 state, for the w'(1) couplings (G_1^2, G_2^2):
    T_w[w]'(1) = w'(1) - P(1, 1) w(1) - int_0^1 P_z(1, zeta) w(zeta) dzeta with the trace P_z(1, .)
    of the kernel (second order: :func:`test_w_tilde_flux_at_1`; the derivative of the P1
    interpolant of P itself, the one-sided difference of T_w[w] at z = 1, is first order only)."""
    d = design_of(name, n)
    _, w, _ = stage1_state(name)
    P = d.kernels.P
    s, ws, _ = panel_rule([np.linspace(0.0, 1.0, 4 * n + 1)], 4)
    P11 = P.P_at_1(np.array([1.0]))[0]
    return w(1.0, 1) - P11 @ w(1.0) - np.einsum("q,qij,qj->i", ws, P.P_z_at_1(s), w(s))


@lru_cache(maxsize=None)
def input_residual(name: str, n: int) -> float:
    """|x~_-(1) - u~| of (hyprfref3t), u~ of (sff1) with the input u that (hyprfref3) gives
    (u = x_-(1) - Q_- x_+(1) - G_3[w]), int ^-K(1, .) x from the kernel's own nodes at z = 1
    (``trace_at_1``: both one-sided values at the jumps), read piecewise linearly."""
    d = design_of(name, n)
    ops, w, x = stage1_state(name)
    K = d.kernels.K
    m, nn = d.plant.n_minus, d.plant.n
    p = d.plant
    u = x(1.0)[:m] - p.Qminus @ x(1.0)[m:] - ops.boundary_functional(3, w)
    Kx = np.zeros(m)
    for i in range(m):
        for j in range(nn):
            zeta, vals = K.trace_at_1(i, j)
            Kx[i] += p1_integral(zeta, vals[:, None, None], lambda s, j=j: x(s)[:, j:j + 1])[0]
    u_tilde = ops.boundary_functional(3, w) + p.Qminus @ x(1.0)[m:] - Kx + u
    xt1 = transform_x(K, np.ones(1), [x], n)[0, 0]
    return float(np.abs(xt1 - u_tilde).max())


# ---------------------------------------------------------------------------------- stage 2

def target_state(d, rng: np.random.Generator) -> tuple[Smooth, Smooth]:  # type: ignore[no-untyped-def]
    """Smooth (w~, x~_-) satisfying the boundary conditions of (plantt): w~'(0) = 0 and
    w~(1) = -int P_I(1, .) w~ + H_3^1 x~_-(0) (P_I(1, .) read P1 on the design grid)."""
    m = d.plant.n_minus
    wb = Smooth.random(rng, m)
    wt = wb.plus_poly([[0.0, -wb(0.0, 1)[i]] for i in range(m)])
    sq, wq, _ = panel_rule([d.kernels.grid], 4)
    I = np.einsum("q,qij,qj->i", wq, d.kernels.P_I.at_1(sq), wt(sq))
    x0 = np.linalg.solve(d.plant.block("H3_1").value(), wt(1.0) + I)
    xb = Smooth.random(rng, m)
    return wt, xb.plus_poly([[x0[i] - xb(0.0)[i]] for i in range(m)])


@dataclass
class TargetData:
    """A (plantt) state and its right-hand side: w~_t = Theta w~'' - mu_c w~ + F~0 w~(0),
    x~_-,t = Lambda^- x~_-' + ^-A~0 x~_-(0) + ^-G~_1[w~] (G~_1 at the design nodes, read cubically
    in between: it is smooth)."""

    d: object
    wt: Smooth
    xt: Smooth

    def wt_dot(self, s):  # type: ignore[no-untyped-def]
        s = np.asarray(s, dtype=float)
        P = self.d.kernels.P
        return self.d.plant.Theta(s) * self.wt(s, 2) - self.d.mu_c * self.wt(s) + np.einsum("...ij,j->...i", P.F0_tilde(s), self.wt(0.0))

    @cached_property
    def G_nodes(self) -> np.ndarray:
        d = self.d
        m = d.plant.n_minus
        idx = np.arange(d.kernels.n + 1)
        return CouplingReader(d)(idx, self.wt, self.wt(1.0), self.wt(1.0, 1)[:m])

    def xt_dot(self, s) -> np.ndarray:  # type: ignore[no-untyped-def]
        s = np.asarray(s, dtype=float)
        d = self.d
        m = d.plant.n_minus
        G = sf._cubic_grid_function(d.kernels.grid, self.G_nodes[:, :, None])(s)[..., 0]
        return d.plant.Lambda(s)[..., :m] * self.xt(s, 1) + d.kernels.K.A0_tilde(s)[..., :m, :] @ self.xt(0.0) + G


@lru_cache(maxsize=None)
def target_data(name: str, n: int) -> TargetData:
    d = design_of(name, n)
    wt, xt = target_state(d, np.random.default_rng(SEEDS[name] + 1))
    return TargetData(d, wt, xt)


@lru_cache(maxsize=None)
def decoupling_residual(name: str, n: int) -> tuple[float, float, float]:
    """The first transformation of (firstdecouplp) applied to a (plantt) state: with
    eps_- = x~_- - int N w~ and eps_-,t = x~_-,t - int N w~_t, the residual
    eps_-,t - Lambda^- eps_-' - Gamma_0 eps_-(0) (the w~ coupling G~_1 removed; Gamma_0 of
    (app:k2)) at the design nodes in [Z_DECOUPLE, 1 - 2h] (eps_-' by the fourth-order centred
    difference over the design nodes, which are levels of N).  Returns (max residual, max |eps_-,t|,
    |w~(1) - H_3^1 eps_-(0)| of (parasys3ttf))."""
    td = target_data(name, n)
    d = td.d
    z = d.kernels.grid
    H = d.plant.block("H3_1").value()
    m = d.plant.n_minus
    J = n_integral(d.N, np.concatenate([[0.0], z]), [td.wt, td.wt_dot])
    eps0 = td.xt(0.0) - J[0, 0]
    Jw, Jwd = J[0, 1:], J[1, 1:]
    idx = np.nonzero((z >= Z_DECOUPLE - 1e-12) & (z <= 1.0 - 2.0 / n + 1e-12))[0]
    zk = z[idx]
    eps_t = td.xt_dot(zk) - Jwd[idx]
    dJ = (8.0 * (Jw[idx + 1] - Jw[idx - 1]) - (Jw[idx + 2] - Jw[idx - 2])) * (n / 12.0)
    eps_z = td.xt(zk, 1) - dJ
    r = eps_t - d.plant.Lambda(zk)[:, :m] * eps_z - gamma0(d, zk) @ eps0
    return float(np.abs(r).max()), float(np.abs(eps_t).max()), float(np.abs(td.wt(1.0) - H @ eps0).max())


@lru_cache(maxsize=None)
def decoupling_weak_residual(name: str, n: int) -> float:
    """The decoupled eps_- equation of :func:`decoupling_residual` weakly, on the whole of (0, 1):
    max_{k, i} |int psi_k (eps_-,t - Gamma_0 eps_-(0))_i + int (psi_k lambda_i)' eps_-,i| for
    psi_k = sin(k pi z) (eps_-' integrated by parts), on the stage-2 rule (panels at the levels of
    N, sqrt substitutions at 0 and below the breaks).  Unlike the nodal line it needs no difference
    quotient of int N w~ (whose z-grid is graded and crosses the moving line: isolated nodal spikes
    where the coefficients of (Ke:fs) kink in z)."""
    td = target_data(name, n)
    d = td.d
    m = d.plant.n_minus
    zq, wq = outer_rule(name, n)
    J = outer_J(name, n)
    eps, eps_t = td.xt(zq) - J[0, :-2], td.xt_dot(zq) - J[1, :-2]
    eps0 = td.xt(0.0) - J[0, -2]
    lam = [cheb_scalar(lambda s, f=f: f(z=s)) for f in d.plant.lam[:m]]
    psi, dpsi = _test_functions("sin", zq, 0), _test_functions("sin", zq, 1)
    g0 = gamma0(d, zq) @ eps0
    worst = 0.0
    for i in range(m):
        dpl = dpsi * lam[i](zq)[:, None] + psi * lam[i](zq, 1)[:, None]
        R = wq @ (psi * (eps_t[:, i] - g0[:, i])[:, None]) + wq @ (dpl * eps[:, i][:, None])
        worst = max(worst, float(np.abs(R).max()))
    return worst


def adjoint_weights(Q, zeta: np.ndarray, g) -> np.ndarray:  # type: ignore[no-untyped-def]
    """A[q, a, i, j] = int_{zeta_q}^1 g_a(z) Q_ij(z, zeta_q) dz for the functions g (callable
    z -> (..., A)).  Q_ii ~ (z - zeta)^{-1/2} at z = zeta; Q_ij (j > i) starts at
    Phi_i(z) = Phi_j(zeta) (a jump, possibly singular); the pieces are mapped by z = lo + L v^2."""
    m = Q.m
    lam_rows = range(m)
    Zs, Ws, Os = [], [], []
    for q, zq in enumerate(zeta):
        cuts = [zq, 1.0]
        for i in lam_rows:
            for j in range(i + 1, m):
                zs = float(Q.transit_inverse(i, Q.transit(j, zq)))
                if zq < zs < 1.0:
                    cuts.append(zs)
        cuts = np.unique(cuts)
        for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
            s, w = endpoint_rule(float(lo), float(hi), at="lo", panels=24, gauss=4)
            Zs.append(s)
            Ws.append(w)
            Os.append(np.full(s.size, q))
    zi, wi, oi = map(np.concatenate, (Zs, Ws, Os))
    Qv = Q.Q(zi, zeta[oi])  # (P, m, m)
    gv = g(zi)  # (P, A)
    out = np.zeros((zeta.size, gv.shape[1], m, m))
    np.add.at(out, oi, wi[:, None, None, None] * gv[:, :, None, None] * Qv[:, None])
    return out


def q1_breaks(d) -> list[float]:  # type: ignore[no-untyped-def]
    """The points in (0, 1) where Q(1, .) jumps or is singular (``boundary_trace``)."""
    bt = d.Q.boundary_trace
    return sorted({float(b) for row in bt.jumps for col in row for b in col}
                  | {float(s) for s in bt.zeta_star.ravel() if np.isfinite(s) and s < 1.0})


@lru_cache(maxsize=None)
def outer_rule(name: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The zeta-rule of the stage-2 integrals: panels at the levels of N (eps_- is linear in z
    between them), sqrt substitutions at 0, below the breaks of Q(1, .) and below 1."""
    d = design_of(name, n)
    return zeta_rule(d.N.z, graded_below=0.3, singular_ends=tuple(q1_breaks(d)) + (1.0,))


@lru_cache(maxsize=None)
def outer_J(name: str, n: int) -> np.ndarray:
    """int N(zeta, .) f for f = w~, w~_t of the (plantt) state and f = T_w[w] of the stage-1 state,
    at the points of :func:`outer_rule`, then zeta = 0 and zeta = 1: (3, len + 2, n_-)."""
    zq, _ = outer_rule(name, n)
    td = target_data(name, n)
    return n_integral(td.d.N, np.concatenate([zq, [0.0, 1.0]]), [td.wt, td.wt_dot, w_tilde(name, n)])


@lru_cache(maxsize=None)
def cascade_weak_residual(name: str, n: int) -> float:
    """(hypsysttf) for eps~_- = T_Q[eps_-] of a (plantt) state (eps_-, eps_-,t as in
    :func:`decoupling_residual`), weakly: for psi_k = sin(k pi z), k = 1..TESTS,
    R_ki = int psi_k (eps~_t - Lambda^- eps~' - A0_check eps~(0))_i
         = int psi_k (T_Q eps_t)_i + int (psi_k lambda_i)' (T_Q eps)_i - int psi_k (A0_check eps(0))_i,
    with int g T_Q[f]_i = int g f_i - sum_j int A_g,ij f_j (A_g the adjoint weights of Q)."""
    td = target_data(name, n)
    zq, wq = outer_rule(name, n)
    J = outer_J(name, n)
    eps, eps_t = td.xt(zq) - J[0, :-2], td.xt_dot(zq) - J[1, :-2]
    eps0 = td.xt(0.0) - J[0, -2]
    return _weak_cascade(td.d, zq, wq, eps, eps_t, eps0)


def _weak_cascade(d, zq: np.ndarray, wq: np.ndarray, eps: np.ndarray, eps_t: np.ndarray, eps0: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    """max_{k, i} |R_ki| of :func:`cascade_weak_residual` for eps, eps_t sampled on the rule (zq, wq)."""
    Q = d.Q
    m = d.plant.n_minus
    lam = [cheb_scalar(lambda s, f=f: f(z=s)) for f in d.plant.lam[:m]]

    def g(s):  # type: ignore[no-untyped-def]
        psi, dpsi = _test_functions("sin", s, 0), _test_functions("sin", s, 1)
        parts = [psi] + [dpsi * lam[i](s)[:, None] + psi * lam[i](s, 1)[:, None] for i in range(m)]
        return np.concatenate(parts, axis=1)

    A = adjoint_weights(Q, zq, g)  # (q, (1 + m) TESTS, m, m)
    gq = g(zq)
    K_ = TESTS
    A0c = Q.A0_check(zq) @ eps0  # (q, m)
    worst = 0.0
    for i in range(m):
        gi = slice((1 + i) * K_, (2 + i) * K_)
        R = (wq[:, None] * (gq[:, :K_] * eps_t[:, i:i + 1] + gq[:, gi] * eps[:, i:i + 1])).sum(0)
        R -= np.einsum("q,qkj,qj->k", wq, A[:, :K_, i, :], eps_t) + np.einsum("q,qkj,qj->k", wq, A[:, gi, i, :], eps)
        R -= np.einsum("q,qk,q->k", wq, gq[:, :K_], A0c[:, i])
        worst = max(worst, float(np.abs(R).max()))
    return worst


@lru_cache(maxsize=None)
def cascade_only_residual(name: str, n: int) -> float:
    """The second transformation of (firstdecouplp) alone: for a smooth f and f_t := Lambda^- f'
    + Gamma_0 f(0) (the decoupled equation), the weak residual of (hypsysttf) for T_Q f, i.e. the
    commutation T_Q[Lambda^- f' + Gamma_0 f(0)] = Lambda^- (T_Q f)' + A0_check f(0) that (app:k2)
    encodes (as in :func:`cascade_weak_residual`)."""
    d = design_of(name, n)
    m = d.plant.n_minus
    f = Smooth.random(np.random.default_rng(SEEDS[name] + 2), m)
    zq, wq = outer_rule(name, n)
    f_t = d.plant.Lambda(zq)[:, :m] * f(zq, 1) + gamma0(d, zq) @ f(0.0)
    return _weak_cascade(d, zq, wq, f(zq), f_t, f(0.0))


@lru_cache(maxsize=None)
def closed_loop_residual(name: str, n: int) -> tuple[float, float]:
    """(hyprfref3ttf) eps~_-(1) = 0 under the feedback (sff1), (sfb2) in original coordinates:
    the stage-1 state with x_- corrected by c z^2 (w, x_-(0), x_+ unchanged) so that the closed
    loop's boundary condition x_-(1) = int k_w w + int k_x x holds; then the chain
    eps~_-(1) = x~_-(1) - int N(1, .) w~ - int Q(1, .) eps_-, eps_- = x~_- - int N w~, is
    evaluated with T_w, T_x, N and Q directly (not through the gains).  Returns
    (max |eps~_-(1)|, max |x~_-(1)|)."""
    d = design_of(name, n)
    _, w, x = stage1_state(name)
    m, nn = d.plant.n_minus, d.plant.n
    M = np.zeros((m, m))
    for j in range(m):
        M[:, j] = gain_integral(d.k_x, lambda s, j=j: np.eye(nn)[j][None, :] * np.asarray(s)[:, None] ** 2)
    c = np.linalg.solve(np.eye(m) - M, gain_integral(d.k_w, w) + gain_integral(d.k_x, x) - x(1.0)[:m])
    xc = x.plus_poly([[0.0, 0.0, c[i]] for i in range(m)] + [[0.0]] * (nn - m))
    np.testing.assert_allclose(xc(1.0)[:m], gain_integral(d.k_w, w) + gain_integral(d.k_x, xc), rtol=0, atol=1e-12)
    K, Q = d.kernels.K, d.Q
    breaks = q1_breaks(d)
    # int Q(1, .) x~_-: x~_- is smooth, Q(1, .) jumps at the breaks and behaves like (b - zeta)^{-1/2}
    # or sqrt(b - zeta) below them and below 1
    ends = np.concatenate([[0.0], breaks, [1.0]])
    rule = [endpoint_rule(float(a), float(b), at="hi", panels=6, gauss=8) for a, b in zip(ends[:-1], ends[1:], strict=True)]
    sa, wa = np.concatenate([r[0] for r in rule]), np.concatenate([r[1] for r in rule])
    T = transform_x(K, np.concatenate([sa, [1.0]]), [xc], n)[0]
    Ia = np.einsum("q,qij,qj->i", wa, Q.Q1(sa), T[:-1])
    # int Q(1, .) J, J = int N(zeta, .) w~: J is linear between the levels of N (and ~ sqrt(zeta) at 0)
    sb, wb = outer_rule(name, n)
    J = outer_J(name, n)[2]
    Ib = np.einsum("q,qij,qj->i", wb, Q.Q1(sb), J[:-2])
    eps_tilde_1 = T[-1] - J[-1] - (Ia - Ib)
    return float(np.abs(eps_tilde_1).max()), float(np.abs(T[-1]).max())


# -------------------------------------------------------------------------------------- tests

CASES = [pytest.param("example1", id="example1"), pytest.param("1x1", id="1x1")]


def _report(label: str, errs: list[float]) -> float:
    order = observed_order(NS, errs)
    print(f"{label}: " + ", ".join(f"{e:.3e}" for e in errs) + f" (n = {NS}), observed order {order:.2f}")
    return order


def _falls(errs: list[float], order: float, minimum: float) -> None:
    assert errs[0] > errs[1] > errs[2], errs
    assert order >= minimum, (order, errs)


@pytest.mark.parametrize("name", CASES)
def test_stage1_parabolic_pde(name: str) -> None:
    """(bcoord) maps (parasys) onto (parasyst) w~_t = Theta w~'' - mu_c w~ + F~0 w~(0), where
    w~_t := T_w[Theta w'' + F w] (the plant's right-hand side, transformed); tested weakly
    (module docstring) against sin(k pi z) (the PDE alone) and cos((k - 1/2) pi z) (the PDE with
    the natural condition w~'(0) = 0 of (parasys3t)), k = 1..4.  The state satisfies the Robin
    condition w'(0) = Q_0 w(0) of (parasys3) that the derivation uses."""
    sin = [parabolic_weak_residual(name, n, "sin") for n in NS]
    cos = [parabolic_weak_residual(name, n, "cos") for n in NS]
    o_sin, o_cos = _report(f"{name} (parasyst) weak, sin tests", sin), _report(f"{name} (parasyst) weak, cos tests", cos)
    # measured: example 1 9.9e-4, 2.4e-4, 6.3e-5 (2.00) and 8.1e-4, 2.3e-4, 5.6e-5 (1.93);
    # 1x1 6.4e-4, 1.6e-4, 4.0e-5 (2.01) and 5.4e-4, 1.4e-4, 3.4e-5 (2.01)
    _falls(sin, o_sin, 1.85)
    _falls(cos, o_cos, 1.85)
    assert max(sin[-1], cos[-1]) < 1.3e-4


@pytest.mark.parametrize("name", CASES)
def test_stage1_parabolic_boundary_conditions(name: str) -> None:
    """(parasys3t): w~'(0) = 0 (from the Robin condition w'(0) = Q_0 w(0) of (parasys3), since
    P(0, 0) = Q_0 is imposed exactly: zero to rounding, no order to fit) and
    w~(1) = -int P_I(1, .) w~ + H_3^1 x~_-(0) (from w(1) = H_3^1 x_-(0): P against its inverse
    kernel P_I, second order)."""
    neumann = [neumann_residual(name, n) for n in NS]
    dirichlet = [dirichlet_residual(name, n) for n in NS]
    print(f"{name} |w~'(0)|: " + ", ".join(f"{e:.1e}" for e in neumann))
    order = _report(f"{name} (parasys3t) Dirichlet at z = 1", dirichlet)
    assert max(neumann) < 1e-8  # measured 6e-11 .. 2e-10 (the difference quotient's rounding)
    # measured: example 1 1.6e-5, 4.2e-6, 9.0e-7 (2.08); 1x1 2.7e-5, 7.8e-6, 1.6e-6 (2.03)
    _falls(dirichlet, order, 1.85)
    assert dirichlet[-1] < 3.5e-6


@pytest.mark.parametrize("name", CASES)
def test_stage1_hyperbolic_pde(name: str) -> None:
    """(bcoord) maps (hypsys) onto (hypsyst) for the x_- rows:
    T_x[x_t]_- = Lambda^- x~_-' + ^-A~0 x~_-(0) + ^-G~_1[w~], x_t := Lambda x' + A x + G_1[w] (the
    plant's right-hand side), with x_+(0) = Q_+ x_-(0) + G_2[w] (Bcp) holding for the state;
    ^-G~_1 is the design's operator (``design.couplings``), read at the design nodes as (Ke:fs)
    reads it.  Checked at the nodes k/25.

    In 0.1 < z < 0.9 the residual is second order.  Near the ends the derivative x~_-' of the
    transform inherits spurious discontinuities of the interpolant ``K.K`` in zeta (it should be
    continuous there): K_21 jumps across its kink line |Phi_2(z)| - |Phi_1(zeta)| = 0.0793 near
    (1, 1) by 2.1e-3 (n = 50, z = 0.99), 3.4e-4 (n = 100), 2.8e-4 (n = 200, z = 0.995), and
    K_11, K_13, K_14 near the origin by up to 2.4e-4, 1.2e-4, 2.8e-5; the quadrature here cuts at
    the kink lines, so only the moving break contributes, [K] dzeta*/dz x.  There the n = 50
    residual is 5e-4 .. 7e-4 and the fall over n = 50, 100, 200 steeper than second order."""
    res = [hyperbolic_residual(name, n)[0] for n in NS]
    inner = (Z_EVAL > 0.1) & (Z_EVAL < 0.9)
    interior = [float(r[inner].max()) for r in res]
    everywhere = [float(r.max()) for r in res]
    o_in = _report(f"{name} (hypsyst), 0.1 < z < 0.9", interior)
    o_all = _report(f"{name} (hypsyst), all nodes k/25", everywhere)
    print(f"{name} scale max |T_x[x_t]|: {hyperbolic_residual(name, NS[-1])[1]:.2f}")
    # measured: example 1 4.7e-5, 1.0e-5, 2.9e-6 (1.99), all nodes 7.3e-4, 2.2e-5, 2.9e-6 (3.97);
    # 1x1 1.3e-4, 3.2e-5, 8.0e-6 (2.00), all nodes 1.3e-4, 3.3e-5, 8.3e-6 (2.01)
    _falls(interior, o_in, 1.85)
    _falls(everywhere, o_all, 1.85)
    assert everywhere[-1] < 1.7e-5


@pytest.mark.parametrize("name", CASES)
def test_stage1_actuated_boundary(name: str) -> None:
    """(hyprfref3t) x~_-(1) = u~ with u~ of (sff1), for the input u that (hyprfref3) gives the
    state (any input): T_x at z = 1 against int ^-K(1, .) x from the kernel's nodes at z = 1."""
    errs = [input_residual(name, n) for n in NS]
    order = _report(f"{name} (hyprfref3t)", errs)
    # measured: example 1 1.3e-6, 2.6e-7, 7.8e-8 (2.03); 1x1 1.2e-6, 2.9e-7, 7.3e-8 (2.00)
    _falls(errs, order, 1.85)
    assert errs[-1] < 1.6e-7


@pytest.mark.parametrize("name", CASES)
def test_stage2_decoupling(name: str) -> None:
    """(firstdecouplp), eps_- = x~_- - int N w~ with N of (Ke:fs), maps the x~_- equation (hypsyst)
    with its coupling ^-G~_1[w~] onto eps_-,t = Lambda^- eps_-' + Gamma_0 eps_-(0) (the w~
    coupling removed; Gamma_0 of (app:k2), with its z^{-1/2} flux), and (parasys3t) onto
    (parasys3ttf) w~(1) = H_3^1 eps~_-(0) (exact by (feqic): N(0, .) = (H_3^1)^{-1} P_I(1, .), up to
    the quadrature).
    Input: a smooth (plantt) state (w~, x~_-) with w~'(0) = 0 and (parasys3t), its right-hand
    side that of (plantt); residual at the design nodes in [0.1, 1 - 2/n]."""
    out = [decoupling_residual(name, n) for n in NS]
    errs = [o[0] for o in out]
    order = _report(f"{name} decoupled eps_- equation", errs)
    print(f"{name} scale max |eps_-,t| {out[-1][1]:.2f}; |w~(1) - H eps_-(0)|: " + ", ".join(f"{o[2]:.1e}" for o in out))
    assert max(o[2] for o in out) < 1e-8  # measured 6e-10 (the 2-point Gauss rules)
    # measured: example 1 4.4e-2, 1.1e-2, 2.8e-3 (1.99; relative to max |eps_-,t| = 15.4:
    # 1.8e-4 at n = 200); 1x1 1.2e-3, 2.9e-4, 7.3e-5 (2.00)
    _falls(errs, order, 1.85)
    assert errs[-1] < 5e-3 and errs[-1] < 4e-4 * out[-1][1]


@pytest.mark.parametrize("name", CASES)
def test_stage2_cascade(name: str) -> None:
    """(firstdecouplp) maps (plantt) onto (hypsysttf) eps~_-,t = Lambda^- eps~_-' + A0_check
    eps~_-(0) (weakly, sin(k pi z), k = 1..4): the whole stage (decoupling and Q) on the (plantt)
    state of :func:`test_stage2_decoupling`, and the Q transformation alone on a smooth f with
    f_t := Lambda^- f' + Gamma_0 f(0) (the commutation that (app:k2) encodes)."""
    chain = [cascade_weak_residual(name, n) for n in NS]
    alone = [cascade_only_residual(name, n) for n in NS]
    o_chain = _report(f"{name} (hypsysttf) weak, the whole stage", chain)
    o_alone = _report(f"{name} (hypsysttf) weak, Q alone", alone)
    # measured: example 1 2.9e-3, 7.3e-4, 1.8e-4 (2.02) and 3.5e-5, 3.2e-6, 6.1e-7 (2.92);
    # 1x1 8.8e-4, 2.2e-4, 5.6e-5 (1.99) and 1.9e-6, 1.7e-7, 1.2e-8 (3.62)
    _falls(chain, o_chain, 1.85)
    _falls(alone, o_alone, 2.5)
    assert chain[-1] < 3.5e-4 and alone[-1] < 1.5e-6


@pytest.mark.parametrize("name", CASES)
def test_closed_loop_actuated_boundary(name: str) -> None:
    """(hyprfref3ttf) eps~_-(1) = 0 when the input is the feedback (sff1), (sfb2) with the design's
    gains k_w, k_x (the stage-1 state corrected so that x_-(1) = int k_w w + int k_x x), the chain
    T_w, T_x, N, Q evaluated directly.

    This check first converged at order 1.65 only, and found two weaknesses of the gains (both
    fixed in ``feedback_gains``): k_x held the bounded part of Q(1, .) piecewise linearly with graded
    abscissae only within h/2 below its breaks, while below the jump zeta* = 0.6188 of Q_12(1, .)
    (and below 1) that part varies like sqrt(zeta* - zeta) on a fixed scale (~0.01); and
    g^ = N(1, .) - int Q(1, s) N(s, .) ds was integrated with a rule not graded toward s = 0, where
    N(s, .) has its sqrt(s)-wide layer at zeta = 1 (an n-independent 4.7e-4 in g^ near zeta = 1 for
    1x1).  With the quadratic grading over max(4h, 0.02) and geometric breaks toward s = 0 it is
    second order."""
    out = [closed_loop_residual(name, n) for n in NS]
    errs = [o[0] for o in out]
    order = _report(f"{name} (hyprfref3ttf) closed loop", errs)
    print(f"{name} scale |x~_-(1)| {out[-1][1]:.3f}")
    # measured: example 1 7.2e-5, 2.1e-5, 4.6e-6 (1.98); 1x1 3.5e-4, 8.3e-5, 1.9e-5 (2.08)
    # (before the fixes: 7.2e-5, 2.5e-5, 7.1e-6 (1.67) and 3.2e-4, 8.5e-5, 3.2e-5 (1.65))
    _falls(errs, order, 1.85)
    assert errs[-1] < 3e-5


# ------------------------------------------- weak forms of the nodal lines, and the whole class

ALL_CASES = CASES + [pytest.param("3x2-all", id="3x2-all")]


@pytest.mark.parametrize("name", ALL_CASES)
def test_stage1_hyperbolic_pde_weakly(name: str) -> None:
    """(hypsyst) weakly against sin(k pi z) (:func:`hyperbolic_weak_residual`): no derivative of
    x~ is taken.  Measured (n = 50, 100, 200): example 1 and 1x1 in the comments below; 3x2-all
    1.6e-4, 2.8e-5, 6.9e-6 (order 2.28), where the nodal line of :func:`test_stage1_hyperbolic_pde`
    has isolated spikes (9.5e-3, 6.6e-4, 1.9e-3 at z = 0.72 alone, present without any coupling:
    the derivative in z of K's interpolant in row 2 is noisy there, 1e-2 at n = 100, 2e-3 at 200)."""
    errs = [hyperbolic_weak_residual(name, n) for n in NS]
    order = _report(f"{name} (hypsyst) weak", errs)
    _falls(errs, order, 1.85)


@pytest.mark.parametrize("name", ALL_CASES)
def test_stage2_decoupling_weakly(name: str) -> None:
    """The decoupled eps_- equation weakly on (0, 1) (:func:`decoupling_weak_residual`)."""
    errs = [decoupling_weak_residual(name, n) for n in NS]
    order = _report(f"{name} decoupled eps_- equation, weak", errs)
    _falls(errs, order, 1.85)


def test_whole_class_plant_has_every_admissible_block() -> None:
    from backstepping.random_plants import FEEDBACK_BLOCKS

    plant = plant_of("3x2-all")
    assert (plant.n_minus, plant.n_plus) == (3, 2) and plant.strict_feedback().holds
    assert all(plant.has(b) for b in FEEDBACK_BLOCKS)
    H = plant.block("H3_1").value()
    assert np.all(H != 0.0) and np.any(H < 0) and np.any(H > 0)


def test_whole_class_plant_stage_by_stage() -> None:
    """The stage-wise commutation on the 3x2 plant with every admissible block (n = 50, 100, 200).
    Measured: (parasyst) weak 1.2e-3, 4.0e-4, 1.1e-4 (1.74; sin) and 1.1e-3, 3.9e-4, 9.5e-5 (1.76;
    cos) -- the P kernel of this 3-state plant converges at 1.7 (as example 1's does by region,
    tests/kernels/test_parabolic.py); Dirichlet (parasys3t) 8.6e-5, 2.1e-5, 5.0e-6 (2.05);
    (hyprfref3t) 8.7e-6, 2.3e-6, 5.3e-7 (2.02); (hypsysttf) weak, the whole stage, 7.3e-4, 2.1e-4,
    5.0e-5 (1.93), Q alone 1.0e-4, 4.2e-5, 4.1e-6 (2.3); (hypsyst) and the decoupled line weakly
    in the tests above."""
    name = "3x2-all"
    sin = [parabolic_weak_residual(name, n, "sin") for n in NS]
    cos = [parabolic_weak_residual(name, n, "cos") for n in NS]
    _falls(sin, _report(f"{name} (parasyst) weak, sin", sin), 1.65)
    _falls(cos, _report(f"{name} (parasyst) weak, cos", cos), 1.65)
    assert max(neumann_residual(name, n) for n in NS) < 1e-8
    dirichlet = [dirichlet_residual(name, n) for n in NS]
    _falls(dirichlet, _report(f"{name} (parasys3t) Dirichlet", dirichlet), 1.85)
    inp = [input_residual(name, n) for n in NS]
    _falls(inp, _report(f"{name} (hyprfref3t)", inp), 1.85)
    assert max(decoupling_residual(name, n)[2] for n in NS) < 1e-8  # (parasys3ttf) by (feqic)
    chain = [cascade_weak_residual(name, n) for n in NS]
    alone = [cascade_only_residual(name, n) for n in NS]
    _falls(chain, _report(f"{name} (hypsysttf) weak, the whole stage", chain), 1.85)
    _falls(alone, _report(f"{name} (hypsysttf) weak, Q alone", alone), 2.0)


def test_whole_class_plant_closed_loop_actuated_boundary() -> None:
    """(hyprfref3ttf) with the gains on the 3x2 plant with every block: measured 1.09e-4, 4.5e-5,
    2.0e-5 (order 1.21; a finer quadrature in this test changes them by < 3e-8).  The gain
    functional int k_w w converges at second order (7.7e-4, 2.0e-4, 5.2e-5 between n and 2n), int
    k_x x does not (7.2e-5, 2.2e-5, 1.2e-5): the regular part of Q(1, .) below the interior
    singular point zeta* of its upper entries converges at order 1.5 only (0.01351, 0.01214,
    0.01168 at 1e-4 below zeta* = 0.6251 of Q_23 for n = 100, 200, 400): the cascade kernel's
    trace there, a known limit (README).  Not pre-asymptotic: at n = 400 and 800 the residual is
    6.08e-6 and 2.51e-6 (orders 1.28, 1.17, 1.72, 1.28 over n = 50 .. 800; 35 s and 154 s, measured
    2026-12-22, fourth session).  Not any kernel solver's error either: with P, K, N or Q alone
    solved on 4n (the rest on n), or Gamma_0's grid data interpolated cubically, or the gains'
    Gauss rules at 4x their panels, or 24 graded abscissae instead of 12, the residual at n = 50,
    100, 200 is unchanged to 3 digits (1.09e-4, 4.52e-5, 2.02e-5): the O(h^1.3) part is made by
    an operation on the design grid itself.  Found (fourth session): the P1 representation of k_x.
    With 8x the abscissae (kernels unchanged) the line is 1.10e-4, 2.70e-5, 6.46e-6 (order 2.02,
    2.07).  The bounded part of Q(1, .) (and of int Q(1, s) K(s, .) ds) is c0 + c1 sqrt(b - zeta) + ...
    on the whole interval below each of its jumps and singular points b, and P1 on the uniform grid
    plus a grading of width w below b errs by ~h^2 w^{-1/2} in L1: with w = max(4h, 0.02) that is
    order 1.5.  Grading over w = 0.25 (2 w n points): 5.63e-5, 2.07e-5, 5.36e-6 (fit 1.70); w = 1:
    1.02e-4, 2.74e-5, 6.74e-6 (fit 1.96) but the gains stage 2.2x (example 1) to 4.8x (the 4x1 plant
    of benchmarks/design.py: 1.3 -> 6.2 s) slower, every new abscissa needing its Gauss rule of
    K; not adopted.  The way on: the integral at graded abscissae by interpolation in
    sqrt(b - zeta) instead of a rule each.  The closed-loop eigenvalues of this plant still converge
    at order 1.9 (lambda_1 relative error 3.2e-3, 8.9e-4, 3.0e-4, 7.6e-5 for N = 50 .. 400)."""
    out = [closed_loop_residual("3x2-all", n) for n in NS]
    errs = [o[0] for o in out]
    order = _report("3x2-all (hyprfref3ttf) closed loop", errs)
    _falls(errs, order, 1.1)
    assert errs[-1] < 3e-5


def test_whole_class_plant_closed_loop_actuated_boundary_is_second_order() -> None:
    """Issue 9's must-show: the stage-wise commutation on the 3x2 plant with every admissible
    block, its actuated line included, at second order: measured 1.02e-4, 2.05e-5, 4.88e-6 at
    n = 50, 100, 200 (fitted 2.19) since k_x's abscissae are graded over the whole interval below
    each sqrt point of Q(1, .) (``state_feedback._sqrt_graded``); a strict xfail before (order 1.2)."""
    errs = [closed_loop_residual("3x2-all", n)[0] for n in NS]
    _falls(errs, observed_order(NS, errs), 1.85)
