"""V o Phi with a C1 reconstruction of V: the quadratic B-spline quasi-interpolant (2D).

The Q1 value V(Phi(x_q)) has a gradient that jumps when Phi(x_q) crosses a grid line, so the
mismatch F_i is only piecewise smooth in the deformation: one Gauss point's crossing can change
a directional derivative by as much as its value (measured on real shapes), and a
quasi-Newton descent stalls at a gradient norm of a few per cent of its largest value.  Here

    V o Phi (p) = sum_{a, b = -1, 0, 1} V[i + a, j + b] B(t_x - i - a) B(t_y - j - b),

t = p / h, (i, j) the node nearest to p, B the centred quadratic B-spline (support 3 cells):
C1 in p, exact for constant and linear V.  Nodes outside the grid take V's extension 1, so
points near or beyond the boundary need no special case.  Each point couples 3 x 3 nodes,
so the v-system has offsets up to 2: a 5^2 stencil (offset o = (dx + 2) + 5 (dy + 2)).

Names and layouts as in ``assembly.py`` (``corner``, ``x0``, ``xq``, ``wq``, ``N``; box
arrays x fastest).  Not SIMD-structured: plain loops over cells and points.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_OPTS = dict(cache=True, error_model="numpy")


@njit(cache=True, inline="always")
def _weights(t):
    """Nearest node i of coordinate t (in cells) and the B-spline weights and derivatives
    (d/dt) of nodes i - 1, i, i + 1."""
    i = np.floor(t + 0.5)
    r = t - i
    a = 0.5 - r
    b = 0.5 + r
    return int(i), 0.5 * a * a, 0.75 - r * r, 0.5 * b * b, -a, -2.0 * r, b


@njit(cache=True, inline="always")
def _point(u, corner, x0, xq, N, e, q):
    px = x0[e, 0] + xq[q, 0]
    py = x0[e, 1] + xq[q, 1]
    for c in range(corner.shape[1]):
        node = corner[e, c]
        px += N[q, c] * u[node, 0]
        py += N[q, c] * u[node, 1]
    return px, py


@njit(**_OPTS)
def bounds_2d(u, corner, x0, xq, N, h, n):
    """Smallest and largest grid node (x, y) of the 3 x 3 stencils of all deformed points
    (hi < lo if none touches the grid)."""
    lo = np.array([n, n], dtype=np.int64)
    hi = np.array([-1, -1], dtype=np.int64)
    invh = 1.0 / h
    for e in range(corner.shape[0]):
        for q in range(xq.shape[0]):
            px, py = _point(u, corner, x0, xq, N, e, q)
            ix = int(np.floor(px * invh + 0.5))
            iy = int(np.floor(py * invh + 0.5))
            if ix + 1 < 0 or iy + 1 < 0 or ix - 1 > n - 1 or iy - 1 > n - 1:
                continue
            lo[0] = min(lo[0], max(ix - 1, 0))
            lo[1] = min(lo[1], max(iy - 1, 0))
            hi[0] = max(hi[0], min(ix + 1, n - 1))
            hi[1] = max(hi[1], min(iy + 1, n - 1))
    return lo, hi


@njit(**_OPTS)
def mismatch_2d(u, corner, x0, xq, wq, N, va, vb, vbox, lo, shape, h, n, want, grad):
    """F = sum_q wq [z^2 va + vb (1 - z)^2] with z = V o Phi (x_q) (C1); adds dF/du to grad
    (nghost, 2) if ``want``.  ``vbox`` holds V on the box [lo, lo + shape) of grid nodes."""
    invh = 1.0 / h
    total = 0.0
    wx = np.empty(3)
    wy = np.empty(3)
    dx = np.empty(3)
    dy = np.empty(3)
    for e in range(corner.shape[0]):
        for q in range(xq.shape[0]):
            px, py = _point(u, corner, x0, xq, N, e, q)
            ix, wx[0], wx[1], wx[2], dx[0], dx[1], dx[2] = _weights(px * invh)
            iy, wy[0], wy[1], wy[2], dy[0], dy[1], dy[2] = _weights(py * invh)
            z = 0.0
            gx = 0.0
            gy = 0.0
            for b in range(3):
                jy = iy + b - 1
                for a in range(3):
                    jx = ix + a - 1
                    if 0 <= jx < n and 0 <= jy < n:
                        val = vbox[(jx - lo[0]) + (jy - lo[1]) * shape[0]]
                    else:
                        val = 1.0
                    z += val * wx[a] * wy[b]
                    gx += val * dx[a] * wy[b]
                    gy += val * wx[a] * dy[b]
            A = va[e, q]
            B = vb[e, q]
            w = wq[q]
            total += w * (z * z * A + B * (1.0 - z) * (1.0 - z))
            if want:
                coef = 2.0 * w * ((A + B) * z - B) * invh
                for c in range(corner.shape[1]):
                    node = corner[e, c]
                    grad[node, 0] += coef * gx * N[q, c]
                    grad[node, 1] += coef * gy * N[q, c]
    return total


@njit(**_OPTS)
def system_2d(u, corner, x0, xq, wq, N, va, vb, lo, shape, h, n, scale, stencil, rhs):
    """Add scale * P^T D P (5^2 stencil per box node) and scale * P^T w (vb - (va + vb) c)
    to rhs, P the C1 reconstruction at the deformed points restricted to grid nodes and c
    the weight of the nodes outside the grid (where V = 1)."""
    invh = 1.0 / h
    wx = np.empty(3)
    wy = np.empty(3)
    dd = np.empty(3)
    weight = np.empty(9)
    row = np.empty(9, dtype=np.int64)
    nx = np.empty(9, dtype=np.int64)
    ny = np.empty(9, dtype=np.int64)
    for e in range(corner.shape[0]):
        for q in range(xq.shape[0]):
            px, py = _point(u, corner, x0, xq, N, e, q)
            ix, wx[0], wx[1], wx[2], dd[0], dd[1], dd[2] = _weights(px * invh)
            iy, wy[0], wy[1], wy[2], dd[0], dd[1], dd[2] = _weights(py * invh)
            m = 0
            outside = 0.0
            for b in range(3):
                jy = iy + b - 1
                for a in range(3):
                    jx = ix + a - 1
                    wab = wx[a] * wy[b]
                    if 0 <= jx < n and 0 <= jy < n:
                        weight[m] = wab
                        nx[m] = jx
                        ny[m] = jy
                        row[m] = (jx - lo[0]) + (jy - lo[1]) * shape[0]
                        m += 1
                    else:
                        outside += wab
            if m == 0:
                continue
            s = scale * wq[q]
            ab = va[e, q] + vb[e, q]
            f = s * (vb[e, q] - ab * outside)
            for k in range(m):
                rhs[row[k]] += f * weight[k]
                for l2 in range(m):
                    o = (nx[l2] - nx[k] + 2) + 5 * (ny[l2] - ny[k] + 2)
                    stencil[row[k], o] += s * ab * weight[k] * weight[l2]
