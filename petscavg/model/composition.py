"""Composition v o Phi_i across ranks.

Phi_i(x_q) can land anywhere in Omega, on another rank's part of the grid.  Each rank gathers
v on the box of nodes its deformed quadrature points touch (a PETSc scatter from the
distributed vector into a local box), then interpolates locally.  For deformations of moderate
size the box is a neighbourhood of the rank's own block, so memory stays O(N / p); no rank ever
holds the whole field unless its points really cover Omega.  The scatter is rebuilt only when
the box must grow (with some padding), so line-search trials reuse it.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ..grid.level import Level


class BoxGather:
    """Gathers a distributed scalar field onto one box of nodes per rank.  Collective."""

    def __init__(self, level: Level):
        self.level = level
        self.lo = np.zeros(level.dim, dtype=np.int64)
        self.shape = np.zeros(level.dim, dtype=np.int64)
        self.scatter: PETSc.Scatter | None = None
        self.local: PETSc.Vec | None = None
        self.rebuilds = 0

    def _contains(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        if np.any(hi < lo):  # no point of this rank lands in Omega
            return self.scatter is not None
        return bool(np.all(lo >= self.lo) and np.all(hi < self.lo + self.shape))

    def box(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Make sure the box covers nodes lo..hi (inclusive).  Collective."""
        lo = np.asarray(lo, dtype=np.int64)
        hi = np.asarray(hi, dtype=np.int64)
        comm = self.level.comm.tompi4py()
        rebuild = comm.allreduce(not self._contains(lo, hi), op=MPI.LOR)
        if rebuild:
            self._rebuild(lo, hi)
        return self.lo, self.shape

    def _rebuild(self, lo: np.ndarray, hi: np.ndarray) -> None:
        n = self.level.n
        if np.any(hi < lo):
            new_lo, new_shape = np.zeros_like(lo), np.zeros_like(lo)
        else:
            pad = np.maximum(2, (hi - lo) // 8)
            new_lo = np.maximum(0, lo - pad)
            new_hi = np.minimum(n - 1, hi + pad)
            new_shape = new_hi - new_lo + 1
        self.destroy()
        idx = self.level.box_index(new_lo, new_shape).ravel().astype(PETSc.IntType)
        iset = PETSc.IS().createGeneral(idx, comm=PETSc.COMM_SELF)
        self.local = PETSc.Vec().createSeq(max(len(idx), 0), comm=PETSc.COMM_SELF)
        template = self.level.da.getGlobalVec()
        self.scatter = PETSc.Scatter().create(template, iset, self.local, None)
        self.level.da.restoreGlobalVec(template)
        iset.destroy()
        self.lo, self.shape = new_lo, new_shape
        self.rebuilds += 1

    def gather(self, vec: PETSc.Vec) -> np.ndarray:
        """Values of vec on the box (x fastest); at least one entry.  Collective."""
        assert self.scatter is not None and self.local is not None
        self.scatter.scatter(vec, self.local, PETSc.InsertMode.INSERT_VALUES,
                             PETSc.ScatterMode.FORWARD)
        arr = self.local.getArray(readonly=True)
        return arr.copy() if arr.size else np.zeros(1)

    def destroy(self) -> None:
        if self.scatter is not None:
            self.scatter.destroy()
        if self.local is not None:
            self.local.destroy()
        self.scatter = self.local = None
