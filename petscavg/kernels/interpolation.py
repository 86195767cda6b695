"""Q1 interpolation from a box of nodal values, and the inverse of a deformation.

A box holds nodal values of the global grid (2^l + 1 nodes per direction, spacing h) on the
node range [lo, lo + shape), x fastest.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _interp_grad(box, lo, shape, p, dim, h, n, grad):
    """Q1 interpolant of the box at p (clamped to Omega) and its gradient into ``grad``
    (0 along a direction where p lies outside Omega: the clamped field is constant there)."""
    t = np.empty(dim, dtype=np.int64)
    xi = np.empty(dim)
    flat = np.empty(dim)
    for k in range(dim):
        flat[k] = 0.0 if (p[k] < 0.0 or p[k] > 1.0) else 1.0
        s = min(max(p[k], 0.0), 1.0) / h
        c = min(int(s), n - 2)
        t[k] = c
        xi[k] = s - c
        grad[k] = 0.0
    value = 0.0
    for a in range(2**dim):
        idx = 0
        stride = 1
        for k in range(dim):
            idx += (t[k] + ((a >> k) & 1) - lo[k]) * stride
            stride *= shape[k]
        f = box[idx]
        w = 1.0
        for k in range(dim):
            w *= xi[k] if (a >> k) & 1 else 1.0 - xi[k]
        value += w * f
        for j in range(dim):
            dw = 1.0 / h
            for k in range(dim):
                if k == j:
                    dw *= 1.0 if (a >> k) & 1 else -1.0
                else:
                    dw *= xi[k] if (a >> k) & 1 else 1.0 - xi[k]
            grad[j] += dw * f * flat[j]
    return value


@njit(cache=True)
def _solve_small(F, r, dim, out):
    """out = F^-1 r = cof(F)^T r / det F for a 2x2 or 3x3 F; False if F is singular."""
    if dim == 2:
        det = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
        if det == 0.0:
            return False
        out[0] = (F[1, 1] * r[0] - F[0, 1] * r[1]) / det
        out[1] = (F[0, 0] * r[1] - F[1, 0] * r[0]) / det
        return True
    det = 0.0
    for c in range(3):  # out[c] = sum_i cof(F)[i, c] r[i] / det
        c1, c2 = (c + 1) % 3, (c + 2) % 3
        acc = 0.0
        for i in range(3):
            i1, i2 = (i + 1) % 3, (i + 2) % 3
            cof = F[i1, c1] * F[i2, c2] - F[i1, c2] * F[i2, c1]
            acc += cof * r[i]
            if c == 0:
                det += F[i, 0] * cof
        out[c] = acc
    if det == 0.0:
        return False
    for c in range(3):
        out[c] /= det
    return True


@njit(cache=True)
def _clamp(value, low, high):
    """value in [low, high]; low for a NaN."""
    if not value >= low:
        return low
    return high if value > high else value


@njit(cache=True)
def _residual(ubox, lo, shape, x, y, dim, h, n, g, r, F):
    """r = x + u(x) - y and F = I + D u(x); returns max |r| (inf if r is not finite)."""
    size = 0.0
    for k in range(dim):
        uk = _interp_grad(ubox[k], lo, shape, x, dim, h, n, g)
        r[k] = x[k] + uk - y[k]
        a = abs(r[k])
        size = max(size, a if a < np.inf else np.inf)  # a NaN counts as infinite
        for l in range(dim):
            F[k, l] = g[l] + (1.0 if k == l else 0.0)
    return size


@njit(cache=True)
def pullback_inverse(points, ubox, fbox, lo, shape, dim, h, n, iterations, A_inv, b):
    """f(Phi^-1(y)) at points y (m, d), with Phi(x) = x + u(x).

    Phi^-1(y) solves x + u(x) = y: Newton's method with the Q1 Jacobian I + D u, started
    at the preimage under the affine map A x + b that fits Phi best (``A_inv`` = A^-1, so
    that a large rotation needs no contraction: the plain fixed point x = y - u(x) diverges
    where |D u| >= 1, e.g. for any turn beyond 60 degrees).  Each step is halved until the
    residual falls, and every iterate is kept in the box (where the preimage lies, |x - y| <=
    max |u|, and where the box's values are: a strongly compressed map sent undamped
    iterates out of it).  ubox holds the d displacement components (d, box size), fbox the
    field f.  Points whose preimage leaves Omega or whose iteration does not converge get 0
    (outside every object).
    """
    m = points.shape[0]
    out = np.zeros(m)
    x = np.empty(dim)
    trial = np.empty(dim)
    r = np.empty(dim)
    dx = np.empty(dim)
    g = np.empty(dim)
    F = np.empty((dim, dim))
    low = np.empty(dim)
    high = np.empty(dim)
    for k in range(dim):
        low[k] = max(lo[k] * h, 0.0)
        high[k] = min((lo[k] + shape[k] - 1) * h, 1.0)
    for j in range(m):
        y = points[j]
        for k in range(dim):
            acc = 0.0
            for l in range(dim):
                acc += A_inv[k, l] * (y[l] - b[l])
            x[k] = _clamp(acc, low[k], high[k])
        ok = False
        size = _residual(ubox, lo, shape, x, y, dim, h, n, g, r, F)
        for _ in range(iterations):
            if size < 1e-10:
                ok = True
                break
            if not _solve_small(F, r, dim, dx):
                break
            t = 1.0
            accepted = False
            while t > 1e-6:
                for k in range(dim):
                    trial[k] = _clamp(x[k] - t * dx[k], low[k], high[k])
                trial_size = _residual(ubox, lo, shape, trial, y, dim, h, n, g, r, F)
                if trial_size < size:
                    accepted = True
                    break
                t *= 0.5
            if not accepted:
                break
            for k in range(dim):
                x[k] = trial[k]
            size = trial_size
        if ok:
            out[j] = _interp_grad(fbox, lo, shape, x, dim, h, n, g)
    return out
