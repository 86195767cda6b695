"""The v-step: the exact minimiser of the discrete energy over the average phase field V.

For fixed deformations the energy (4.2) is quadratic in V with the SPD matrix of
``LevelProblem.vsystem``; one KSP solve (prefix ``v_``, default CG + Jacobi: the matrix is
dominated by mass-like terms, so the iteration count does not grow with the resolution).
With Jacobi (or no preconditioner) the system is not a matrix but the rows of the owned
nodes in double precision, node after node, during the v-step alone
(``grid.stencil.StencilOperator.box_rows``: one scatter, no insertion of 3^d entries per
node); a ``-v_pc_type`` that needs the entries gets the assembled matrix (the level's
scratch matrix).

V is extended by 1 outside Omega (the paper).  With ``-average_boundary one`` (default) V = 1
is also imposed on the boundary nodes (rows and columns eliminated, the system stays SPD), so
that the extension is continuous and the energy has no jump when a deformed point crosses
the boundary of Omega: with the paper's natural boundary condition (``natural``) V was 0.976
on the boundary of the MPEG-7 device0 stars' 33^2 level, the energy jumped by 1.7 where a
point left Omega, and the line searches failed there.
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from ..grid.stencil import StencilOperator
from ..model.energy import LevelProblem
from ..profiling import event
from .checks import check_ksp, set_up


# the preconditioners of the v-system that need its diagonal alone: with them it is held as
# the rows of the owned nodes, not as a matrix (LevelProblem.create_vsystem)
ROWS_PRECONDITIONERS = ("jacobi", "none")


class PhaseFieldSolver:
    """Solves for V on one level.  Collective."""

    def __init__(self, problem: LevelProblem, boundary: str = "one"):
        self.problem = problem
        self.ksp = PETSc.KSP().create(comm=problem.level.comm)
        self.ksp.setOptionsPrefix("v_")
        self.ksp.setType("cg")
        self.ksp.getPC().setType("jacobi")
        self.ksp.setTolerances(rtol=1e-10, atol=1e-50, max_it=2000)
        self.ksp.setFromOptions()
        # the rows of the owned nodes (grid/stencil.py) where the preconditioner needs no more
        # than the diagonal, else an assembled matrix
        rows = self.ksp.getPC().getType() in ROWS_PRECONDITIONERS
        self.A, self.b = problem.create_vsystem(rows=rows)
        self.operator = self.A.mat if isinstance(self.A, StencilOperator) else self.A
        self.boundary = boundary == "one"  # V = 1 imposed on the boundary nodes
        self.boundary_rows = None  # ... their rows of the matrix
        if self.boundary and isinstance(self.A, PETSc.Mat):
            lev = problem.level
            nodes = lev.box_nodes(*lev.owned_box())  # natural indices, in the array's order
            on = np.any((nodes == 0) | (nodes == lev.n - 1), axis=1)
            start = self.A.getOwnershipRange()[0]
            self.boundary_rows = (start + np.flatnonzero(on)).astype(PETSc.IntType)
            self._ones = self.b.duplicate()
            self._ones.set(1.0)
        self.iterations = 0

    def solve(self, displacements: list, V: PETSc.Vec) -> int:
        """V = argmin E[., displacements]; V on entry is the initial guess."""
        event("v-assembly").begin()
        self.problem.vsystem(displacements, self.A, self.b)
        if self.boundary_rows is not None:
            self.A.zeroRowsColumns(self.boundary_rows, diag=1.0, x=self._ones, b=self.b)
        elif self.boundary:
            self.A.eliminate_boundary(self.b)
        event("v-assembly").end()
        event("v-solve").begin()
        self.ksp.setOperators(self.operator)
        self.ksp.setInitialGuessNonzero(True)
        set_up(self.ksp, "v_")  # an option its PC cannot take: one line, not a traceback
        self.ksp.solve(self.b, V)
        if isinstance(self.A, StencilOperator):
            self.A.release()  # until the next v-step
        event("v-solve").end()
        self.iterations = check_ksp(self.ksp, "phase-field system (-v_)")
        return self.iterations

    def destroy(self) -> None:
        for obj in (self.ksp, self.b):
            obj.destroy()
        if isinstance(self.A, StencilOperator) or not self.problem.level.is_scratch(self.A):
            self.A.destroy()  # else the level's own
        if self.boundary_rows is not None:
            self._ones.destroy()
