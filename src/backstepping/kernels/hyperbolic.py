"""The hyperbolic kernel K of the controller backstepping transformation (bcoord).

``solve_hyperbolic_kernel`` solves lines 5-7 of the controller kernel equations (app:k1),

    Lambda(z) K_z(z, zeta) + (K(z, .) Lambda)_zeta(zeta) = K(z, zeta) A(zeta)     (app:k1, line 5)
    K(z, 0) (Lambda_-(0) + Lambda_+(0) Q_+) = A0~(z)                              (app:k1, line 6)
    K(z, z) Lambda(z) - Lambda(z) K(z, z) = A(z)                                  (app:k1, line 7)

on the triangle 0 <= zeta <= z <= 1, where ^-A0~ (the x_- rows of A0~) is strictly lower
triangular: its upper entries (j >= i) are *conditions*, its strictly lower entries and all of
^+A0~ are *outputs*.  The kernel defines x~ = x - int_0^z K(z, zeta) x(zeta) dzeta of (sftrafx)
and the control law (sff1) needs ^-K(1, zeta).

Method (``docs/methods-hyperbolic.md`` derives it).  The problem decouples by rows.  Entry (i, j)
satisfies lambda_i(z) d_z K_ij + d_zeta(lambda_j K_ij) = sum_q K_iq a_qj(zeta); with
x = Phi_i(z), y = Phi_j(zeta), Phi_k(s) = int_0^s 1/lambda_k and L_ij = lambda_j(zeta) K_ij this is

    (d_x + d_y) L_ij = lambda_j(zeta) sum_q a_qj(zeta) K_iq(z, zeta),

transport along the exact characteristics Phi_i(z) - Phi_j(zeta) = const.  Every entry of row i
gets its own grid, uniform in x with step g = |Phi_i(1)|/N (common to the row: the z-levels
z_k = Phi_i^{-1}(k g)) and uniform in |y| with the same step, so that characteristics pass
through nodes; lines that meet the curved diagonal get one partial step to the exact crossing.
Successive approximations: the source is interpolated (cubic Lagrange in |Phi_q(zeta)| on the
same z-level, one-sided across jump lines and across kink lines of the interpolated entry),
integrated along each characteristic with the trapezoidal rule (a cell crossed by jump lines of
other entries is split at the crossings, with the one-sided sources evaluated there), and the
boundary data are applied (the zeta = 0 data Gauss-Seidel-wise, from the same sweep); this is
repeated until the update is below ``tol`` (GMRES on the same map if it stalls).  O(h^2) in
max-norm on each side of the jump lines, O(N^2) work and memory per entry and sweep.

Data, entry by entry (row i in x_-; the choices for free data are documented in
``docs/methods-hyperbolic.md``):

* characteristics that meet the diagonal (every j != i with lambda_j != lambda_i does so on part
  of the triangle): K_ij(z, z) = a_ij(z) / (lambda_j(z) - lambda_i(z)) (line 7);
* j in x_-, j >= i, characteristics from zeta = 0: ^-A0~_ij = 0, i.e.
  lambda_j(0) K_ij(z, 0) = -sum_{q in +} lambda_q(0) (Q_+)_qj K_iq(z, 0) (line 6).  For j = i this
  also fixes K_ii(z, z) (the diagonal is a characteristic): it is transported from
  K_ii(0, 0) = -sum_q lambda_q(0) (Q_+)_qi a_iq(0) / (lambda_i(0) (lambda_q(0) - lambda_i(0)));
* j in x_-, j < i: the sub-triangle below the characteristic through (1, 1) gets no data from
  (app:k1).  Artificial datum (fixed choice): K_ij(1, zeta) = a_ij(1) / (lambda_j(1) - lambda_i(1)),
  the diagonal value at the corner (1, 1), so K stays continuous there.
* Rows of x_+ (``rows="all"``, used only for checks): the ++ block gets the same kind of
  artificial datum at z = 1 (K_ij(1, zeta) = a_ij(1)/(lambda_j(1) - lambda_i(1)) for j != i and
  K_ii(1, zeta) = 0) on characteristics that do not meet the diagonal.

K_ij jumps across the characteristic through the origin when the two data that meet there
differ (x_- rows: entries j > i in the x_- block, e.g. K_12 of the paper's example: -0.15 from the
diagonal, +0.0204 from the zeta = 0 condition; x_+ rows: ++ entries j < i).  Those jump lines are
stored with both one-sided values, reported in :attr:`HyperbolicKernel.jump_lines` and respected
by every interpolation.  Each jump line of K_ij is a kink line (gradient jump) of the other
entries of its row, and the characteristic of K_ij (j < i) through (1, 1) is a kink line of K_ij.

The observer kernel K-bar of (app:k1o) (``solve_observer_hyperbolic_kernel``),

    Lambda K-bar_z + (K-bar(z) Lambda)_zeta = -A(z) K-bar                       (app:o3)
    ^-K-bar(1, zeta) - Q_- ^+K-bar(1, zeta) = -A-bar_0(zeta)                     (app:k1o, line 6)
    K-bar(z, z) Lambda(z) - Lambda(z) K-bar(z, z) = -A(z)                        (app:o4)

(A-bar_{0,-} strictly upper triangular), is not solved by a second solver but mapped onto the
controller problem: K-bar(z, zeta) = Lambda(z) M^T(1 - zeta, 1 - z) Lambda^{-1}(zeta) and
A-bar_0(zeta) = -A0~_check^T(1 - zeta) Lambda^{-1}(zeta), where M solves (app:k1) lines 5-7 for
Lambda_check(x) = Lambda(1 - x), A_check(x) = Lambda(1 - x) A^T(1 - x) Lambda^{-1}(1 - x) and
Q_check_+ = -Q_-^T (derived in ``docs/methods-hyperbolic.md`` section 7; the speeds keep their
signs and order, so the dual has the same n_- and n_+, and the columns of K-bar are the rows of M).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Literal

import numpy as np
import scipy.sparse as sp

from ..grids import gauss_legendre
from ._base import ConvergenceError, SolverDiagnostics

if TYPE_CHECKING:  # pragma: no cover
    from ..plant import Plant

__all__ = [
    "EntryNodes",
    "HyperbolicKernel",
    "JumpLine",
    "ObserverHyperbolicKernel",
    "ObserverJumpLine",
    "solve_hyperbolic_kernel",
    "solve_hyperbolic_kernel_for",
    "solve_observer_hyperbolic_kernel",
    "solve_observer_hyperbolic_kernel_for",
]

#: panels of the transit-time tables (Phi_k as C^1 piecewise cubic Hermite interpolants)
_TABLE = 2048
#: points of the Lagrange interpolation of sources and of evaluations (4 = cubic)
_ORDER = 4

Side = Literal["below", "above"]


# --------------------------------------------------------------------------------------------
# transit times Phi_k and their inverses
# --------------------------------------------------------------------------------------------


class _Hermite:
    """A monotone function on [0, 1] tabulated with values and derivatives (cubic Hermite)."""

    def __init__(self, values: np.ndarray, derivs: np.ndarray) -> None:
        self.v = np.asarray(values, dtype=float)
        self.d = np.asarray(derivs, dtype=float)
        self.n = len(self.v) - 1
        self.H = 1.0 / self.n
        self.sign = 1.0 if self.v[-1] > self.v[0] else -1.0
        self._inc = self.sign * self.v  # increasing table for searchsorted

    @property
    def total(self) -> float:
        return float(self.v[-1])

    def _cell(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(s, dtype=float), 0.0, 1.0) * self.n
        idx = np.minimum(t.astype(np.intp), self.n - 1)
        return idx, t - idx

    def __call__(self, s: np.ndarray | float) -> np.ndarray:
        """The table at s (compiled: ``_interpolation.hermite_values``; ``call_numpy`` is the
        reference it is tested against)."""
        from ._interpolation import hermite_values

        s = np.asarray(s, dtype=float)
        return hermite_values(self.v, self.d, s.ravel()).reshape(s.shape)

    def call_numpy(self, s: np.ndarray | float) -> np.ndarray:
        idx, t = self._cell(np.asarray(s, dtype=float))
        return self._eval(idx, t)

    def _eval(self, idx: np.ndarray, t: np.ndarray) -> np.ndarray:
        t2 = t * t
        t3 = t2 * t
        h00 = 2 * t3 - 3 * t2 + 1
        h10 = t3 - 2 * t2 + t
        h01 = -2 * t3 + 3 * t2
        h11 = t3 - t2
        H = self.H
        return h00 * self.v[idx] + h10 * H * self.d[idx] + h01 * self.v[idx + 1] + h11 * H * self.d[idx + 1]

    def _deval(self, idx: np.ndarray, t: np.ndarray) -> np.ndarray:
        t2 = t * t
        H = self.H
        g00 = (6 * t2 - 6 * t) / H
        g10 = 3 * t2 - 4 * t + 1
        g01 = (-6 * t2 + 6 * t) / H
        g11 = 3 * t2 - 2 * t
        return g00 * self.v[idx] + g10 * self.d[idx] + g01 * self.v[idx + 1] + g11 * self.d[idx + 1]

    def inv(self, y: np.ndarray | float) -> np.ndarray:
        """The s in [0, 1] with f(s) = y (clipped to the range; compiled:
        ``_interpolation.hermite_inverse``, the same steps as ``inv_numpy``)."""
        from ._interpolation import hermite_inverse

        y = np.asarray(y, dtype=float)
        return hermite_inverse(self.v, self.d, self._inc, self.sign, y.ravel()).reshape(y.shape)

    def inv_numpy(self, y: np.ndarray | float) -> np.ndarray:
        """``inv`` in numpy (the reference of ``tests/kernels/test_interpolation.py``)."""
        y = np.asarray(y, dtype=float)
        yi = np.clip(self.sign * y, self._inc[0], self._inc[-1])
        idx = np.clip(np.searchsorted(self._inc, yi, side="right") - 1, 0, self.n - 1)
        lo, hi = self._inc[idx], self._inc[idx + 1]
        t = (yi - lo) / (hi - lo)
        target = self.sign * yi
        for _ in range(6):
            fval = self._eval(idx, t) - target
            der = self._deval(idx, t) * self.H
            t = np.clip(t - fval / der, 0.0, 1.0)
        return (idx + t) * self.H


def _lam_values(f: Callable[..., np.ndarray], s: np.ndarray) -> np.ndarray:
    return np.broadcast_to(np.asarray(f(z=s), dtype=float), s.shape).astype(float)


def _transit(f: Callable[..., np.ndarray]) -> _Hermite:
    """Phi(s) = int_0^s dsigma / lambda(sigma), composite 6-point Gauss-Legendre, Hermite table."""
    s = np.linspace(0.0, 1.0, _TABLE + 1)
    xg, wg = gauss_legendre(6)
    H = 1.0 / _TABLE
    pts = s[:-1, None] + 0.5 * H * (xg[None, :] + 1.0)
    inc = (wg[None, :] / _lam_values(f, pts.ravel()).reshape(pts.shape)).sum(axis=1) * 0.5 * H
    phi = np.concatenate([[0.0], np.cumsum(inc)])
    return _Hermite(phi, 1.0 / _lam_values(f, s))


def _difference(a: _Hermite, b: _Hermite) -> _Hermite:
    """Phi_a - Phi_b (strictly monotone when lambda_a != lambda_b pointwise)."""
    return _Hermite(a.v - b.v, a.d - b.d)


# --------------------------------------------------------------------------------------------
# Lagrange helpers (no floating-point exceptions in masked lanes: tests run with seterr raise)
# --------------------------------------------------------------------------------------------


def _lagrange(absc: np.ndarray, u: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Weights of the Lagrange interpolant through the valid abscissae (rows), evaluated at u
    (compiled: ``_interpolation.lagrange_rows``, bit-identical to ``_lagrange_numpy``)."""
    from ._interpolation import lagrange_rows

    absc = np.asarray(absc, dtype=float)
    u = np.broadcast_to(np.asarray(u, dtype=float), absc.shape[:1])
    return lagrange_rows(np.ascontiguousarray(absc), np.ascontiguousarray(u), np.ascontiguousarray(valid, dtype=np.bool_))


def _lagrange_numpy(absc: np.ndarray, u: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``_lagrange`` in numpy (the reference of ``tests/kernels/test_interpolation.py``)."""
    n, p = absc.shape
    w = np.ones((n, p))
    for r in range(p):
        for s in range(p):
            if r == s:
                continue
            ok = valid[:, r] & valid[:, s]
            den = np.where(ok, absc[:, r] - absc[:, s], 1.0)
            num = np.where(ok, u - absc[:, s], 1.0)
            w[:, r] *= num / den
    return np.where(valid, w, 0.0)


def _stencil_1d(lo: np.ndarray, m: np.ndarray, u: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions t0 + (0..order-1) of a centred stencil in a list of m points starting at lo.

    Returns (t, valid) where t are list offsets (ints) and valid marks the used columns."""
    P = np.minimum(order, m)
    tf = np.floor(u - lo).astype(np.intp)
    t0 = np.clip(tf - (P - 1) // 2, 0, np.maximum(m - P, 0))
    t = t0[:, None] + np.arange(order)[None, :]
    valid = np.arange(order)[None, :] < P[:, None]
    return t, valid


# --------------------------------------------------------------------------------------------
# one entry: its characteristic grid
# --------------------------------------------------------------------------------------------

_DIAG, _ZETA0, _Z1, _DIAG_NODE = 0, 1, 2, 3


@dataclass(frozen=True, eq=False)
class _Entry:
    """The grid (and after the solve the values) of one kernel entry K_ij on its own grid.

    Nodes (k, l): z = z_k = Phi_i^{-1}(s_i k g), zeta = zeta_l = Phi_j^{-1}(s_j l g), with
    g = |Phi_i(1)| / N.  Piece 0 lies below the jump line (|Phi_j(zeta)| <= |Phi_i(z)|), piece 1
    above it (only entries with a jump line have two pieces; their nodes on the line are stored
    once per piece, with the two one-sided values).  Nodes are numbered level by level: the nodes
    of piece p on level k are base[p, k] + (l - row_lo[p, k]), l = row_lo..row_hi.
    """

    i: int
    j: int
    N: int
    M: int
    g: float
    two_piece: bool
    z_levels: np.ndarray
    zeta_nodes: np.ndarray
    node_k: np.ndarray
    node_l: np.ndarray
    node_piece: np.ndarray
    base: np.ndarray  # (pieces, N+1)
    row_lo: np.ndarray  # (pieces, N+1)
    row_hi: np.ndarray  # (pieces, N+1), -1 where the level has no node of the piece
    has_diag: np.ndarray  # (pieces, N+1): the level row ends at the exact diagonal datum
    u_diag: np.ndarray  # (N+1,) |Phi_j(z_k)| / g
    diag_value: np.ndarray  # (N+1,) K_ij(z_k, z_k) from (app:k1) line 7 (0 for j == i, unused)
    # kink lines of K_ij (C^0, gradient jump): |Phi_i(z)| - |Phi_p(zeta)| = kappa for each
    # (p, kappa) in ``breaks``; break_u[b, k] is where break b crosses level k (in u units)
    breaks: tuple[tuple[int, float], ...] = ()
    break_u: np.ndarray | None = None
    values: np.ndarray | None = None

    @property
    def n_nodes(self) -> int:
        return len(self.node_k)

    def flat(self, piece: np.ndarray, k: np.ndarray, l: np.ndarray) -> np.ndarray:
        """Flat index of node (k, l) of a piece, -1 where there is none."""
        lo = self.row_lo[piece, k]
        hi = self.row_hi[piece, k]
        ok = (l >= lo) & (l <= hi)
        return np.where(ok, self.base[piece, k] + l - lo, -1)


@dataclass
class _Lines:
    """Characteristics of one entry, with their positions (nodes and partial diagonal points),
    ordered along each line by increasing x = Phi_i(z)."""

    entry: _Entry
    line_dtype: np.ndarray
    line_data_at_start: np.ndarray
    line_count: np.ndarray  # positions per line
    line_xc: np.ndarray  # x - y on the line
    pos_x: np.ndarray
    pos_z: np.ndarray
    pos_zeta: np.ndarray
    pos_node: np.ndarray  # flat node index, -1 for a partial (diagonal) point
    pos_k: np.ndarray
    pos_l: np.ndarray


def _build_entry(i: int, j: int, *, tr: Sequence[_Hermite], N: int, z_levels: np.ndarray, n_minus: int) -> _Lines:
    """Characteristic grid of K_ij: nodes, lines, boundary types and data types (no coefficients)."""
    s_i = int(tr[i].sign)
    s_j = int(tr[j].sign)
    sigma = s_i * s_j
    g = abs(tr[i].total) / N
    if j == i:
        M = N
        zeta_nodes = z_levels.copy()
    else:
        M = int(np.floor(abs(tr[j].total) / g + 1e-9))
        zeta_nodes = tr[j].inv(s_j * np.arange(M + 1) * g)
        zeta_nodes[0] = 0.0
    inside = zeta_nodes[None, :] <= z_levels[:, None]
    kk, ll = np.nonzero(inside)
    c = kk - sigma * ll
    order = np.lexsort((s_i * kk, c))
    kk, ll, c = kk[order], ll[order], c[order]
    uc, first, counts = np.unique(c, return_index=True, return_counts=True)
    last = first + counts - 1

    def flags(kn: np.ndarray, kp: np.ndarray, lp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        zeta0 = lp < 0
        zedge = (kp < 0) | (kp > N)
        z1 = zedge & (kn == N) & ~zeta0
        diag = ~zeta0 & ~zedge
        return diag, zeta0, z1

    k0, l0, k1, l1 = kk[first], ll[first], kk[last], ll[last]
    st_diag, st_zeta0, st_z1 = flags(k0, k0 - s_i, l0 - s_j)
    en_diag, _, en_z1 = flags(k1, k1 + s_i, l1 + s_j)
    if j == i and (st_diag.any() or en_diag.any()):  # pragma: no cover - geometry invariant
        raise RuntimeError("diagonal crossing on a diagonal entry")
    nl = len(uc)
    dtype = np.empty(nl, dtype=np.intp)
    at_start = np.zeros(nl, dtype=bool)
    touch = (st_diag | en_diag) if j != i else np.zeros(nl, dtype=bool)
    dtype[touch] = _DIAG
    at_start[touch] = st_diag[touch]
    single = (counts == 1) & (k0 == 0) & (l0 == 0) & ~touch & (j != i)
    dtype[single] = _DIAG_NODE  # the origin alone: the diagonal datum
    at_start[single] = True
    rest = ~touch & ~single
    if i < n_minus and j < n_minus and j >= i:
        if not np.all(st_zeta0[rest]):  # pragma: no cover - geometry invariant
            raise RuntimeError("zeta = 0 data expected at the start of a characteristic")
        dtype[rest] = _ZETA0
        at_start[rest] = True
    else:
        if not np.all((st_z1 | en_z1)[rest]):  # pragma: no cover - geometry invariant
            raise RuntimeError("z = 1 artificial data expected at an end of a characteristic")
        dtype[rest] = _Z1
        at_start[rest] = st_z1[rest]

    # the characteristic through the origin separates different data: a jump line
    two_piece = False
    piece = np.zeros(nl, dtype=np.intp)
    if j != i and sigma == 1 and np.any(uc == 0) and np.any(uc == 1) and np.any(uc == -1):
        p0 = int(np.searchsorted(uc, 0))
        t_lo, t_hi = dtype[p0 + 1], dtype[p0 - 1]
        if counts[p0] > 1 and t_lo != t_hi:
            if dtype[p0] != t_lo or t_hi != _DIAG:  # pragma: no cover - geometry invariant
                raise RuntimeError("unexpected data types around the jump line")
            two_piece = True
            piece = np.where(uc >= 0, 0, 1)
            seg = slice(first[p0], last[p0] + 1)
            kk = np.concatenate([kk, kk[seg]])
            ll = np.concatenate([ll, ll[seg]])
            first = np.append(first, len(kk) - counts[p0])
            counts = np.append(counts, counts[p0])
            piece = np.append(piece, 1)
            dtype = np.append(dtype, _DIAG_NODE)
            at_start = np.append(at_start, kk[seg][0] == 0)
            st_diag = np.append(st_diag, False)
            en_diag = np.append(en_diag, False)
            nl += 1
    n_pieces = 2 if two_piece else 1

    # line order of the nodes -> level-major flat numbering
    line_of_node = np.repeat(np.arange(nl), counts)
    lk, ll_, lp = kk, ll, piece[line_of_node]
    perm = np.lexsort((ll_, lk, lp))
    flat_of_line = np.empty(len(lk), dtype=np.intp)
    flat_of_line[perm] = np.arange(len(lk))
    nk, nlv, npc = lk[perm], ll_[perm], lp[perm]
    key = npc * (N + 1) + nk
    grid_keys = (np.arange(n_pieces)[:, None] * (N + 1) + np.arange(N + 1)[None, :])
    base = np.searchsorted(key, grid_keys, side="left")
    row_lo = np.zeros((n_pieces, N + 1), dtype=np.intp)
    row_hi = np.full((n_pieces, N + 1), -1, dtype=np.intp)
    has_node = np.searchsorted(key, grid_keys, side="right") > base
    row_lo[has_node] = nlv[base[has_node]]
    row_hi[has_node] = nlv[np.searchsorted(key, grid_keys, side="right")[has_node] - 1]
    u_diag = np.abs(tr[j](z_levels)) / g if j != i else np.arange(N + 1, dtype=float)
    has_diag = np.zeros((n_pieces, N + 1), dtype=bool)
    if j != i:
        pd = n_pieces - 1
        has_diag[pd] = (row_hi[pd] >= 0) & (u_diag - row_hi[pd] > 1e-9)
    entry = _Entry(i=i, j=j, N=N, M=M, g=g, two_piece=two_piece, z_levels=z_levels, zeta_nodes=zeta_nodes,
                   node_k=nk, node_l=nlv, node_piece=npc, base=base, row_lo=row_lo, row_hi=row_hi,
                   has_diag=has_diag, u_diag=u_diag, diag_value=np.zeros(N + 1))

    # positions: [partial start] nodes [partial end]
    line_first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    line_xc = s_i * lk[line_first] * g - s_j * ll_[line_first] * g
    partial = st_diag | en_diag
    zstar = np.zeros(nl)
    xstar = np.zeros(nl)
    if np.any(partial):
        zs = _difference(tr[i], tr[j]).inv(line_xc[partial])
        zstar[partial] = zs
        xstar[partial] = tr[i](zs)
    cnt = counts + st_diag + en_diag
    tot = int(cnt.sum())
    pos_x = np.empty(tot)
    pos_z = np.empty(tot)
    pos_zeta = np.empty(tot)
    pos_node = np.full(tot, -1, dtype=np.intp)
    pos_k = np.full(tot, -1, dtype=np.intp)
    pos_l = np.full(tot, -1, dtype=np.intp)
    line_off = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    node_pos = np.repeat(line_off + st_diag, counts) + (np.arange(len(lk)) - np.repeat(line_first, counts))
    pos_node[node_pos] = flat_of_line
    pos_k[node_pos] = lk
    pos_l[node_pos] = ll_
    pos_x[node_pos] = s_i * lk * g
    pos_z[node_pos] = z_levels[lk]
    pos_zeta[node_pos] = zeta_nodes[ll_]
    ps = line_off[st_diag]
    pos_x[ps], pos_z[ps], pos_zeta[ps] = xstar[st_diag], zstar[st_diag], zstar[st_diag]
    pe = (line_off + cnt - 1)[en_diag]
    pos_x[pe], pos_z[pe], pos_zeta[pe] = xstar[en_diag], zstar[en_diag], zstar[en_diag]
    if len(ps) and np.any(np.abs(pos_x[ps + 1] - pos_x[ps]) > g * (1 + 1e-6)):  # pragma: no cover
        raise RuntimeError("diagonal crossing outside its cell")
    if len(pe) and np.any(np.abs(pos_x[pe] - pos_x[pe - 1]) > g * (1 + 1e-6)):  # pragma: no cover
        raise RuntimeError("diagonal crossing outside its cell")
    return _Lines(entry=entry, line_dtype=dtype, line_data_at_start=at_start, line_count=cnt, line_xc=line_xc,
                  pos_x=pos_x, pos_z=pos_z, pos_zeta=pos_zeta, pos_node=pos_node, pos_k=pos_k, pos_l=pos_l)


def _level_weights(ent: _Entry, piece: np.ndarray, k: np.ndarray, u: np.ndarray, order: int | None = None,
                   blo: np.ndarray | None = None, bhi: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Interpolation (extrapolation outside the row) in u = |Phi_j(zeta)|/g on z-level k, within
    one piece and, if given, within the bounds [blo, bhi] (kink lines: one-sided stencils).
    Returns (cols, weights, const): value = sum(weights * values[cols]) + const, where the exact
    diagonal datum of the level (line 7) enters through const."""
    order = _ORDER if order is None else order
    lo0 = ent.row_lo[piece, k]
    lo = lo0
    hi = ent.row_hi[piece, k]
    hd = ent.has_diag[piece, k]
    if blo is not None and bhi is not None:
        M2 = float(ent.M + 2)
        lo2 = np.maximum(lo, np.ceil(np.clip(blo, -1.0, M2) - 1e-9).astype(np.intp))
        hi2 = np.minimum(hi, np.floor(np.clip(bhi, -1.0, M2) + 1e-9).astype(np.intp))
        hd2 = hd & (ent.u_diag[k] <= bhi + 1e-9) & (hi2 == hi)
        ok2 = (np.maximum(hi2 - lo2 + 1, 0) + hd2) >= 2
        lo = np.where(ok2, lo2, lo)
        hi = np.where(ok2, hi2, hi)
        hd = np.where(ok2, hd2, hd)
    m = np.maximum(hi - lo + 1, 0) + hd
    t, valid = _stencil_1d(lo, m, u, order)
    is_diag = valid & hd[:, None] & (t == (m - 1)[:, None])
    absc = np.where(is_diag, ent.u_diag[k][:, None], (lo[:, None] + t).astype(float))
    w = _lagrange(absc, u, valid)
    node_ok = valid & ~is_diag
    cols = np.where(node_ok, (ent.base[piece, k] + lo - lo0)[:, None] + t, 0)
    const = np.where(is_diag, w, 0.0).sum(axis=1) * ent.diag_value[k]
    return cols, np.where(node_ok, w, 0.0), const


def _node_weights(ent: _Entry, piece: np.ndarray, k: np.ndarray, l_src: np.ndarray, u_l: np.ndarray,
                  order: int | None = None, blo: np.ndarray | None = None, bhi: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_level_weights`` for queries whose u depends only on an index l_src (u = u_l[l_src]):
    interior stencils (uniform abscissae) are computed once per l, the rest in general."""
    order = _ORDER if order is None else order
    tf = np.floor(u_l).astype(np.intp)
    a0_l = tf - (order - 1) // 2
    offs = np.arange(order)
    W_l = _lagrange((a0_l[:, None] + offs[None, :]).astype(float), u_l, np.ones((len(u_l), order), dtype=bool))
    a0 = a0_l[l_src]
    lo = ent.row_lo[piece, k]
    hi = ent.row_hi[piece, k]
    reg = (a0 >= lo) & (a0 + order - 1 <= hi)
    if blo is not None and bhi is not None:
        reg &= (a0 >= blo - 1e-9) & (a0 + order - 1 <= bhi + 1e-9)
    cols = (ent.base[piece, k] + a0 - lo)[:, None] + offs[None, :]
    w = W_l[l_src]
    const = np.zeros(len(k))
    irr = np.nonzero(~reg)[0]
    if len(irr):
        cols[irr], w[irr], const[irr] = _level_weights(
            ent, piece[irr], k[irr], u_l[l_src[irr]], order,
            None if blo is None else blo[irr], None if bhi is None else bhi[irr])
    return cols, w, const


def _break_bounds(ent: _Entry, tr: Sequence[_Hermite], g: float, absx: np.ndarray, zeta: np.ndarray,
                  k: np.ndarray, sides: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
    """Bounds (in u of ``ent`` on level k) that keep a stencil on the query's side of every kink
    line of ``ent``; the query is (|Phi_i(z)| = absx, zeta).  ``sides`` (n_breaks, n) overrides
    the side (+1 below the line, -1 above)."""
    if not ent.breaks or ent.break_u is None:
        return None, None
    blo = np.full(len(k), -np.inf)
    bhi = np.full(len(k), np.inf)
    for b, (p, kappa) in enumerate(ent.breaks):
        if sides is not None:
            below = sides[b] > 0
        else:
            chi = (absx - np.abs(tr[p](zeta)) - kappa) / g
            below = chi >= -1e-9
        ub = ent.break_u[b, k]
        bhi = np.where(below, np.minimum(bhi, ub), bhi)
        blo = np.where(below, blo, np.maximum(blo, ub))
    return blo, bhi


def _diag_weights(ent_ii: _Entry, u: np.ndarray, order: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Interpolation of K_ii along its diagonal nodes (k, k) at the level coordinate u."""
    order = _ORDER if order is None else order
    N = ent_ii.N
    t, valid = _stencil_1d(np.zeros(len(u), dtype=np.intp), np.full(len(u), N + 1, dtype=np.intp), u, order)
    w = _lagrange(t.astype(float), u, valid)
    tt = np.clip(t, 0, N)
    cols = ent_ii.flat(np.zeros_like(tt), tt, tt)
    if np.any(valid & (cols < 0)):  # pragma: no cover - geometry invariant
        raise RuntimeError("diagonal node missing")
    return np.where(valid, cols, 0), np.where(valid, w, 0.0)


# --------------------------------------------------------------------------------------------
# one row: the linear fixed-point problem v = T v + b
# --------------------------------------------------------------------------------------------


@dataclass
class _Row:
    """The discrete successive-approximation map of one row, in flat (unpadded) layout."""

    i: int
    lines: list[_Lines]
    entries: list[_Entry]
    node_off: np.ndarray
    n_nodes: int
    S: sp.csr_matrix  # positions x nodes: source lambda_j sum_q a_qj K_iq
    s0: np.ndarray
    half_dx: np.ndarray  # (n_pos - 1,), 0 across line ends
    line_last_pos: np.ndarray
    line_first_pos: np.ndarray
    node_pos: np.ndarray
    node_anchor: np.ndarray
    node_line: np.ndarray
    inv_lam_node: np.ndarray
    d_const: np.ndarray  # data of the lines, L units (constant part)
    B: sp.csr_matrix | None  # zeta = 0 data from the + entries (K units), per line
    lam_data: np.ndarray
    corr: tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray, np.ndarray] | None


class _Coefficients:
    """lambda and A evaluated once on all the points a row needs."""

    def __init__(self, pts: np.ndarray, lam_fns: Sequence[Callable[..., np.ndarray]],
                 A_fn: Callable[[np.ndarray], np.ndarray], n: int) -> None:
        self.A = np.asarray(A_fn(pts), dtype=float).reshape(len(pts), n, n)
        self.lam = np.stack([_lam_values(f, pts) for f in lam_fns], axis=-1)

    def datum(self, i: int, j: int, sl: slice | np.ndarray) -> np.ndarray:
        """K_ij(s, s) = a_ij(s) / (lambda_j(s) - lambda_i(s)), (app:k1) line 7."""
        return self.A[sl, i, j] / (self.lam[sl, j] - self.lam[sl, i])


def _build_row(i: int, *, tr: Sequence[_Hermite], N: int, n_minus: int, lam_fns: Sequence[Callable[..., np.ndarray]],
               A_fn: Callable[[np.ndarray], np.ndarray], Qplus: np.ndarray) -> _Row:
    n = len(tr)
    s_i = int(tr[i].sign)
    g = abs(tr[i].total) / N
    z_levels = tr[i].inv(s_i * np.arange(N + 1) * g)
    z_levels[0], z_levels[-1] = 0.0, 1.0
    L = [_build_entry(i, j, tr=tr, N=N, z_levels=z_levels, n_minus=n_minus) for j in range(n)]

    # all coefficient evaluations of the row at once: z-levels, zeta-nodes, partial points, 0, 1
    parts = [z_levels] + [ln.entry.zeta_nodes for ln in L] + [ln.pos_zeta[ln.pos_node < 0] for ln in L] + [np.array([0.0, 1.0])]
    offs = np.concatenate([[0], np.cumsum([len(p) for p in parts])])
    co = _Coefficients(np.concatenate(parts), lam_fns, A_fn, n)
    sl_lev = slice(0, N + 1)
    sl_nodes = [slice(offs[1 + j], offs[2 + j]) for j in range(n)]
    sl_part = [slice(offs[1 + n + j], offs[2 + n + j]) for j in range(n)]
    i0, i1 = offs[-2], offs[-2] + 1
    ents: list[_Entry] = []
    for j, ln in enumerate(L):
        if j != i:
            ln.entry = replace(ln.entry, diag_value=co.datum(i, j, sl_lev))
        ents.append(ln.entry)
    # kink lines of every entry (one-sided interpolation across them)
    jump_entries = [p for p in range(n) if ents[p].two_piece]
    kl = np.arange(N + 1) * g
    for q in range(n):
        br = [(p, 0.0) for p in jump_entries if p != q]
        if q != i and not ents[q].two_piece and np.any(L[q].line_dtype == _Z1):
            br.append((q, abs(tr[i].total) - abs(tr[q].total)))  # characteristic through (1, 1)
        if not br:
            continue
        bu = np.empty((len(br), N + 1))
        for b, (p, kappa) in enumerate(br):
            xb = kl - kappa
            if p == q:
                bu[b] = xb / g
            else:
                zb = tr[p].inv(tr[p].sign * np.clip(xb, 0.0, abs(tr[p].total)))
                bu[b] = np.abs(tr[q](zb)) / g
                bu[b, xb < 0] = -np.inf
                bu[b, xb > abs(tr[p].total)] = np.inf
        ents[q] = replace(ents[q], breaks=tuple(br), break_u=bu)
        L[q].entry = ents[q]
    node_off = np.concatenate([[0], np.cumsum([e.n_nodes for e in ents])])
    n_nodes = int(node_off[-1])
    pos_off = np.concatenate([[0], np.cumsum([len(ln.pos_x) for ln in L])])
    n_pos = int(pos_off[-1])

    # the source at every position, as a sparse map of the node values (CSR, filled in place:
    # every position of entry j has the same number of stored entries, _ORDER per source q)
    qs_all = []
    for j, ln in enumerate(L):
        A_n, A_p = co.A[sl_nodes[j]], co.A[sl_part[j]]
        qs_all.append([q for q in range(n) if q != j and (np.any(A_n[:, q, j]) or np.any(A_p[:, q, j]))])
    widths = np.concatenate([np.full(len(ln.pos_x), _ORDER * len(qs_all[j]), dtype=np.int64) for j, ln in enumerate(L)])
    indptr = np.concatenate([[0], np.cumsum(widths)])
    S_data = np.zeros(int(indptr[-1]))
    S_cols = np.zeros(int(indptr[-1]), dtype=np.int32)
    s0 = np.zeros(n_pos)
    chi_all: list[dict[int, np.ndarray]] = []
    for j, ln in enumerate(L):
        node_idx = np.nonzero(ln.pos_node >= 0)[0]
        part_idx = np.nonzero(ln.pos_node < 0)[0]
        lpos, kpos = ln.pos_l[node_idx], ln.pos_k[node_idx]
        A_n, lam_n = co.A[sl_nodes[j]], co.lam[sl_nodes[j], j]
        A_p, lam_p = co.A[sl_part[j]], co.lam[sl_part[j], j]
        # |Phi_p(zeta)| at the positions: per zeta-node (nodes) and directly (partial points)
        phin = [np.abs(tr[p](ents[j].zeta_nodes)) for p in range(n)]
        zpart = ln.pos_zeta[part_idx]
        xabs_n = kpos * g
        xabs_p = np.abs(ln.pos_x[part_idx])
        chis: dict[int, np.ndarray] = {}
        for q in range(n):
            if q != j and ents[q].two_piece:
                chi = np.empty(len(ln.pos_x))
                chi[node_idx] = (xabs_n - phin[q][lpos]) / g
                chi[part_idx] = (xabs_p - np.abs(tr[q](zpart))) / g
                chis[q] = _fix_ties(chi, ln.line_count)
        chi_all.append(chis)
        qs = qs_all[j]
        npj = len(ln.pos_x)
        W = _ORDER * len(qs)
        base_j = int(indptr[pos_off[j]])
        dat = S_data[base_j: base_j + npj * W].reshape(npj, W)
        col = S_cols[base_j: base_j + npj * W].reshape(npj, W)
        for a, q in enumerate(qs):
            entq = ents[q]
            cs = slice(a * _ORDER, (a + 1) * _ORDER)
            coef_l = lam_n * A_n[:, q, j]  # per zeta-node of entry j
            coef_n = coef_l[lpos]
            u_l = phin[q] / g
            piece_n = (chis[q][node_idx] < 0).astype(np.intp) if entq.two_piece else np.zeros(len(node_idx), np.intp)
            blo = bhi = None
            if entq.breaks:
                sides = np.stack([np.where(xabs_n - phin[p][lpos] - kappa >= -1e-9 * g, 1.0, -1.0)
                                  for p, kappa in entq.breaks])
                blo, bhi = _break_bounds(entq, tr, g, xabs_n, ln.pos_zeta[node_idx], kpos, sides)
            cols, w, const = _node_weights(entq, piece_n, kpos, lpos, u_l, blo=blo, bhi=bhi)
            dat[node_idx, cs] = w * coef_n[:, None]
            col[node_idx, cs] = cols + node_off[q]
            s0[pos_off[j] + node_idx] += coef_n * const
            if len(part_idx):
                coef_p = lam_p * A_p[:, q, j]
                if q != i:
                    s0[pos_off[j] + part_idx] += coef_p * co.datum(i, q, sl_part[j])
                else:
                    cols, w = _diag_weights(entq, np.abs(tr[i](ln.pos_zeta[part_idx])) / g)
                    dat[part_idx, cs] = w * coef_p[:, None]
                    col[part_idx, cs] = cols + node_off[q]
    S = sp.csr_matrix((S_data, S_cols, indptr.astype(np.int64 if indptr[-1] > 2**31 - 1 else np.int32)),
                      shape=(n_pos, n_nodes))

    # flat layout of the lines
    line_counts = np.concatenate([ln.line_count for ln in L])
    nl = len(line_counts)
    line_first_pos = np.concatenate([[0], np.cumsum(line_counts)[:-1]])
    line_last_pos = line_first_pos + line_counts - 1
    px = np.concatenate([ln.pos_x for ln in L])
    half_dx = 0.5 * (px[1:] - px[:-1])
    half_dx[line_last_pos[:-1]] = 0.0
    if np.any(half_dx < -1e-14):  # pragma: no cover - geometry invariant
        raise RuntimeError("positions not ordered along a characteristic")
    half_dx = np.maximum(half_dx, 0.0)
    start_data = np.concatenate([ln.line_data_at_start for ln in L])
    anchor = np.where(start_data, line_first_pos, line_last_pos)
    pos_line = np.repeat(np.arange(nl), line_counts)
    pnode = np.concatenate([np.where(ln.pos_node >= 0, ln.pos_node + node_off[j], -1) for j, ln in enumerate(L)])
    is_node = pnode >= 0
    node_pos = np.empty(n_nodes, dtype=np.intp)
    node_pos[pnode[is_node]] = np.nonzero(is_node)[0]
    node_line = pos_line[node_pos]
    node_anchor = anchor[node_line]
    lam_node = np.concatenate([co.lam[sl_nodes[j], j][e.node_l] for j, e in enumerate(ents)])

    # data of the lines
    d0 = np.zeros(nl)
    lam_data = np.zeros(nl)
    Br: list[np.ndarray] = []
    Bc: list[np.ndarray] = []
    Bv: list[np.ndarray] = []
    line_off_entry = np.concatenate([[0], np.cumsum([len(ln.line_count) for ln in L])])
    lam0 = co.lam[i0]
    for j, ln in enumerate(L):
        gl = line_off_entry[j] + np.arange(len(ln.line_count))
        dpos = anchor[gl] - pos_off[j]  # position (in the entry) of the datum
        node_d = ln.pos_node[dpos]
        lam_data[gl] = np.where(node_d >= 0, co.lam[sl_nodes[j], j][np.maximum(ln.pos_l[dpos], 0)], 0.0)
        part_d = node_d < 0
        if np.any(part_d):
            # partial points are ordered as in pos_node < 0
            pidx = np.searchsorted(np.nonzero(ln.pos_node < 0)[0], dpos[part_d])
            sl = np.arange(sl_part[j].start, sl_part[j].stop)[pidx]
            lam_data[gl[part_d]] = co.lam[sl, j]
            d0[gl[part_d]] = co.datum(i, j, sl)
        dt = ln.line_dtype
        m = (dt == _DIAG_NODE)
        if np.any(m):
            if np.any(ln.pos_k[dpos[m]] != 0):  # pragma: no cover - geometry invariant
                raise RuntimeError("diagonal node datum away from the origin")
            d0[gl[m]] = co.datum(i, j, slice(i0, i0 + 1))[0]
        m = dt == _Z1
        if np.any(m):
            d0[gl[m]] = 0.0 if j == i else co.datum(i, j, slice(i1, i1 + 1))[0]
        m = dt == _ZETA0
        if np.any(m):
            kd = ln.pos_k[dpos[m]]
            for q in range(n_minus, n):
                beta = -Qplus[q - n_minus, j] * lam0[q] / lam0[j]
                if beta == 0.0:
                    continue
                cq = ents[q].flat(np.zeros_like(kd), kd, np.zeros_like(kd))
                if np.any(cq < 0):  # pragma: no cover - geometry invariant
                    raise RuntimeError("zeta = 0 trace missing")
                Br.append(gl[m])
                Bc.append(node_off[q] + cq)
                Bv.append(np.full(len(kd), beta))
    B = None
    if Br:
        B = sp.csr_matrix((np.concatenate(Bv), (np.concatenate(Br), np.concatenate(Bc))), shape=(nl, n_nodes))
    corr = _jump_corrections(L, ents, chi_all, tr=tr, g=g, pos_off=pos_off, n_pos=n_pos, node_off=node_off,
                             lam_fns=lam_fns, A_fn=A_fn)
    return _Row(i=i, lines=L, entries=ents, node_off=node_off, n_nodes=n_nodes, S=S, s0=s0, half_dx=half_dx,
                line_last_pos=line_last_pos, line_first_pos=line_first_pos, node_pos=node_pos,
                node_anchor=node_anchor, node_line=node_line, inv_lam_node=1.0 / lam_node,
                d_const=d0 * lam_data, B=B, lam_data=lam_data, corr=corr)


def _fix_ties(chi: np.ndarray, line_count: np.ndarray) -> np.ndarray:
    """Points on a jump line (chi == 0, e.g. the origin) take the side of their neighbours on the line."""
    tie = np.abs(chi) < 1e-9
    if not np.any(tie):
        return chi
    chi = chi.copy()
    off = np.concatenate([[0], np.cumsum(line_count)[:-1]])
    line_of = np.repeat(np.arange(len(line_count)), line_count)
    for idx in np.nonzero(tie)[0]:
        lo = off[line_of[idx]]
        seg = chi[lo: lo + line_count[line_of[idx]]]
        p = idx - lo
        cand = [t for t in range(len(seg)) if abs(seg[t]) >= 1e-9]
        val = seg[min(cand, key=lambda t: abs(t - p))] if cand else 1.0
        chi[idx] = 1e-6 * np.sign(val)
    return chi


def _jump_corrections(L: list[_Lines], ents: list[_Entry], chi_all: list[dict[int, np.ndarray]], *,
                      tr: Sequence[_Hermite], g: float, pos_off: np.ndarray, n_pos: int, node_off: np.ndarray,
                      lam_fns: Sequence[Callable[..., np.ndarray]], A_fn: Callable[[np.ndarray], np.ndarray]
                      ) -> tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray, np.ndarray] | None:
    """Cells of a characteristic of entry j crossed by jump lines of other entries q.

    The trapezoidal rule over such a cell, dx (f_p + f_p+1)/2, is replaced by trapezoids over the
    sub-intervals between the crossings X_1 < ... < X_m (near the origin a cell can be crossed by
    several jump lines), with the one-sided sources f(X_r-), f(X_r+) evaluated at the crossings
    (one-sided 2-D interpolation of K_iq): cell error O(h^3) instead of O(h).  Returns the
    correction dI = Cf f + Cv v + c0 per corrected cell and the cells (position of their start)."""
    n = len(L)
    n_nodes = int(node_off[-1])
    groups = []  # per entry j: sorted crossings
    for j, ln in enumerate(L):
        cnt = ln.line_count
        line_of = np.repeat(np.arange(len(cnt)), cnt)
        x = ln.pos_x
        P: list[np.ndarray] = []
        X: list[np.ndarray] = []
        Z: list[np.ndarray] = []
        Q: list[np.ndarray] = []
        for q, chi in chi_all[j].items():
            p = np.nonzero((line_of[:-1] == line_of[1:]) & (np.sign(chi[:-1]) != np.sign(chi[1:])))[0]
            if len(p) == 0:
                continue
            xa, xb = x[p], x[p + 1]
            xc = ln.line_xc[line_of[p]]
            lo_x, hi_x, flo, fhi = xa.copy(), xb.copy(), chi[p].copy(), chi[p + 1].copy()
            for _ in range(5):  # regula falsi on chi(x) = (|x| - |Phi_q(Phi_j^{-1}(x - xc))|)/g
                xm = lo_x - flo * (hi_x - lo_x) / (fhi - flo)
                fm = (np.abs(xm) - np.abs(tr[q](tr[j].inv(xm - xc)))) / g
                left = np.sign(fm) == np.sign(flo)
                lo_x, flo = np.where(left, xm, lo_x), np.where(left, fm, flo)
                hi_x, fhi = np.where(left, hi_x, xm), np.where(left, fhi, fm)
            xX = np.clip(lo_x - flo * (hi_x - lo_x) / (fhi - flo), xa, xb)
            P.append(p)
            X.append(xX)
            Z.append(tr[j].inv(xX - xc))
            Q.append(np.full(len(p), q))
        if not P:
            continue
        p_, x_, z_, q_ = (np.concatenate(a) for a in (P, X, Z, Q))
        o = np.lexsort((x_, p_))
        groups.append((j, p_[o], x_[o], z_[o], q_[o]))
    if not groups:
        return None
    zall = np.concatenate([gr[3] for gr in groups])
    Aall = np.asarray(A_fn(zall), dtype=float).reshape(len(zall), n, n)
    laml = [_lam_values(fn, zall) for fn in lam_fns]
    rows_f: list[np.ndarray] = []
    cols_f: list[np.ndarray] = []
    vals_f: list[np.ndarray] = []
    # one-sided evaluations at the crossings, collected per source entry qq and done at once
    req: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = {}
    cells: list[np.ndarray] = []
    ncell = 0
    zoff = 0
    for j, p, xX, zX, qX in groups:
        m = len(p)
        sl = slice(zoff, zoff + m)
        zoff += m
        x = L[j].pos_x
        ucell, first, mult = np.unique(p, return_index=True, return_counts=True)
        cell_row = ncell + np.repeat(np.arange(len(ucell)), mult)  # row of every crossing
        rank = np.arange(m) - np.repeat(first, mult)
        # sub-interval lengths before and after each crossing
        prev_x = np.where(rank == 0, x[p], np.concatenate([[0.0], xX[:-1]]))
        last = rank == np.repeat(mult, mult) - 1
        next_x = np.where(last, x[p + 1], np.concatenate([xX[1:], [0.0]]))
        len_before = xX - prev_x
        len_after = next_x - xX
        # f_p and f_p+1: (first sub-interval)/2 - dx/2 and (last sub-interval)/2 - dx/2
        dxc = x[ucell + 1] - x[ucell]
        r_cells = ncell + np.arange(len(ucell))
        rows_f.append(np.concatenate([r_cells, r_cells]))
        cols_f.append(np.concatenate([ucell, ucell + 1]) + pos_off[j])
        vals_f.append(np.concatenate([len_before[first] / 2 - dxc / 2, len_after[first + mult - 1] / 2 - dxc / 2]))
        # side of every jump line before each crossing (True = below): the side at p, flipped
        # by the crossings of that line earlier in the same cell
        chis = chi_all[j]
        before = {q: chis[q][p] > 0 for q in chis}
        for q in before:
            for r in range(1, int(mult.max())):
                before[q] ^= (rank >= r) & (np.roll(qX, r) == q)
        absx = np.abs(xX)
        for is_after, wt in ((False, len_before / 2), (True, len_after / 2)):
            for qq in range(n):
                if qq == j:
                    continue
                coef = laml[j][sl] * Aall[sl, qq, j]
                if not np.any(coef):
                    continue
                e = ents[qq]
                if qq in before:
                    piece = np.where(before[qq] ^ (is_after & (qX == qq)), 0, 1).astype(np.intp)
                elif e.two_piece:
                    piece = ((absx - np.abs(tr[qq](zX))) / g < 0).astype(np.intp)
                else:
                    piece = np.zeros(m, dtype=np.intp)
                req.setdefault(qq, []).append((absx, zX, piece, cell_row, wt * coef))
        cells.append(ucell + pos_off[j])
        ncell += len(ucell)
    rows_v: list[np.ndarray] = []
    cols_v: list[np.ndarray] = []
    vals_v: list[np.ndarray] = []
    c0 = np.zeros(ncell)
    for qq, items in req.items():
        absx, zX, piece, crow, fac = (np.concatenate(a) for a in zip(*items, strict=True))
        cw, ww, kw = _point_weights(ents[qq], tr, absx, zX, piece)
        rows_v.append(np.repeat(crow, cw.shape[1]))
        cols_v.append((cw + node_off[qq]).ravel())
        vals_v.append((ww * fac[:, None]).ravel())
        c0 += np.bincount(crow, weights=fac * kw, minlength=ncell)
    Cf = sp.csr_matrix((np.concatenate(vals_f), (np.concatenate(rows_f), np.concatenate(cols_f))), shape=(ncell, n_pos))
    Cv = sp.csr_matrix((np.concatenate(vals_v) if vals_v else np.zeros(0),
                        (np.concatenate(rows_v) if rows_v else np.zeros(0, np.intp),
                         np.concatenate(cols_v) if cols_v else np.zeros(0, np.intp))), shape=(ncell, n_nodes))
    return Cf, Cv, c0, np.concatenate(cells)


def _sweep(row: _Row, v: np.ndarray) -> np.ndarray:
    """One successive approximation (app:k1): integrate the source of the current iterate along
    every characteristic from its datum; the zeta = 0 data (line 6) use the + entries of this
    sweep (Gauss-Seidel in the boundary reflection)."""
    f = row.S @ v
    f += row.s0
    c = np.empty(len(f))
    np.multiply(row.half_dx, f[:-1] + f[1:], out=c[:-1])
    c[-1] = 0.0
    if row.corr is not None:
        Cf, Cv, c0, cells = row.corr
        np.add.at(c, cells, Cf @ f + Cv @ v + c0)
    # running sums restarted on every line (keeps the magnitudes, and the rounding, per line)
    c[row.line_last_pos] -= np.add.reduceat(c, row.line_first_pos)
    C = np.empty(len(f))
    C[0] = 0.0
    np.cumsum(c[:-1], out=C[1:])
    Lnode = row.d_const[row.node_line] + C[row.node_pos] - C[row.node_anchor]
    vn = Lnode * row.inv_lam_node
    if row.B is not None:
        d = (row.B @ vn) * row.lam_data
        vn += d[row.node_line] * row.inv_lam_node
    return vn


def _solve_row(row: _Row, *, tol: float, max_iter: int) -> tuple[np.ndarray, int, float]:
    v = np.zeros(row.n_nodes)
    upd = np.inf
    history: list[float] = []
    for it in range(1, max_iter + 1):
        vn = _sweep(row, v)
        upd = float(np.max(np.abs(vn - v))) if row.n_nodes else 0.0
        scale = max(1.0, float(np.max(np.abs(vn)))) if row.n_nodes else 1.0
        v = vn
        history.append(upd)
        if not np.isfinite(upd):
            break
        if upd <= tol * scale:
            return v, it, upd
        # geometric divergence or stagnation: solve (I - T) v = b by GMRES instead
        if it >= 8 and history[-1] > 0.9 * history[-4]:
            break
    v2, ok, it2, res = _krylov(row, tol=tol)
    if ok:
        return v2, len(history) + it2, res
    raise ConvergenceError(
        f"hyperbolic kernel (app:k1), row {row.i + 1}: successive approximations did not converge "
        f"(last update {upd:.3e} after {len(history)} sweeps; GMRES residual {res:.3e})"
    )


def _krylov(row: _Row, *, tol: float) -> tuple[np.ndarray, bool, int, float]:
    from scipy.sparse.linalg import LinearOperator, gmres

    b = _sweep(row, np.zeros(row.n_nodes))
    count = [0]

    def mv(v: np.ndarray) -> np.ndarray:
        count[0] += 1
        return v - (_sweep(row, v) - b)

    op = LinearOperator((row.n_nodes, row.n_nodes), matvec=mv, dtype=float)
    x, _ = gmres(op, b, rtol=tol, atol=0.0, restart=80, maxiter=10)
    res = float(np.max(np.abs(_sweep(row, x) - x))) if np.all(np.isfinite(x)) else float("inf")
    ok = bool(np.isfinite(res) and res <= 10 * tol * max(1.0, float(np.max(np.abs(x)))))
    return x, ok, count[0], res


# --------------------------------------------------------------------------------------------
# public result
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class JumpLine:
    """A line across which K_{row,col} jumps: the characteristic |Phi_col(zeta)| = |Phi_row(z)|
    through the origin.  ``zeta_at_1`` is where it meets z = 1 (split quadratures of K(1, .) there)."""

    row: int
    col: int
    zeta_at_1: float
    _phi_row: _Hermite = field(repr=False, compare=False)
    _phi_col: _Hermite = field(repr=False, compare=False)

    def zeta(self, z: np.ndarray | float) -> np.ndarray:
        """The zeta of the jump line at level z."""
        x = np.abs(self._phi_row(np.asarray(z, dtype=float)))
        return self._phi_col.inv(self._phi_col.sign * x)

    def level(self, zeta: np.ndarray | float) -> np.ndarray:
        """The level z of the jump line at zeta (the inverse of :meth:`zeta`; clipped to [0, 1]:
        the caller tells by ``zeta_at_1`` whether the line reaches zeta)."""
        y = np.abs(self._phi_col(np.asarray(zeta, dtype=float)))
        return self._phi_row.inv(self._phi_row.sign * y)


@dataclass(frozen=True, kw_only=True)
class EntryNodes:
    """The grid values of one entry K_ij (nodes on a jump line appear once per side, ``piece``
    0 = below the line, 1 = above)."""

    row: int
    col: int
    z: np.ndarray
    zeta: np.ndarray
    k: np.ndarray
    l: np.ndarray
    piece: np.ndarray
    values: np.ndarray


@dataclass(frozen=True, kw_only=True)
class HyperbolicKernel:
    """The solution K of (app:k1) lines 5-7 and the output A0~ (app:k1) line 6.

    ``K(z, zeta)`` evaluates the computed rows (``rows``: 0-based indices into x = col(x_-, x_+))
    with shape ``broadcast(z, zeta).shape + (len(rows), n)``; NaN for zeta > z.  On a jump line
    ``side`` selects the one-sided limit ("below": zeta -> zeta*-, "above": zeta -> zeta*+).
    """

    n_minus: int
    n_plus: int
    rows: tuple[int, ...]
    N: int
    diagnostics: SolverDiagnostics
    jump_lines: tuple[JumpLine, ...]
    artificial: str
    _entries: tuple[tuple[_Entry, ...], ...] = field(repr=False)
    _transit: tuple[_Hermite, ...] = field(repr=False)
    _a0_matrix: np.ndarray = field(repr=False)
    _lam: tuple[Callable[..., np.ndarray], ...] = field(repr=False)
    _A: Callable[[np.ndarray], np.ndarray] = field(repr=False)

    @property
    def n(self) -> int:
        return self.n_minus + self.n_plus

    def K(self, z: np.ndarray | float, zeta: np.ndarray | float, *, side: Side = "below") -> np.ndarray:
        """K(z, zeta) for the computed rows, shape (..., len(rows), n); NaN outside 0 <= zeta <= z <= 1."""
        zz, ss = np.broadcast_arrays(np.asarray(z, dtype=float), np.asarray(zeta, dtype=float))
        shape = zz.shape
        zf, sf = zz.ravel(), ss.ravel()
        inside = np.isfinite(zf) & np.isfinite(sf) & (sf >= -1e-14) & (zf <= 1 + 1e-14) & (sf <= zf + 1e-14)
        out = np.full((len(zf), len(self.rows), self.n), np.nan)
        zi = np.clip(zf[inside], 0.0, 1.0)
        si = np.clip(sf[inside], 0.0, 1.0)
        si = np.minimum(si, zi)
        on_diag = np.abs(si - zi) <= 1e-14
        A_d = np.asarray(self._A(zi[on_diag]), dtype=float).reshape(-1, self.n, self.n) if np.any(on_diag) else None
        lam_d = np.stack([_lam_values(f, zi[on_diag]) for f in self._lam], axis=-1) if A_d is not None else None
        idx = np.nonzero(inside)[0]
        at_z, at_zeta = _TransitAt(self._transit, zi), _TransitAt(self._transit, si)
        for a, ents in enumerate(self._entries):
            for ent in ents:
                val = _evaluate(ent, self._transit, zi, si, side, at_z, at_zeta)
                if A_d is not None and lam_d is not None and ent.j != ent.i:
                    # K_ij(z, z) = a_ij(z) / (lambda_j(z) - lambda_i(z)) exactly, (app:k1) line 7;
                    # the origin of an entry with a jump line also belongs to the zeta = 0 side
                    exact = A_d[:, ent.i, ent.j] / (lam_d[:, ent.j] - lam_d[:, ent.i])
                    keep = ent.two_piece and side == "below"
                    use = (zi[on_diag] > 0) if keep else np.ones(len(exact), dtype=bool)
                    dv = val[on_diag]
                    dv[use] = exact[use]
                    val[on_diag] = dv
                out[idx, a, ent.j] = val
        return out.reshape(shape + (len(self.rows), self.n))

    def A0_tilde(self, z: np.ndarray | float) -> np.ndarray:
        """A0~(z) = K(z, 0)(Lambda_-(0) + Lambda_+(0) Q_+), (app:k1) line 6: shape (..., len(rows), n_-).

        The entries that line 6 sets to zero (x_- rows, j >= i) are returned as exact zeros."""
        z = np.asarray(z, dtype=float)
        K0 = self.K(z, np.zeros_like(z))
        A0 = K0 @ self._a0_matrix
        for a, i in enumerate(self.rows):
            if i < self.n_minus:
                A0[..., a, i:] = 0.0
        return A0

    def nodes(self, row: int, col: int) -> EntryNodes:
        """Grid values of K_{row,col} (row: 0-based index into x; must be one of ``rows``)."""
        a = self.rows.index(row)
        ent = self._entries[a][col]
        assert ent.values is not None
        return EntryNodes(row=row, col=col, z=ent.z_levels[ent.node_k], zeta=ent.zeta_nodes[ent.node_l],
                          k=ent.node_k.copy(), l=ent.node_l.copy(), piece=ent.node_piece.copy(),
                          values=ent.values.copy())

    def trace_at_1(self, row: int, col: int) -> tuple[np.ndarray, np.ndarray]:
        """K_{row,col}(1, zeta) at the grid points of z = 1 (sorted; at a jump both one-sided values,
        below first) and the exact diagonal value at zeta = 1."""
        a = self.rows.index(row)
        ent = self._entries[a][col]
        assert ent.values is not None
        sel = ent.node_k == ent.N
        zeta = ent.zeta_nodes[ent.node_l[sel]]
        vals = ent.values[sel]
        pieces = ent.node_piece[sel]
        o = np.lexsort((pieces, zeta))
        zeta, vals = zeta[o], vals[o]
        if ent.j != ent.i and zeta[-1] < 1.0 - 1e-12:
            zeta = np.append(zeta, 1.0)
            vals = np.append(vals, ent.diag_value[-1])
        return zeta, vals

    def jumps_at_1(self) -> np.ndarray:
        """Sorted zeta where some computed K(1, zeta) jumps."""
        return np.unique(np.array([jl.zeta_at_1 for jl in self.jump_lines], dtype=float))


def _point_weights(ent: _Entry, tr: Sequence[_Hermite], absx: np.ndarray, zeta: np.ndarray, piece: np.ndarray,
                   at_zeta: _TransitAt | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_point_weights_numpy`` compiled (:mod:`._interpolation`): the same weights, ~20x faster
    (``at_zeta``: the transit maps at zeta, if already evaluated)."""
    from ._interpolation import point_weights

    at_zeta = _TransitAt(tr, zeta) if at_zeta is None else at_zeta
    g = ent.g
    n = len(absx)
    nb = len(ent.breaks)
    sides = np.empty((nb, n))
    for b, (p, kappa) in enumerate(ent.breaks):
        sides[b] = np.where((absx - at_zeta(p) - kappa) / g >= -1e-9, 1.0, -1.0)
    break_u = ent.break_u if nb else np.zeros((0, ent.N + 1))
    return point_weights(np.ascontiguousarray(absx / g, dtype=float),
                         np.ascontiguousarray(at_zeta(ent.j) / g, dtype=float),
                         np.ascontiguousarray(piece, dtype=np.intp), sides,
                         ent.row_lo, ent.row_hi, ent.has_diag, ent.u_diag, ent.base, break_u,
                         ent.diag_value, ent.N, ent.M, _ORDER)


def _point_weights_numpy(ent: _Entry, tr: Sequence[_Hermite], absx: np.ndarray, zeta: np.ndarray, piece: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weights of K_ij at arbitrary points (|Phi_i(z)| = absx, zeta) of a given piece: cubic
    Lagrange across z-levels (in |Phi_i(z)|/g) of cubic Lagrange values within the levels (in
    |Phi_j(zeta)|/g).  Only levels whose row covers the point on the point's side of every kink
    line are used, so no stencil straddles a jump or a kink.  Returns (cols, w, const)."""
    g, N, order = ent.g, ent.N, _ORDER
    n = len(absx)
    ux = absx / g
    uy = np.abs(tr[ent.j](zeta)) / g
    nb = len(ent.breaks)
    sides = np.empty((nb, n))
    for b, (p, kappa) in enumerate(ent.breaks):
        sides[b] = np.where((absx - np.abs(tr[p](zeta)) - kappa) / g >= -1e-9, 1.0, -1.0)
    kf = np.clip(np.floor(ux).astype(np.intp), 0, N)
    span = np.arange(-order, order + 2)
    cand = kf[:, None] + span[None, :]
    inr = (cand >= 0) & (cand <= N)
    cc = np.clip(cand, 0, N)
    pc = piece[:, None]
    rlo, rhi = ent.row_lo[pc, cc], ent.row_hi[pc, cc]
    end = np.where(ent.has_diag[pc, cc], ent.u_diag[cc], rhi.astype(float))
    npts = np.where(rhi >= 0, rhi - rlo + 1, 0) + ent.has_diag[pc, cc]
    uq = uy[:, None]
    cov = inr & (rhi >= 0) & (rlo <= uq + 1e-9) & (end >= uq - 1e-9)
    # near a corner few levels cover the point: add levels that miss it by less than one cell
    # (with at least two points), i.e. extrapolate by less than a cell within them
    loose = inr & (npts >= 2) & (rlo <= uq + 1.0) & (end >= uq - 1.0)
    for b in range(nb):
        ubc = ent.break_u[b, cc]  # type: ignore[index]
        same = np.where(sides[b][:, None] > 0, uq <= ubc + 1e-9, uq >= ubc - 1e-9)
        cov &= same
        loose &= same
    dist = np.abs(cand - ux[:, None])
    home = np.where(cov.any(axis=1), np.argmin(np.where(cov, dist, np.inf), axis=1),
                    np.where(loose.any(axis=1), np.argmin(np.where(loose, dist, np.inf), axis=1), order))
    cols_idx = np.arange(len(span))[None, :]

    def interval(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mask = mask.copy()
        mask[np.arange(n), home] = True
        g_lo = np.where(~mask & (cols_idx < home[:, None]), cols_idx, -1).max(axis=1)
        g_hi = np.where(~mask & (cols_idx > home[:, None]), cols_idx, len(span)).min(axis=1)
        return g_lo + 1, g_hi - 1

    ca, cb = interval(cov)
    la, lb = interval(loose | cov)
    short = (cb - ca + 1) < order
    ca = np.where(short, la, ca)
    cb = np.where(short, lb, cb)
    a = kf + span[ca]
    b_ = kf + span[cb]
    t, valid = _stencil_1d(a, b_ - a + 1, ux, order)
    t = a[:, None] + t
    wx = _lagrange(t.astype(float), ux, valid)
    cols = np.zeros((n, order * order), dtype=np.intp)
    w = np.zeros((n, order * order))
    const = np.zeros(n)
    for r in range(order):
        use = valid[:, r] & (wx[:, r] != 0.0)
        if not np.any(use):
            continue
        k = np.clip(t[use, r], 0, N)
        blo, bhi = _break_bounds(ent, tr, g, absx[use], zeta[use], k, sides[:, use] if nb else None)
        c_r, w_r, k_r = _level_weights(ent, piece[use], k, uy[use], order, blo, bhi)
        cs = slice(r * order, (r + 1) * order)
        cols[use, cs] = c_r
        w[use, cs] = wx[use, r][:, None] * w_r
        const[use] += wx[use, r] * k_r
    return cols, w, const


class _TransitAt:
    """|Phi_c(s)| for every component c at fixed points s, each evaluated once (the entries of a
    kernel share their components' transit maps)."""

    def __init__(self, tr: Sequence[_Hermite], s: np.ndarray) -> None:
        self._tr, self._s = tr, s
        self._values: dict[int, np.ndarray] = {}

    def __call__(self, c: int) -> np.ndarray:
        if c not in self._values:
            self._values[c] = np.abs(self._tr[c](self._s))
        return self._values[c]


def _evaluate(ent: _Entry, tr: Sequence[_Hermite], z: np.ndarray, zeta: np.ndarray, side: Side,
              at_z: _TransitAt | None = None, at_zeta: _TransitAt | None = None) -> np.ndarray:
    """K_ij at arbitrary points of the triangle (one-sided on the jump line as ``side`` says);
    ``at_z``, ``at_zeta``: the transit maps at z and zeta, shared by the entries of one call."""
    assert ent.values is not None
    at_z = _TransitAt(tr, z) if at_z is None else at_z
    at_zeta = _TransitAt(tr, zeta) if at_zeta is None else at_zeta
    absx = at_z(ent.i)
    if ent.two_piece:
        chi = (absx - at_zeta(ent.j)) / ent.g
        default = 0 if side == "below" else 1
        piece = np.where(chi > 1e-9, 0, np.where(chi < -1e-9, 1, default)).astype(np.intp)
    else:
        piece = np.zeros(len(z), dtype=np.intp)
    cols, w, const = _point_weights(ent, tr, absx, zeta, piece, at_zeta)
    return (w * ent.values[cols]).sum(axis=1) + const


# --------------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------------


def _solve(*, tr: Sequence[_Hermite], lam_fns: Sequence[Callable[..., np.ndarray]], A_fn: Callable[[np.ndarray], np.ndarray],
           Qplus: np.ndarray, n_minus: int, N: int, rows: Sequence[int], tol: float, max_iter: int
           ) -> tuple[list[list[_Entry]], int, float]:
    out: list[list[_Entry]] = []
    its, upd = 0, 0.0
    for i in rows:
        row = _build_row(i, tr=tr, N=N, n_minus=n_minus, lam_fns=lam_fns, A_fn=A_fn, Qplus=Qplus)
        v, it, u = _solve_row(row, tol=tol, max_iter=max_iter)
        its, upd = max(its, it), max(upd, u)
        ents = []
        for j, ent in enumerate(row.entries):
            ents.append(replace(ent, values=v[row.node_off[j]: row.node_off[j + 1]].copy()))
        out.append(ents)
        del row
    return out, its, upd


def _compare_coarse(fine: list[list[_Entry]], coarse: list[list[_Entry]]) -> float:
    """max |K_fine - K_coarse| over the coarse nodes (nested grids: fine node (2k, 2l))."""
    err = 0.0
    for ef_row, ec_row in zip(fine, coarse, strict=True):
        for ef, ec in zip(ef_row, ec_row, strict=True):
            assert ef.values is not None and ec.values is not None
            kf, lf = 2 * ec.node_k, 2 * ec.node_l
            ok = (kf <= ef.N) & (lf <= ef.M)
            idx = ef.flat(ec.node_piece[ok], kf[ok], lf[ok])
            good = idx >= 0
            if np.any(good):
                err = max(err, float(np.max(np.abs(ef.values[idx[good]] - ec.values[ok][good]))))
    return err


def _validate(lam_fns: Sequence[Callable[..., np.ndarray]], A: Callable[[np.ndarray], np.ndarray],
              Qp: np.ndarray, n_minus: int) -> None:
    """The assumptions of Section II that the method uses (checked on a grid of [0, 1])."""
    s = np.linspace(0.0, 1.0, 1001)
    lam = np.stack([_lam_values(f, s) for f in lam_fns], axis=-1)
    n = lam.shape[1]
    if not np.all(np.isfinite(lam)):
        raise ValueError("lambda is not finite on [0, 1]")
    if np.any(lam[:, :n_minus] <= 0) or np.any(lam[:, n_minus:] >= 0):
        raise ValueError("the first n_minus speeds must be positive and the others negative on [0, 1]")
    if n > 1 and (np.any(np.diff(lam[:, :n_minus], axis=1) >= 0) or np.any(np.diff(lam[:, n_minus:], axis=1) >= 0)):
        raise ValueError("the speeds must be strictly decreasing within x_- and within x_+ on [0, 1]")
    a = np.asarray(A(s), dtype=float)
    if a.shape != (len(s), n, n):
        raise ValueError(f"A(z) must return shape (len(z), {n}, {n}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("A is not finite on [0, 1]")
    if np.any(np.diagonal(a, axis1=1, axis2=2) != 0):
        raise ValueError("A must have a zero diagonal (a_ii = 0, Section II)")
    if not np.all(np.isfinite(Qp)):
        raise ValueError("Q_+ is not finite")


def solve_hyperbolic_kernel(
    *,
    lam: Sequence[Callable[..., np.ndarray]],
    A: Callable[[np.ndarray], np.ndarray],
    Qplus: np.ndarray | Sequence[Sequence[float]],
    n_minus: int,
    n: int = 200,
    rows: Literal["minus", "all"] = "minus",
    tol: float = 1e-13,
    max_iter: int = 200,
    error_estimate: bool = True,
) -> HyperbolicKernel:
    """Solve the hyperbolic controller kernel equations (app:k1), lines 5-7, for K and A0~.

    Parameters (keyword-only): ``lam`` the diagonal of Lambda (n_- positive strictly decreasing
    speeds, then n_+ negative strictly decreasing ones; callables ``f(z=array)``), ``A`` a callable
    ``A(z) -> (len(z), n, n)`` with zero diagonal, ``Qplus`` (n_+ x n_-), ``n_minus``; ``n`` the
    number of z-levels of every row's characteristic grid; ``rows`` "minus" (^-K, what the control
    law (sff1) needs) or "all" (also ^+K, with artificial data in the ++ block, for checks);
    ``tol`` the relative max-norm update at which the successive approximations stop;
    ``error_estimate`` compare with a solve at n/2 (O(h^2) Richardson estimate, stored in
    ``diagnostics.error_estimate``).  Raises :class:`ConvergenceError` on non-convergence.
    """
    lam_fns = tuple(lam)
    ntot = len(lam_fns)
    if n_minus < 1 or n_minus > ntot:
        raise ValueError(f"n_minus = {n_minus} must be in 1..{ntot}")
    n_plus = ntot - n_minus
    Qp = np.asarray(Qplus, dtype=float).reshape(n_plus, n_minus)
    if n < 4:
        raise ValueError("n must be at least 4")
    if rows not in ("minus", "all"):
        raise ValueError("rows must be 'minus' or 'all'")
    _validate(lam_fns, A, Qp, n_minus)
    tr = tuple(_transit(f) for f in lam_fns)
    row_idx = tuple(range(n_minus)) if rows == "minus" else tuple(range(ntot))
    ents, its, upd = _solve(tr=tr, lam_fns=lam_fns, A_fn=A, Qplus=Qp, n_minus=n_minus, N=n, rows=row_idx,
                            tol=tol, max_iter=max_iter)
    err = float("nan")
    if error_estimate and n >= 16:
        coarse, _, _ = _solve(tr=tr, lam_fns=lam_fns, A_fn=A, Qplus=Qp, n_minus=n_minus, N=n // 2,
                              rows=row_idx, tol=tol, max_iter=max_iter)
        if n % 2 == 0:
            err = _compare_coarse(ents, coarse) / 3.0
    jumps = []
    for i_, row_e in zip(row_idx, ents, strict=True):
        for ent in row_e:
            if ent.two_piece:
                x1 = abs(tr[i_].total)
                z1 = float(tr[ent.j].inv(tr[ent.j].sign * x1))
                jumps.append(JumpLine(row=i_, col=ent.j, zeta_at_1=z1, _phi_row=tr[i_], _phi_col=tr[ent.j]))
    lam0 = np.array([float(_lam_values(f, np.array([0.0]))[0]) for f in lam_fns])
    a0m = np.zeros((ntot, n_minus))
    a0m[:n_minus, :] = np.diag(lam0[:n_minus])
    a0m[n_minus:, :] = lam0[n_minus:, None] * Qp
    return HyperbolicKernel(
        n_minus=n_minus, n_plus=n_plus, rows=row_idx, N=n,
        diagnostics=SolverDiagnostics(iterations=its, last_update=upd, error_estimate=err),
        jump_lines=tuple(jumps),
        artificial="K_ij(1, zeta) = a_ij(1)/(lambda_j(1) - lambda_i(1)) (j != i), K_ii(1, zeta) = 0 (++ block)",
        _entries=tuple(tuple(r) for r in ents), _transit=tr, _a0_matrix=a0m, _lam=lam_fns, _A=A,
    )


def solve_hyperbolic_kernel_for(
    plant: Plant,
    *,
    n: int = 200,
    rows: Literal["minus", "all"] = "minus",
    tol: float = 1e-13,
    max_iter: int = 200,
    error_estimate: bool = True,
) -> HyperbolicKernel:
    """:func:`solve_hyperbolic_kernel` with Lambda, A, Q_+ and n_- of a :class:`~backstepping.Plant`."""
    return solve_hyperbolic_kernel(lam=plant.lam, A=plant.A, Qplus=plant.Qplus, n_minus=plant.n_minus, n=n,
                                   rows=rows, tol=tol, max_iter=max_iter, error_estimate=error_estimate)


# --------------------------------------------------------------------------------------------
# the observer kernel K-bar of (app:k1o), by duality with the controller kernel
# --------------------------------------------------------------------------------------------


def _reflected(f: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """lambda_check_k(x) = lambda_k(1 - x) (same sign: no reordering, see ``solve_observer_hyperbolic_kernel``)."""

    def g(z: np.ndarray | float) -> np.ndarray:
        x = np.asarray(z, dtype=float)
        return np.broadcast_to(np.asarray(f(z=1.0 - x), dtype=float), x.shape)

    return g


def _dual_coupling(lam_fns: Sequence[Callable[..., np.ndarray]], A: Callable[[np.ndarray], np.ndarray]
                   ) -> Callable[[np.ndarray], np.ndarray]:
    """A_check(x) = Lambda(1 - x) A^T(1 - x) Lambda^{-1}(1 - x) (zero diagonal when A has one)."""

    def A_check(z: np.ndarray) -> np.ndarray:
        x = np.asarray(z, dtype=float)
        s = 1.0 - x.ravel()
        a = np.asarray(A(s), dtype=float).reshape(len(s), len(lam_fns), len(lam_fns))
        lv = np.stack([_lam_values(f, s) for f in lam_fns], axis=-1)
        out = lv[:, :, None] * np.swapaxes(a, 1, 2) / lv[:, None, :]
        return out.reshape(x.shape + out.shape[1:])

    return A_check


@dataclass(frozen=True, kw_only=True)
class ObserverJumpLine:
    """A line across which K-bar_{row,col} jumps (x_- block, row > col): it runs from the corner
    (1, 1) to (z_at_0, 0), the image of the dual kernel's jump line through the origin.

    The side containing (1, 0) is ``side="below"`` of :meth:`ObserverHyperbolicKernel.K_bar`
    (zeta -> zeta*- at fixed z, z -> z*+ at fixed zeta); the side of the diagonal is "above"."""

    row: int
    col: int
    z_at_0: float
    _phi_x: _Hermite = field(repr=False, compare=False)  # Phi_check of M's row (= col)
    _phi_y: _Hermite = field(repr=False, compare=False)  # Phi_check of M's column (= row)

    def zeta(self, z: np.ndarray | float) -> np.ndarray:
        """The zeta of the jump line at level z (NaN for z < z_at_0, where it does not exist)."""
        z = np.asarray(z, dtype=float)
        target = np.abs(self._phi_y(1.0 - z))
        x = self._phi_x.inv(self._phi_x.sign * target)
        return np.where(target <= abs(self._phi_x.total) * (1 + 1e-12), 1.0 - x, np.nan)


@dataclass(frozen=True, kw_only=True)
class ObserverHyperbolicKernel:
    """The observer kernel K-bar of (app:k1o), lines (app:o3)-(app:o4), and the output A-bar_0.

    ``K_bar(z, zeta)`` evaluates the computed columns (``columns``: 0-based indices into
    e = col(e_-, e_+); always all rows) with shape ``broadcast(z, zeta).shape + (n, len(columns))``,
    NaN for zeta > z.  It is the image of the dual controller kernel ``dual`` (a
    :class:`HyperbolicKernel`, rows = ``columns``) under

        K-bar(z, zeta) = Lambda(z) M^T(1 - zeta, 1 - z) Lambda^{-1}(zeta),
        A-bar_0(zeta) = -A0~_check^T(1 - zeta) Lambda^{-1}(zeta).

    ``side`` selects the one-sided limit on a jump line (see :class:`ObserverJumpLine`).
    """

    n_minus: int
    n_plus: int
    columns: tuple[int, ...]
    N: int
    diagnostics: SolverDiagnostics
    jump_lines: tuple[ObserverJumpLine, ...]
    artificial: str
    dual: HyperbolicKernel = field(repr=False)
    _lam: tuple[Callable[..., np.ndarray], ...] = field(repr=False)

    @property
    def n(self) -> int:
        return self.n_minus + self.n_plus

    def _lam_at(self, s: np.ndarray) -> np.ndarray:
        s = np.clip(np.nan_to_num(np.asarray(s, dtype=float), nan=0.0), 0.0, 1.0)
        return np.stack([_lam_values(f, s) for f in self._lam], axis=-1)

    def K_bar(self, z: np.ndarray | float, zeta: np.ndarray | float, *, side: Side = "below") -> np.ndarray:
        """K-bar(z, zeta) for the computed columns, shape (..., n, len(columns)); NaN outside
        0 <= zeta <= z <= 1.  On the diagonal K-bar_ij(z, z) = a_ij(z)/(lambda_i(z) - lambda_j(z)),
        i != j, exactly ((app:o4))."""
        zz, ss = np.broadcast_arrays(np.asarray(z, dtype=float), np.asarray(zeta, dtype=float))
        Mv = self.dual.K(1.0 - ss, 1.0 - zz, side=side)  # (..., len(columns), n): M[a, b]
        cols = list(self.columns)
        lz = self._lam_at(zz)
        ls = self._lam_at(ss)[..., cols]
        return np.swapaxes(Mv, -1, -2) * lz[..., :, None] / ls[..., None, :]

    def K_bar_at_0(self, z: np.ndarray | float, *, side: Side = "below") -> np.ndarray:
        """K-bar(z, 0) Lambda_-(0) = Lambda(z) [^-M(1, 1 - z)]^T, the term of the gain (obsgain1a):
        shape (..., n, n_-).  For the pure hyperbolic error system with L~ = 0 the injection gain is
        L(z) = -K_bar_at_0(z).  It jumps at ``jumps_at_0()``."""
        z = np.asarray(z, dtype=float)
        K0 = self.K_bar(z, np.zeros_like(z), side=side)[..., : self.n_minus]
        lam0 = self._lam_at(np.zeros(1))[0, : self.n_minus]
        return K0 * lam0

    def A_bar0(self, zeta: np.ndarray | float) -> np.ndarray:
        """A-bar_0(zeta) = -(^-K-bar(1, zeta) - Q_- ^+K-bar(1, zeta)), (app:k1o) line 2, for the computed
        columns: shape (..., n_-, len(columns)).  A-bar_{0,-} is strictly upper triangular: the
        entries that the boundary condition sets to zero (i >= j) are returned as exact zeros."""
        zeta = np.asarray(zeta, dtype=float)
        At = self.dual.A0_tilde(1.0 - zeta)  # (..., len(columns), n_-)
        ls = self._lam_at(zeta)[..., list(self.columns)]
        out = -np.swapaxes(At, -1, -2) / ls[..., None, :]
        return out + 0.0  # no signed zeros

    def jumps_at_0(self) -> np.ndarray:
        """Sorted z where some computed K-bar(z, 0) (and so the gain L) jumps."""
        return np.unique(np.array([jl.z_at_0 for jl in self.jump_lines], dtype=float))


def solve_observer_hyperbolic_kernel(
    *,
    lam: Sequence[Callable[..., np.ndarray]],
    A: Callable[[np.ndarray], np.ndarray],
    Qminus: np.ndarray | Sequence[Sequence[float]],
    n_minus: int,
    n: int = 200,
    columns: Literal["minus", "all"] = "minus",
    tol: float = 1e-13,
    max_iter: int = 200,
    error_estimate: bool = True,
) -> ObserverHyperbolicKernel:
    """Solve the hyperbolic observer kernel equations (app:k1o), lines 5-7,

        Lambda(z) K-bar_z + (K-bar(z, .) Lambda)_zeta(zeta) = -A(z) K-bar(z, zeta)        (app:o3)
        ^-K-bar(1, zeta) - Q_- ^+K-bar(1, zeta) = -A-bar_0(zeta)                            (app:k1o, line 6)
        K-bar(z, z) Lambda(z) - Lambda(z) K-bar(z, z) = -A(z)                              (app:o4)

    on 0 <= zeta <= z <= 1, with A-bar_0 = [A-bar_{0,-} A-bar_{0,+}], A-bar_{0,-} strictly upper
    triangular (its entries i >= j are conditions, its upper entries and A-bar_{0,+} outputs),
    by duality with :func:`solve_hyperbolic_kernel` (``docs/methods-hyperbolic.md`` section 7):

        K-bar(z, zeta) = Lambda(z) M^T(1 - zeta, 1 - z) Lambda^{-1}(zeta),
        A-bar_0(zeta) = -A0~_check^T(1 - zeta) Lambda^{-1}(zeta),

    where M, A0~_check solve (app:k1) lines 5-7 for Lambda_check(x) = Lambda(1 - x) (same signs and
    order, so n_-(dual) = n_-), A_check(x) = Lambda(1 - x) A^T(1 - x) Lambda^{-1}(1 - x) and
    Q_check_+ = -Q_-^T.  The columns of K-bar are the rows of M: ``columns="minus"`` (rows "minus"
    of M) gives K-bar_- = K-bar E_-, K-bar(z, 0) Lambda_-(0) of (obsgain1a) and A-bar_{0,-}, all that
    the gains (obsgain1), (obsgain2), (Ke:fso), (app:k2o) need; ``columns="all"`` (rows "all" of M,
    with the dual's artificial ++ data, which land on zeta = 0) also gives K-bar_+ and A-bar_{0,+}
    (the target system (obset3) and the + columns of the H-bar operators).

    Parameters as for :func:`solve_hyperbolic_kernel`; ``Qminus`` is Q_- (n_- x n_+).  The
    diagnostics are the dual solve's, with its error estimate scaled by max|lambda| / min|lambda|
    (the largest factor of the map).  Raises :class:`ConvergenceError` on non-convergence.
    """
    lam_fns = tuple(lam)
    ntot = len(lam_fns)
    if n_minus < 1 or n_minus > ntot:
        raise ValueError(f"n_minus = {n_minus} must be in 1..{ntot}")
    n_plus = ntot - n_minus
    Qm = np.asarray(Qminus, dtype=float).reshape(n_minus, n_plus)
    if columns not in ("minus", "all"):
        raise ValueError("columns must be 'minus' or 'all'")
    _validate(lam_fns, A, Qm.T, n_minus)
    lam_check = tuple(_reflected(f) for f in lam_fns)
    M = solve_hyperbolic_kernel(lam=lam_check, A=_dual_coupling(lam_fns, A), Qplus=-Qm.T, n_minus=n_minus, n=n,
                                rows=columns, tol=tol, max_iter=max_iter, error_estimate=error_estimate)
    s = np.linspace(0.0, 1.0, 1001)
    absl = np.abs(np.stack([_lam_values(f, s) for f in lam_fns], axis=-1))
    scale = float(absl.max() / absl.min())
    d = M.diagnostics
    diag = SolverDiagnostics(iterations=d.iterations, last_update=d.last_update,
                             error_estimate=d.error_estimate * scale, residual=d.residual)
    jumps = tuple(
        ObserverJumpLine(row=jl.col, col=jl.row, z_at_0=1.0 - jl.zeta_at_1, _phi_x=jl._phi_row, _phi_y=jl._phi_col)
        for jl in M.jump_lines
    )
    artificial = ("K-bar_ij(z, 0) = lambda_i(z) a_ij(0) / (lambda_i(0) (lambda_i(0) - lambda_j(0))) for the --"
                  " entries i < j" + ("; the same for the ++ entries i != j and K-bar_ii(z, 0) = 0 (++ block)"
                                     if columns == "all" else ""))
    return ObserverHyperbolicKernel(
        n_minus=n_minus, n_plus=n_plus, columns=M.rows, N=n, diagnostics=diag, jump_lines=jumps,
        artificial=artificial, dual=M, _lam=lam_fns,
    )


def solve_observer_hyperbolic_kernel_for(
    plant: Plant,
    *,
    n: int = 200,
    columns: Literal["minus", "all"] = "minus",
    tol: float = 1e-13,
    max_iter: int = 200,
    error_estimate: bool = True,
) -> ObserverHyperbolicKernel:
    """:func:`solve_observer_hyperbolic_kernel` with Lambda, A, Q_- and n_- of a :class:`~backstepping.Plant`."""
    return solve_observer_hyperbolic_kernel(lam=plant.lam, A=plant.A, Qminus=plant.Qminus, n_minus=plant.n_minus,
                                            n=n, columns=columns, tol=tol, max_iter=max_iter,
                                            error_estimate=error_estimate)
