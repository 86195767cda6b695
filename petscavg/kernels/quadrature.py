"""Q1 (bi/trilinear) basis on the unit cell [0, 1]^d and the 2-point Gauss rule per direction.

Corners are numbered c = c_x + 2 c_y + 4 c_z with c_k in {0, 1}; coordinates are in x, y, z order.
"""

from __future__ import annotations

import numpy as np


def corners(dim: int) -> np.ndarray:
    """The 2^d corner offsets of the unit cell, shape (2^d, d), in corner-number order."""
    c = np.arange(2**dim)
    return np.stack([(c >> k) & 1 for k in range(dim)], axis=1)


def q1_basis(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Basis values N (m, 2^d) and reference gradients dN (m, 2^d, d) at points xi (m, d)."""
    xi = np.atleast_2d(xi)
    m, dim = xi.shape
    cs = corners(dim)
    # one-dimensional factors: value (1 - xi) or xi, derivative -1 or +1
    f = np.where(cs[None, :, :] == 1, xi[:, None, :], 1.0 - xi[:, None, :])  # (m, nc, d)
    df = np.where(cs == 1, 1.0, -1.0)[None, :, :] * np.ones((m, 1, 1))
    values = f.prod(axis=2)
    grads = np.empty((m, cs.shape[0], dim))
    for k in range(dim):
        others = np.delete(f, k, axis=2).prod(axis=2) if dim > 1 else 1.0
        grads[:, :, k] = df[:, :, k] * others
    return values, grads


def gauss_rule(dim: int) -> tuple[np.ndarray, np.ndarray]:
    """2-point Gauss points (2^d, d) on the unit cell and their weights (sum 1)."""
    g = np.array([0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)])
    points = g[corners(dim)]
    weights = np.full(2**dim, 0.5**dim)
    return points, weights


def reference_matrices(dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Element mass and stiffness matrices of the unit cell (h = 1), shape (2^d, 2^d) each.

    For a cell of width h: M_h = h^d M, K_h = h^(d-2) K.
    """
    xq, wq = gauss_rule(dim)
    n, dn = q1_basis(xq)
    mass = np.einsum("q,qa,qb->ab", wq, n, n)
    stiff = np.einsum("q,qak,qbk->ab", wq, dn, dn)
    return mass, stiff
