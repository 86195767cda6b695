"""The v-step: the exact minimiser of the discrete energy over the average phase field V.

For fixed deformations the energy (4.2) is quadratic in V with the SPD matrix of
``LevelProblem.vsystem``; one KSP solve (prefix ``v_``, default CG + Jacobi: the matrix is
dominated by mass-like terms, so the iteration count does not grow with the resolution).
"""

from __future__ import annotations

from petsc4py import PETSc

from ..model.energy import LevelProblem
from .checks import check_ksp


class PhaseFieldSolver:
    """Solves for V on one level.  Collective."""

    def __init__(self, problem: LevelProblem):
        self.problem = problem
        self.A, self.b = problem.create_vsystem()
        self.ksp = PETSc.KSP().create(comm=problem.level.comm)
        self.ksp.setOptionsPrefix("v_")
        self.ksp.setType("cg")
        self.ksp.getPC().setType("jacobi")
        self.ksp.setTolerances(rtol=1e-10, atol=1e-50, max_it=2000)
        self.ksp.setFromOptions()
        self.iterations = 0

    def solve(self, displacements: list, V: PETSc.Vec) -> int:
        """V = argmin E[., displacements]; V on entry is the initial guess."""
        self.problem.vsystem(displacements, self.A, self.b)
        self.ksp.setOperators(self.A)
        self.ksp.setInitialGuessNonzero(True)
        self.ksp.solve(self.b, V)
        self.iterations = check_ksp(self.ksp, "phase-field system (-v_)")
        return self.iterations

    def destroy(self) -> None:
        for obj in (self.ksp, self.A, self.b):
            obj.destroy()
