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


@njit(**_OPTS)
def stencil_apply(rows, diagonal, x, ghost_shape, start, owned_shape, y):
    """y[r] = diagonal[r] x[r] + sum_o rows[o, r] x[r + o] for the owned nodes r of a
    3^d-point operator (the centre entry of ``rows`` is not used).

    ``rows`` (3^d, owned nodes), nodes x fastest, offset o = sum_k (o_k + 1) 3^k; ``x`` the
    ghosted array (x fastest) of shape ``ghost_shape`` (gx, gy, gz); ``start`` the owned
    box's first node in it and ``owned_shape`` its size per axis (2D: gz = 1, oz = 1, and 9
    entries).  A neighbour outside the ghosted array lies outside the grid, where the row's
    entry is 0: it is skipped.  Line by line along x, each entry's loop contiguous in
    ``rows``, ``x`` and ``y`` (vectorised); y is accumulated in float64."""
    ns = rows.shape[0]
    gx, gy, gz = ghost_shape[0], ghost_shape[1], ghost_shape[2]
    ox, oy, oz = owned_shape[0], owned_shape[1], owned_shape[2]
    for k in range(oz):
        ck = start[2] + k
        for j in range(oy):
            cj = start[1] + j
            r0 = ox * (j + oy * k)
            base = start[0] + gx * (cj + gy * ck)
            line = y[r0:r0 + ox]  # slices: the loops below vectorise (twice as fast)
            xl = x[base:base + ox]
            dl = diagonal[r0:r0 + ox]
            for i in range(ox):
                line[i] = dl[i] * xl[i]
            for o in range(ns):
                dx, dy = o % 3 - 1, (o // 3) % 3 - 1
                dz = o // 9 - 1 if ns == 27 else 0
                if not (0 <= cj + dy < gy and 0 <= ck + dz < gz) or o == (ns - 1) // 2:
                    continue
                lo = 1 if start[0] + dx < 0 else 0
                hi = ox - 1 if start[0] + ox - 1 + dx > gx - 1 else ox
                shift = base + dx + gx * (dy + gy * dz)
                entry = rows[o, r0:r0 + ox]
                xs = x[shift + lo:shift + hi]
                for i in range(lo, hi):
                    line[i] += entry[i] * xs[i - lo]


@njit(**_OPTS)
def add_element_stencil(element, cell_row, corner_row, offset, stencil):
    """stencil[corner a of cell e, offset(a, b)] += element[a, b] for every cell (the
    layout of :func:`stencil_layout`)."""
    nc = corner_row.shape[0]
    for e in range(cell_row.shape[0]):
        for a in range(nc):
            row = cell_row[e] + corner_row[a]
            for b in range(nc):
                stencil[row, offset[a, b]] += element[a, b]


@njit(**_OPTS)
def element_quadratic(field, corner, element):
    """sum_e f_e^T element f_e over the cells (f_e a ghosted nodal field at the cell's
    corners): f^T A f of the operator A assembled from one constant element matrix."""
    ncell, nc = corner.shape
    total = 0.0
    for e in range(ncell):
        for a in range(nc):
            acc = 0.0
            for b in range(nc):
                acc += element[a, b] * field[corner[e, b]]
            total += field[corner[e, a]] * acc
    return total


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


# the pairs of corners (lower, upper) joined by the cell's 4 edges along each axis, corners
# numbered by their bits (x, y, z)
_EDGES = tuple(tuple((a, a | (1 << k)) for a in range(8) if not (a >> k) & 1) for k in range(3))


@njit(**_OPTS)
def _corner_volume_3d(u, corner, h, omega, weight, r, s, want, grad):
    """corner_volume in 3D, in rows over the 8 corners of a cell: column k of D Phi at corner
    a is the difference along the cell's edge of axis k through a.  The cell's gradient is
    summed per edge (both corners of an edge move its two nodes, with opposite signs) and
    added to ``grad`` once per node: 24 scattered additions per cell instead of 144.
    (numba compiles the rows to scalar code, measured: 180 ns per cell at 65^3 with the
    gradient, 112 without, against 253 and 125 per corner with 3 x 3 temporaries.)"""
    ncell = corner.shape[0]
    inv_h = 1.0 / h
    total = 0.0
    best = np.inf
    simple = r == 2.0 and s == 2.0
    U = np.empty((3, 8))
    F = np.empty((9, 8))  # F[3 i + k, a] = d Phi_i / d x_k at corner a
    C = np.empty((9, 8))  # its cofactors, d det / d F
    det = np.empty(8)
    dg = np.empty(8)
    L = np.empty((8, 3))
    for e in range(ncell):
        for a in range(8):
            c = corner[e, a]
            U[0, a] = u[c, 0]
            U[1, a] = u[c, 1]
            U[2, a] = u[c, 2]
        for i in range(3):
            x0 = (U[i, 1] - U[i, 0]) * inv_h  # the x-edges from corners 0, 2, 4, 6
            x1 = (U[i, 3] - U[i, 2]) * inv_h
            x2 = (U[i, 5] - U[i, 4]) * inv_h
            x3 = (U[i, 7] - U[i, 6]) * inv_h
            y0 = (U[i, 2] - U[i, 0]) * inv_h  # the y-edges from corners 0, 1, 4, 5
            y1 = (U[i, 3] - U[i, 1]) * inv_h
            y2 = (U[i, 6] - U[i, 4]) * inv_h
            y3 = (U[i, 7] - U[i, 5]) * inv_h
            z0 = (U[i, 4] - U[i, 0]) * inv_h  # the z-edges from corners 0, 1, 2, 3
            z1 = (U[i, 5] - U[i, 1]) * inv_h
            z2 = (U[i, 6] - U[i, 2]) * inv_h
            z3 = (U[i, 7] - U[i, 3]) * inv_h
            rx, ry, rz = 3 * i, 3 * i + 1, 3 * i + 2
            F[rx, 0], F[rx, 1], F[rx, 2], F[rx, 3] = x0, x0, x1, x1
            F[rx, 4], F[rx, 5], F[rx, 6], F[rx, 7] = x2, x2, x3, x3
            F[ry, 0], F[ry, 1], F[ry, 2], F[ry, 3] = y0, y1, y0, y1
            F[ry, 4], F[ry, 5], F[ry, 6], F[ry, 7] = y2, y3, y2, y3
            F[rz, 0], F[rz, 1], F[rz, 2], F[rz, 3] = z0, z1, z2, z3
            F[rz, 4], F[rz, 5], F[rz, 6], F[rz, 7] = z0, z1, z2, z3
        for a in range(8):
            F[0, a] += 1.0
            F[4, a] += 1.0
            F[8, a] += 1.0
            C[0, a] = F[4, a] * F[8, a] - F[5, a] * F[7, a]
            C[1, a] = F[5, a] * F[6, a] - F[3, a] * F[8, a]
            C[2, a] = F[3, a] * F[7, a] - F[4, a] * F[6, a]
            C[3, a] = F[7, a] * F[2, a] - F[8, a] * F[1, a]
            C[4, a] = F[8, a] * F[0, a] - F[6, a] * F[2, a]
            C[5, a] = F[6, a] * F[1, a] - F[7, a] * F[0, a]
            C[6, a] = F[1, a] * F[5, a] - F[2, a] * F[4, a]
            C[7, a] = F[2, a] * F[3, a] - F[0, a] * F[5, a]
            C[8, a] = F[0, a] * F[4, a] - F[1, a] * F[3, a]
            det[a] = F[0, a] * C[0, a] + F[1, a] * C[1, a] + F[2, a] * C[2, a]
        for a in range(8):  # in corner order, as the energy's sum has always been taken
            d = det[a]
            dg[a] = 0.0
            if d < best:
                best = d
            if not d > 0.0:
                total = np.inf
                continue
            wa = weight * omega[corner[e, a]]
            if simple:
                d2 = d * d
                inv2 = 1.0 / d2
                total += wa * (inv2 + d2 - 2.0)
                dg[a] = wa * 2.0 * (d - inv2 / d) * inv_h
            else:
                value, slope = _gamma(d, r, s)
                total += wa * value
                dg[a] = wa * slope * inv_h
        if not want:
            continue
        for a in range(8):
            for m in range(9):
                C[m, a] *= dg[a]
        L[:, :] = 0.0
        for k in range(3):
            for lo, hi in _EDGES[k]:
                for i in range(3):
                    g = C[3 * i + k, lo] + C[3 * i + k, hi]
                    L[hi, i] += g
                    L[lo, i] -= g
        for a in range(8):
            c = corner[e, a]
            grad[c, 0] += L[a, 0]
            grad[c, 1] += L[a, 1]
            grad[c, 2] += L[a, 2]
    return total, best


@njit(**_OPTS)
def _cell_min_det(u, corner, e, h, F):
    """The smallest det D Phi at the corners of cell e (2^d corners, numbered by their bits
    (x, y, z)), by the edge differences of :func:`corner_volume`; ``F``: 3 x 3 scratch."""
    d = u.shape[1]
    inv_h = 1.0 / h
    best = np.inf
    for a in range(corner.shape[1]):
        for k in range(d):
            lo = corner[e, a & ~(1 << k)]
            hi = corner[e, a | (1 << k)]
            for i in range(d):
                F[i, k] = (u[hi, i] - u[lo, i]) * inv_h + (1.0 if i == k else 0.0)
        if d == 2:
            det = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
        else:
            det = (F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1])
                   + F[0, 1] * (F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2])
                   + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]))
        if det != det:  # NaN: a fold, as corner_volume counts it
            return det
        if det < best:
            best = det
    return best


@njit(**_OPTS)
def fold_cells(u, corner, h, barrier, out):
    """Write into ``out`` the first owned cells (up to its length) with a corner at
    det D Phi <= barrier; returns how many were written."""
    F = np.empty((3, 3))  # once: an array made per cell would cost more than the cell
    count = 0
    for e in range(corner.shape[0]):
        if not _cell_min_det(u, corner, e, h, F) > barrier:
            out[count] = e
            count += 1
            if count == out.shape[0]:
                break
    return count


@njit(**_OPTS)
def lowest_det_of(u, corner, h, cells):
    """The smallest det D Phi at the corners of the given cells (inf for none)."""
    best = np.inf
    F = np.empty((3, 3))
    for e in cells:
        det = _cell_min_det(u, corner, e, h, F)
        if det != det:
            return det
        if det < best:
            best = det
    return best
