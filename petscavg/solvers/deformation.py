"""The Phi-step: descent of the discrete energy in each deformation, with TAO.

For shape i and fixed V, TAO (prefix ``phi_``) minimises u_i -> lambda_i W_i + gamma/n F_i with
a line search; the objective returns the derivative (a dual vector), and an SPD operator H_i
turns it into a direction:

* ``-h0 tangent`` (default in 2D): H_i = R + a model of the Hessian at the current (u_i, V),
  renewed every ``-h0_renew`` descents of the shape and after each restart of the histories
  (``LevelProblem.tangent_stencil``, ``TangentModel``): the parts of known sign of the Hessian
  of W at D Phi_i, the Gauss-Newton term of the mismatch along grad V o Phi_i, and a floor of
  a tenth of the elastic stiffness below.  A model at the identity underestimates the
  curvature about 30-fold where a region is compressed (apple-1,2's stalk at det 0.3) and
  is wrong in kind there (stiff against a change of volume only).
* ``-h0 elastic`` (default with ``-descent reduced``): H_i = R + K[lambda_i c omega_i]
  + M[2 gamma/(n eps) (va + vb) |grad v_i|^2], the H1 metric R = M + sigma^2/2 K of (7.4) plus a model of the Hessian of the
  objective at the identity: the elastic stiffness (c the stretch modulus of W, omega_i the
  material weight, 1 in the object and delta outside) and the Gauss-Newton term of the
  mismatch.  R alone is a poor model where the material is stiff: the direction R^-1 dE then
  concentrates where the stress does, the energy along it follows its slope only for moves below 1e-4 h,
  and the line searches stall (measured on the bars' 17^2 and 33^2 levels).
* ``-h0 trace`` (default in 3D): the elastic model with its stiffness at the current
  deformation, lambda_i omega_i tr C(D Phi_i) / d (C the tangent model's; the stretch
  modulus c at the identity), renewed like the tangent model: it sees the volume term's
  barrier where a region is compressed, at the memory of the elastic model (one scalar
  operator).
* ``-h0 metric``: H_i = R, the paper's choice.

Each elastic H_i is one assembled scalar operator per shape, applied component by component
and inverted by one PCMG V-cycle (``RieszMap``); the tangent one is a coupled dof-d operator
(``TangentModel``).  The descent:

* ``-descent lbfgs`` (default): L-BFGS with H_i as initial Hessian, a history per shape
  and one TAO of the python type for all shapes, its line search PETSc's
  (``solvers/lbfgs.py``): LMVM's steps within a descent, 16 vectors fewer per shape;
* ``-descent lmvm``: one TAO LMVM per shape with H_i as initial Hessian (its inverse is
  applied through a PCPYTHON);
* ``-descent sd``: the paper's preconditioned steepest descent (7.3), u -= tau H_i^-1 dE,
  with its Armijo step control (halve tau on failure, double it while the condition holds);
  with ``-h0 metric`` it is exactly the paper's scheme.

The stopping test always measures the gradient in the metric R.

``-det_floor theta`` (0.75 with the elastic and anisotropic models, which are blind to the
volume term's barrier, and with the tangent model in 3D, where it was measured faster
too): during a descent of shape i, a trial whose smallest corner det falls below theta
times the smallest det at the descent's start is rejected like a fold, at the cost of the
corner pass.  Without it the quasi-Newton step of such a model goes far past
det = 0 where a shape is compressed (on a KiTS19 kidney at det 0.018 on 65^3: unit step
folds, a tenth of it gives 93 % of the linear decrease), and the line search halves its
way back through trials of finite but higher energy, each a full evaluation.  The floor
only cuts steps: a stationary point with det > 0 is one with the floor or without it.

``-blend on`` (3D's default, ``-descent lbfgs``): where the unit quasi-Newton step would fold
a cell or take it below the floor, the direction there is blended towards H_i^-1 g before
the line search (``solvers/blend.py``), instead of every step of a compressed shape being
halved along the whole direction.

det D Phi <= 0 is infinite energy: the Armijo line search (default ``-phi_tao_ls_type armijo``)
backs off from it and never accepts a fold.  Each shape keeps a step scale tau_i, the paper's
step size: the objective is tau_i E_i, so TAO's unit first step is tau_i R^-1 dE; tau_i is
doubled when TAO accepted the full first step and set to the accepted one otherwise.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

from petsc4py import PETSc

from .. import compat
from ..model.energy import LevelProblem
from ..errors import ConvergenceError, UserError
from ..profiling import event
from .checks import set_up
from .defaults import solver_defaults
from . import lbfgs
from .blend import FoldBlend
from .riesz import SAFE_DAMPING, CoupledModel, RieszMap, RieszPC, TangentModel


@dataclass
class DescentReport:
    """What one descent of one shape did."""

    iterations: int
    evaluations: int
    step: float
    tau: float
    reason: str


log = logging.getLogger(__name__)

_TAO_REASONS = {v: k for k, v in vars(compat.TAO_REASON).items() if isinstance(v, int)}


def _lmvm_matrix_options(prefix: str) -> dict:
    """The user's ``-<prefix>tao_lmvm_mat_*`` options (e.g. the history size
    ``-phi_tao_lmvm_mat_lmvm_hist_size``) under the unprefixed names ``-tao_lmvm_mat_*``,
    which is where PETSc 3.18 reads the LMVM matrix's options whatever the TAO's prefix
    (:func:`_mark_read` then marks the prefixed names PETSc read that way).  Not collective."""
    return {name[len(prefix):]: value for name, value in PETSc.Options().getAll().items()
            if name.startswith(prefix + "tao_lmvm_mat_")}


def _mark_read(prefix: str, passed: dict) -> None:
    """Mark ``-<prefix><name>`` read for every passed-on ``-<name>`` that PETSc read, so that
    the end-of-run check still names the ones nobody read (a misspelt name, say)."""
    unread = set(compat.never_used(list(passed)))
    for name in passed:
        if name not in unread:
            PETSc.Options().getString(prefix + name)


# The quasi-Newton history per shape in 3D (PETSc's default 5 in 2D).  TAO LMVM keeps 35
# vectors of a shape's size with 5 pairs, 29 with 3 (measured).  Two 3D cases descended
# further in fewer evaluations with 3: two KiTS19 kidneys at 33^3 (200 alternations either
# way) 3697 evaluations to energy 4.67528e6 against 4436 to 4.69289e6, three cylinders at
# 33^3 converged in 92 alternations (929 evaluations) against 108 (1051).
HISTORY_3D = 3


def history_size(prefix: str, default: int) -> int:
    """The quasi-Newton history's size, ``-<prefix>tao_lmvm_mat_lmvm_hist_size`` (read, so
    marked used) or ``default``; UserError unless a whole number >= 0.  Not collective."""
    name = prefix + "tao_lmvm_mat_lmvm_hist_size"
    text = PETSc.Options().getString(name, str(default)).strip()
    if not (text.isdigit() or (text.startswith("+") and text[1:].isdigit())):
        raise UserError(f"-{name} {text}: the quasi-Newton history holds a whole number "
                        "(0 or more) of pairs")
    return int(text)


def configure_lmvm(tao: PETSc.TAO, prefix: str, h0: PETSc.Mat, inverse,
                   defaults: dict | None = None, history: int | None = None) -> None:
    """Set up a TAO LMVM whose initial Hessian is ``h0`` (the Riesz map), applied inverted by
    the PCPYTHON context ``inverse``; Armijo's line search by default, which backs off from
    the infinite energy of a fold (``defaults``: more default options; ``history``: the
    quasi-Newton history's default size instead of PETSc's 5).  Collective."""
    tao.setLMVMH0(h0)
    passed = _lmvm_matrix_options(prefix)
    defaults = {"tao_ls_type": "armijo", **(defaults or {})}
    # No scaling of J0 by the history: with a J0 of ours PETSc applies J0 itself (3.18) or
    # decides on no scaling (later versions), yet a diagonal scaling, PETSc 3.18's default,
    # keeps 10 vectors of a shape's size (the same steps without: tests/test_riesz.py)
    matrix = {"tao_lmvm_mat_lmvm_scale_type": "none"}
    if history is not None:
        matrix["tao_lmvm_mat_lmvm_hist_size"] = str(history)
    # PETSc 3.18 reads the matrix's options unprefixed, later versions under the TAO's prefix
    unprefixed = {name: value for name, value in matrix.items() if name not in passed}
    defaults.update(unprefixed)
    with solver_defaults(prefix, defaults), solver_defaults("", {**passed, **unprefixed}):
        tao.setFromOptions()
        set_up(tao, prefix)
        _mark_read(prefix, passed)
    ksp = tao.getLMVMH0KSP()
    ksp.setType("preonly")
    pc = ksp.getPC()
    pc.setType("python")
    pc.setPythonContext(inverse)


def unfold(problem: LevelProblem, us: list, V: PETSc.Vec, halvings: int = 40) -> None:
    """Damp each displacement towards the identity (halving it) while it folds, so that every
    descent starts from finite energy (a fold can appear in 3D after prolongation: det D Phi
    of a trilinear map is not bounded below by its values at the Gauss points).
    Collective."""
    for i, u in enumerate(us):
        k = 0
        while not problem.shape_energy(i, u, V).elastic < math.inf and k < halvings:
            u.scale(0.5)
            k += 1
        if k and problem.level.comm.getRank() == 0:  # the same on every rank: logged once
            log.warning("level %d: deformation %d folds at the start; damped by 2^-%d towards "
                        "the identity", problem.level.level, i, k)


def initial_hessian(problem: LevelProblem, i: int, sigma: float, kind: str, scale: float):
    """Shape i's initial Hessian: scale R + the elastic stiffness + the Gauss-Newton term of
    the mismatch, on every component (``elastic``) or as the tensor (``anisotropic``)."""
    lev = problem.level
    if kind == "anisotropic":
        return CoupledModel(lev, sigma, problem.hessian_tensor_model(i), scale=scale)
    if kind == "tangent":  # DeformationSolver puts in the model at each descent's start
        return TangentModel(lev, sigma, problem.hessian_model(i)[1], scale=scale)
    # the model's stencil computed cell by cell (LevelProblem.model_stencil)
    model = functools.partial(problem.model_stencil, i, None)
    if kind == "trace":  # ... and the stiffness at the current deformation
        return RieszMap(lev, sigma, scale=scale, model=model, damping=SAFE_DAMPING)
    return RieszMap(lev, sigma, scale=scale, model=model)


class DeformationSolver:
    """TAO descent for the deformations of one level; each shape keeps its own quasi-Newton
    history from one alternation to the next (``-phi_tao_lmvm_recycle``, default true; the
    step scale tau_i is then frozen after the first descent, so that the history stays
    consistent with the scaled objective): ``method`` lbfgs, one TAO for all shapes and a
    ``lbfgs.History`` each; lmvm, one TAO LMVM per shape; sd, no TAO.  Collective.
    """

    prefix = "phi_"

    def __init__(self, problem: LevelProblem, riesz: RieszMap, steps: int, method: str,
                 h0: str = "metric", h0_scale: float = 1.0, renew: int = 4,
                 det_floor: float = 0.0, blend: bool = False):
        self.problem = problem
        self.riesz = riesz
        lev = problem.level
        self.gradient = lev.dav.createGlobalVec()
        self._first_step: float | None = None
        self.tau = [math.nan] * problem.n_shapes
        self.current = 0
        self.V: PETSc.Vec | None = None
        self.evaluations = 0
        self.shape_gradient_norms: list = []  # of the last gradient_norm, per shape
        self.method = method
        self.steps = steps
        self.det_floor = det_floor
        self.first_value: float | None = None  # shape energy where the last descent started
        self._x = lev.dav.createGlobalVec()
        # keep each shape's quasi-Newton history across alternations (measured: the same
        # energy in a quarter of the time on the bars' level 5 than restarting it)
        self.recycle = PETSc.Options().getBool(self.prefix + "tao_lmvm_recycle", True)
        self.descents = [0] * problem.n_shapes
        self.taos = []
        # the initial Hessian of each shape: the metric R, or R scaled plus a model of the
        # energy's Hessian at the identity (elastic stiffness, Gauss-Newton mismatch)
        self.h0 = [riesz] * problem.n_shapes
        # -h0 tangent and trace: the model is renewed every `renew` descents of a shape and at the
        # first descent after a restart of the histories (so that a level continued from a
        # checkpoint renews it where the uninterrupted run did)
        self.renew_every = renew if h0 in ("tangent", "trace") else 0
        self._renewed_model = (self.problem.tangent_stencil if h0 == "tangent" else
                               lambda i, u, V: functools.partial(
                                   self.problem.model_stencil, i, u))
        self._stale = [True] * problem.n_shapes
        if h0 != "metric":
            self.h0 = [initial_hessian(problem, i, riesz.sigma, h0, h0_scale)
                       for i in range(problem.n_shapes)]
        self.quasi: lbfgs.QuasiNewton | None = None
        self.fold_blend: FoldBlend | None = None
        self.histories: list = []
        if method == "lbfgs":  # one TAO for all shapes, a history each (solvers/lbfgs.py)
            size = history_size(self.prefix, HISTORY_3D if lev.dim == 3 else 5)
            self.histories = [lbfgs.History(size, lbfgs.SINGLE_PRECISION[lev.dim])
                              for _ in range(problem.n_shapes)]
            self.quasi = lbfgs.QuasiNewton(self.gradient, self._objective_gradient)
            if blend:  # -blend: the direction where its unit step folds (solvers/blend.py)
                self.fold_blend = FoldBlend(problem, self.h0)
                self.quasi.blend = lambda x, g, d: self.fold_blend(self.current, x, g, d)
            self.taos = [self._new_python_tao()]
        elif method != "sd":
            history_size(self.prefix, 0)  # a bad value: one line, before PETSc reads it
            self.taos = [self._new_tao(i) for i in range(problem.n_shapes)]

    def _new_tao(self, i: int) -> PETSc.TAO:
        tao = PETSc.TAO().create(comm=self.problem.level.comm)
        tao.setOptionsPrefix(self.prefix)
        tao.setType("lmvm")
        tao.setObjectiveGradient(self._objective_gradient, self.gradient)
        tao.setMaximumIterations(self.steps)
        tao.setTolerances(gatol=0.0, grtol=0.0, gttol=0.0)
        tao.setMonitor(self._monitor)
        tao.setSolution(self._x)
        configure_lmvm(tao, self.prefix, self.h0[i].matrix, RieszPC(self.h0[i]),
                       {"tao_lmvm_recycle": "true" if self.recycle else "false"},
                       history=HISTORY_3D if self.problem.level.dim == 3 else None)
        return tao

    def _new_python_tao(self) -> PETSc.TAO:
        """The one TAO of ``-descent lbfgs``: PETSc's loop and line search, the direction
        from :class:`QuasiNewton`.  Collective."""
        tao = PETSc.TAO().create(comm=self.problem.level.comm)
        tao.setOptionsPrefix(self.prefix)
        tao.setType("python")
        tao.setPythonContext(self.quasi)
        tao.setObjectiveGradient(self.quasi.objective_gradient, self.gradient)
        tao.setTolerances(gatol=0.0, grtol=0.0, gttol=0.0)
        tao.setMonitor(self._monitor)
        tao.setSolution(self._x)
        with solver_defaults(self.prefix, {"tao_ls_type": "armijo"}):
            tao.setFromOptions()
            set_up(tao, self.prefix)
        return tao

    def restart_histories(self) -> None:
        """Forget the quasi-Newton histories: every shape's TAO made afresh, as a descent
        set up from :meth:`state` is.  What remains of the descent is its :meth:`state`
        (the step scales), so that a level continued from a checkpoint goes on exactly as
        one that was never interrupted.  Collective."""
        for history in self.histories:
            history.destroy()
        if self.quasi is None:
            for i, tao in enumerate(self.taos):
                tao.destroy()
                self.taos[i] = self._new_tao(i)
        self._stale = [True] * self.problem.n_shapes
        if self.fold_blend is not None:
            self.fold_blend.restart()

    def state(self) -> dict:
        """What the next descents depend on besides u and V (after restart_histories)."""
        return {"tau": list(self.tau), "descents": list(self.descents),
                "evaluations": self.evaluations}

    def set_state(self, state: dict) -> None:
        self.tau = [float(t) for t in state["tau"]]
        self.descents = [int(k) for k in state["descents"]]
        self.evaluations = int(state["evaluations"])

    def _objective_gradient(self, tao, x, g) -> float:
        i = self.current
        self.evaluations += 1
        terms = self.problem.shape_energy(i, x, self.V, grad=g)
        value = self.problem.objective(i, terms)
        if self.first_value is None:
            self.first_value = value
        if not math.isfinite(value):
            return compat.FOLD_VALUE
        g.scale(self.tau[i])
        return self.tau[i] * value

    def _monitor(self, tao) -> None:
        its = tao.getIterationNumber()
        if its == 1 and self._first_step is None:
            self._first_step = compat.tao_step_length(tao)

    def _initial_tau(self, i: int, u: PETSc.Vec, V: PETSc.Vec) -> float:
        """A step whose first trial moves points by about h/2 (resolution independent)."""
        self.problem.shape_energy(i, u, V, grad=self.gradient)
        direction = self.gradient.duplicate()
        self.h0[i].apply(self.gradient, direction)
        largest = direction.norm(PETSc.NormType.INFINITY)
        direction.destroy()
        return 0.5 * self.problem.level.h / largest if largest > 0 else 1.0

    def gradient_norm(self, us: list, V: PETSc.Vec) -> float:
        """sqrt(sum_i g_i^T R^-1 g_i) of g_i = d/du_i (lambda_i W_i + gamma/n F_i) at V.

        With V = V*(u) this is the H1 dual norm of the derivative of the reduced energy
        min_V E, the measure of the stopping test (always in the metric R, whatever the
        descent's initial Hessian); each shape's sqrt(g_i^T R^-1 g_i) is kept in
        ``shape_gradient_norms``.  Collective."""
        direction = self.gradient.duplicate()
        squares = []
        for i, u in enumerate(us):
            self.problem.shape_energy(i, u, V, grad=self.gradient)
            self.riesz.apply(self.gradient, direction)
            squares.append(max(self.gradient.dot(direction), 0.0))
        direction.destroy()
        self.shape_gradient_norms = [math.sqrt(x) for x in squares]
        return math.sqrt(sum(squares))

    def descend(self, i: int, u: PETSc.Vec, V: PETSc.Vec) -> DescentReport:
        """A few descent steps for shape i from u (updated in place).  Collective."""
        self.current, self.V = i, V
        if self.renew_every and (self._stale[i] or self.descents[i] % self.renew_every == 0):
            event("h0-renew").begin()
            self.h0[i].update(self._renewed_model(i, u, V), consume=True)
            event("h0-renew").end()
            self._stale[i] = False
        if not math.isfinite(self.tau[i]):
            self.tau[i] = self._initial_tau(i, u, V)
        if self.det_floor > 0:  # a fraction of the smallest det where the descent starts
            start = self.problem.shape_energy(i, u, V, grad=self.gradient)
            self.problem.det_floor[i] = self.det_floor * start.min_det
        try:
            return self._descend(i, u, V)
        finally:
            self.problem.det_floor[i] = 0.0

    def _descend(self, i: int, u: PETSc.Vec, V: PETSc.Vec) -> DescentReport:
        if self.method == "sd":
            return self._steepest_descent(i, u)
        before = self.evaluations
        self.first_value = None
        self._first_step = None
        tao = self.taos[0 if self.quasi is not None else i]
        try:
            if self.quasi is not None:
                if not self.recycle:
                    self.histories[i].clear()
                its, reason, step = self.quasi.descend(tao, u, self.histories[i],
                                                       self.h0[i].apply, self.steps)
                if its == 0:  # no step taken: the monitor's first step was a failed one
                    self._first_step = step
            else:
                tao.setSolution(u)
                tao.solve(u)
                its, reason = tao.getIterationNumber(), tao.getConvergedReason()
                step = compat.tao_step_length(tao)
        except PETSc.Error as exc:  # inf or NaN TAO could not back off from
            raise ConvergenceError(f"deformation {i} (-phi_): TAO stopped with PETSc error "
                                   f"{exc.ierr} after {tao.getIterationNumber()} "
                                   "iterations") from None
        name = _TAO_REASONS.get(reason, str(reason))
        if reason == compat.TAO_REASON.DIVERGED_NAN:
            raise ConvergenceError(f"deformation {i} (-phi_): TAO {name} after {its} iterations")
        # the paper's rule on the first step of the descent: double tau when TAO took the
        # full first step, else keep the step it accepted
        first = self._first_step if self._first_step is not None else step
        if not (self.recycle and self.descents[i] > 0):
            self.tau[i] *= 2.0 if first >= 1.0 else max(first, 1e-3)
        self.descents[i] += 1
        return DescentReport(its, self.evaluations - before, step, self.tau[i], name)

    def _energy(self, i: int, u: PETSc.Vec, grad: PETSc.Vec | None = None) -> float:
        self.evaluations += 1
        return self.problem.objective(i, self.problem.shape_energy(i, u, self.V, grad=grad))

    def _steepest_descent(self, i: int, u: PETSc.Vec) -> DescentReport:
        """The paper's scheme (7.3): u -= tau R^-1 dE with Armijo's rule on tau: halve tau
        while the decrease is below 1/4 of the linear estimate, else double it as often as the
        condition still holds."""
        before = self.evaluations
        direction = u.duplicate()
        trial = u.duplicate()
        tau = self.tau[i]
        energy = self._energy(i, u, self.gradient)
        self.first_value = energy
        its, reason = 0, "DIVERGED_MAXITS"

        def armijo(t: float) -> bool:
            u.copy(trial)
            trial.axpy(-t, direction)
            value = self._energy(i, trial)
            return math.isfinite(value) and energy - value >= 0.25 * t * slope

        for _ in range(self.steps):
            self.h0[i].apply(self.gradient, direction)
            slope = self.gradient.dot(direction)
            if not slope > 0:
                reason = "CONVERGED_GRADIENT"
                break
            ok = armijo(tau)
            halvings = 0
            while not ok and halvings < 40:
                tau *= 0.5
                halvings += 1
                ok = armijo(tau)
            if not ok:
                reason = "DIVERGED_LS_FAILURE"
                break
            if halvings == 0:
                while armijo(2.0 * tau):
                    tau *= 2.0
            u.axpy(-tau, direction)
            energy = self._energy(i, u, self.gradient)
            its += 1
        direction.destroy()
        trial.destroy()
        self.tau[i] = tau
        return DescentReport(its, self.evaluations - before, tau, tau, reason)

    def destroy(self) -> None:
        for tao in self.taos:
            tao.destroy()
        for history in self.histories:
            history.destroy()
        if self.quasi is not None:
            self.quasi.destroy()
        if self.fold_blend is not None:
            self.fold_blend.destroy()
        for h0 in self.h0:
            if h0 is not self.riesz:
                h0.destroy()
        self.gradient.destroy()
        self._x.destroy()
