"""The corner rule of the volume term and the fold tests, compiled with numba (no PETSc).

At a corner of an axis-parallel Q1 cell, the derivative along axis k is the difference along
the cell's edge in direction k from that corner: column k of D u is
(u(corner with bit k set) - u(corner with bit k clear)) / h, d^2 differences per corner
instead of the 2^d d^2 products of the basis gradients.  In 2D det D Phi of a bilinear map
is affine on each cell, so positive corners mean no fold anywhere in the cell; in 3D the
corners add to the Gauss points what the quadrature cannot see.

Names as in ``assembly.py``: ``corner`` (ncell, 2^d) flat ghosted index of each corner of
each cell, corners numbered by their bits (x, y, z); ``u`` (nghost, d) the ghosted nodal
displacement; ``h`` the cell width.

In 3D the cells are taken in runs: consecutive cells of the table that are neighbours
along x (a line of a level's cells, which the tables of ``grid.level.Level`` are, x
fastest), whose corner a lies at base + j + off[a] for the j-th cell of the run.  Along a
run every corner's det is one loop over the run's cells that the compiler vectorises;
the sums and the additions to the gradient then go cell by cell in the table's order, so
the numbers are those of a loop over the cells one by one, bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_OPTS = dict(cache=True, error_model="numpy")
RUN = 256  # cells per run at most (the scratch of a run: 120 doubles per cell)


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

    sum over cells e and their corners a of weight omega_a Gamma(det D Phi(x_a)), with
    ``omega`` the ghosted nodal material weight and ``weight`` the corner rule's weight (times
    the share of the volume term it carries).  Returns (sum, smallest det); the sum is inf
    if a corner folds (det <= 0).  With ``want``, adds the derivative to ``grad`` (nghost, d):
    d det / dF = cof F.
    """
    if u.shape[1] == 2:
        return _corner_volume_2d(u, corner, h, omega, weight, r, s, want, grad)
    return _corner_volume_3d(u, corner, h, omega, weight, r, s, want, grad)


@njit(**_OPTS)
def _offsets(corner):
    """off[a] = corner[e, a] - corner[e, 0], the same for every cell of a level's table."""
    off = np.zeros(corner.shape[1], dtype=np.int64)
    if corner.shape[0]:
        for a in range(corner.shape[1]):
            off[a] = corner[0, a] - corner[0, 0]
    return off


@njit(**_OPTS)
def _run_length(corner, e):
    """The number of cells from e on that follow each other along x (at most RUN)."""
    m = 1
    while (m < RUN and e + m < corner.shape[0]
           and corner[e + m, 0] == corner[e, 0] + m):
        m += 1
    return m


@njit(**_OPTS)
def _run_dets(u, base, m, off, inv_h, det, C, want):
    """det[a, j] = det D Phi at corner a of the run's cell j (cell j's corner 0 at node
    base + j), and with ``want`` its cofactors C[9 a + 3 i + k, j] = d det / d F_ik.

    F_ik at corner a is the difference along the edge of axis k through a; the products in
    the order of a 3 x 3 cofactor expansion along the first row."""
    for a in range(8):
        ax0, ax1 = off[a & 6], off[a | 1]  # the corners of the edges through a
        ay0, ay1 = off[a & 5], off[a | 2]
        az0, az1 = off[a & 3], off[a | 4]
        row = 9 * a
        for j in range(m):
            n = base + j
            f00 = (u[n + ax1, 0] - u[n + ax0, 0]) * inv_h + 1.0
            f01 = (u[n + ay1, 0] - u[n + ay0, 0]) * inv_h
            f02 = (u[n + az1, 0] - u[n + az0, 0]) * inv_h
            f10 = (u[n + ax1, 1] - u[n + ax0, 1]) * inv_h
            f11 = (u[n + ay1, 1] - u[n + ay0, 1]) * inv_h + 1.0
            f12 = (u[n + az1, 1] - u[n + az0, 1]) * inv_h
            f20 = (u[n + ax1, 2] - u[n + ax0, 2]) * inv_h
            f21 = (u[n + ay1, 2] - u[n + ay0, 2]) * inv_h
            f22 = (u[n + az1, 2] - u[n + az0, 2]) * inv_h + 1.0
            c0 = f11 * f22 - f12 * f21
            c1 = f12 * f20 - f10 * f22
            c2 = f10 * f21 - f11 * f20
            det[a, j] = f00 * c0 + f01 * c1 + f02 * c2
            if want:
                C[row, j] = c0
                C[row + 1, j] = c1
                C[row + 2, j] = c2
                C[row + 3, j] = f21 * f02 - f22 * f01
                C[row + 4, j] = f22 * f00 - f20 * f02
                C[row + 5, j] = f20 * f01 - f21 * f00
                C[row + 6, j] = f01 * f12 - f02 * f11
                C[row + 7, j] = f02 * f10 - f00 * f12
                C[row + 8, j] = f00 * f11 - f01 * f10


@njit(**_OPTS)
def _corner_volume_3d(u, corner, h, omega, weight, r, s, want, grad):
    """corner_volume in 3D by runs of cells (module docstring).  The cell's gradient is
    summed per corner over its 3 edges (both corners of an edge move its two nodes, with
    opposite signs), then added to ``grad`` along the run's 4 lines of nodes, each node
    taking its two cells of the run in cell order."""
    ncell = corner.shape[0]
    inv_h = 1.0 / h
    total = 0.0
    best = np.inf
    simple = r == 2.0 and s == 2.0
    off = _offsets(corner)
    det = np.empty((8, RUN))
    term = np.empty((8, RUN))
    dg = np.empty((8, RUN))
    C = np.empty((72, RUN) if want else (1, 1))
    L = np.empty((24, RUN) if want else (1, 1))
    e = 0
    while e < ncell:
        m = _run_length(corner, e)
        base = corner[e, 0]
        _run_dets(u, base, m, off, inv_h, det, C, want)
        for a in range(8):
            wrow = base + off[a]
            if simple:
                for j in range(m):
                    d = det[a, j]
                    d2 = d * d
                    inv2 = 1.0 / d2
                    wa = weight * omega[wrow + j]
                    term[a, j] = wa * (inv2 + d2 - 2.0)
                    dg[a, j] = wa * (2.0 * (d - inv2 / d)) * inv_h if d > 0.0 else 0.0
            else:
                for j in range(m):
                    d = det[a, j]
                    value, slope = _gamma(d, r, s)
                    wa = weight * omega[wrow + j]
                    term[a, j] = wa * value
                    dg[a, j] = wa * slope * inv_h if d > 0.0 else 0.0
        for j in range(m):  # in cell and corner order, as the energy's sum has always been
            for a in range(8):
                d = det[a, j]
                if d < best:
                    best = d
                if not d > 0.0:
                    total = np.inf
                    continue
                total += term[a, j]
        if want:
            # L[3 a + i] = sum over the 3 edges of corner a (axes k in order) of +-(the
            # cofactor column k of both ends times their dg): + at the edge's upper end
            for a in range(8):
                # the other end of corner a's edge along x, y, z, and the sign of a's end
                b0, b1, b2 = a ^ 1, a ^ 2, a ^ 4
                s0 = 1.0 if a & 1 else -1.0
                s1 = 1.0 if a & 2 else -1.0
                s2 = 1.0 if a & 4 else -1.0
                for i in range(3):
                    ra, r0, r1, r2 = 9 * a + 3 * i, 9 * b0 + 3 * i, 9 * b1 + 3 * i, 9 * b2 + 3 * i
                    for j in range(m):
                        da = dg[a, j]
                        # (an edge's two ends summed in the order lower + upper: the same sum)
                        g0 = C[ra, j] * da + C[r0, j] * dg[b0, j]
                        g1 = C[ra + 1, j] * da + C[r1 + 1, j] * dg[b1, j]
                        g2 = C[ra + 2, j] * da + C[r2 + 2, j] * dg[b2, j]
                        L[3 * a + i, j] = ((0.0 + s0 * g0) + s1 * g1) + s2 * g2
            # onto the nodes: node base + j + off[a] (a even) takes the run's cell j - 1
            # at corner a + 1 and then cell j at corner a, the order of a loop over the
            # cells, and nothing else from this run
            for a in range(0, 8, 2):
                row = base + off[a]
                for i in range(3):
                    la, lb = 3 * a + i, 3 * (a + 1) + i
                    grad[row, i] += L[la, 0]
                    for j in range(1, m):
                        grad[row + j, i] = (grad[row + j, i] + L[lb, j - 1]) + L[la, j]
                    grad[row + m, i] += L[lb, m - 1]
        e += m
    return total, best


@njit(**_OPTS)
def _cell_min_det(u, corner, e, h, F):
    """The smallest det D Phi at the corners of cell e (2^d corners, numbered by their bits
    (x, y, z)), by the edge differences of :func:`corner_volume`; ``F``: d x d scratch."""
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
    """Write into ``out`` the first cells of the table (up to its length) with a corner at
    det D Phi <= barrier (or NaN); returns how many were written."""
    count = 0
    if u.shape[1] == 2:
        F = np.empty((2, 2))  # once: an array made per cell would cost more than the cell
        for e in range(corner.shape[0]):
            if not _cell_min_det(u, corner, e, h, F) > barrier:
                out[count] = e
                count += 1
                if count == out.shape[0]:
                    break
        return count
    inv_h = 1.0 / h
    off = _offsets(corner)
    det = np.empty((8, RUN))
    C = np.empty((1, 1))
    e = 0
    while e < corner.shape[0]:
        m = _run_length(corner, e)
        _run_dets(u, corner[e, 0], m, off, inv_h, det, C, False)
        for j in range(m):
            for a in range(8):
                if not det[a, j] > barrier:
                    out[count] = e + j
                    count += 1
                    if count == out.shape[0]:
                        return count
                    break
        e += m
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
