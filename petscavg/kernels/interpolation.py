"""Q1 interpolation from a box of nodal values, and the inverse of a deformation.

A box holds nodal values of the global grid (2^l + 1 nodes per direction, spacing h) on the
node range [lo, lo + shape), x fastest.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _interp(box, lo, shape, p, dim, h, n):
    """Q1 interpolant of the box at point p (clamped to Omega)."""
    value = 0.0
    t = np.empty(dim, dtype=np.int64)
    xi = np.empty(dim)
    for k in range(dim):
        s = min(max(p[k], 0.0), 1.0) / h
        c = min(int(s), n - 2)
        t[k] = c
        xi[k] = s - c
    for a in range(2**dim):
        w = 1.0
        idx = 0
        stride = 1
        for k in range(dim):
            bit = (a >> k) & 1
            w *= xi[k] if bit else 1.0 - xi[k]
            idx += (t[k] + bit - lo[k]) * stride
            stride *= shape[k]
        value += w * box[idx]
    return value


@njit(cache=True)
def pullback_inverse(points, ubox, fbox, lo, shape, dim, h, n, iterations):
    """f(Phi^-1(y)) at points y (m, d), with Phi(x) = x + u(x).

    Phi^-1(y) is the fixed point of x = y - u(x) (a contraction where |D u| < 1).  ubox holds
    the d displacement components (d, box size), fbox the field f.  Points whose preimage
    leaves Omega or does not converge get 0 (outside every object).
    """
    m = points.shape[0]
    out = np.zeros(m)
    x = np.empty(dim)
    for j in range(m):
        for k in range(dim):
            x[k] = points[j, k]
        ok = False
        for _ in range(iterations):
            moved = 0.0
            for k in range(dim):
                new = points[j, k] - _interp(ubox[k], lo, shape, x, dim, h, n)
                moved = max(moved, abs(new - x[k]))
                x[k] = new
            if moved < 1e-9:
                ok = True
                break
        inside = True
        for k in range(dim):
            if x[k] < 0.0 or x[k] > 1.0:
                inside = False
        if ok and inside:
            out[j] = _interp(fbox, lo, shape, x, dim, h, n)
    return out
