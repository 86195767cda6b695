"""Galerkin coarse operators P^T A P of 3^d-point stencils on the nested Q1 grids, compiled
with numba (no PETSc).

The levels' grids are nested (a coarse node I is the fine node 2 I) and P is the Q1
prolongation, a tensor product of the 1D weights: a fine node f gets the value of its coarse
node f / 2 if f is even, the mean of (f - 1) / 2 and (f + 1) / 2 if it is odd (the
interpolation PETSc's DMDA builds between a grid and its refinement).  Two fine nodes at most
one apart have coarse parents at most one apart, so P^T A P is again a 3^d-point stencil:

    (P^T A P)_IJ = sum_{i, j} P_iI A_ij P_jJ.

It is linear in A, so a rank computes the coarse stencil of its own part of A (the stencil of
its owned cells, over their node box, ``Level.weighted_stencil``) over the coarse nodes its
box's nodes are interpolated from, and the ranks' parts are added where the coarse operator
is assembled (``Level.add_stencil``): the same operator as PETSc's parallel triple product
(MatPtAP) of the assembled fine matrix, without that matrix and without the product's
intermediate data (:func:`galerkin_stencil`: one pass per axis).  The next coarser level is
computed from this coarse part in the same way, so each rank goes down the hierarchy on its
own part.

Layout as in ``fem.py``: box nodes x fastest, offset index o = sum_k (o_k + 1) 3^k.  2D
boxes are given with a third axis of one node.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_OPTS = dict(cache=True, error_model="numpy")


def coarse_box(lo: np.ndarray, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The coarse node box [clo, clo + cshape) that the fine box [lo, lo + shape)'s nodes are
    interpolated from."""
    lo = np.asarray(lo, dtype=np.int64)
    hi = lo + np.asarray(shape, dtype=np.int64) - 1
    clo = lo // 2
    return clo, (hi + 1) // 2 - clo + 1


def galerkin_stencil(lo: np.ndarray, shape: np.ndarray, stencil: np.ndarray,
                     n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(clo, cshape, coarse stencil) of P^T A P for the part A of a fine operator given as
    the ``stencil`` (box nodes, 3^d) of the fine node box [lo, lo + shape) on a grid of
    ``n`` nodes per direction.  Entries that couple a node with one outside the grid are
    not used (they are 0 in an operator of the grid).

    P is a product of one 1D prolongation per axis, P = P_z P_y P_x (each acting along its
    axis alone), so P^T A P is computed one axis after the other: each pass coarsens the
    stencil along one axis (again a 3^d-point stencil, on the grid coarse along the axes
    done), at most 4 products per entry, about 2.2 on average; three passes take about 100
    products per fine node in 3D against 280 for the pairs of parents of all axes at once."""
    d = len(lo)
    pad = 3 - d
    box_lo = np.array(list(lo) + [0] * pad, dtype=np.int64)
    box_shape = np.array(list(shape) + [1] * pad, dtype=np.int64)
    values = np.ascontiguousarray(stencil, dtype=np.float64)
    for axis in range(d):
        clo, cshape = box_lo.copy(), box_shape.copy()  # coarse along this axis alone
        coarse_lo, coarse_shape = coarse_box(box_lo, box_shape)
        clo[axis], cshape[axis] = coarse_lo[axis], coarse_shape[axis]
        coarse = np.zeros((int(np.prod(cshape)), values.shape[1]))
        _coarsen_axis(box_lo, box_shape, values, n, axis, clo, cshape, coarse)
        box_lo, box_shape, values = clo, cshape, coarse
    return box_lo[:d], box_shape[:d], values


@njit(**_OPTS)
def _axis_table(lo, size, n, clo, axis):
    """For each fine node f = lo + k (k < size) along the axis and each offset o_k + 1 of
    a neighbour g = f + o_k: the number of pairs (I, J) of coarse parents of f and g,
    and for each pair I - clo, the change of the offset's index (J - I - o_k) 3^axis and
    the weight P_fI P_gJ (no pair where g lies outside the grid)."""
    stride = 1 if axis == 0 else (3 if axis == 1 else 9)
    count = np.zeros((size, 3), dtype=np.int64)
    rows = np.zeros((size, 3, 4), dtype=np.int64)
    shift = np.zeros((size, 3, 4), dtype=np.int64)
    weight = np.zeros((size, 3, 4))
    for k in range(size):
        f = lo + k
        nf = 1 if f % 2 == 0 else 2
        for ok in range(-1, 2):
            g = f + ok
            if g < 0 or g > n - 1:
                continue
            ng = 1 if g % 2 == 0 else 2
            c = 0
            for p in range(nf):
                parent = f // 2 + p
                for q in range(ng):
                    rows[k, ok + 1, c] = parent - clo
                    shift[k, ok + 1, c] = (g // 2 + q - parent - ok) * stride
                    weight[k, ok + 1, c] = (1.0 if nf == 1 else 0.5) * (1.0 if ng == 1 else 0.5)
                    c += 1
            count[k, ok + 1] = c
    return count, rows, shift, weight


@njit(**_OPTS)
def _coarsen_axis(lo, shape, stencil, n, axis, clo, cshape, out):
    """Add the stencil coarsened along ``axis`` (P_k^T A P_k) into ``out`` (the box [clo,
    clo + cshape), equal to [lo, lo + shape) along the other axes)."""
    ns = stencil.shape[1]
    stride = 1 if axis == 0 else (3 if axis == 1 else 9)
    count, rows, shift, weight = _axis_table(lo[axis], shape[axis], n, clo[axis], axis)
    step = 1 if axis == 0 else (cshape[0] if axis == 1 else cshape[0] * cshape[1])
    which = np.empty(ns, dtype=np.int64)  # o_k + 1 of each offset
    for o in range(ns):
        which[o] = (o // stride) % 3
    for kz in range(shape[2]):
        for ky in range(shape[1]):
            for kx in range(shape[0]):
                row = kx + shape[0] * (ky + shape[1] * kz)
                if axis == 0:
                    k, base = kx, cshape[0] * (ky + cshape[1] * kz)
                elif axis == 1:
                    k, base = ky, kx + cshape[0] * cshape[1] * kz
                else:
                    k, base = kz, kx + cshape[0] * ky
                for o in range(ns):
                    a = stencil[row, o]
                    w = which[o]
                    for p in range(count[k, w]):
                        out[base + rows[k, w, p] * step, o + shift[k, w, p]] += \
                            a * weight[k, w, p]
