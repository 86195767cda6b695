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
    """y[r] = diagonal[r] x[r] + sum_o rows[line, o, i] x[r + o] for the owned nodes r (node
    i of its line along x) of a 3^d-point operator (the centre entry of ``rows`` is not used).

    ``rows`` (lines, 3^d, nodes per line), lines in the order (y, z) of the owned nodes, x
    fastest within a line, offset o = sum_k (o_k + 1) 3^k; ``x`` the
    ghosted array (x fastest) of shape ``ghost_shape`` (gx, gy, gz); ``start`` the owned
    box's first node in it and ``owned_shape`` its size per axis (2D: gz = 1, oz = 1, and 9
    entries).  A neighbour outside the ghosted array lies outside the grid, where the row's
    entry is 0: it is skipped.  Line by line along x, each entry's loop contiguous in
    ``rows``, ``x`` and ``y`` (vectorised); y is accumulated in float64."""
    ns = rows.shape[1]
    gx, gy, gz = ghost_shape[0], ghost_shape[1], ghost_shape[2]
    ox, oy, oz = owned_shape[0], owned_shape[1], owned_shape[2]
    for k in range(oz):
        ck = start[2] + k
        for j in range(oy):
            cj = start[1] + j
            li = j + oy * k
            r0 = ox * li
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
                entry = rows[li, o]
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


def point_element_matrices(wq: np.ndarray, N: np.ndarray, dN: np.ndarray) -> tuple:
    """Each Gauss point's part of the element mass and stiffness matrices,
    w_q N_qa N_qb and w_q dN_qa . dN_qb: (nq, 2^d, 2^d) each."""
    return (np.einsum("q,qa,qb->qab", wq, N, N), np.einsum("q,qak,qbk->qab", wq, dN, dN))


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
    wnn, wgg = point_element_matrices(wq, N, dN)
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
