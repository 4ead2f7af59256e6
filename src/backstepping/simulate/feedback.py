"""Linear state feedback on the discretised plant: gains enter as rows of the same DAE.

The state feedback (sff1), (sfb2) in original coordinates is
u = int_0^1 k_w(zeta) w(zeta) dzeta + int_0^1 k_x(zeta) x(zeta) dzeta - G_3[w] - Q_- x_+(1),
so the closed-loop actuated boundary condition (hyprfref3) becomes x_-(1) = int k_w w + int k_x x:
G_3[w] and Q_- x_+(1) cancel exactly (w'(1) is not needed).  The integrals are computed exactly
for the P1 interpolant of the state (product integration of the gain against the hat functions of
the simulation grid), with the gain's (1 - zeta)^{-1/2} part integrated exactly too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..grids import UniformGrid
from .system import DiscretePlant

__all__ = ["GainFunction", "hat_moments", "feedback_matrix", "close_loop"]

_GX2 = np.array([-1.0, 1.0]) / np.sqrt(3.0)


@dataclass(frozen=True)
class GainFunction:
    """k(zeta) = P1 interpolant of ``values`` on ``zeta`` + sum_k c_k (b_k - zeta)^{-1/2} [zeta < b_k].

    ``values``: (len(zeta), rows, cols) on a strictly increasing abscissa (a jump is represented by
    two abscissae a rounding error apart); ``singular``: (rows, cols), the coefficient of
    (1 - zeta)^{-1/2}, or None; ``singular_points``: further (b_k, c_k) pairs.
    """

    zeta: np.ndarray
    values: np.ndarray
    singular: np.ndarray | None = None
    singular_points: tuple[tuple[float, np.ndarray], ...] = ()

    def terms(self) -> tuple[tuple[float, np.ndarray], ...]:
        extra = ((1.0, self.singular),) if self.singular is not None and np.any(self.singular) else ()
        return extra + tuple((b, c) for b, c in self.singular_points if np.any(c))

    def __call__(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        flat = self.values.reshape(self.values.shape[0], -1)
        out = np.stack([np.interp(s, self.zeta, flat[:, c]) for c in range(flat.shape[1])], axis=-1)
        out = out.reshape(s.shape + self.values.shape[1:])
        for b, c in self.terms():
            with np.errstate(divide="ignore", invalid="ignore"):
                sing = np.where(s < b, np.abs(b - s) ** -0.5, 0.0)
            out = out + c * sing[..., None, None]
        return out


def hat_moments(gain: GainFunction, grid: UniformGrid) -> np.ndarray:
    """W[l] = int_0^1 k(zeta) l_l(zeta) dzeta for the hat functions l_l of ``grid``: (n+1, rows, cols).

    Exact for the P1 gain (2-point Gauss on the merged breakpoints) and for the singular part
    (substitution zeta = 1 - s^2, again 2-point Gauss, exact).
    """
    br = np.union1d(gain.zeta, grid.nodes)
    br = br[(br >= 0.0) & (br <= 1.0)]
    a, b = br[:-1], br[1:]
    mid, half = 0.5 * (a + b), 0.5 * (b - a)
    pts = (mid[:, None] + half[:, None] * _GX2[None, :]).ravel()
    wts = np.repeat(half, 2)
    regular = GainFunction(gain.zeta, gain.values)(pts)  # (P, r, c)
    E = grid.interpolation(pts)  # (P, n+1): hat values
    W = np.einsum("pl,prc->lrc", (E.multiply(wts[:, None])).toarray(), regular)
    for b, c in gain.terms():
        # int_0^b (b - zeta)^{-1/2} l(zeta) dzeta = 2 int l(b - s^2) ds, s in [0, sqrt(b)], split
        # at the images of the grid nodes (l is linear between them): 2-point Gauss is exact
        nodes = np.union1d(grid.nodes[grid.nodes <= b], [b])
        sa, sb = np.sqrt(b - nodes[1:]), np.sqrt(b - nodes[:-1])
        smid, shalf = 0.5 * (sa + sb), 0.5 * (sb - sa)
        sp_ = (smid[:, None] + shalf[:, None] * _GX2[None, :]).ravel()
        sw = np.repeat(2.0 * shalf, 2)
        Es = grid.interpolation(b - sp_**2)
        moments = np.asarray(Es.multiply(sw[:, None]).sum(axis=0)).ravel()
        W = W + moments[:, None, None] * c[None]
    return W


def feedback_matrix(disc: DiscretePlant, *, k_w: GainFunction, k_x: GainFunction) -> sp.csr_matrix:
    """The (n_- x N) matrix of int k_w w + int k_x x on the discrete state."""
    m, n = disc.m, disc.n
    Ww = hat_moments(k_w, disc.grid_w)  # (Nw+1, m, m)
    Wx = hat_moments(k_x, disc.grid_x)  # (Nx+1, m, n)
    rows, cols, vals = [], [], []
    for i in range(m):
        for j in range(m):
            idx = disc.w_index(j)
            rows.append(np.full(idx.size, i))
            cols.append(idx)
            vals.append(Ww[:, i, j])
        for j in range(n):
            idx = disc.x_index(j)
            rows.append(np.full(idx.size, i))
            cols.append(idx)
            vals.append(Wx[:, i, j])
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, disc.size)
    )


def close_loop(disc: DiscretePlant, Kfb: sp.csr_matrix) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(M, A) of the closed loop: the rows of (hyprfref3) become 0 = -x_-(1) + Kfb X."""
    m = disc.m
    xm1 = np.array([disc.x_index(j)[-1] for j in range(m)])
    Kd = Kfb.toarray()
    Kd[np.arange(m), xm1] -= 1.0
    ri, ci = np.nonzero(Kd)
    new_rows = (xm1[ri], ci, Kd[ri, ci])  # the rows of (hyprfref3): -x_-(1) + Kfb X
    return replace_rows(disc.M, xm1, None), replace_rows(disc.A, xm1, new_rows)


def replace_rows(S: sp.spmatrix, rows: np.ndarray,
                  new: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> sp.csr_matrix:
    """S with the given rows emptied (and filled with the COO triplets ``new``), in CSR arrays (a
    LIL round trip costs ~20 ms per matrix; the stored entries are the same)."""
    C = sp.csr_matrix(S)
    r = np.repeat(np.arange(C.shape[0]), np.diff(C.indptr))
    keep = ~np.isin(r, rows)
    parts = [(r[keep], C.indices[keep], C.data[keep])] + ([new] if new is not None else [])
    out = sp.csr_matrix((np.concatenate([p[2] for p in parts]),
                         (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))),
                        shape=C.shape)
    out.sort_indices()
    return out
