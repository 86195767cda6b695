"""The natural grid numbering of a DMDA and the insertion of stencils by it.

A :class:`Grid` maps natural node indices (x, y, z) of a DMDA of 2^l + 1 nodes per direction to
PETSc's global numbering (the ranks' boxes one after the other) and adds 3^d-point stencils
over node boxes into matrices of that DMDA.  ``grid.level.Level`` is one (with everything
else a level of the hierarchy holds); the coarse grids of the V-cycles are bare ones: their
Galerkin operators are assembled from stencils (``kernels.galerkin``) with nothing more.
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc


def stencil_offsets(dim: int, radius: int = 1) -> np.ndarray:
    """The (2r + 1)^d neighbour offsets ((2r + 1)^d, d) of radius r; offset o has index
    sum_k (o_k + r) (2r + 1)^k."""
    width = 2 * radius + 1
    o = np.arange(width**dim)
    return np.stack([(o // width**k) % width - radius for k in range(dim)], axis=1)


class Grid:
    """The numbering of the DMDA ``da`` (not owned: nothing to destroy).  Not collective."""

    def __init__(self, da: PETSc.DMDA):
        self.da = da
        d = self.dim = da.getDim()
        self.n = da.getSizes()[0]
        # natural -> PETSc numbering: ownership boundaries per direction
        lxyz = da.getOwnershipRanges()
        self._bounds = [np.concatenate([[0], np.cumsum(lk)]) for lk in lxyz]
        self._procs = [len(lk) for lk in lxyz]
        # number of nodes per rank, rank = px + Px (py + Py pz)
        counts = np.ones([len(lk) for lk in lxyz][::-1], dtype=np.int64)
        for k, lk in enumerate(lxyz):
            shape = [1] * d
            shape[d - 1 - k] = len(lk)
            counts = counts * np.asarray(lk, dtype=np.int64).reshape(shape)
        self._rank_offset = np.concatenate([[0], np.cumsum(counts.ravel())])

    def petsc_index(self, idx: np.ndarray) -> np.ndarray:
        """PETSc global index of nodes given by natural indices idx (m, d), x, y, z order."""
        idx = np.asarray(idx, dtype=np.int64)
        rank = np.zeros(idx.shape[0], dtype=np.int64)
        local = np.zeros(idx.shape[0], dtype=np.int64)
        stride_rank = 1
        stride_local = np.ones(idx.shape[0], dtype=np.int64)
        for k in range(self.dim):
            b = self._bounds[k]
            p = np.searchsorted(b, idx[:, k], side="right") - 1
            local += (idx[:, k] - b[p]) * stride_local
            stride_local = stride_local * (b[p + 1] - b[p])
            rank += p * stride_rank
            stride_rank *= self._procs[k]
        return self._rank_offset[rank] + local

    def box_index(self, lo: np.ndarray, shape: np.ndarray) -> np.ndarray:
        """PETSc global indices of the box [lo, lo + shape) as an array in C order
        ((z,) y, x); nodes outside the grid get -1.  Vectorised per axis (O(box) work)."""
        d = self.dim
        ranks = np.zeros((1,) * d, dtype=np.int64)
        local = np.zeros((1,) * d, dtype=np.int64)
        stride = np.ones((1,) * d, dtype=np.int64)
        valid = np.ones((1,) * d, dtype=bool)
        rank_stride = 1
        for k in range(d):
            i = np.arange(lo[k], lo[k] + shape[k], dtype=np.int64)
            ok = (i >= 0) & (i < self.n)
            ic = np.clip(i, 0, self.n - 1)
            b = self._bounds[k]
            p = np.searchsorted(b, ic, side="right") - 1
            view = [1] * d
            view[d - 1 - k] = len(i)  # axis k is array axis d-1-k
            local = local + ((ic - b[p]) * 1).reshape(view) * stride
            stride = stride * (b[p + 1] - b[p]).reshape(view)
            ranks = ranks + (p * rank_stride).reshape(view)
            rank_stride *= self._procs[k]
            valid = valid & ok.reshape(view)
        index = self._rank_offset[ranks] + local
        return np.where(valid, index, -1)

    def box_nodes(self, lo: np.ndarray, shape: np.ndarray) -> np.ndarray:
        """Natural indices (m, d) of the nodes of the box [lo, lo + shape), x fastest."""
        axes = [np.arange(lo[k], lo[k] + shape[k]) for k in range(self.dim)]
        grids = np.meshgrid(*axes[::-1], indexing="ij")[::-1]
        return np.stack([g.ravel() for g in grids], axis=1)

    # -----------------------------------------------------------------------------------------
    # assembly of 3^d-stencil contributions

    def _stencil_columns(self, lo: np.ndarray, shape: np.ndarray, radius: int = 1) -> tuple:
        """Global indices of the box [lo, lo + shape) (rows, flat) and of each row's
        neighbours within ``radius`` (rows, (2 radius + 1)^d), -1 outside the grid."""
        lo = np.asarray(lo, dtype=np.int64)
        shape = np.asarray(shape, dtype=np.int64)
        d, r = self.dim, radius
        ext = self.box_index(lo - r, shape + 2 * r)  # the box and its neighbours
        inner = tuple(slice(r, r + shape[k]) for k in reversed(range(d)))
        rows = ext[inner].ravel()
        offs = stencil_offsets(d, r)
        cols = np.empty((rows.size, offs.shape[0]), dtype=np.int64)
        for o, off in enumerate(offs):
            sl = tuple(slice(r + off[k], r + off[k] + shape[k]) for k in reversed(range(d)))
            cols[:, o] = ext[sl].ravel()
        return rows, cols

    STENCIL_SLAB_NODES = 1 << 15  # box nodes per call of setValuesIJV in add_stencil

    def add_stencil(self, mat: PETSc.Mat, lo: np.ndarray, shape: np.ndarray,
                    stencil: np.ndarray, dof: int = 1, block: tuple | None = None,
                    radius: int = 1) -> None:
        """Add stencil contributions of the box [lo, lo + shape) into ``mat`` (ADD_VALUES).

        stencil[row, o] couples box node ``row`` with its neighbour at offset o.  With dof > 1
        the same scalar coupling is added to every component (block-diagonal operator), or
        with ``block`` = (k, l) only to component k of the rows and l of the columns.
        The box goes in by slabs of layers along its last axis of about
        ``STENCIL_SLAB_NODES`` nodes: the index arrays of one call take several times the
        stencil's own memory (0.8 kB per node in 3D), which over a whole box would be a
        run's peak.  Not collective (assembly is left to the caller).
        """
        lo = np.asarray(lo, dtype=np.int64)
        shape = np.asarray(shape, dtype=np.int64)
        stencil = np.asarray(stencil, dtype=float)
        per_layer = int(np.prod(shape[:-1]))
        step = max(1, self.STENCIL_SLAB_NODES // max(per_layer, 1))
        for first in range(0, int(shape[-1]), step):
            last = min(first + step, int(shape[-1]))
            slo, sshape = lo.copy(), shape.copy()
            slo[-1] += first
            sshape[-1] = last - first
            rows, cols = self._stencil_columns(slo, sshape, radius)
            m, ns = cols.shape
            indptr = np.arange(0, m * ns + 1, ns, dtype=PETSc.IntType)
            vals = np.ascontiguousarray(stencil[first * per_layer:last * per_layer]).ravel()
            for k, c in ([block] if block is not None else [(c, c) for c in range(dof)]):
                r = (rows * dof + k).astype(PETSc.IntType)
                cc = np.where(cols >= 0, cols * dof + c, -1).astype(PETSc.IntType)
                mat.setValuesIJV(indptr, cc.ravel(), vals, addv=PETSc.InsertMode.ADD_VALUES,
                                 rowmap=r)

    def add_coupled_stencil(self, mat: PETSc.Mat, lo: np.ndarray, shape: np.ndarray,
                            stencil: np.ndarray) -> None:
        """Add a coupled stencil (box nodes, 3^d, d, d) into the dof-d ``mat``:
        stencil[row, o, k, l] couples component k of box node ``row`` with component l of
        its neighbour at offset o.  Not collective (assembly is left to the caller)."""
        d = self.dim
        rows, cols = self._stencil_columns(lo, shape)
        m, ns = cols.shape
        r = (rows[:, None] * d + np.arange(d)).ravel()
        cc = np.where(cols[:, :, None] >= 0, cols[:, :, None] * d + np.arange(d), -1)
        cc = np.broadcast_to(cc[:, None], (m, d, ns, d))  # row (node, k): columns (o, l)
        vals = np.ascontiguousarray(np.asarray(stencil, dtype=float).transpose(0, 2, 1, 3))
        indptr = np.arange(0, m * d * ns * d + 1, ns * d, dtype=PETSc.IntType)
        mat.setValuesIJV(indptr, cc.astype(PETSc.IntType).ravel(), vals.ravel(),
                         addv=PETSc.InsertMode.ADD_VALUES, rowmap=r.astype(PETSc.IntType))
