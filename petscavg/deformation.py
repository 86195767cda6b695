"""The Phi-step: descent of the discrete energy in each deformation, with TAO.

For shape i and fixed V, TAO (prefix ``phi_``) minimises u_i -> lambda_i W_i + gamma/n F_i with
a line search; the objective returns the derivative (a dual vector) and the H1 Riesz map of
(7.4) turns it into a direction:

* ``-descent lmvm`` (default): TAO LMVM with the Riesz map as initial Hessian (its inverse is
  applied by the ``riesz_`` KSP through a PCPYTHON);
* ``-descent sd``: the same with an empty quasi-Newton history, i.e. the paper's preconditioned
  steepest descent (7.3) with TAO's line search.

det D Phi <= 0 is infinite energy: the Armijo line search (default ``-phi_tao_ls_type armijo``)
backs off from it and never accepts a fold.  Each shape keeps a step scale tau_i, the paper's
step size: the objective is tau_i E_i, so TAO's unit first step is the paper's tau; tau_i is
doubled after an unreduced step and shrunk with the accepted step otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from .energy import LevelProblem
from .errors import ConvergenceError
from .riesz import RieszMap, RieszPC


def _default_option(name: str, value: str) -> None:
    opts = PETSc.Options()
    if not opts.hasName(name):
        opts.setValue(name, value)


@dataclass
class DescentReport:
    """What one descent of one shape did."""

    iterations: int
    evaluations: int
    step: float
    tau: float
    reason: str


_TAO_REASONS = {v: k for k, v in vars(PETSc.TAO.Reason).items() if isinstance(v, int)}


class DeformationSolver:
    """TAO descent for the deformations of one level (one TAO shared by all shapes).

    Collective.
    """

    prefix = "phi_"

    def __init__(self, problem: LevelProblem, riesz: RieszMap, steps: int, method: str):
        self.problem = problem
        self.riesz = riesz
        lev = problem.level
        self.gradient = lev.dav.createGlobalVec()
        self.tau = [math.nan] * problem.n_shapes
        self.current = 0
        self.V: PETSc.Vec | None = None
        self.evaluations = 0
        self.first_value: float | None = None  # shape energy where the last descent started
        _default_option(self.prefix + "tao_ls_type", "armijo")
        if method == "sd":
            # no quasi-Newton history: x -= step * R^-1 grad (7.3)
            _default_option(self.prefix + "tao_lmvm_mat_lmvm_hist_size", "0")
        tao = PETSc.TAO().create(comm=lev.comm)
        tao.setOptionsPrefix(self.prefix)
        tao.setType("lmvm")
        tao.setObjectiveGradient(self._objective_gradient, self.gradient)
        tao.setMaximumIterations(steps)
        tao.setTolerances(gatol=0.0, grtol=0.0, gttol=0.0)
        tao.setLMVMH0(riesz.matrix)
        tao.setFromOptions()
        x = lev.dav.createGlobalVec()
        tao.setSolution(x)
        tao.setUp()
        ksp = tao.getLMVMH0KSP()
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("python")
        pc.setPythonContext(RieszPC(riesz))
        self._x = x
        self.tao = tao

    def _objective_gradient(self, tao, x, g) -> float:
        i = self.current
        self.evaluations += 1
        terms = self.problem.shape_energy(i, x, self.V, grad=g)
        value = self.problem.objective(i, terms)
        if self.first_value is None:
            self.first_value = value
        if not math.isfinite(value):
            return math.inf
        g.scale(self.tau[i])
        return self.tau[i] * value

    def _initial_tau(self, i: int, u: PETSc.Vec, V: PETSc.Vec) -> float:
        """A step whose first trial moves points by about h/2 (resolution independent)."""
        self.problem.shape_energy(i, u, V, grad=self.gradient)
        direction = self.gradient.duplicate()
        self.riesz.apply(self.gradient, direction)
        largest = direction.norm(PETSc.NormType.INFINITY)
        direction.destroy()
        return 0.5 * self.problem.level.h / largest if largest > 0 else 1.0

    def descend(self, i: int, u: PETSc.Vec, V: PETSc.Vec) -> DescentReport:
        """A few descent steps for shape i from u (updated in place).  Collective."""
        self.current, self.V = i, V
        if not math.isfinite(self.tau[i]):
            self.tau[i] = self._initial_tau(i, u, V)
        before = self.evaluations
        self.first_value = None
        self.tao.setSolution(u)
        self.tao.solve(u)
        reason = self.tao.getConvergedReason()
        its = self.tao.getIterationNumber()
        status = self.tao.getSolutionStatus()
        step = float(status[4])
        name = _TAO_REASONS.get(reason, str(reason))
        if reason in (PETSc.TAO.Reason.DIVERGED_NAN,):
            raise ConvergenceError(f"deformation {i} (-phi_): TAO {name} after {its} iterations")
        if its > 0 and step >= 1.0:
            self.tau[i] *= 2.0
        elif its > 0 and step > 0:
            self.tau[i] *= max(step, 1e-3)
        elif its == 0:
            self.tau[i] *= 0.1
        return DescentReport(its, self.evaluations - before, step, self.tau[i], name)

    def destroy(self) -> None:
        self.tao.destroy()
        self.gradient.destroy()
        self._x.destroy()
