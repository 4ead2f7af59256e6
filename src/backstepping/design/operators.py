"""An algebra of the coupling operators of (HGmat) on a uniform grid, for composing them.

The transformed couplings of the appendix (the operators G~_i of (plantt), H-bar_i of (obset2))
are compositions of a plant coupling with backstepping transformations.  Rather than transcribing
the appendix (which has typos, ``docs/errata.md``), they are computed by composing operators
numerically.  An operator acting on a function v with values in R^q, with values in R^r, is

    O[v](z) = c0(z) v(0) + d1(z) v'(1) + c1(z) v(1) + L(z) v(z)
              + int_0^z V(z, zeta) v(zeta) dzeta + int_0^1 F(z, zeta) v(zeta) dzeta

stored on the grid z_k = k/N (c0, d1, c1, L: (N+1, r, q); V, F: (N+1, N+1, r, q), V zero for
zeta > z).  Integrals over the grid are trapezoidal, O(h^2) where the integrands are smooth.

A left factor that jumps inside a cell (the hyperbolic kernel ^-K jumps across the characteristic
through the origin, e.g. K_12 across Phi_1(z) = Phi_2(zeta)) makes the plain trapezoid rule O(h),
with a constant that depends on where the jump falls in its cell.  Such jumps are passed as
:class:`KernelJump` (position s*(z_k) and both one-sided limits); the rule on the cut cell is then
replaced by the trapezoid rule on its two parts (the right factor interpolated linearly at s*),
which restores O(h^2) at O(N^2) extra cost.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..kernels.volterra import volterra_apply

__all__ = ["GridOperator", "KernelJump", "trapezoid_compose", "volterra_transform"]


@dataclass(frozen=True)
class KernelJump:
    """Entry (row, col) of a grid kernel A(z_k, s) jumps, as a function of s, at s = s_star[k].

    ``below[k]`` = A(z_k, s*-) and ``above[k]`` = A(z_k, s*+) are the one-sided limits; NaN in
    ``s_star`` means no jump on that level.  The grid samples of A must be consistent with the
    convention that a node on the jump carries the value from below (``side="below"`` of
    :meth:`~backstepping.kernels.hyperbolic.HyperbolicKernel.K`).
    """

    row: int
    col: int
    s_star: np.ndarray
    below: np.ndarray
    above: np.ndarray

    def cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(valid, j, theta): the cut cell [s_j, s_j+1] and s* = s_j + theta h (0 <= theta < 1).

        A jump within 1e-9 h of a node is snapped onto it (theta = 0: the node keeps the value
        from below, the cell to its right starts from the value above)."""
        n1 = self.s_star.shape[0]
        N = n1 - 1
        valid = np.isfinite(self.s_star)
        u = np.where(valid, self.s_star, 0.0) * N
        j = np.floor(u + 1e-9).astype(np.intp)
        theta = np.clip(u - j, 0.0, 1.0)
        theta[np.abs(theta) < 1e-9] = 0.0
        valid &= (j >= 0) & (j < N)
        j = np.clip(j, 0, N - 1)
        return valid, j, theta


def _jump_weights(A: np.ndarray, jump: KernelJump) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(valid, j, a_j, a_j1): the split rule on the cut cell of level k minus the trapezoid rule is
    (h/2) [a_j B(s_j) + a_j1 B(s_j+1)] (the right factor B linear on the cell), with
    a_j = (1 - theta)(Abar - A_j), a_j1 = theta (Abar - A_j+1), Abar = theta A- + (1 - theta) A+."""
    valid, j, theta = jump.cells()
    k = np.arange(A.shape[0])
    below = np.where(valid, jump.below, 0.0)
    above = np.where(valid, jump.above, 0.0)
    abar = theta * below + (1.0 - theta) * above
    a_j = (1.0 - theta) * (abar - A[k, j, jump.row, jump.col])
    a_j1 = theta * (abar - A[k, j + 1, jump.row, jump.col])
    return valid, j, np.where(valid, a_j, 0.0), np.where(valid, a_j1, 0.0)


def _matmul_blocks(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """C[k, l] = sum_s A[k, s] @ B[s, l] for block arrays (N+1, N+1, r, q) x (N+1, N+1, q, m)."""
    n1, _, r, q = A.shape
    m = B.shape[3]
    Am = A.transpose(0, 2, 1, 3).reshape(n1 * r, n1 * q)
    Bm = B.transpose(0, 2, 1, 3).reshape(n1 * q, n1 * m)
    return (Am @ Bm).reshape(n1, r, n1, m).transpose(0, 2, 1, 3)


def trapezoid_compose(A: np.ndarray, B: np.ndarray, *, lower: str, upper: str,
                      jumps: Sequence[KernelJump] = ()) -> np.ndarray:
    """C(z_k, zeta_l) = int_a^b A(z_k, s) B(s, zeta_l) ds by the trapezoidal rule on the grid.

    ``lower`` is ``"0"`` or ``"zeta"``; ``upper`` is ``"z"`` or ``"1"``: the four integrals of the
    appendix.  Entries of A, B outside the integration range are masked; where the range is
    empty (zeta > z) the result is 0.  One block matrix product: O(N^3) flops, O(N^2) memory.
    ``jumps``: jumps of entries of A in s (B is continuous in s); the cut cells are integrated
    piecewise (module docstring), O(N^2) each.
    """
    n1 = A.shape[0]
    if not np.any(B) or (not jumps and not np.any(A)):  # a coupling the plant does not have
        return np.zeros((n1, n1, A.shape[2], B.shape[3]))
    h = 1.0 / (n1 - 1)
    k = np.arange(n1)
    Am = A * (k[None, :] <= k[:, None])[:, :, None, None] if upper == "z" else A
    Bm = B * (k[:, None] >= k[None, :])[:, :, None, None] if lower == "zeta" else B
    C = h * _matmul_blocks(Am, Bm)
    if lower == "0":  # end point s = 0
        C -= 0.5 * h * np.einsum("kij,ljm->klim", A[:, 0], B[0], optimize=True)
    else:  # end point s = zeta_l
        C -= 0.5 * h * np.einsum("klij,ljm->klim", A, B[k, k], optimize=True)
    if upper == "z":  # end point s = z_k
        C -= 0.5 * h * np.einsum("kij,kljm->klim", A[k, k], B, optimize=True)
    else:  # end point s = 1
        C -= 0.5 * h * np.einsum("kij,ljm->klim", A[:, -1], B[-1], optimize=True)
    for jp in jumps:
        valid, j, a_j, a_j1 = _jump_weights(A, jp)
        # the cut cell must lie in the range: j >= l (lower = zeta), j + 1 <= k (upper = z)
        inside = np.broadcast_to(valid[:, None], (n1, n1)).copy()
        if lower == "zeta":
            inside &= j[:, None] >= k[None, :]
        if upper == "z":
            inside &= (j + 1 <= k)[:, None]
        C[:, :, jp.row, :] += 0.5 * h * inside[:, :, None] * (a_j[:, None, None] * B[j, :, jp.col, :]
                                                            + a_j1[:, None, None] * B[j + 1, :, jp.col, :])
    if lower == "zeta" and upper == "z":
        C *= (k[None, :] <= k[:, None])[:, :, None, None]
    return C


def volterra_transform(kernel: np.ndarray, f: np.ndarray) -> np.ndarray:
    """f(z) - int_0^z kernel(z, s) f(s) ds on the grid, for f of shape (N+1, q, m)."""
    return f - volterra_apply(kernel, f)


@dataclass(frozen=True)
class GridOperator:
    """O[v](z) = c0 v(0) + d1 v'(1) + c1 v(1) + L v(z) + int_0^z V v + int_0^1 F v, on a grid."""

    c0: np.ndarray
    d1: np.ndarray
    c1: np.ndarray
    L: np.ndarray
    V: np.ndarray
    F: np.ndarray

    @property
    def n(self) -> int:
        return self.c0.shape[0] - 1

    @staticmethod
    def zeros(n: int, r: int, q: int) -> GridOperator:
        z1 = np.zeros((n + 1, r, q))
        z2 = np.zeros((n + 1, n + 1, r, q))
        return GridOperator(z1, z1.copy(), z1.copy(), z1.copy(), z2, z2.copy())

    def __add__(self, other: GridOperator) -> GridOperator:
        return GridOperator(
            self.c0 + other.c0, self.d1 + other.d1, self.c1 + other.c1, self.L + other.L, self.V + other.V, self.F + other.F
        )

    def rows(self, sel: slice | np.ndarray) -> GridOperator:
        """The operator of the selected output rows."""
        return GridOperator(
            self.c0[:, sel], self.d1[:, sel], self.c1[:, sel], self.L[:, sel], self.V[:, :, sel], self.F[:, :, sel]
        )

    def left_multiply(self, M: np.ndarray) -> GridOperator:
        """M(z) O[v](z) for a matrix function M on the grid, shape (N+1, r', r)."""
        lm = lambda a: np.einsum("kij,kjm->kim", M, a)  # noqa: E731
        lm2 = lambda a: np.einsum("kij,kljm->klim", M, a, optimize=True)  # noqa: E731
        return GridOperator(lm(self.c0), lm(self.d1), lm(self.c1), lm(self.L), lm2(self.V), lm2(self.F))

    def compose_inverse_parabolic(self, PI: np.ndarray, PI_z1: np.ndarray | None) -> GridOperator:
        """O o T_w^{-1}: v = v~ + int_0^z P_I(z, zeta) v~(zeta) dzeta (inverse of (bcoord)).

        v(0) = v~(0); v(1) = v~(1) + int P_I(1, .) v~; v'(1) = v~'(1) + P_I(1,1) v~(1) +
        int P_{I,z}(1, .) v~; v(z) = v~(z) + int_0^z P_I(z, .) v~.  ``PI``: (N+1, N+1, q, q)
        lower-triangular samples; ``PI_z1``: P_{I,z}(1, zeta) (N+1, q, q), needed only where
        d1 != 0.
        """
        if PI_z1 is None:
            if np.any(self.d1):
                raise ValueError("P_{I,z}(1, zeta) is needed for a w'(1) coupling")
            PI_z1 = np.zeros_like(PI[-1])
        PI11 = PI[-1, -1]
        c1 = self.c1 + np.einsum("kij,jm->kim", self.d1, PI11)
        V = (
            self.V
            + np.einsum("kij,kljm->klim", self.L, PI, optimize=True)
            + trapezoid_compose(self.V, PI, lower="zeta", upper="z")
        )
        F = (
            self.F
            + np.einsum("kij,ljm->klim", self.d1, PI_z1, optimize=True)
            + np.einsum("kij,ljm->klim", self.c1, PI[-1], optimize=True)
            + trapezoid_compose(self.F, PI, lower="zeta", upper="1")
        )
        k = np.arange(self.n + 1)
        V = V * (k[None, :] <= k[:, None])[:, :, None, None]
        return replace(self, c1=c1, V=V, F=F)

    def apply_volterra_left(self, K: np.ndarray, *, keep: slice | np.ndarray,
                            jumps: Sequence[KernelJump] = ()) -> GridOperator:
        """T[O[v]](z) = O[v]_keep(z) - int_0^z K(z, s) O[v](s) ds, K: (N+1, N+1, r', r).

        ``keep`` selects the r' output rows of the identity part (E_-^T for ^-T_x).  The point
        coefficients are transformed as functions of z, the local term adds the Volterra kernel
        -K(z, zeta) L(zeta), the Volterra kernel becomes V - int_zeta^z K V and the Fredholm
        kernel F - int_0^z K F.  ``jumps``: the jumps of K in s (:class:`KernelJump`), respected
        by every integral.  (The local term -K L keeps the jump of K: its node samples are the
        values from below on a jump.)
        """
        vt = lambda a: a[:, keep] - _vint(K, a, jumps)  # noqa: E731
        k = np.arange(self.n + 1)
        lower = (k[None, :] <= k[:, None])[:, :, None, None]
        V = (
            self.V[:, :, keep]
            - np.einsum("klij,ljm->klim", K, self.L, optimize=True)
            - trapezoid_compose(K, self.V, lower="zeta", upper="z", jumps=jumps)
        ) * lower
        F = self.F[:, :, keep] - trapezoid_compose(K, self.F, lower="0", upper="z", jumps=jumps)
        return GridOperator(vt(self.c0), vt(self.d1), vt(self.c1), self.L[:, keep], V, F)


def _vint(K: np.ndarray, f: np.ndarray, jumps: Sequence[KernelJump] = ()) -> np.ndarray:
    """int_0^z K(z, s) f(s) ds on the grid (trapezoid, cut cells of ``jumps`` split),
    K: (N+1, N+1, r', r), f: (N+1, r, q)."""
    n1 = K.shape[0]
    h = 1.0 / (n1 - 1)
    k = np.arange(n1)
    out = volterra_apply(K, f)
    for jp in jumps:
        valid, j, a_j, a_j1 = _jump_weights(K, jp)
        inside = valid & (j + 1 <= k)
        out[:, jp.row, :] += 0.5 * h * inside[:, None] * (a_j[:, None] * f[j, jp.col] + a_j1[:, None] * f[j + 1, jp.col])
    return out
