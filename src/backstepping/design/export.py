"""The design file's variables (``cli-and-results.md``) of the state feedback and of the observer,
and the gains read back from a design file.

State feedback (Section III): P, P_I, F0_tilde, K, A0_tilde (K_I), N, Q, k_w, k_x (+ k_x_singular).
Observer (Section IV): P_bar, K_bar, N_bar, Q_bar, F0_bar, A0_bar, L_w, L (+ L_singular), M_w and
the constant matrices L_0, L_1.  Every function is sampled on the design's uniform grid of [0, 1]
(``z`` and ``zeta``), rows and columns numbered from 1 as in the paper, NaN outside the kernel's
domain and at a singular point.

The gains k_w, k_x, L_w, L are also stored exactly (design layout 2, ``docs/design-file.md``):
:func:`state_feedback_gains` and :func:`observer_gains` turn the design's gains into
:class:`~backstepping.results.DesignGain` (their own abscissae, values and singular terms), and
:func:`feedback_gains_from_file`, :func:`observer_gains_from_file` give back the very
:class:`~backstepping.simulate.feedback.GainFunction` objects the design computed.  A file of
layout 1 (gains on the grid only) is read approximately (:func:`gains_from_design`,
:func:`observer_gains_from_design`).  :func:`mat_contents` is the MATLAB file of
``design --format mat`` and ``export``.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import TYPE_CHECKING, Any

import numpy as np

from ..results import DESIGN_LAYOUT, DesignGain, DesignVariable
from ..simulate.feedback import GainFunction
from .state_feedback import ControllerKernels, design_variables

if TYPE_CHECKING:  # pragma: no cover
    from ..results import Design
    from ..simulate.observer import ObserverGains
    from .observer import ObserverDesign
    from .state_feedback import StateFeedbackDesign

__all__ = [
    "state_feedback_variables",
    "gains_from_design",
    "observer_variables",
    "observer_gains_from_design",
    "observer_gains_from_file",
    "piecewise_sqrt_gain",
    "gain_jumps",
    "OBSERVER_GAIN_VARIABLES",
    "EXACT_GAINS",
    "design_gain",
    "state_feedback_gains",
    "observer_gains",
    "gain_function",
    "feedback_gains_from_file",
    "observer_gains_from_stored",
    "mat_contents",
]

#: The gains a design file of layout 2 stores exactly (L_0, L_1 are constant matrices: exact as they are).
EXACT_GAINS: tuple[str, ...] = ("k_w", "k_x", "L_w", "L")

#: The design-file variables the observer (obs) needs (``simulate --design`` reads them back).
OBSERVER_GAIN_VARIABLES: tuple[str, ...] = ("L_w", "L", "L_0", "L_1")


def _kernel(a: Any) -> np.ndarray:
    """(Z, S, r, c) samples -> (r, c, Z, S), the design file's axis order."""
    return np.moveaxis(np.asarray(a, dtype=float), (0, 1), (-2, -1))


def _function(a: Any) -> np.ndarray:
    """(Z, r, c) samples -> (r, c, Z)."""
    return np.moveaxis(np.asarray(a, dtype=float), 0, -1)


def _finite_or_nan(a: Any) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return np.where(np.isfinite(a), a, np.nan)


def state_feedback_variables(design, *, kernels_only: Collection[str] | None = None) -> dict[str, DesignVariable]:  # type: ignore[no-untyped-def]
    """P, P_I, F0_tilde, K, A0_tilde (and K_I where computed), N, Q, k_w, k_x on the design grid.

    k_x's (1 - zeta)^{-1/2} part (from Q(1, .)) is written as ``k_x_singular`` (constant matrix),
    and k_x holds NaN at the singular end point zeta = 1, as the contract asks.  ``kernels_only``:
    of the kernels (P .. Q) just those named, each sampled only if asked for (the gains always).
    """
    kernels: ControllerKernels = design.kernels
    z = kernels.grid
    Z, S = np.meshgrid(z, z, indexing="ij")
    out = design_variables(kernels, only=kernels_only)
    lower = _kernel
    fn = _function
    if kernels_only is None or "N" in kernels_only:
        out["N"] = DesignVariable(values=lower(design.N(Z, S)), args=("z", "zeta"), domain="square",
                                  long_name="decoupling kernel N of (Ke:fs)")
    if kernels_only is None or "Q" in kernels_only:
        Qv = _finite_or_nan(design.Q.Q(Z, S))
        out["Q"] = DesignVariable(values=lower(Qv), args=("z", "zeta"), domain="lower",
                                  long_name="kernel Q of (app:k2)")
    out["k_w"] = DesignVariable(values=fn(design.k_w.values), args=("zeta",), long_name="gain k_w of (sff1), (sfb2)")
    kx = design.k_x_on_grid()
    sing = design.k_x.singular if design.k_x.singular is not None else np.zeros(kx.shape[1:])
    if np.any(sing):
        kx[-1] = np.nan
    out["k_x"] = DesignVariable(values=fn(kx), args=("zeta",), long_name="gain k_x of (sff1), (sfb2) (regular part)")
    out["k_x_singular"] = DesignVariable(values=sing, args=(), long_name="coefficient of (1 - zeta)^(-1/2) in k_x")
    points = tuple(design.k_x.singular_points)
    if points:
        # interior singular terms c_k (b_k - zeta)^{-1/2} [zeta < b_k] (an H_3^1 with entries above the
        # diagonal): one row per point, [b_k, c_k flattened row-major (n_- x n)]
        m_, n_ = kx.shape[1:]
        table = np.array([[float(b)] + list(np.asarray(c, dtype=float).ravel()) for b, c in points])
        out["k_x_singular_points"] = DesignVariable(
            values=table, args=(),
            long_name=f"interior singular terms of k_x: row k = [b_k, c_k (n_- x n = {m_} x {n_}, row-major)], "
            "k_x += c_k (b_k - zeta)^(-1/2) for zeta < b_k")
    return out


def gains_from_design(zeta: np.ndarray, k_w: np.ndarray, k_x: np.ndarray, k_x_singular: np.ndarray | None,
                      k_x_singular_points: np.ndarray | None = None) -> tuple[GainFunction, GainFunction]:
    """Gains from design-file arrays (k_w: (m, m, Z), k_x: (m, n, Z), the table ``k_x_singular_points``
    of rows [b, c (m x n)]); a NaN end value is replaced by the linear extrapolation of the two
    before it."""
    kw = np.moveaxis(np.asarray(k_w, dtype=float), -1, 0)
    kx = np.moveaxis(np.asarray(k_x, dtype=float), -1, 0)
    for a in (kw, kx):
        if np.any(~np.isfinite(a[-1])):
            a[-1] = 2 * a[-2] - a[-3]
        if not np.all(np.isfinite(a)):
            raise ValueError("the design file's gains are not finite")
    points: list[tuple[float, np.ndarray]] = []
    if k_x_singular_points is not None:
        table = np.asarray(k_x_singular_points, dtype=float)
        m, n = kx.shape[1:]
        if table.ndim != 2 or table.shape[1] != 1 + m * n or not np.all(np.isfinite(table)):
            raise ValueError(f"the design file's k_x_singular_points must be finite rows [b, {m} x {n} coefficients]")
        points = [(float(row[0]), row[1:].reshape(m, n)) for row in table]
    return GainFunction(np.asarray(zeta, dtype=float), kw), GainFunction(
        np.asarray(zeta, dtype=float), kx, singular=k_x_singular, singular_points=tuple(points))


# ------------------------------------------------------------------------------- observer
def observer_variables(design: ObserverDesign) -> dict[str, DesignVariable]:
    """The observer's variables of the design file, on the design grid z_k = k/N.

    Kernels of (bcoordobs), (app:k1o): ``P_bar`` (n_- x n_-, domain 0 <= z <= zeta <= 1, NaN
    below), ``F0_bar`` (F-bar_0(zeta), strictly upper triangular), ``K_bar`` (K-bar(z, zeta) on
    zeta <= z: only its columns 1..n_- are computed, the e_- columns that the observer needs, so
    it is written n x n_-), ``A0_bar`` (A-bar_0(zeta), columns 1..n_-: A-bar_{0,-}); ``M_w`` of
    (obsgain1b); the decoupling kernel ``N_bar`` of (Ke:fso) (square); the kernel ``Q_bar`` of
    (app:k2o) (zeta <= z; its diagonal entries are singular along the diagonal, where the
    (z - zeta)^{-1/2} singularity that starts at (0, 0) travels: NaN there); the gains of (obsgain1),
    (obsgain2): ``L_w`` (n_- x n_-), ``L`` (n x n_-; its bounded part, NaN at the singular end
    point z = 0 in the entries with L_singular != 0), ``L_singular`` (the coefficient of z^{-1/2}
    in L, constant n x n_-), and the constants ``L_0``, ``L_1``.
    """
    kernels = design.kernels
    gains = design.gains
    z = np.asarray(kernels.grid, dtype=float)
    Z, S = np.meshgrid(z, z, indexing="ij")
    m = design.plant.n_minus
    n = design.plant.n
    out: dict[str, DesignVariable] = {
        "P_bar": DesignVariable(values=_kernel(_finite_or_nan(kernels.P.P_bar(Z, S))), args=("z", "zeta"),
                                domain="upper", long_name="parabolic observer kernel P-bar of (bcoordobs), (app:k1o)"),
        "F0_bar": DesignVariable(values=_function(kernels.P.F0_bar(z)), args=("zeta",),
                                 long_name="F-bar_0(zeta) of (obset2), strictly upper triangular"),
        "K_bar": DesignVariable(values=_kernel(_finite_or_nan(kernels.K.K_bar(Z, S))), args=("z", "zeta"),
                                domain="lower",
                                long_name=f"hyperbolic observer kernel K-bar of (bcoordobs), (app:k1o): "
                                f"columns 1..{m} (the e_- columns) of the {n} x {n} kernel"),
        "A0_bar": DesignVariable(values=_function(kernels.K.A_bar0(z)), args=("zeta",),
                                 long_name=f"A-bar_0(zeta) of (app:k1o): columns 1..{m} (A-bar_0,-)"),
        "M_w": DesignVariable(values=_function(kernels.M_w), args=("z",),
                              long_name="M_w(z) = -T-bar_w[P-bar(., 1) Theta(1)](z) of (obsgain1b)"),
        "N_bar": DesignVariable(values=_kernel(_finite_or_nan(design.N_bar(Z, S))), args=("z", "zeta"),
                                domain="square", long_name="observer decoupling kernel N-bar of (Ke:fso)"),
        "Q_bar": DesignVariable(values=_kernel(_finite_or_nan(design.Q.Q(Z, S))), args=("z", "zeta"),  # type: ignore[attr-defined]
                                domain="lower",
                                long_name="kernel Q-bar of (app:k2o) (NaN where singular: its diagonal entries on zeta = z)"),
    }
    out["L_w"] = DesignVariable(values=_function(gains.L_w(z)), args=("z",), long_name="observer gain L_w(z) of (obsgain1b)")
    points = tuple(getattr(gains, "L_singular_points", ()))
    if points:
        # interior singular terms c_k (z - b_k)^{-1/2} [z > b_k] (a non-diagonal G_3^2): one row per
        # point, [b_k, c_k flattened row-major (n x n_-)]
        table = np.array([[float(b)] + list(np.asarray(c, dtype=float).ravel()) for b, c in points])
        out["L_singular_points"] = DesignVariable(
            values=table, args=(),
            long_name=f"interior singular terms of L: row k = [b_k, c_k (n x n_- = {n} x {m}, row-major)], "
            "L += c_k (z - b_k)^(-1/2) for z > b_k")
    sing = np.zeros((n, m)) if gains.L_singular is None else np.asarray(gains.L_singular, dtype=float)
    Lb = np.asarray(GainFunction(gains.L.zeta, gains.L.values)(z), dtype=float)  # the bounded part only
    Lb[0] = np.where(sing != 0.0, np.nan, Lb[0])
    out["L"] = DesignVariable(values=_function(Lb), args=("z",), breakpoints=gain_jumps(gains.L),
                              long_name="observer gain L(z) of (obsgain1a): bounded part (L = L + L_singular z^(-1/2)); "
                              "jumps at the breakpoints, ~ c0 + c1 (z - b)^(1/2) to the right of z = 0 and of each")
    out["L_singular"] = DesignVariable(values=sing, args=(), long_name="coefficient of z^(-1/2) in the observer gain L")
    out["L_0"] = DesignVariable(values=np.asarray(gains.L_0, dtype=float), long_name="observer gain L_0 = H_2^1")
    out["L_1"] = DesignVariable(values=np.asarray(gains.L_1, dtype=float), long_name="observer gain L_1 = H_3^1")
    return out


def gain_jumps(gain: GainFunction, *, tol: float = 1e-12) -> tuple[float, ...]:
    """The points where a :class:`~backstepping.simulate.feedback.GainFunction` jumps (two
    abscissae a rounding error apart), inside (0, 1)."""
    zeta = np.asarray(gain.zeta, dtype=float)
    close = np.flatnonzero(np.diff(zeta) < tol)
    return tuple(float(zeta[k]) for k in close if 0.0 < zeta[k] < 1.0)


#: graded abscissae of a rebuilt piece above its start a: a + (z_first - a) 2^-j, j = 1.._GRADE
_GRADE = 12


def _sqrt_fit(x: np.ndarray, start: float, values: np.ndarray) -> np.ndarray:
    """Coefficients (c_0, c_1, c_2) of c_0 + c_1 (x - start)^{1/2} + c_2 (x - start) through the
    three samples ``values`` (3, ...) at ``x`` (3,)."""
    d = np.asarray(x, dtype=float) - start
    V = np.stack([np.ones(3), np.sqrt(d), d], axis=1)
    return np.linalg.solve(V, values.reshape(3, -1)).reshape((3,) + values.shape[1:])


def piecewise_sqrt_gain(z: np.ndarray, samples: np.ndarray, *, breakpoints: tuple[float, ...] = ()) -> GainFunction:
    """A gain rebuilt from its samples on the grid ``z`` (``samples``: (Z, rows, cols), NaN allowed
    at z = 0), piece by piece between 0, the ``breakpoints`` and 1.

    Each piece [a, e] behaves like c_0 + c_1 (z - a)^{1/2} + c_2 (z - a) to the right of a (the
    bounded part of the observer gain L next to the z^{-1/2} singularity of (obsg2a) and above each
    jump of K-bar(., 0): the traces of Q-bar are series in (z - a)^{1/2}).  That form is fitted to
    the piece's first three samples (at z = 0 the sample at 0 itself where it is finite) and
    evaluated at graded abscissae in the first cell; the piece's left end value at a breakpoint
    between grid points is extrapolated linearly from its last two samples.  Where a piece has
    fewer samples, lower-order fits are used.  Without breakpoints and with smooth samples this is
    the P1 interpolant except in the first cell."""
    z = np.asarray(z, dtype=float)
    samples = np.asarray(samples, dtype=float)
    eps = 1e-12
    starts = [0.0, *breakpoints]
    ends = [*breakpoints, 1.0]
    xs: list[np.ndarray] = []
    vs: list[np.ndarray] = []
    for a, e in zip(starts, ends, strict=True):
        inner = np.flatnonzero((z > a + eps) & (z <= e + eps))
        iz, iv = z[inner], samples[inner]
        if iz.size == 0:
            continue
        px: list[float] = []
        pv: list[np.ndarray] = []
        graded = a + (iz[0] - a) * 2.0 ** -np.arange(_GRADE, 0, -1, dtype=float)
        if iz.size >= 3:
            c = _sqrt_fit(iz[:3], a, iv[:3])
            if a == 0.0:
                # where the sample at z = 0 is finite, fit through it and the next two
                ok = np.isfinite(samples[0])
                first = np.where(ok, samples[0], 0.0)
                c0 = _sqrt_fit(np.array([0.0, iz[0], iz[1]]), 0.0, np.concatenate([first[None], iv[:2]]))
                c = np.where(ok[None], c0, c)
            d = graded - a
            start = c[0]
            gv = c[0][None] + c[1][None] * np.sqrt(d)[:, None, None] + c[2][None] * d[:, None, None]
            px += [a, *graded.tolist()]
            pv += [start, *gv]
        elif iz.size == 2:
            start = iv[0] + (iv[0] - iv[1]) / (iz[1] - iz[0]) * (iz[0] - a)
            px.append(a)
            pv.append(start)
        else:
            px.append(a)
            pv.append(iv[0])
        if a == 0.0:
            pv[0] = np.where(np.isfinite(samples[0]), samples[0], pv[0])
        px += iz.tolist()
        pv += list(iv)
        if e < 1.0 and iz[-1] < e - eps:  # the left limit at the breakpoint e
            endv = iv[-1] if iz.size < 2 else iv[-1] + (iv[-1] - iv[-2]) / (iz[-1] - iz[-2]) * (e - iz[-1])
            px.append(e)
            pv.append(endv)
        if xs:  # the right limit sits a rounding error above the left one
            px[0] = float(np.nextafter(max(px[0], float(xs[-1][-1])), 2.0))
        xs.append(np.asarray(px, dtype=float))
        vs.append(np.stack(pv))
    zeta = np.concatenate(xs)
    values = np.concatenate(vs)
    if np.any(np.diff(zeta) <= 0.0):  # pragma: no cover - the construction keeps them increasing
        raise ValueError("rebuilt gain abscissae are not increasing")
    return GainFunction(zeta, values)


def observer_gains_from_design(
    z: np.ndarray,
    *,
    L_w: np.ndarray,
    L: np.ndarray,
    L_singular: np.ndarray | None,
    L_0: np.ndarray,
    L_1: np.ndarray,
    L_breakpoints: tuple[float, ...] = (),
    L_singular_points: np.ndarray | None = None,
) -> ObserverGains:
    """The observer gains of (obsgain1), (obsgain2) from design-file arrays (L_w: (m, m, Z),
    L: (n, m, Z), L_singular: (n, m) or None, L_0, L_1: (m, m); ``L_breakpoints``: the jumps of L,
    the ``breakpoints`` attribute of the file's L).

    L's bounded part is rebuilt by :func:`piecewise_sqrt_gain`: its NaN at the singular end
    point z = 0 becomes the value of its c_0 + c_1 z^{1/2} + c_2 z behaviour fitted to the next
    grid points, and its jumps are restored at the breakpoints."""
    from ..simulate.observer import ObserverGains

    z = np.asarray(z, dtype=float)
    lw = np.moveaxis(np.asarray(L_w, dtype=float), -1, 0)
    lb = np.moveaxis(np.asarray(L, dtype=float), -1, 0).copy()
    if z.size < 4:
        raise ValueError("the design grid is too coarse for the observer gains (fewer than 4 points)")
    for name, a in (("L_w", lw), ("L", lb[1:]), ("L_0", L_0), ("L_1", L_1)):
        if not np.all(np.isfinite(np.asarray(a, dtype=float))):
            raise ValueError(f"the design file's observer gain {name} is not finite")
    L_gain = piecewise_sqrt_gain(z, lb, breakpoints=tuple(L_breakpoints))
    if not np.all(np.isfinite(L_gain.values)):
        raise ValueError("the design file's observer gain L is not finite")
    sing = None
    if L_singular is not None:
        sing = np.asarray(L_singular, dtype=float)
        if not np.all(np.isfinite(sing)):
            raise ValueError("the design file's L_singular is not finite")
        if not np.any(sing):
            sing = None
    points: list[tuple[float, np.ndarray]] = []
    if L_singular_points is not None:
        table = np.asarray(L_singular_points, dtype=float)
        n, m = lb.shape[1], lb.shape[2]
        if table.ndim != 2 or table.shape[1] != 1 + n * m or not np.all(np.isfinite(table)):
            raise ValueError(f"the design file's L_singular_points must be finite rows [b, {n} x {m} coefficients]")
        points = [(float(row[0]), row[1:].reshape(n, m)) for row in table]
    return ObserverGains(
        L_w=GainFunction(z, lw),
        L_0=np.asarray(L_0, dtype=float),
        L_1=np.asarray(L_1, dtype=float),
        L=L_gain,
        L_singular=sing,
        L_singular_points=tuple(points),
    )


def observer_gains_from_file(design: Design) -> ObserverGains:
    """The observer gains of a design file read by :func:`backstepping.results.read_design`: exact
    from a file of layout 2 (:func:`observer_gains_from_stored`), rebuilt from the grid samples
    (:func:`observer_gains_from_design`) from a file of layout 1; raises KeyError naming the first
    observer variable it lacks."""
    for name in OBSERVER_GAIN_VARIABLES:
        if name not in design.variables:
            raise KeyError(name)
    if "L_w" in design.gains or "L" in design.gains:
        for name in ("L_w", "L"):
            if name not in design.gains:
                raise KeyError(name)
        return observer_gains_from_stored(L_w=design.gains["L_w"], L=design.gains["L"],
                                          L_0=design["L_0"], L_1=design["L_1"])
    sing = design["L_singular"] if "L_singular" in design.variables else None
    return observer_gains_from_design(
        design.z, L_w=design["L_w"], L=design["L"], L_singular=sing, L_0=design["L_0"], L_1=design["L_1"],
        L_breakpoints=design.variables["L"].breakpoints,
        L_singular_points=design["L_singular_points"] if "L_singular_points" in design.variables else None,
    )


# ------------------------------------------------------------------------ the exact gains (layout 2)
def design_gain(
    gain: GainFunction, *, above: tuple[tuple[float, np.ndarray], ...] = (), long_name: str = ""
) -> DesignGain:
    """``gain`` as stored exactly: its abscissae and values, its singular terms (the end term at
    zeta = 1 first, then its ``singular_points``, each living below its point, side -1, in the order
    :meth:`GainFunction.terms` adds them) and the terms ``above`` (b, c): c (s - b)^{-1/2} for s > b
    (side +1; the observer gain L's z^{-1/2} at z = 0 and its interior points)."""
    values = np.moveaxis(np.asarray(gain.values, dtype=float), 0, -1)
    rows, cols = values.shape[:2]
    terms = [(float(b), -1, np.asarray(c, dtype=float)) for b, c in gain.terms()]
    terms += [(float(b), 1, np.asarray(c, dtype=float)) for b, c in above if np.any(c)]
    coef = np.stack([c for _, _, c in terms], axis=-1) if terms else np.zeros((rows, cols, 0))
    return DesignGain(
        abscissa=np.asarray(gain.zeta, dtype=float), values=values,
        term_at=np.array([b for b, _, _ in terms], dtype=float),
        term_side=np.array([side for _, side, _ in terms], dtype=np.int8),
        term_coefficient=coef, long_name=long_name,
    )


def state_feedback_gains(design: StateFeedbackDesign) -> dict[str, DesignGain]:
    """k_w and k_x of the state feedback, stored exactly (``docs/design-file.md``)."""
    return {
        "k_w": design_gain(design.k_w, long_name="gain k_w(zeta) of (sff1), (sfb2)"),  # type: ignore[arg-type]
        "k_x": design_gain(design.k_x, long_name="gain k_x(zeta) of (sff1), (sfb2)"),  # type: ignore[arg-type]
    }


def observer_gains(gains: ObserverGains) -> dict[str, DesignGain]:
    """L_w and L of the observer (:class:`~backstepping.simulate.observer.ObserverGains`), stored
    exactly: L with its z^{-1/2} term at z = 0 (``L_singular``) and its interior terms
    (``L_singular_points``), both living above their points."""
    above: list[tuple[float, np.ndarray]] = []
    if gains.L_singular is not None:
        above.append((0.0, np.asarray(gains.L_singular, dtype=float)))
    above += [(float(b), np.asarray(c, dtype=float)) for b, c in gains.L_singular_points]
    return {
        "L_w": design_gain(gains.L_w, long_name="observer gain L_w(z) of (obsgain1b)"),
        "L": design_gain(gains.L, above=tuple(above), long_name="observer gain L(z) of (obsgain1a)"),
    }


def _below_terms(name: str, gain: DesignGain) -> tuple[np.ndarray | None, tuple[tuple[float, np.ndarray], ...]]:
    """The side -1 terms of ``gain`` as a GainFunction's (singular at 1, singular_points)."""
    assert gain.term_coefficient is not None
    singular: np.ndarray | None = None
    points: list[tuple[float, np.ndarray]] = []
    for k, (b, side) in enumerate(zip(gain.term_at, gain.term_side, strict=True)):
        if side > 0:
            continue
        c = gain.term_coefficient[:, :, k].copy()
        if b == 1.0 and singular is None and not points:
            singular = c
        elif b < 1.0:
            points.append((float(b), c))
        else:
            raise ValueError(f"the design file's gain {name} has more than one term at 1, or it comes late")
    return singular, tuple(points)


def gain_function(name: str, gain: DesignGain) -> GainFunction:
    """The :class:`GainFunction` of a stored gain whose singular terms all live below their points
    (k_w, k_x, L_w); raises ValueError naming the gain otherwise."""
    if np.any(gain.term_side > 0):
        raise ValueError(f"the design file's gain {name} has terms above a point, which {name} cannot have")
    singular, points = _below_terms(name, gain)
    return GainFunction(np.asarray(gain.abscissa), np.moveaxis(gain.values, -1, 0).copy(),
                        singular=singular, singular_points=points)


def feedback_gains_from_file(design: Design) -> tuple[GainFunction, GainFunction]:
    """k_w, k_x from a design file: exact from a file of layout 2, rebuilt from the grid samples
    (:func:`gains_from_design`; the jumps of k_x smeared) from a file of layout 1.  Raises KeyError
    naming the first variable it lacks, ValueError for a malformed one."""
    if "k_w" in design.gains or "k_x" in design.gains:
        for name in ("k_w", "k_x"):
            if name not in design.gains:
                raise KeyError(name)
        return gain_function("k_w", design.gains["k_w"]), gain_function("k_x", design.gains["k_x"])
    for name in ("k_w", "k_x"):
        if name not in design.variables:
            raise KeyError(name)
    sing = design["k_x_singular"] if "k_x_singular" in design.variables else None
    pts = design["k_x_singular_points"] if "k_x_singular_points" in design.variables else None
    return gains_from_design(design.z, design["k_w"], design["k_x"], sing, pts)


def observer_gains_from_stored(*, L_w: DesignGain, L: DesignGain, L_0: np.ndarray, L_1: np.ndarray) -> ObserverGains:
    """The observer gains from their exact records: the terms of L above z = 0 are ``L_singular``,
    those above interior points ``L_singular_points`` (as the design holds them)."""
    from ..simulate.observer import ObserverGains

    assert L.term_coefficient is not None
    below = L.term_side < 0
    bounded = DesignGain(abscissa=L.abscissa, values=L.values, term_at=L.term_at[below],
                         term_side=L.term_side[below], term_coefficient=L.term_coefficient[:, :, below])
    L_singular: np.ndarray | None = None
    points: list[tuple[float, np.ndarray]] = []
    for k in np.flatnonzero(~below):
        b, c = float(L.term_at[k]), L.term_coefficient[:, :, k].copy()
        if b == 0.0 and L_singular is None and not points:
            L_singular = c
        elif b > 0.0:
            points.append((b, c))
        else:
            raise ValueError("the design file's gain L has more than one term at z = 0, or it comes late")
    for name, a, shape in (("L_0", L_0, L_w.shape), ("L_1", L_1, L_w.shape)):
        a = np.asarray(a, dtype=float)
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise ValueError(f"the design file's observer gain {name} must be a finite {shape[0]} x {shape[1]} matrix")
    return ObserverGains(
        L_w=gain_function("L_w", L_w), L_0=np.asarray(L_0, dtype=float), L_1=np.asarray(L_1, dtype=float),
        L=gain_function("L", bounded), L_singular=L_singular, L_singular_points=tuple(points),
    )


# ------------------------------------------------------------------------------------ MATLAB
def mat_contents(design: Design) -> dict[str, Any]:
    """The MATLAB file of ``design --format mat`` / ``export`` (``docs/design-file.md``): for every
    exact gain G of ``design`` ``G_abscissa`` (K x 1), ``G_values`` (K x rows x cols: the abscissa
    first, for ``interp1``), ``G_term_at``, ``G_term_side`` (T x 1), ``G_term_coefficient``
    (T x rows x cols); the constants ``L_0``, ``L_1`` where designed; ``mu_c``, ``alpha_c``,
    ``mu_o``, ``alpha_o`` where designed; ``n_minus``, ``n_plus``; ``plant`` (the plant file's
    text), ``version`` and ``design_layout``.  Raises ValueError for a design without exact gains
    (layout 1)."""
    if not design.gains:
        raise ValueError("it has no exact gains (a design file of layout 1, gains on the common grid only: "
                         "design it again with this version)")
    out: dict[str, Any] = {"design_layout": np.array([[DESIGN_LAYOUT]], dtype=float)}
    m = n = None
    for name, g in design.gains.items():
        assert g.term_coefficient is not None
        out[f"{name}_abscissa"] = g.abscissa.reshape(-1, 1)
        out[f"{name}_values"] = np.ascontiguousarray(np.moveaxis(g.values, -1, 0))
        out[f"{name}_term_at"] = g.term_at.reshape(-1, 1)
        out[f"{name}_term_side"] = g.term_side.astype(float).reshape(-1, 1)
        out[f"{name}_term_coefficient"] = np.ascontiguousarray(np.moveaxis(g.term_coefficient, -1, 0))
        if name == "k_x":
            m, n = g.shape
        elif name == "L":
            n, m = g.shape
    for name in ("L_0", "L_1"):
        if "L" in design.gains and name in design.variables:
            out[name] = np.asarray(design[name], dtype=float)
    for key in ("mu_c", "alpha_c", "mu_o", "alpha_o"):
        if key in design.attrs:
            out[key] = np.array([[float(design.attrs[key])]])  # type: ignore[arg-type]
    if m is not None and n is not None:
        out["n_minus"] = np.array([[float(m)]])
        out["n_plus"] = np.array([[float(n - m)]])
    out["plant"] = str(design.attrs.get("plant", ""))
    out["version"] = str(design.attrs.get("version", ""))
    return out
