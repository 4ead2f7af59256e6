"""The plant of Section II as the paper states it, mapped to the form the design needs (issue 12).

The paper assumes Phi = 0, a_ii = 0 and states listed in its order ("they can always be removed
by Hopf-Cole-type transformations").  This module does those transformations and undoes them for
the user (derivation: ``docs/methods-transform.md``):

1. a permutation (exact relabelling): w in decreasing theta; x as the entries with lambda > 0 in
   decreasing lambda (x_-), then those with lambda < 0 in decreasing lambda (x_+);
2. the scalings  w_i = s_i(z) w~_i,  s_i(z) = exp(-int_0^z Phi_i / (2 theta_i)),
   and  x_j = d_j(z) x~_j,  d_j(z) = exp(-int_0^z a_jj / lambda_j),
   which remove Phi_i w_i' and a_jj (s(0) = d(0) = 1: w(0), x(0), y are unchanged).

A scaling w = s w~ (sigma = s'/s) of a plant with advection Phi gives (parasys) with
Phi~ = Phi + 2 Theta sigma and F~ = S^-1 F S + diag(theta (sigma' + sigma^2) + Phi sigma);
x = d x~ (mu = d'/d) gives A~ = D^-1 A D + diag(lambda mu).  The same formula with 1/s, 1/d is
the inverse, which is how transform-and-back is checked.  The point terms w'(1) become
w'(1) = s(1) (w~'(1) + sigma(1) w~(1)); the w~(1) part (= S(1)^-1 H_3[x]) is outside the class
unless it vanishes (Phi(1) = 0 or H_3 = 0): at the actuated boundary the state feedback cancels it
(it cancels G_3[w] in the user's coordinates), everywhere else the design is refused with the reason.

The permuted plant (``ordered``) keeps Phi and diag(A): it is the user's plant with its states
relabelled, and it is what the simulator runs (the simulator lists x_- first).  The gains of a
design on the paper-form plant are mapped back to it and to the user's order.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .plant import BLOCKS, MatrixFunction, Plant, PlantError
from .simulate.feedback import GainFunction
from .simulate.observer import ObserverGains

__all__ = [
    "Permutation",
    "Scaling",
    "PlantTransform",
    "paper_order",
    "permute_plant",
    "scaling_of",
    "scale_plant",
    "transform_plant",
    "map_feedback_gains",
    "map_observer_gains",
    "TransformedStateFeedback",
    "TransformedObserver",
    "design_state_feedback_any",
    "design_observer_any",
]

Vector = Callable[[np.ndarray], np.ndarray]  # z -> z.shape + (k,)

# ----------------------------------------------------------------- index roles of every block
#: the index set of the rows and of the columns of each quantity: "w", "x", "x-" or "x+"
_ROLES: Mapping[str, tuple[str, str]] = {
    "H1_1": ("w", "x-"), "H1_2": ("w", "x+"), "H1_3": ("w", "x"), "H1_4": ("w", "x"), "H1_5": ("w", "x"),
    "H2_1": ("w", "x-"), "H2_2": ("w", "x+"), "H2_3": ("w", "x"),
    "H3_1": ("w", "x-"), "H3_2": ("w", "x+"), "H3_3": ("w", "x"),
    "G1_1": ("x", "w"), "G1_2": ("x", "w"), "G1_3": ("x", "w"), "G1_4": ("x", "w"), "G1_5": ("x", "w"),
    "G2_1": ("x+", "w"), "G2_2": ("x+", "w"), "G2_3": ("x+", "w"),
    "G3_1": ("x-", "w"), "G3_2": ("x-", "w"), "G3_3": ("x-", "w"),
}


# ================================================================================ permutation
@dataclass(frozen=True)
class Permutation:
    """Index maps from the new order to the old one: new w_i = old w_{w[i]}, new x_j = old x_{x[j]};
    ``minus``/``plus``: the same for the x_-/x_+ sub-vectors (positions among their own kind)."""

    w: np.ndarray
    x: np.ndarray
    minus: np.ndarray
    plus: np.ndarray

    def index(self, role: str) -> np.ndarray:
        """The map of an index set ``w``, ``x``, ``x-`` or ``x+``."""
        return {"w": self.w, "x": self.x, "x-": self.minus, "x+": self.plus}[role]

    def inverse(self) -> Permutation:
        """The permutation that undoes this one."""
        return Permutation(*(np.argsort(a) for a in (self.w, self.x, self.minus, self.plus)))

    @property
    def is_identity(self) -> bool:
        return all(np.array_equal(a, np.arange(a.size)) for a in (self.w, self.x, self.minus, self.plus))


def paper_order(plant: Plant) -> Permutation:
    """The permutation to the paper's order: theta decreasing; lambda > 0 decreasing, then lambda < 0
    decreasing (Section II).  Entries do not cross (validated), so their order at z = 0 is the order."""
    th = plant.Theta(np.array(0.0))
    lam = plant.Lambda(np.array(0.0))
    w = np.argsort(-th, kind="stable")
    pos = np.flatnonzero(lam > 0)
    neg = np.flatnonzero(lam < 0)
    pos_sorted = pos[np.argsort(-lam[pos], kind="stable")]
    neg_sorted = neg[np.argsort(-lam[neg], kind="stable")]
    x = np.concatenate([pos_sorted, neg_sorted])
    minus = np.array([int(np.flatnonzero(pos == k)[0]) for k in pos_sorted], dtype=int)
    plus = np.array([int(np.flatnonzero(neg == k)[0]) for k in neg_sorted], dtype=int)
    return Permutation(w=w, x=x, minus=minus, plus=plus)


def _kind_positions(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    lam = plant.Lambda(np.array(0.0))
    return np.flatnonzero(lam > 0), np.flatnonzero(lam < 0)


def _permute_mf(mf: MatrixFunction, rows: np.ndarray, cols: np.ndarray) -> MatrixFunction:
    """new[i][j] = old[rows[i]][cols[j]] (the entries themselves are kept)."""
    entries = tuple(tuple(mf.entries[r][c] for c in cols) for r in rows)
    return MatrixFunction(entries=entries, args=mf.args, empty_cols=len(cols))


def permute_plant(plant: Plant, perm: Permutation) -> Plant:
    """The plant with its states relabelled by ``perm`` (exact: every entry is kept as it is).

    The x_-/x_+ of a plant are its entries with lambda > 0/< 0 in the order they are listed, so
    the sub-permutations ``perm.minus``/``perm.plus`` act on Q_+, Q_- and the x_-/x_+ blocks."""
    pw, px, pm, pp = perm.w, perm.x, perm.minus, perm.plus

    def pick(fs: tuple[Any, ...] | None, idx: np.ndarray) -> tuple[Any, ...] | None:
        return None if fs is None else tuple(fs[int(k)] for k in idx)

    coupling = {}
    for name, mf in plant.coupling.items():
        r, c = _ROLES[name]
        coupling[name] = _permute_mf(mf, perm.index(r), perm.index(c))
    return replace(
        plant,
        theta=pick(plant.theta, pw),
        Phi=pick(plant.Phi, pw),
        F=_permute_mf(plant.F, pw, pw),
        Q0=plant.Q0[pw],
        lam=pick(plant.lam, px),
        A=_permute_mf(plant.A, px, px),
        Qplus=plant.Qplus[np.ix_(pp, pm)],
        Qminus=plant.Qminus[np.ix_(pm, pp)],
        coupling=coupling,
        w0=pick(plant.w0, pw),
        x0=pick(plant.x0, px),
        source=None,
    )


# ================================================================================== scalings
_GL_X, _GL_W = np.polynomial.legendre.leggauss(40)
_FD_H = 1e-3


def _integral_from_0(f: Vector, z: np.ndarray) -> np.ndarray:
    """int_0^z f (40-point Gauss-Legendre on [0, z]; exact to rounding for the smooth f of a plant)."""
    z = np.asarray(z, dtype=float)
    pts = 0.5 * z[..., None] * (1.0 + _GL_X)  # z.shape + (40,)
    vals = f(pts)  # z.shape + (40, k)
    return 0.5 * z[..., None] * np.einsum("...qk,q->...k", vals, _GL_W)


def _derivative(f: Vector, z: np.ndarray) -> np.ndarray:
    """f'(z) by fourth-order differences inside [0, 1] (one-sided near the ends, step 1e-3)."""
    z = np.asarray(z, dtype=float)
    h = _FD_H
    out = np.empty(z.shape + f(np.zeros(1)).shape[-1:])
    lo, hi = z < 2 * h, z > 1 - 2 * h
    mid = ~(lo | hi)
    if np.any(mid):
        s = z[mid]
        out[mid] = (f(s - 2 * h) - 8 * f(s - h) + 8 * f(s + h) - f(s + 2 * h)) / (12 * h)
    for mask, sgn in ((lo, 1.0), (hi, -1.0)):
        if np.any(mask):
            s = z[mask]
            dh = sgn * h
            out[mask] = (-25 * f(s) + 48 * f(s + dh) - 36 * f(s + 2 * dh) + 16 * f(s + 3 * dh) - 3 * f(s + 4 * dh)) / (12 * dh)
    return out


@dataclass(frozen=True)
class Scaling:
    """w = diag(s(z)) w~ and x = diag(d(z)) x~, with sigma = s'/s, mu = d'/d (vectorised in z)."""

    sigma: Vector  # z -> z.shape + (n_-,)
    mu: Vector  # z -> z.shape + (n,)

    def s(self, z: np.ndarray | float) -> np.ndarray:
        """s(z) = exp(int_0^z sigma)."""
        return np.exp(_integral_from_0(self.sigma, np.asarray(z, dtype=float)))

    def d(self, z: np.ndarray | float) -> np.ndarray:
        """d(z) = exp(int_0^z mu)."""
        return np.exp(_integral_from_0(self.mu, np.asarray(z, dtype=float)))

    def sigma_prime(self, z: np.ndarray) -> np.ndarray:
        """sigma'(z)."""
        return _derivative(self.sigma, z)

    def inverse(self) -> Scaling:
        """The scaling by 1/s, 1/d (sigma -> -sigma, mu -> -mu)."""
        sig, mu = self.sigma, self.mu
        return Scaling(sigma=lambda z: -sig(z), mu=lambda z: -mu(z))

    def is_identity(self) -> bool:
        z = np.linspace(0.0, 1.0, 201)
        return not (np.any(self.sigma(z)) or np.any(self.mu(z)))


def scaling_of(plant: Plant) -> Scaling:
    """The Hopf-Cole-type scaling that removes Phi and diag(A): sigma = -Phi/(2 theta), mu = -a_jj/lambda_j."""

    def sigma(z: np.ndarray) -> np.ndarray:
        return -plant.Phi_diagonal(z) / (2.0 * plant.Theta(z))

    def mu(z: np.ndarray) -> np.ndarray:
        return -np.diagonal(plant.A(z), axis1=-2, axis2=-1) / plant.Lambda(z)

    return Scaling(sigma=sigma, mu=mu)


class _Entry:
    """Entry (i, j) of a matrix-valued function of the keyword arguments ``args`` (cached per call)."""

    def __init__(self, cache: _Cached, i: int, j: int) -> None:
        self.cache, self.i, self.j = cache, i, j

    def __call__(self, **values: np.ndarray | float) -> np.ndarray:
        return self.cache(values)[..., self.i, self.j]


class _Cached:
    """A matrix function of keyword arrays that remembers its last evaluation (MatrixFunction calls
    every entry with the same arrays)."""

    def __init__(self, fun: Callable[..., np.ndarray], args: tuple[str, ...]) -> None:
        self.fun, self.args = fun, args
        self.key: tuple[int, ...] | None = None
        self.value: np.ndarray | None = None
        self.inputs: tuple[Any, ...] = ()

    def __call__(self, values: Mapping[str, np.ndarray | float]) -> np.ndarray:
        inputs = tuple(values[a] for a in self.args)
        if self.value is None or len(inputs) != len(self.inputs) or any(a is not b for a, b in zip(inputs, self.inputs, strict=True)):
            arrays = [np.asarray(v, dtype=float) for v in inputs]
            self.value = self.fun(*arrays)
            self.inputs = inputs
        return self.value


def _matrix_function(fun: Callable[..., np.ndarray], shape: tuple[int, int], args: tuple[str, ...]) -> MatrixFunction:
    """A MatrixFunction of ``fun(*arrays) -> broadcast shape + shape``."""
    cache = _Cached(fun, args)
    entries = tuple(tuple(_Entry(cache, i, j) for j in range(shape[1])) for i in range(shape[0]))
    return MatrixFunction(entries=entries, args=args, empty_cols=shape[1])


def scale_plant(plant: Plant, scaling: Scaling, *, removes: bool = False) -> tuple[Plant, tuple[str, ...]]:
    """The plant in the coordinates w = s w~, x = d x~ (``docs/methods-transform.md``, section 2).

    Theta, Lambda, Q_+ are unchanged (s(0) = d(0) = 1 is not assumed: point values scale with s, d
    at the point).  Returns the plant and the names of the G_i^2 blocks whose w'(1) term leaves a
    term G_i^2 S(1) sigma(1) w~(1) (= G_i^2 sigma(1) H_3[x]) that the new plant does not carry
    (nonzero only where sigma(1) != 0 and H_3 != 0).  ``removes``: the scaling is
    :func:`scaling_of` the plant, so Phi~ = 0 and a~_jj = 0 are set exactly (not up to rounding)."""
    m, p, n = plant.n_minus, plant.n_plus, plant.n
    sc = scaling
    s, d, sig, mu = sc.s, sc.d, sc.sigma, sc.mu
    one, zero = np.array(1.0), np.array(0.0)
    s0, s1, d0, d1 = s(zero), s(one), d(zero), d(one)
    d0m, d1m, d1p = d0[:m], d1[:m], d1[m:]

    def th(z: np.ndarray) -> np.ndarray:
        return plant.Theta(z)

    # ---------------------------------------------------------------- (parasys): Phi~ and F~
    def F_new(z: np.ndarray) -> np.ndarray:
        sz = s(z)
        base = plant.F(z) * sz[..., None, :] / sz[..., :, None]
        sg = sig(z)
        extra = th(z) * (sc.sigma_prime(z) + sg**2) + plant.Phi_diagonal(z) * sg
        return base + extra[..., :, None] * np.eye(m)

    phi_new = None
    if not removes and (plant.Phi is not None or sc.sigma(np.linspace(0, 1, 11)).any()):
        phi_cache = _Cached(lambda z: plant.Phi_diagonal(z) + 2.0 * th(z) * sig(z), ("z",))
        phi_new = tuple(_PhiEntry(phi_cache, i) for i in range(m))
    Q0_new = plant.Q0 - sig(zero)

    def A_new(z: np.ndarray) -> np.ndarray:
        dz = d(z)
        base = plant.A(z) * dz[..., None, :] / dz[..., :, None]
        if removes:
            return base * (1.0 - np.eye(n))
        return base + (plant.Lambda(z) * mu(z))[..., :, None] * np.eye(n)

    Qplus_new = plant.Qplus * d0m[None, :] / d0[m:][:, None] if p else plant.Qplus
    Qminus_new = plant.Qminus * d1p[None, :] / d1m[:, None] if p else plant.Qminus

    # ----------------------------------------------------------------------- coupling blocks
    # left factor of each equation: w~ eq. S(z)^-1, w~'(0) S(0)^-1, w~(1) S(1)^-1, x~ eq. D(z)^-1,
    # x~_+(0) D_+(0)^-1, x~_-(1) D_-(1)^-1; right factor: the scaling at the point each block reads
    def left(name: str, z: np.ndarray | None) -> np.ndarray:
        eq = name[:2]
        if eq == "H1":
            return 1.0 / s(z)
        if eq == "H2":
            return 1.0 / s0
        if eq == "H3":
            return 1.0 / s1
        if eq == "G1":
            return 1.0 / d(z)
        if eq == "G2":
            return 1.0 / d0[m:]
        return 1.0 / d1m

    def right(name: str, zeta: np.ndarray | None) -> np.ndarray:
        j = name[3]
        if name[0] == "H":
            if j == "1":
                return d0m
            if j == "2":
                return d1p
            return d(zeta)
        if j == "1":
            return s0
        if j == "2":
            return s1
        return s(zeta)

    coupling: dict[str, MatrixFunction] = {}
    for name, mf in plant.coupling.items():
        spec = BLOCKS[name]

        def fun(*arrays: np.ndarray, name: str = name, mf: MatrixFunction = mf) -> np.ndarray:
            args = BLOCKS[name].args
            val = mf(*arrays)
            z = arrays[0] if args and args[0] == "z" else None
            zeta = arrays[-1] if args and args[-1] == "zeta" else (z if args == ("z",) else None)
            lv = left(name, z)
            rv = right(name, zeta)
            return lv[..., :, None] * val * rv[..., None, :]

        coupling[name] = _matrix_function(fun, spec.shape(m, p), spec.args)

    # ---------------------------------------------------- what leaves the class: w~(1) terms
    sigma1 = sig(one)
    h3 = any(plant.has(b) for b in ("H3_1", "H3_2", "H3_3"))
    dropped = tuple(
        b for b in ("G1_2", "G2_2", "G3_2") if plant.has(b) and h3 and np.any(sigma1 != 0)
    )

    w0 = x0 = None
    if plant.w0 is not None:
        w0c = _Cached(lambda z: np.moveaxis(plant.initial_w(z), 0, -1) / s(z), ("z",))
        w0 = tuple(_PhiEntry(w0c, i) for i in range(m))
    if plant.x0 is not None:
        x0c = _Cached(lambda z: np.moveaxis(plant.initial_x(z), 0, -1) / d(z), ("z",))
        x0 = tuple(_PhiEntry(x0c, j) for j in range(n))

    new = replace(
        plant,
        F=_matrix_function(F_new, (m, m), ("z",)),
        Phi=phi_new,
        Q0=Q0_new,
        A=_matrix_function(A_new, (n, n), ("z",)),
        Qplus=Qplus_new,
        Qminus=Qminus_new,
        coupling=coupling,
        w0=w0,
        x0=x0,
        source=None,
    )
    return new, dropped


class _PhiEntry:
    """Component i of a vector-valued function of z (for the diagonal quantities and initial states)."""

    def __init__(self, cache: _Cached, i: int) -> None:
        self.cache, self.i = cache, i

    def __call__(self, **values: np.ndarray | float) -> np.ndarray:
        return self.cache(values)[..., self.i]


# ============================================================================ the whole map
@dataclass(frozen=True)
class PlantTransform:
    """user --(permutation)--> ordered --(scaling)--> paper (``docs/methods-transform.md``).

    ``dropped``: the G_i^2 blocks whose w~(1) term (Phi(1) != 0 with H_3 != 0) the paper-form plant
    does not carry (see :func:`scale_plant`)."""

    user: Plant
    ordered: Plant
    paper: Plant
    permutation: Permutation
    scaling: Scaling
    dropped: tuple[str, ...] = ()

    @property
    def is_identity(self) -> bool:
        return self.permutation.is_identity and not self.user.paper_form_failures()

    def require_designable(self, *, loop: str) -> None:
        """Refuse (PlantError naming parabolic.Phi) a design the w~(1) terms would falsify.

        The state feedback cancels G_3[w] of the user's plant exactly (x_-(1) = int k_w w + int k_x x
        in the user's coordinates), so the term at the actuated boundary does no harm there; the
        observer copies the plant, and the error system keeps G_3^2 sigma(1) H_3[e] at z = 1."""
        bad = [b for b in self.dropped if not (loop == "controller" and b == "G3_2")]
        if bad:
            where = {"G1_2": "in the hyperbolic PDE (hypsys)", "G2_2": "in the boundary condition (Bcp) of x_+ at z = 0",
                     "G3_2": "in the observer error's boundary condition (hyprfref3) at z = 1"}
            detail = "; ".join(f"{b}: {where[b]}" for b in bad)
            raise PlantError(
                f"parabolic.Phi: Phi(1) != 0 with H_3 != 0 turns the w'(1) coupling into a term in w(1) = H_3[x] "
                f"that is not of the paper's class ({detail}); the {loop} cannot be designed for this plant "
                "(Phi(1) = 0, H_3 = 0 or the G_i^2 block = 0 would put it in the class)",
                key="parabolic.Phi",
            )


def transform_plant(plant: Plant) -> PlantTransform:
    """Permute ``plant`` to the paper's order, then scale Phi and diag(A) away."""
    perm = paper_order(plant)
    ordered = permute_plant(plant, perm) if not perm.is_identity else plant
    scaling = scaling_of(ordered)
    if scaling.is_identity():
        return PlantTransform(user=plant, ordered=ordered, paper=replace(ordered, Phi=None, source=None) if ordered.Phi is not None else ordered,
                              permutation=perm, scaling=scaling)
    paper, dropped = scale_plant(ordered, scaling, removes=True)
    return PlantTransform(user=plant, ordered=ordered, paper=paper, permutation=perm, scaling=scaling, dropped=dropped)


# ============================================================================== gains back
def _scaled_gain(g: GainFunction, *, left: np.ndarray, right: Vector) -> GainFunction:
    """left k(zeta) diag(right(zeta)) for a gain with singular terms c (b - zeta)^{-1/2} below b:
    c r(zeta) (b - zeta)^{-1/2} = c r(b) (b - zeta)^{-1/2} + c (r(zeta) - r(b)) (b - zeta)^{-1/2},
    the second part bounded (O((b - zeta)^{1/2})) and added to the values on the abscissae."""
    zeta = np.asarray(g.zeta, dtype=float)
    r = right(zeta)
    values = left[None, :, None] * g.values * r[:, None, :]
    singular = None
    points: list[tuple[float, np.ndarray]] = []
    for k, (b, c) in enumerate(g.terms()):
        rb = right(np.array(b))
        with np.errstate(divide="ignore", invalid="ignore"):
            rem = np.where((zeta < b)[:, None], (r - rb[None, :]) / np.sqrt(np.abs(b - zeta))[:, None], 0.0)
        values = values + left[None, :, None] * c[None, :, :] * rem[:, None, :]
        cb = left[:, None] * c * rb[None, :]
        if k == 0 and g.singular is not None and np.any(g.singular) and b == 1.0:
            singular = cb
        else:
            points.append((b, cb))
    return GainFunction(zeta=zeta, values=values, singular=singular, singular_points=tuple(points))


def _permuted_gain(g: GainFunction, rows: np.ndarray, cols: np.ndarray) -> GainFunction:
    """The gain in the user's order: new[rows[i], cols[j]] = old[i, j]."""
    ri, ci = np.argsort(rows), np.argsort(cols)

    def perm(a: np.ndarray) -> np.ndarray:
        return a[..., ri, :][..., :, ci]

    return GainFunction(
        zeta=g.zeta, values=perm(g.values), singular=None if g.singular is None else perm(g.singular),
        singular_points=tuple((b, perm(c)) for b, c in g.singular_points),
    )


def map_feedback_gains(tr: PlantTransform, *, k_w: GainFunction, k_x: GainFunction, order: str) -> tuple[GainFunction, GainFunction]:
    """k_w, k_x of the paper-form plant as gains of the ``ordered`` or the ``user`` plant:
    k_w(zeta) = D_-(1) k~_w(zeta) S(zeta)^-1, k_x(zeta) = D_-(1) k~_x(zeta) D(zeta)^-1, then permuted
    (u = P_-^T u~: rows by the x_- permutation, columns by that of w and x)."""
    m = tr.paper.n_minus
    sc = tr.scaling
    d1m = sc.d(np.array(1.0))[:m]
    kw = _scaled_gain(k_w, left=d1m, right=lambda z: 1.0 / sc.s(z))
    kx = _scaled_gain(k_x, left=d1m, right=lambda z: 1.0 / sc.d(z))
    if order == "ordered":
        return kw, kx
    p = tr.permutation
    return _permuted_gain(kw, p.minus, p.w), _permuted_gain(kx, p.minus, p.x)


def _scaled_gain_above(g: GainFunction, *, left: Vector, right: np.ndarray) -> GainFunction:
    """diag(left(z)) L(z) right for a bounded gain (P1 on its abscissae)."""
    z = np.asarray(g.zeta, dtype=float)
    return GainFunction(zeta=z, values=left(z)[:, :, None] * g.values * right[None, None, :])


def map_observer_gains(tr: PlantTransform, gains: ObserverGains, *, order: str) -> ObserverGains:
    """Observer gains of the paper-form plant for the ``ordered`` or ``user`` plant:
    L_w = S(z) L~_w D_-(0)^-1, L_0 = S(0) L~_0 D_-(0)^-1, L_1 = S(1) L~_1 D_-(0)^-1, L = D(z) L~ D_-(0)^-1;
    a singular term c (z - b)^{-1/2} (z > b) of L: D(b) c (z - b)^{-1/2} + (D(z) - D(b)) c (z - b)^{-1/2}."""
    m = tr.paper.n_minus
    sc = tr.scaling
    zero, one = np.array(0.0), np.array(1.0)
    r = 1.0 / sc.d(zero)[:m]
    L_w = _scaled_gain_above(gains.L_w, left=sc.s, right=r)
    L_0 = sc.s(zero)[:, None] * gains.L_0 * r[None, :]
    L_1 = sc.s(one)[:, None] * gains.L_1 * r[None, :]
    L = _scaled_gain_above(gains.L, left=sc.d, right=r)
    z = np.asarray(L.zeta, dtype=float)
    dz = sc.d(z)
    values = L.values
    terms: list[tuple[float, np.ndarray]] = []
    if gains.L_singular is not None:
        terms.append((0.0, gains.L_singular))
    terms += list(gains.L_singular_points)
    new_terms: list[tuple[float, np.ndarray]] = []
    for b, c in terms:
        db = sc.d(np.array(b))
        with np.errstate(divide="ignore", invalid="ignore"):
            rem = np.where((z > b)[:, None], (dz - db[None, :]) / np.sqrt(np.abs(z - b))[:, None], 0.0)
        values = values + rem[:, :, None] * (c * r[None, :])[None, :, :]
        new_terms.append((b, db[:, None] * c * r[None, :]))
    L = GainFunction(zeta=z, values=values)
    L_sing = new_terms[0][1] if gains.L_singular is not None else None
    pts = tuple(new_terms[1:] if gains.L_singular is not None else new_terms)
    out = ObserverGains(L_w=L_w, L_0=L_0, L_1=L_1, L=L, L_singular=L_sing, L_singular_points=pts)
    if order == "ordered":
        return out
    p = tr.permutation
    ri, cm, cx = np.argsort(p.w), np.argsort(p.minus), np.argsort(p.x)

    def pm(a: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return a[..., rows, :][..., :, cm]

    return ObserverGains(
        L_w=GainFunction(zeta=out.L_w.zeta, values=pm(out.L_w.values, ri)),
        L_0=pm(out.L_0, ri), L_1=pm(out.L_1, ri),
        L=GainFunction(zeta=out.L.zeta, values=pm(out.L.values, cx)),
        L_singular=None if out.L_singular is None else pm(out.L_singular, cx),
        L_singular_points=tuple((b, pm(c, cx)) for b, c in out.L_singular_points),
    )


# ==================================================================================== designs
@dataclass(frozen=True)
class TransformedStateFeedback:
    """A state feedback designed on the paper-form plant, with its gains for the user's plant.

    ``k_w``, ``k_x``: the user's order and coordinates; ``k_w_ordered``, ``k_x_ordered``: those of
    ``transform.ordered`` (what the simulator runs); ``verification``: the closed-loop spectrum with
    these gains on the simulator's discretisation of ``transform.ordered`` (with Phi and diag(A))."""

    transform: PlantTransform
    design: Any  # StateFeedbackDesign of transform.paper
    k_w: GainFunction
    k_x: GainFunction
    k_w_ordered: GainFunction
    k_x_ordered: GainFunction
    verification: Any = None

    @property
    def alpha_c(self) -> float:
        return float(self.design.alpha_c)

    @property
    def mu_c(self) -> float:
        return float(self.design.mu_c)


@dataclass(frozen=True)
class TransformedObserver:
    """An observer designed on the paper-form plant, with its gains for the user's plant."""

    transform: PlantTransform
    design: Any  # ObserverDesign of transform.paper
    gains: ObserverGains
    gains_ordered: ObserverGains
    verification: Any = None

    @property
    def alpha_o(self) -> float:
        return float(self.design.alpha_o)

    @property
    def mu_o(self) -> float:
        return float(self.design.mu_o)


def design_state_feedback_any(plant: Plant, *, mu_c: float, n: int = 200, verify: bool = True,
                              inverse_hyperbolic: bool = False) -> TransformedStateFeedback:
    """Transform, design (Section III) on the paper-form plant, map k_w, k_x back; with ``verify``
    the closed-loop spectrum is checked on the user's plant (ordered), against the target of Theorem 1.
    ``inverse_hyperbolic``: passed to ``design_state_feedback`` (the CLI's design, as in ``design``)."""
    from .design.state_feedback import design_state_feedback
    from .design.verification import verify_state_feedback

    tr = transform_plant(plant)
    tr.require_designable(loop="controller")
    design = design_state_feedback(tr.paper, mu_c=mu_c, n=n, verify=verify and tr.is_identity,
                                   inverse_hyperbolic=inverse_hyperbolic)
    kw_o, kx_o = map_feedback_gains(tr, k_w=design.k_w, k_x=design.k_x, order="ordered")
    kw_u, kx_u = map_feedback_gains(tr, k_w=design.k_w, k_x=design.k_x, order="user")
    ver = design.verification
    if verify and not tr.is_identity:
        ver = verify_state_feedback(tr.ordered, mu_c=mu_c, k_w=kw_o, k_x=kx_o)
    return TransformedStateFeedback(transform=tr, design=design, k_w=kw_u, k_x=kx_u, k_w_ordered=kw_o,
                                    k_x_ordered=kx_o, verification=ver)


def design_observer_any(plant: Plant, *, mu_o: float, n: int = 200, verify: bool = True) -> TransformedObserver:
    """Transform, design (Section IV) on the paper-form plant, map L_w, L_0, L_1, L back; with
    ``verify`` the error system's spectrum is checked on the user's plant (ordered) (Theorem 2)."""
    from .design.observer import design_observer
    from .design.verification import verify_observer

    tr = transform_plant(plant)
    tr.require_designable(loop="observer")
    design = design_observer(tr.paper, mu_o=mu_o, n=n, verify=verify and tr.is_identity)
    g_o = map_observer_gains(tr, design.gains, order="ordered")
    g_u = map_observer_gains(tr, design.gains, order="user")
    ver = design.verification
    if verify and not tr.is_identity:
        ver = verify_observer(tr.ordered, mu_o=mu_o, gains=g_o)
    return TransformedObserver(transform=tr, design=design, gains=g_u, gains_ordered=g_o, verification=ver)
