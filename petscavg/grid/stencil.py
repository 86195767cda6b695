"""A scalar 3^d-point operator of a level held as the rows of its owned nodes, not as a
matrix.

An assembled 27-point AIJ matrix takes about 330 bytes per node in 3D (values, column indices
and PETSc's row data); the rows here take 116: the off-diagonal entries in single precision
(27 x 4 bytes per node, the centre unused) and the diagonal in double
precision, computed so that each row keeps its exact sum (the diagonal is the row's sum less
its rounded off-diagonal entries).  So the operator is exact on constants: the stiffness part
of M[m] + K[s] has zero row sums, and rounding its entries alone would change A 1 = M 1 by
about 1e-7 s h^(d-1) per row against m h^d, which for the smooth modes of a fine grid
(h = 1/512, s / m = 1e8 in the models) is not small.  With the row sums kept, the error on a
smooth u of wavelength L is the rounded entries times the differences of u, 1e-7 L / h
relative to K u.  The entries are stored line by line along x, each line's 3^d entries one
after the other (``rows[line, offset, node of the line]``): the compiled loop that applies
them (``kernels.fem.stencil_apply``, after a ghost update of x) then reads the rows as one
stream instead of 3^d (measured at 65^3 on one rank: 15 ns per node against 28 when they
were stored entry by entry over all nodes; 18 against 19 at 129^3, where the lines are
longer); as a MATPYTHON it has ``mult`` and ``getDiagonal`` (the V-cycles' Jacobi
smoothers), and each ``set_rows`` raises the matrix's state so that the preconditioners
built on it are set up again.

The phase-field system is one in double precision (``dtype=float``, 216 bytes per node in 3D
against 330), held only during a v-step (:meth:`StencilOperator.release`): its rows come
from a stencil over any box by one scatter (:meth:`StencilOperator.box_rows`; the targets of
a rank's deformed cells reach beyond its ghosts) and are laid out in lines
(:meth:`StencilOperator.set_node_rows`); its boundary rows and columns are eliminated by
:meth:`StencilOperator.eliminate_boundary` as MatZeroRowsColumns does.
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from ..kernels.fem import stencil_apply
from .level import Level
from .numbering import stencil_offsets


class StencilOperator:
    """y = A x for a scalar operator of ``level`` given by :meth:`set_rows`.  Collective."""

    def __init__(self, level: Level, dtype=np.float32):
        self.level = level
        d = level.dim
        self._centre = (3**d - 1) // 2
        gs = [s for s, _ in level.ghost_ranges]
        self._start = np.array([s - g for (s, _), g in zip(level.ranges, gs)] + [0] * (3 - d),
                               dtype=np.int64)
        self._ghost = np.array(list(level.ghost_shape) + [1] * (3 - d), dtype=np.int64)
        self._owned = np.array(list(level.owned_shape) + [1] * (3 - d), dtype=np.int64)
        self._x = level.da.createLocalVec()
        self.diagonal = level.da.createGlobalVec()
        self._lines = (int(np.prod(self._owned[1:])), 3**d, int(self._owned[0]))
        n = self.diagonal.getLocalSize()
        self.rows = np.zeros(self._lines, dtype=dtype)
        self.mat = PETSc.Mat().createPython(((n, None), (n, None)), _Context(self),
                                            comm=level.comm)
        self.mat.setUp()

    def set_rows(self, lo: np.ndarray, shape: np.ndarray, stencil: np.ndarray) -> None:
        """The operator whose owned cells' part is the ``stencil`` of the node box [lo, lo +
        shape) (``Level.weighted_stencil``).  Collective."""
        sums = self.level.owned_rows(lo, shape, stencil, self.rows)  # in place: no copy
        self.rows[:, self._centre] = 0.0
        self.diagonal.setArray(sums - self.rows.sum(axis=1, dtype=np.float64).ravel())
        self.mat.assemble()  # a new state: the PCs on it are set up again

    def box_rows(self, index: np.ndarray, stencil: np.ndarray) -> np.ndarray:
        """The rows (owned nodes, 3^d) of the operator whose rank's part is the ``stencil``
        (box nodes, 3^d) of any node box, given by its nodes' global ``index``
        (``Level.box_index``, flat; -1 outside the grid), also one that reaches beyond the
        ghosts (the v-system's: the targets Phi_i(x_q) of a rank's cells lie anywhere): the
        ranks' parts added by one scatter of the box's rows (block size 3^d) onto their
        owners; for :meth:`set_node_rows`.  Collective."""
        lev = self.level
        ns = self.rows.shape[1]
        inside = np.flatnonzero(index >= 0)
        nodes = self.diagonal.getLocalSize()
        owned = np.zeros((nodes, ns))
        source = PETSc.Vec().createWithArray(np.ascontiguousarray(stencil, dtype=float).ravel(),
                                             bsize=ns, comm=PETSc.COMM_SELF)
        target = PETSc.Vec().createWithArray(owned.ravel(), size=(nodes * ns, PETSc.DECIDE),
                                             bsize=ns, comm=lev.comm)
        sources = PETSc.IS().createBlock(ns, inside.astype(PETSc.IntType), comm=PETSc.COMM_SELF)
        targets = PETSc.IS().createBlock(ns, index[inside].astype(PETSc.IntType),
                                         comm=PETSc.COMM_SELF)
        del inside
        scatter = PETSc.Scatter().create(source, sources, target, targets)
        scatter.scatter(source, target, addv=PETSc.InsertMode.ADD_VALUES,
                        mode=PETSc.Scatter.Mode.FORWARD)
        for obj in (scatter, sources, targets, source, target):
            obj.destroy()
        return owned

    def set_node_rows(self, owned: np.ndarray) -> None:
        """The operator of the rows (owned nodes, 3^d) of :meth:`box_rows`, copied into its
        lines (the caller lets go of ``owned``: with the box's stencil freed before, the
        v-step holds two copies of the rows at most; in lines their apply is a third faster
        than node after node, measured at 65^3), the diagonal the centre entries as they are
        (no rounding unless the rows are of single precision).  Collective (the state)."""
        self.diagonal.setArray(owned[:, self._centre])
        lines, ns, nx = self._lines
        if self.rows.shape != self._lines:  # let go of by release()
            self.rows = np.empty(self._lines, dtype=self.rows.dtype)
        self.rows[...] = owned.reshape(lines, nx, ns).transpose(0, 2, 1)
        self.rows[:, self._centre] = 0.0
        self.mat.assemble()

    def release(self) -> None:
        """Let go of the rows until the next :meth:`set_node_rows` (the v-system's between
        v-steps: 216 bytes per node in 3D).  Not collective."""
        self.rows = np.zeros((0,) + self._lines[1:], dtype=self.rows.dtype)

    def eliminate_boundary(self, b: PETSc.Vec, value: float = 1.0) -> None:
        """Impose ``value`` on the grid's boundary nodes as ``MatZeroRowsColumns`` does
        (diagonal 1): each other row's entries towards them moved to ``b``, their rows and
        columns 0, their diagonal 1 and their b the value.  Collective (the state)."""
        lev = self.level
        d = lev.dim
        n = lev.n
        lines, ns, nx = self._lines
        owned = [np.arange(s, e) for s, e in lev.ranges]
        axes = [owned[k].reshape([-1 if j == k else 1 for j in reversed(range(d))])
                for k in range(d)]  # (z, y, x) broadcasting, x last

        def on_boundary(shift):
            mask = np.zeros(tuple(len(a) for a in reversed(owned)), dtype=bool)
            for k in range(d):
                c = axes[k] + shift[k]
                mask |= (c == 0) | (c == n - 1)
            return mask.reshape(lines, nx)

        row = on_boundary([0] * d)
        with b as rhs:
            rhs = rhs.reshape(lines, nx)
            for o, offset in enumerate(stencil_offsets(d)):
                if o == self._centre:
                    continue
                towards = on_boundary(offset) & ~row
                entry = self.rows[:, o]
                rhs[towards] -= value * entry[towards]
                entry[towards | row] = 0.0
            rhs[row] = value
        with self.diagonal as diag:
            diag.reshape(lines, nx)[row] = 1.0
        self.mat.assemble()

    def assembled(self) -> PETSc.Mat:
        """The operator as an assembled matrix of the level (for tests and preconditioners
        that need the entries).  Collective."""
        lev = self.level
        lo, shape = lev.owned_box()
        ns = self.rows.shape[1]
        stencil = self.rows.transpose(0, 2, 1).reshape(-1, ns).astype(float)
        stencil[:, self._centre] = self.diagonal.getArray(readonly=True)
        mat = lev.da.createMat()
        lev.add_stencil(mat, lo, shape, stencil)
        mat.assemble()
        return mat

    def mult(self, x: PETSc.Vec, y: PETSc.Vec) -> None:
        """y = A x.  Collective."""
        self.level.da.globalToLocal(x, self._x)
        xg = self._x.getArray(readonly=True)
        with y as out:
            stencil_apply(self.rows, self.diagonal.getArray(readonly=True), xg, self._ghost,
                          self._start, self._owned, out)

    def destroy(self) -> None:
        for obj in (self.mat, self._x, self.diagonal):
            obj.destroy()


class _Context:
    """MATPYTHON context of a StencilOperator (PETSc calls ``destroy`` of a context itself)."""

    def __init__(self, operator: StencilOperator):
        self.operator = operator

    def mult(self, mat, x: PETSc.Vec, y: PETSc.Vec) -> None:
        self.operator.mult(x, y)

    def getDiagonal(self, mat, d: PETSc.Vec) -> None:
        self.operator.diagonal.copy(d)
