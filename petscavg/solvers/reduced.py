"""Descent of the reduced energy J(u_1, ..., u_n) = min_V E[V, u] with one TAO per level.

The v-step is an exact SPD minimisation, so J is differentiable with dJ/du_i = dE/du_i at
V = V*(u) (the envelope theorem): every evaluation solves for V (warm started from the
previous one) and returns the derivative of E in the deformations.  All displacements are
stacked in one vector and descend together with TAO LMVM (prefix ``phi_``), whose initial
Hessian is the block-diagonal H1 Riesz map of (7.4) (one R per shape and component), so the
quasi-Newton history is kept over the whole level instead of being restarted for every shape
in every alternation.

Stopping test (a convergence test, not a change criterion): a level has converged when the
H1 dual norm of the derivative, sqrt(g^T R^-1 g), has fallen below ``gtol`` times its largest
value on the level and the relative energy decrease of the last step is below ``ftol``.
A line-search failure, vanishing steps or the iteration cap end the level as *not converged*
with the reason.  det D Phi <= 0 (at a Gauss point or a cell corner) is infinite energy: the
line search backs off and never accepts a fold; the driver damps a start point that folds
(after prolongation) towards the identity until it does not.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from petsc4py import PETSc

from .. import compat
from ..errors import ConvergenceError
from ..model.energy import LevelProblem
from .deformation import configure_lmvm
from .phasefield import PhaseFieldSolver
from .riesz import RieszMap

log = logging.getLogger(__name__)

_TAO_REASONS = {v: k for k, v in vars(compat.TAO_REASON).items() if isinstance(v, int)}


@dataclass
class Iterate:
    """The state after one accepted step (or at the start: iteration 0)."""

    iteration: int
    energy: float
    terms: list
    length: float
    gradient_norm: float
    step: float
    evaluations: int
    v_iterations: int


@dataclass
class LevelOutcome:
    """How the descent of one level ended."""

    converged: bool
    reason: str
    iterations: int
    evaluations: int
    history: list = field(default_factory=list)


class _Stacked:
    """Per-shape dof-d views (DMDA global vectors) into a stacked vector's array."""

    def __init__(self, level, n: int):
        self.n = n
        self.views = [level.dav.createGlobalVec() for _ in range(n)]
        self.m = self.views[0].getLocalSize()

    def place(self, x: PETSc.Vec, readonly: bool = True) -> list:
        arr = x.getArray(readonly=readonly)
        for i, v in enumerate(self.views):
            v.placeArray(arr[i * self.m:(i + 1) * self.m])
        return self.views

    def reset(self) -> None:
        for v in self.views:
            v.resetArray()

    def destroy(self) -> None:
        for v in self.views:
            v.destroy()


class _BlockRiesz:
    """MATPYTHON / PCPYTHON context: H_i (mult) or H_i^-1 (apply) on each shape's block i,
    with H_i = ``maps[i]`` (RieszMap: the metric R or a shape's elastic model)."""

    def __init__(self, maps: list, level, n: int, scale: float = 1.0):
        self.maps = maps
        self.a = _Stacked(level, n)
        self.b = _Stacked(level, n)
        self.scale = scale  # the objective is scale * J: H0 = scale R keeps steps in units of R

    def mult(self, mat, x, y) -> None:
        for h, xi, yi in zip(self.maps, self.a.place(x), self.b.place(y, readonly=False)):
            h.mult(xi, yi)
        self.a.reset()
        self.b.reset()
        y.scale(self.scale)

    def apply(self, pc, x, y) -> None:
        for h, xi, yi in zip(self.maps, self.a.place(x), self.b.place(y, readonly=False)):
            h.apply(xi, yi)
        self.a.reset()
        self.b.reset()
        y.scale(1.0 / self.scale)

    def free(self) -> None:
        """Destroy the views (not ``destroy``: PETSc calls that on the context)."""
        self.a.destroy()
        self.b.destroy()


class ReducedDescent:
    """One TAO over all deformations of a level, V solved in every evaluation.  Collective.

    ``run(us, V)`` updates the displacements ``us`` and the phase field ``V`` in place.
    """

    prefix = "phi_"

    def __init__(self, problem: LevelProblem, riesz: RieszMap, vsolver: PhaseFieldSolver,
                 *, max_it: int, gtol: float, ftol: float, monitor=None,
                 h0: list | None = None):
        self.problem = problem
        self.riesz = riesz
        self.vsolver = vsolver
        self.max_it, self.gtol, self.ftol = max_it, gtol, ftol
        self.monitor = monitor
        lev = problem.level
        n = problem.n_shapes
        self.n = n
        self.shapes = _Stacked(lev, n)
        self.grads = _Stacked(lev, n)
        m = self.shapes.m
        self.X = PETSc.Vec().createMPI((n * m, None), comm=lev.comm)
        self.G = self.X.duplicate()  # dJ at the current iterate (unscaled)
        self._tao_gradient = self.X.duplicate()  # TAO's (scaled) gradient
        self.V: PETSc.Vec | None = None
        self.scale = 1.0
        self.evaluations = 0
        self.v_iterations = 0
        self.last: tuple | None = None  # (energy, terms, length) of the last evaluation
        self.history: list[Iterate] = []
        # the initial Hessian: one map per shape (``h0``: e.g. the elastic models), else R
        self.block = _BlockRiesz(h0 or [riesz] * n, lev, n)
        self._unscaled = _BlockRiesz(h0 or [riesz] * n, lev, n)
        size = ((n * m, None), (n * m, None))
        self.H0 = PETSc.Mat().createPython(size, self.block, comm=lev.comm)
        self.H0.setUp()
        self.norm_ctx = _BlockRiesz([riesz] * n, lev, n)  # the stopping test's metric R
        self._dual = self.X.duplicate()
        # the previous iterate and TAO gradient, for the scale of the initial Hessian
        self._x_prev = self.X.duplicate()
        self._g_prev = self.X.duplicate()
        self._s = self.X.duplicate()
        self._y = self.X.duplicate()

    # -----------------------------------------------------------------------------------------

    def _evaluate(self, x: PETSc.Vec, g: PETSc.Vec | None) -> float:
        """J(x) (unscaled) and, if g is given, dJ/dx; V becomes V*(x).  Collective."""
        prob = self.problem
        self.evaluations += 1
        us = self.shapes.place(x)
        try:
            self.v_iterations += self.vsolver.solve(us, self.V)
            length = prob.length(self.V)
            gs = self.grads.place(g, readonly=False) if g is not None else [None] * self.n
            terms = [prob.shape_energy(i, u, self.V, grad=gi)
                     for i, (u, gi) in enumerate(zip(us, gs))]
        finally:
            self.shapes.reset()
            if g is not None:
                self.grads.reset()
        energy = prob.total(terms, length)
        self.last = (energy, terms, length)
        return energy

    def _objective_gradient(self, tao, x, g) -> float:
        energy = self._evaluate(x, g)
        if not math.isfinite(energy):
            return compat.FOLD_VALUE
        g.scale(self.scale)
        return self.scale * energy

    def dual_norm(self, g: PETSc.Vec) -> float:
        """sqrt(g^T R^-1 g) of a stacked derivative (unscaled R); R^-1 g is left in
        ``self._dual``.  Collective."""
        self.norm_ctx.apply(None, g, self._dual)
        return math.sqrt(max(g.dot(self._dual), 0.0))

    # -----------------------------------------------------------------------------------------

    def _start(self, us: list) -> float:
        """Stack ``us`` (fold-free: ``deformation.unfold``) into X; J at X."""
        arr = self.X.getArray()
        for i, u in enumerate(us):
            arr[i * self.shapes.m:(i + 1) * self.shapes.m] = u.getArray(readonly=True)
        del arr
        energy = self._evaluate(self.X, self.G)
        if not math.isfinite(energy):
            raise ConvergenceError("the identity has infinite energy (inputs or parameters)")
        return energy

    def _record(self, iteration: int, step: float) -> Iterate:
        energy, terms, length = self.last
        it = Iterate(iteration=iteration, energy=energy, terms=terms, length=length,
                     gradient_norm=self.dual_norm(self.G), step=step,
                     evaluations=self.evaluations, v_iterations=self.v_iterations)
        self.history.append(it)
        if self.monitor is not None:
            self.monitor(it)
        return it

    def _convergence_test(self, tao) -> None:
        its = tao.getIterationNumber()
        if its == 0:
            return
        step = compat.tao_step_length(tao)
        # the derivative at the accepted point (TAO's last evaluation there), unscaled
        self._tao_gradient.copy(self.G)
        self.G.scale(1.0 / self.scale)
        it = self._record(its, step)
        self._rescale_h0()
        previous = self.history[-2].energy
        decrease = (previous - it.energy) / max(abs(previous), 1e-300)
        reason = None
        g_ref = max(h.gradient_norm for h in self.history)  # as the alternation's test
        if it.gradient_norm <= self.gtol * g_ref and decrease <= self.ftol:
            reason = compat.TAO_REASON.CONVERGED_USER
        elif its >= self.max_it:
            reason = compat.TAO_REASON.DIVERGED_MAXITS
        elif step == 0.0:
            reason = compat.TAO_REASON.DIVERGED_LS_FAILURE
        if reason is not None:
            tao.setConvergedReason(reason)

    def _rescale_h0(self) -> None:
        """H0 = c H with the Barzilai-Borwein scale c = y^T H^-1 y / s^T y of the last step.

        LMVM applies a user initial Hessian as it is (no scalar rescaling): without this the
        quasi-Newton steps keep the scale of the first step, and the line search backtracks
        at every iteration."""
        self.X.copy(self._s)
        self._s.axpy(-1.0, self._x_prev)
        self._tao_gradient.copy(self._y)
        self._y.axpy(-1.0, self._g_prev)
        sy = self._s.dot(self._y)
        self._unscaled.apply(None, self._y, self._dual)
        yry = self._y.dot(self._dual)
        if sy > 0 and yry > 0:
            self.block.scale = yry / sy
        self.X.copy(self._x_prev)
        self._tao_gradient.copy(self._g_prev)

    def run(self, us: list, V: PETSc.Vec) -> LevelOutcome:
        """Descend from ``us`` (and V as the first guess of the v-solves).  Collective."""
        self.V = V
        self._start(us)
        g0 = self.dual_norm(self.G)
        # the objective is scale * J, with the scale that makes the first step R^-1 dJ move
        # points by about h/2 (the steps of the paper's descent, resolution independent)
        largest = self._dual.norm(PETSc.NormType.INFINITY)
        self.scale = 0.5 * self.problem.level.h / largest if largest > 0 else 1.0
        self.X.copy(self._x_prev)
        self.G.copy(self._g_prev)
        self._g_prev.scale(self.scale)
        self._record(0, 0.0)
        if g0 == 0.0:
            return LevelOutcome(True, "CONVERGED_GRADIENT", 0, self.evaluations, self.history)
        tao = PETSc.TAO().create(comm=self.problem.level.comm)
        try:
            tao.setOptionsPrefix(self.prefix)
            tao.setType("lmvm")
            tao.setObjectiveGradient(self._objective_gradient, self._tao_gradient)
            tao.setSolution(self.X)
            tao.setMaximumIterations(self.max_it)
            tao.setMaximumFunctionEvaluations(max(100, 20 * self.max_it))
            tao.setConvergenceTest(self._convergence_test)
            configure_lmvm(tao, self.prefix, self.H0, self.block)
            try:
                tao.solve(self.X)
            except PETSc.Error as exc:  # inf/NaN from a trial TAO could not back off from
                raise ConvergenceError(f"deformation descent (-phi_): TAO stopped with PETSc "
                                       f"error {exc.ierr} after {tao.getIterationNumber()} "
                                       "iterations") from None
            reason = tao.getConvergedReason()
            name = _TAO_REASONS.get(reason, str(reason))
        finally:
            tao.destroy()
        # the fields at the final iterate: TAO's last evaluation may be a rejected trial
        energy = self._evaluate(self.X, None)
        if not math.isfinite(energy):
            raise ConvergenceError("deformation descent ended on a fold")
        for i, u in enumerate(self.shapes.place(self.X)):
            u.copy(us[i])
        self.shapes.reset()
        converged = reason == compat.TAO_REASON.CONVERGED_USER
        if converged:
            name = "CONVERGED_GRADIENT"
        return LevelOutcome(converged, name, len(self.history) - 1, self.evaluations,
                            self.history)

    def destroy(self) -> None:
        for obj in (self.X, self.G, self._tao_gradient, self.H0, self._dual, self._x_prev,
                    self._g_prev, self._s, self._y):
            obj.destroy()
        for ctx in (self.shapes, self.grads):
            ctx.destroy()
        for ctx in (self.block, self._unscaled, self.norm_ctx):
            ctx.free()

