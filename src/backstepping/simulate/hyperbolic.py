"""Semi-discretisation of the transport part of (hypsys): upwind-biased finite differences.

For a component x_t = lambda(z) x_z the derivative is approximated by the third-order
upwind-biased stencil (kappa = 1/3),

    lambda > 0 (wind towards z = 0, inflow at z = 1):  x_z ~ (-2 x_{k-1} - 3 x_k + 6 x_{k+1} - x_{k+2}) / (6h)
    lambda < 0 (wind towards z = 1, inflow at z = 0):  x_z ~ ( x_{k-2} - 6 x_{k-1} + 3 x_k + 2 x_{k+1}) / (6h)

closed by the central difference next to the inflow node and by the third-order one-sided
(fully upwind) difference at the outflow node.  The inflow node itself is algebraic: its row is
replaced by the boundary condition (Bcp) or (hyprfref3) by the caller.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["upwind_derivative"]


def upwind_derivative(n: int, h: float, *, inflow_at_one: bool) -> sp.csr_matrix:
    """Matrix D (size (n+1)^2) with D x ~ x_z, biased towards the inflow side.

    ``inflow_at_one`` is True for a component with lambda > 0 (x_- in the paper).  The row of the
    inflow node is zero (it carries a boundary condition instead).
    """
    if n < 4:
        raise ValueError("the upwind-biased stencil needs at least 4 cells")
    # stencils written for inflow at z = 1 (upwind side = larger k); mirrored below
    k = np.arange(1, n - 1)
    row_parts = [np.zeros(4, dtype=int), np.repeat(k, 4), np.full(2, n - 1)]
    col_parts = [np.array([0, 1, 2, 3]),  # outflow: one-sided, third order
            (k[:, None] + np.array([-1, 0, 1, 2])[None, :]).ravel(),  # interior: upwind-biased
            np.array([n - 2, n])]  # next to the inflow node: central
    coeff_parts = [np.array([-11 / 6, 3.0, -3 / 2, 1 / 3]),
              np.tile(np.array([-2 / 6, -3 / 6, 6 / 6, -1 / 6]), k.size),
              np.array([-0.5, 0.5])]
    rows, cols = np.concatenate(row_parts), np.concatenate(col_parts)
    vals = np.concatenate(coeff_parts) / h
    D = sp.csr_matrix((vals, (rows, cols)), shape=(n + 1, n + 1))
    if inflow_at_one:
        return D
    # mirror k -> n - k: derivative changes sign
    P = sp.csr_matrix((np.ones(n + 1), (np.arange(n + 1), np.arange(n, -1, -1))), shape=(n + 1, n + 1))
    return (-(P @ D @ P)).tocsr()
