"""Grid levels: DMDA structured grids on Omega = [0, 1]^d with 2^l + 1 nodes per direction.

A :class:`Level` owns the DMDAs of one level (dof 1 for phase fields, dof d for displacements,
box stencil of width 1, same parallel layout), the Q1/Gauss quadrature on the cells this rank
owns (a cell belongs to the rank that owns its lowest corner), the Q1 mass and stiffness
matrices, and (as a ``numbering.Grid``) the map from natural grid indices to PETSc's global
numbering.  The hierarchy is
built by DMDA refinement, so that ``createInterpolation`` between neighbouring levels is the
exact Q1 prolongation.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from petsc4py import PETSc

from ..kernels.fem import add_element_stencil, stencil_layout, weighted_stencil
from ..kernels.quadrature import corners, gauss_rule, q1_basis, reference_matrices
from .numbering import Grid


class Level(Grid):
    """One grid level; it owns ``da`` (given) and everything it builds on it
    (:meth:`destroy`).  Collective on creation (``comm`` of the DMDA)."""

    def __init__(self, da: PETSc.DMDA, level: int):
        super().__init__(da)
        self.comm = da.getComm()
        self.level = level
        self.h = 1.0 / 2**level
        sizes = da.getSizes()
        if any(s != 2**level + 1 for s in sizes):  # Grid took n from the first axis
            raise ValueError(f"DMDA sizes {sizes} do not match level {level}")
        self.dav = da.duplicate(dof=self.dim)
        d = self.dim
        self.ranges = da.getRanges()  # owned nodes per direction, x, y, z order
        self.ghost_ranges = da.getGhostRanges()
        self.owned_shape = tuple(e - s for s, e in self.ranges)  # x, y, z order
        self.ghost_shape = tuple(e - s for s, e in self.ghost_ranges)
        self.num_ghost = int(np.prod(self.ghost_shape))

        # owned cells and their corners (flat index into the ghosted local array, x fastest)
        cell_ranges = [(s, min(e, self.n - 1)) for s, e in self.ranges]
        axes = [np.arange(s, e) for s, e in cell_ranges]
        grids = np.meshgrid(*axes[::-1], indexing="ij")[::-1]  # C order (z, y, x) of cells
        cell_idx = np.stack([g.ravel() for g in grids], axis=1)  # (ncell, d) x, y, z
        self.cell_index = cell_idx
        self.num_cells = cell_idx.shape[0]
        self.cell_shape = tuple(e - s for s, e in cell_ranges)  # x, y, z order
        # the first node of the cells' box within the ghosted array (x, y, z)
        self.cell_start = tuple(s - g for (s, _), (g, _) in zip(self.ranges, self.ghost_ranges))
        cs = corners(d)
        gs = np.array([s for s, _ in self.ghost_ranges])
        gstride = np.cumprod([1] + list(self.ghost_shape[:-1]))
        # each cell's lowest corner plus the corners' fixed offsets (no (ncell, nc, d)
        # temporaries: at 65^3 they raised the level's set-up to 5 times the table's size)
        lowest = ((cell_idx - gs) * gstride).sum(axis=1)
        self.corner = np.ascontiguousarray(lowest[:, None] + (cs * gstride).sum(axis=1),
                                           dtype=np.int64)
        self.x0 = cell_idx.astype(float) * self.h

        # quadrature on the unit cell, scaled to cells of width h
        xq, wq = gauss_rule(d)
        N, dN = q1_basis(xq)
        self.xq = xq * self.h
        self.wq = wq * self.h**d
        self.N = np.ascontiguousarray(N)
        self.dN = np.ascontiguousarray(dN / self.h)

        self._mass: Optional[PETSc.Mat] = None
        self._stiffness: Optional[PETSc.Mat] = None
        self._scratch: Optional[PETSc.Mat] = None
        self._interpolations: dict = {}  # dof -> (coarse DMDAs, interpolations)

    def cell_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The node box [lo, lo + shape) that holds every corner of the owned cells."""
        return np.array([s for s, _ in self.ranges]), np.array(self.cell_shape) + 1

    def cell_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The first and last node (inclusive) of :meth:`cell_box`."""
        lo, shape = self.cell_box()
        return lo, lo + shape - 1

    def owned_box(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([s for s, _ in self.ranges])
        return lo, np.array(self.owned_shape)

    def node_coordinates(self) -> np.ndarray:
        """Coordinates (m, d) of the owned nodes in the order of the global vector's array."""
        lo, shape = self.owned_box()
        return self.box_nodes(lo, shape) * self.h

    def owned_rows(self, lo: np.ndarray, shape: np.ndarray, stencil: np.ndarray,
                   out: np.ndarray) -> np.ndarray:
        """The rows of the owned nodes of the scalar operator whose owned cells' part is the
        ``stencil`` (box nodes, 3^d) of the node box [lo, lo + shape) (:meth:`cell_box`):
        each entry's contributions of every rank added (the box's upper layer belongs
        partly to the next ranks), one entry at a time through a scalar local-to-global sum,
        into ``out`` (lines, 3^d, nodes per line: the owned nodes in the order of the global
        vector's array, x fastest, one line of x after the other, each line's entries one
        after the other; its dtype rounds them).  Returns each row's sum of the entries
        before rounding (float64, in the order of the global vector's array).  Collective."""
        d = self.dim
        gs = np.array([s for s, _ in self.ghost_ranges])
        inner = tuple(slice(lo[k] - gs[k], lo[k] - gs[k] + shape[k]) for k in reversed(range(d)))
        box = stencil.reshape(tuple(int(n) for n in shape[::-1]) + (stencil.shape[1],))
        loc, glob = self.da.createLocalVec(), self.da.createGlobalVec()
        sums = np.zeros(glob.getLocalSize())
        loc.set(0.0)  # outside the box it stays 0; the box is overwritten entry by entry
        for o in range(stencil.shape[1]):
            with loc as arr:
                arr.reshape(self.ghost_shape[::-1])[inner] = box[..., o]
            glob.set(0.0)
            self.da.localToGlobal(loc, glob, addv=PETSc.InsertMode.ADD_VALUES)
            entry = glob.getArray(readonly=True)
            sums += entry
            out[:, o, :] = entry.reshape(out.shape[0], out.shape[2])
        loc.destroy()
        glob.destroy()
        return sums

    def add_weighted(self, mat: PETSc.Mat, mass_weight, stiff_weight, dof: int = 1,
                     block: tuple | None = None) -> None:
        """Add M[m] + K[s] (``kernels.fem.weighted_stencil``: the weights m, s at the Gauss
        points of the owned cells, arrays or scalars) into ``mat``: the scalar operator, or
        with dof > 1 the same on every component or on the ``block`` (k, l) only
        (:meth:`add_stencil`).  Not collective (assembly is left to the caller)."""
        lo, shape, stencil = self.weighted_stencil(mass_weight, stiff_weight)
        self.add_stencil(mat, lo, shape, stencil, dof=dof, block=block)

    def weighted_stencil(self, mass_weight, stiff_weight) -> tuple:
        """(lo, shape, stencil) of M[m] + K[s] over the owned cells (:meth:`add_weighted`)."""
        lo, shape = self.cell_box()
        return lo, shape, weighted_stencil(mass_weight, stiff_weight, self.wq, self.N, self.dN,
                                           self.cell_index, lo, shape)

    def scratch_matrix(self) -> PETSc.Mat:
        """One assembled scalar 3^d-point matrix of the level for transient use, made on
        first use and shared: the phase-field system where its preconditioner needs the
        entries (``LevelProblem.create_vsystem``; by default the system is held as rows,
        ``stencil.StencilOperator``, and this matrix is never made).  Whoever fills it must
        not expect its values to stay.  Collective then."""
        if self._scratch is None:
            self._scratch = self.da.createMat()
            self._scratch.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        return self._scratch

    def is_scratch(self, mat: PETSc.Mat) -> bool:
        return self._scratch is not None and mat.handle == self._scratch.handle

    def weighted_operator(self, mass_weight, stiff_weight, dof: int = 1) -> PETSc.Mat:
        """The assembled M[m] + K[s] (:meth:`add_weighted`), on every component when
        dof > 1: one matrix, where a sum of assembled matrices (MatAXPY) would hold two or
        three of them at once.  Collective."""
        mat = (self.da if dof == 1 else self.dav).createMat()
        self.add_weighted(mat, mass_weight, stiff_weight, dof=dof)
        mat.assemble()
        return mat

    def _element_stencil(self, element: np.ndarray) -> tuple:
        """Stencil of a constant element matrix summed over the owned cells."""
        lo, shape = self.cell_box()
        stencil = np.zeros((int(np.prod(shape)), 3**self.dim))
        self.add_element_stencil(element, lo, shape, stencil)
        return lo, shape, stencil

    def add_element_stencil(self, element: np.ndarray, lo: np.ndarray, shape: np.ndarray,
                            stencil: np.ndarray) -> None:
        """Add a constant element matrix of every owned cell into the ``stencil`` (box
        nodes, 3^d) of a node box [lo, lo + shape) that holds the owned cells."""
        add_element_stencil(np.ascontiguousarray(element, dtype=float),
                            *stencil_layout(self.cell_index, lo, shape), stencil)

    def _assemble_constant(self, element: np.ndarray, dof: int = 1) -> PETSc.Mat:
        dm = self.da if dof == 1 else self.dav
        mat = dm.createMat()
        mat.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        lo, shape, stencil = self._element_stencil(element)
        self.add_stencil(mat, lo, shape, stencil, dof=dof)
        mat.assemble()
        return mat

    def mass_times_one(self) -> PETSc.Vec:
        """M 1, the integrals of the basis functions, as a new global vector (without
        assembling M).  Collective."""
        m, _ = reference_matrices(self.dim)
        return self._row_sums(*self._element_stencil(m * self.h**self.dim))

    def weighted_load(self, weight) -> PETSc.Vec:
        """M[w] 1, the load vector int w phi_a (w at the Gauss points of the owned cells, an
        array or a scalar), as a new global vector.  Collective."""
        lo, shape = self.cell_box()
        return self._row_sums(lo, shape, weighted_stencil(
            weight, 0.0, self.wq, self.N, self.dN, self.cell_index, lo, shape))

    def _row_sums(self, lo: np.ndarray, shape: np.ndarray, stencil: np.ndarray) -> PETSc.Vec:
        """The operator of a box's stencil applied to 1, as a new global vector (the rows'
        sums, added across the ranks).  Collective."""
        vec = self.da.createGlobalVec()
        vec.setValues(self.box_index(lo, shape).ravel().astype(PETSc.IntType),
                      stencil.sum(axis=1), addv=PETSc.InsertMode.ADD_VALUES)
        vec.assemble()
        return vec

    def mass(self) -> PETSc.Mat:
        """Q1 mass matrix M[1] (scalar).  Collective."""
        if self._mass is None:
            m, _ = reference_matrices(self.dim)
            self._mass = self._assemble_constant(m * self.h**self.dim)
        return self._mass

    def stiffness(self) -> PETSc.Mat:
        """Q1 stiffness matrix L[1] (scalar).  Collective."""
        if self._stiffness is None:
            _, k = reference_matrices(self.dim)
            self._stiffness = self._assemble_constant(k * self.h ** (self.dim - 2))
        return self._stiffness

    # -----------------------------------------------------------------------------------------
    # fields

    def ghosted(self, vec: PETSc.Vec, dof: int = 1) -> np.ndarray:
        """Ghosted local copy of a global vector: (n_ghost,) or (n_ghost, d).  Collective."""
        dm = self.da if dof == 1 else self.dav
        loc = dm.getLocalVec()
        dm.globalToLocal(vec, loc)
        arr = loc.getArray(readonly=True).copy()
        dm.restoreLocalVec(loc)
        return arr if dof == 1 else arr.reshape(-1, dof)

    def interpolations(self, levels: int, dof: int = 1) -> list:
        """The interpolations of a multigrid hierarchy of ``levels`` levels below this one,
        coarsest first: P_k from DMDA coarsening ``k`` to ``k + 1``, as PCMG builds them from
        the DM.  Built once per level and dof and shared by every multigrid on it (a PCMG
        given the DM builds its own: about 60 bytes per node and V-cycle in 3D, measured).
        A longer hierarchy asked for later replaces the cache; the V-cycles that hold the
        old matrices keep them.  Collective."""
        dms, mats = self._interpolations.get(dof, ([], []))
        if len(mats) < levels - 1:
            for obj in dms + mats:
                obj.destroy()
            dms = [self.da if dof == 1 else self.dav]
            for _ in range(levels - 1):
                dms.insert(0, dms[0].coarsen())
            mats = [dms[k].createInterpolation(dms[k + 1])[0] for k in range(levels - 1)]
            dms = dms[:-1]  # the level's own DMDA is not the cache's to destroy
            self._interpolations[dof] = (dms, mats)
        return mats[len(mats) - (levels - 1):]

    def coarse_grids(self, levels: int) -> list[Grid]:
        """The numberings of the DMDAs of :meth:`interpolations` (``levels`` levels, dof 1)
        below this level, coarsest first: where the V-cycles' Galerkin operators computed
        from stencils (``kernels.galerkin``) are assembled.  Collective on first use."""
        if levels <= 1:
            return []
        self.interpolations(levels, 1)
        dms, _ = self._interpolations[1]
        return [Grid(dm) for dm in dms[len(dms) - (levels - 1):]]

    def destroy(self) -> None:
        """Destroy the level's DMDAs and matrices (the level owns its DMDAs).  Collective."""
        for dms, mats in self._interpolations.values():
            for obj in dms + mats:
                obj.destroy()
        self._interpolations = {}
        for obj in (self._mass, self._stiffness, self._scratch, self.dav, self.da):
            if obj is not None:
                obj.destroy()
        self._mass = self._stiffness = self._scratch = self.dav = self.da = None


def create_hierarchy(comm, dim: int, coarse: int, fine: int) -> list[Level]:
    """Levels coarse..fine by DMDA refinement (2^l + 1 -> 2^(l+1) + 1 nodes).  Collective."""
    n = 2**coarse + 1
    da = PETSc.DMDA().create(dim=dim, sizes=(n,) * dim, dof=1, stencil_width=1,
                             stencil_type=PETSc.DMDA.StencilType.BOX, comm=comm)
    da.setUniformCoordinates(0.0, 1.0, 0.0, 1.0, 0.0, 1.0)
    levels = [Level(da, coarse)]
    for lev in range(coarse + 1, fine + 1):
        fda = levels[-1].da.refine()
        levels.append(Level(fda, lev))
    return levels
