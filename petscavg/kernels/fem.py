"""Q1 finite elements with variable coefficients, compiled with numba (no PETSc).

The weighted mass and stiffness matrices of the Ambrosio-Tortorelli segmentation (4.1),

    M[m]_ab = int m phi_a phi_b dx,        L[s]_ab = int s grad phi_a . grad phi_b dx,

are integrated with the weights m and s given at the Gauss points of one rank's owned cells,
so that v^T M[m] v and u^T L[s] u are exactly the quadratures of int m v^2 and
int s |grad u|^2 that the energy uses.  The result is a 3^d stencil over the node box of the
owned cells, in the layout of ``Level._element_stencil`` (box nodes x fastest, offset index
o = sum_k (b_k - a_k + 1) 3^k of node b seen from node a), for ``Level.add_stencil``.

Names as in ``assembly.py``: ``corner`` (ncell, 2^d) flat ghosted index of each corner of
each owned cell, ``wq`` (nq,) Gauss weights times h^d, ``N`` (nq, 2^d) basis values and
``dN`` (nq, 2^d, d) physical basis gradients at the Gauss points.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .quadrature import corners

_OPTS = dict(cache=True, error_model="numpy")


@njit(**_OPTS)
def gradient_norm2(field, corner, dN):
    """|grad f|^2 of a ghosted nodal scalar field at every Gauss point: (ncell, nq)."""
    ncell, nc = corner.shape
    nq, _, dim = dN.shape
    out = np.empty((ncell, nq))
    fc = np.empty(nc)
    grad = np.empty(dim)
    for e in range(ncell):
        for c in range(nc):
            fc[c] = field[corner[e, c]]
        for q in range(nq):
            for k in range(dim):
                grad[k] = 0.0
            for c in range(nc):
                for k in range(dim):
                    grad[k] += fc[c] * dN[q, c, k]
            acc = 0.0
            for k in range(dim):
                acc += grad[k] * grad[k]
            out[e, q] = acc
    return out


@njit(**_OPTS)
def _weighted_stencil(mass_weight, stiff_weight, wnn, wgg, cell_row, corner_row, offset,
                      stencil):
    """Add sum_q m_eq wnn_qab + s_eq wgg_qab of every owned cell e into the stencil."""
    ncell, nq = mass_weight.shape
    nc = corner_row.shape[0]
    for e in range(ncell):
        base = cell_row[e]
        for a in range(nc):
            row = base + corner_row[a]
            for b in range(nc):
                acc = 0.0
                for q in range(nq):
                    acc += mass_weight[e, q] * wnn[q, a, b] + stiff_weight[e, q] * wgg[q, a, b]
                stencil[row, offset[a, b]] += acc


def stencil_layout(cell_index: np.ndarray, lo: np.ndarray, shape: np.ndarray) -> tuple:
    """Where the cells' couplings go in a stencil over the node box [lo, lo + shape): the box
    row of each cell's lowest corner (ncell,), each corner's offset from it in rows (2^d,),
    and the stencil offset index of corner b seen from corner a (2^d, 2^d)."""
    dim = cell_index.shape[1]
    shape = np.asarray(shape, dtype=np.int64)
    stride = np.cumprod(np.r_[1, shape[:-1]]).astype(np.int64)
    cs = corners(dim)
    cell_row = ((np.asarray(cell_index, dtype=np.int64) - lo) * stride).sum(axis=1)
    corner_row = (cs * stride).sum(axis=1)
    offset = ((cs[None, :, :] - cs[:, None, :] + 1) * 3 ** np.arange(dim)).sum(axis=2)
    return (np.ascontiguousarray(cell_row), np.ascontiguousarray(corner_row),
            np.ascontiguousarray(offset))


def weighted_stencil(mass_weight: np.ndarray, stiff_weight: np.ndarray, wq: np.ndarray,
                     N: np.ndarray, dN: np.ndarray, cell_index: np.ndarray, lo: np.ndarray,
                     shape: np.ndarray) -> np.ndarray:
    """Stencil (prod(shape), 3^d) of M[m] + L[s] summed over the owned cells.

    ``mass_weight`` m and ``stiff_weight`` s are (ncell, nq) values at the Gauss points;
    ``cell_index`` (ncell, d) are the natural indices of the cells' lowest corners (x, y, z
    order) and [lo, lo + shape) is the node box that holds all their corners.
    """
    ncell, dim = cell_index.shape
    nq = wq.shape[0]
    mass_weight = np.ascontiguousarray(np.broadcast_to(mass_weight, (ncell, nq)), dtype=float)
    stiff_weight = np.ascontiguousarray(np.broadcast_to(stiff_weight, (ncell, nq)), dtype=float)
    cell_row, corner_row, offset = stencil_layout(cell_index, lo, shape)
    wnn = np.einsum("q,qa,qb->qab", wq, N, N)
    wgg = np.einsum("q,qak,qbk->qab", wq, dN, dN)
    stencil = np.zeros((int(np.prod(shape)), 3**dim))
    _weighted_stencil(mass_weight, stiff_weight, wnn, wgg, cell_row, corner_row, offset,
                      stencil)
    return stencil


@njit(**_OPTS)
def cell_values(field, corner, N):
    """Q1 interpolation of a ghosted nodal scalar field at every Gauss point: (ncell, nq)."""
    ncell, nc = corner.shape
    nq = N.shape[0]
    out = np.empty((ncell, nq))
    fc = np.empty(nc)
    for e in range(ncell):
        for c in range(nc):
            fc[c] = field[corner[e, c]]
        for q in range(nq):
            acc = 0.0
            for c in range(nc):
                acc += N[q, c] * fc[c]
            out[e, q] = acc
    return out


@njit(**_OPTS)
def _gamma(det, r, s):
    """Gamma(det) = det^-s + s/r det^r - (r + s)/r and s (det^(r-1) - det^(-s-1)) = Gamma'.

    The default r = s = 2 by products: pow costs more than the rest of a corner."""
    if r == 2.0 and s == 2.0:
        d2 = det * det
        inv2 = 1.0 / d2
        return inv2 + d2 - 2.0, 2.0 * (det - inv2 / det)
    return (det ** (-s) + s / r * det**r - (r + s) / r,
            s * (det ** (r - 1.0) - det ** (-s - 1.0)))


@njit(**_OPTS)
def _corner_volume_2d(u, corner, h, omega, weight, r, s, want, grad):
    """corner_volume in 2D, unrolled: corner a = 0..3 at (a & 1, a >> 1) of the cell."""
    ncell = corner.shape[0]
    inv_h = 1.0 / h
    total = 0.0
    best = np.inf
    for e in range(ncell):
        n0, n1, n2, n3 = corner[e, 0], corner[e, 1], corner[e, 2], corner[e, 3]
        # edge differences: x along the bottom (0-1) and top (2-3), y on the left (0-2)
        # and right (1-3) edges
        bx0 = (u[n1, 0] - u[n0, 0]) * inv_h + 1.0
        bx1 = (u[n1, 1] - u[n0, 1]) * inv_h
        tx0 = (u[n3, 0] - u[n2, 0]) * inv_h + 1.0
        tx1 = (u[n3, 1] - u[n2, 1]) * inv_h
        ly0 = (u[n2, 0] - u[n0, 0]) * inv_h
        ly1 = (u[n2, 1] - u[n0, 1]) * inv_h + 1.0
        ry0 = (u[n3, 0] - u[n1, 0]) * inv_h
        ry1 = (u[n3, 1] - u[n1, 1]) * inv_h + 1.0
        for a in range(4):
            if a & 1:
                y0, y1, ylo, yhi = ry0, ry1, n1, n3
            else:
                y0, y1, ylo, yhi = ly0, ly1, n0, n2
            if a & 2:
                x0, x1, xlo, xhi = tx0, tx1, n2, n3
            else:
                x0, x1, xlo, xhi = bx0, bx1, n0, n1
            # F = [[x0, y0], [x1, y1]] (columns d/dx, d/dy)
            det = x0 * y1 - y0 * x1
            if det < best:
                best = det
            if not det > 0.0:
                total = np.inf
                continue
            wa = weight * omega[corner[e, a]]
            value, slope = _gamma(det, r, s)
            total += wa * value
            if want:
                dg = wa * slope * inv_h
                # cof F = [[y1, -x1], [-y0, x0]]: d det/d F[i, 0] along x, F[i, 1] along y
                gx0, gx1 = dg * y1, -dg * y0
                gy0, gy1 = -dg * x1, dg * x0
                grad[xhi, 0] += gx0
                grad[xhi, 1] += gx1
                grad[xlo, 0] -= gx0
                grad[xlo, 1] -= gx1
                grad[yhi, 0] += gy0
                grad[yhi, 1] += gy1
                grad[ylo, 0] -= gy0
                grad[ylo, 1] -= gy1
    return total, best


@njit(**_OPTS)
def corner_volume(u, corner, h, omega, weight, r, s, want, grad):
    """The volume term Gamma(det) = det^-s + s/r det^r - (r + s)/r of W at the cell corners.

    sum over owned cells e and their corners a of weight omega_a Gamma(det D Phi(x_a)), with
    ``omega`` the ghosted nodal material weight and ``weight`` the corner rule's weight (times
    the share of the volume term it carries).  Returns (sum, smallest det); the sum is inf
    if a corner folds (det <= 0).  With ``want``, adds the derivative to ``grad`` (nghost, d):
    d det / dF = cof F.  ``u`` (nghost, d) ghosted nodal displacement, ``h`` the cell width.

    At a corner of an axis-parallel Q1 cell, the derivative along axis k is the difference
    along the cell's edge in direction k from that corner: column k of D u is
    (u(corner with bit k set) - u(corner with bit k clear)) / h, d^2 differences per corner
    instead of the 2^d d^2 products of the basis gradients.  In 2D det D Phi of a bilinear
    map is affine on each cell, so positive corners mean no fold anywhere in the cell; in 3D
    the corners add to the Gauss points what the quadrature cannot see.
    """
    if u.shape[1] == 2:
        return _corner_volume_2d(u, corner, h, omega, weight, r, s, want, grad)
    return _corner_volume_3d(u, corner, h, omega, weight, r, s, want, grad)


@njit(**_OPTS)
def _corner_volume_3d(u, corner, h, omega, weight, r, s, want, grad):
    """corner_volume in 3D: the 12 edge differences of a cell once, then per corner a
    (bits x, y, z) its three edges: x-edge a >> 1, y-edge (a & 1) | ((a >> 2) << 1), z-edge
    a & 3 (edges numbered by the bits of their lower corner other than their own)."""
    ncell = corner.shape[0]
    inv_h = 1.0 / h
    total = 0.0
    best = np.inf
    E = np.empty((3, 4, 3))  # E[k, edge, i]: d u_i / d x_k along edge of direction k
    lo_of = np.empty((3, 4), dtype=np.int64)  # lower and upper corner of each edge
    hi_of = np.empty((3, 4), dtype=np.int64)
    for k in range(3):
        m = 0
        for a in range(8):
            if not (a >> k) & 1:
                lo_of[k, m] = a
                hi_of[k, m] = a | (1 << k)
                m += 1
    F = np.empty((3, 3))
    C = np.empty((3, 3))
    for e in range(ncell):
        for k in range(3):
            for m in range(4):
                nlo = corner[e, lo_of[k, m]]
                nhi = corner[e, hi_of[k, m]]
                for i in range(3):
                    E[k, m, i] = (u[nhi, i] - u[nlo, i]) * inv_h
        for a in range(8):
            ex = a >> 1
            ey = (a & 1) | ((a >> 2) << 1)
            ez = a & 3
            for i in range(3):
                F[i, 0] = E[0, ex, i]
                F[i, 1] = E[1, ey, i]
                F[i, 2] = E[2, ez, i]
                F[i, i] += 1.0
            C[0, 0] = F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]
            C[0, 1] = F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2]
            C[0, 2] = F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]
            C[1, 0] = F[2, 1] * F[0, 2] - F[2, 2] * F[0, 1]
            C[1, 1] = F[2, 2] * F[0, 0] - F[2, 0] * F[0, 2]
            C[1, 2] = F[2, 0] * F[0, 1] - F[2, 1] * F[0, 0]
            C[2, 0] = F[0, 1] * F[1, 2] - F[0, 2] * F[1, 1]
            C[2, 1] = F[0, 2] * F[1, 0] - F[0, 0] * F[1, 2]
            C[2, 2] = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
            det = F[0, 0] * C[0, 0] + F[0, 1] * C[0, 1] + F[0, 2] * C[0, 2]
            if det < best:
                best = det
            if not det > 0.0:
                total = np.inf
                continue
            wa = weight * omega[corner[e, a]]
            value, slope = _gamma(det, r, s)
            total += wa * value
            if want:
                dg = wa * slope * inv_h
                edges = (ex, ey, ez)
                for k in range(3):
                    nlo = corner[e, lo_of[k, edges[k]]]
                    nhi = corner[e, hi_of[k, edges[k]]]
                    for i in range(3):
                        gk = dg * C[i, k]
                        grad[nhi, i] += gk
                        grad[nlo, i] -= gk
    return total, best
