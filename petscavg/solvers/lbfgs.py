"""Limited-memory BFGS for the deformations, all shapes on one TAO: the memory of a shape's
descent is its quasi-Newton history alone.

TAO LMVM keeps 16 vectors of a deformation's size per TAO besides the solution and the
gradient (measured with PETSc 3.18, a history of 3 pairs: its direction, step, last iterate
and gradient, the matrix's 2 x 3 pairs and its last iterate, gradient and work vector, the
line search's trial), and the descent needs one TAO per shape to keep each shape's history
from one alternation to the next.  Here one TAO of the python type (``TAOPYTHON``) serves
every shape in turn: PETSc's loop and line search (``-phi_tao_ls_type``, Armijo by default,
which backs off from folds), with the direction computed by :class:`QuasiNewton`'s
``step``, from the history of the shape being descended.  Per shape that is 2 m vectors
(m = ``-phi_tao_lmvm_mat_lmvm_hist_size``, filled as the pairs come), in single precision in
3D (``SINGLE_PRECISION``: half their memory; the pairs rounded, the inverse Hessian exactly
BFGS's of the rounded pairs, the energy and gradient of every step exact); shared, the TAO's
step direction and line-search trial and the last iterate, gradient and work vector here.

The direction is LMVM's: the two-loop recursion of BFGS with the initial Hessian H_i (the
shape's Riesz map or model, applied inverted) as J0 and no scaling, a pair (s, y) kept when
s^T y > eps s^T s (eps = machine epsilon^(2/3), PETSc's), the oldest pair dropped when the
history is full.  A direction that is not one of descent (g^T d <= 0 or not finite) clears
the history and takes d = H_i^-1 g, as LMVM does.  Where LMVM differs: after a failed line
search from a quasi-Newton step it clears the history and tries the gradient step H_i^-1 g
once more within the same solve; here :meth:`QuasiNewton.descend` does that with a second
TAO solve from the restored iterate (one evaluation more, to recompute the gradient there).
And PETSc 3.18's LMVM takes that retry's direction from a stale vector (``MatSolve`` into
the gradient, not the direction) and the non-descent fallback without J0 (the dual vector
itself); here both are H_i^-1 g.  On the common path (every line search succeeds, every
direction descends) the steps within one solve are LMVM's, bit for bit, with histories
in double precision (the same vector operations in the same order).  Between solves they differ: LMVM makes the pair of a
solve's last step at the start of the next one, with the gradient of the new V (the
v-step in between changed the objective); here it is made at the end of the step, with the
gradient the line search computed, so that every pair is of one objective.

A failed line search: PETSc 3.18's loop of the python type goes on from the search's last
trial (a fold, perhaps) as if it had succeeded, later versions stop with
DIVERGED_LS_FAILURE before ``postStep``.  So ``postStep`` takes a step that did not lower
the objective for a failure and stops the TAO, and :meth:`QuasiNewton.descend` puts the
iterate where the step started back in either case.
"""

from __future__ import annotations

import math

import numpy as np
from petsc4py import PETSc

from .. import compat

# s^T y > EPS s^T s keeps a pair (MatUpdate_LMVMBFGS; s^T y > 0 where s^T s < EPS)
EPS = float(np.finfo(float).eps) ** (2.0 / 3.0)
# the histories in single precision, by dimension (History): 3D, where the pairs of 5 shapes
# at 129^3 take 770 MB per rank on 2 ranks in double precision
SINGLE_PRECISION = {2: False, 3: True}


class History:
    """One shape's quasi-Newton pairs (s, y, s^T y), the oldest first; at most ``size``.

    ``single``: the pairs kept in single precision (numpy arrays of the rank's part), half
    the memory; s^T y is then that of the rounded pair, so each pair kept is an exact BFGS
    update of the inverse Hessian (positive definite while s^T y > 0) and the direction
    only the preconditioner of a step whose energy and gradient stay exact.  Otherwise
    PETSc vectors, made as pairs come and reused once the history is full or cleared."""

    def __init__(self, size: int, single: bool = False):
        self.size = size
        self.single = single
        self.pairs: list = []
        self._spare: list = []

    def __len__(self) -> int:
        return len(self.pairs)

    def clear(self) -> None:
        if not self.single:
            self._spare.extend(pair[:2] for pair in self.pairs)
        self.pairs = []

    def push(self, s: PETSc.Vec, y: PETSc.Vec) -> None:
        """Keep a copy of the pair if it passes the curvature test (s^T y > EPS s^T s, or
        > 0 where s^T s < EPS), dropping the oldest when full."""
        if self.size <= 0:
            return
        if self.single:
            s32 = s.getArray(readonly=True).astype(np.float32)
            y32 = y.getArray(readonly=True).astype(np.float32)
            s64 = s32.astype(float)  # the rounded pair's products, in double precision
            local = np.array([np.dot(s64, y32.astype(float)), np.dot(s64, s64)])
            sy, ss = (float(x) for x in s.getComm().tompi4py().allreduce(local))
        else:
            sy, ss = s.dot(y), s.dot(s)
        if not sy > (EPS * ss if ss >= EPS else 0.0):
            return
        if self.single:
            if len(self.pairs) == self.size:
                self.pairs.pop(0)
            self.pairs.append((s32, y32, sy))
            return
        if len(self.pairs) == self.size:
            slot = self.pairs.pop(0)[:2]
        elif self._spare:
            slot = self._spare.pop()
        else:
            slot = (s.duplicate(), y.duplicate())
        s.copy(slot[0])
        y.copy(slot[1])
        self.pairs.append((slot[0], slot[1], sy))

    def dot(self, k: int, which: int, vec: PETSc.Vec) -> float:
        """s_k^T vec (which 0) or y_k^T vec (which 1).  Collective."""
        item = self.pairs[k][which]
        if not self.single:
            return item.dot(vec)
        local = float(np.dot(vec.getArray(readonly=True), item.astype(float)))
        return vec.getComm().tompi4py().allreduce(local)

    def axpy(self, k: int, which: int, alpha: float, vec: PETSc.Vec) -> None:
        """vec += alpha s_k (which 0) or alpha y_k (which 1).  Not collective."""
        item = self.pairs[k][which]
        if not self.single:
            vec.axpy(alpha, item)
            return
        with vec as arr:
            arr += alpha * item.astype(float)

    def destroy(self) -> None:
        self.clear()
        for s, y in self._spare:
            s.destroy()
            y.destroy()
        self._spare = []


class QuasiNewton:
    """The TAOPYTHON context: ``step`` is the L-BFGS direction of the shape set by
    :meth:`descend` (no method may be called ``solve``: TAO would call it instead of its
    own loop).  ``objective(tao, x, g) -> f`` is the TAO's objective and gradient, through
    :meth:`objective_gradient`, which notes the value of the last evaluation (the line
    search ends on the point it returns).  Collective (every rank descends the same
    shape)."""

    def __init__(self, gradient: PETSc.Vec, objective):
        self.gradient = gradient  # the TAO's (its objective writes it)
        self._objective = objective
        self.x_old = gradient.duplicate()
        self.g_old = gradient.duplicate()
        self.work = gradient.duplicate()
        self.history: History | None = None
        self.h0 = None  # apply(dual, primal): primal = H^-1 dual
        self.stepped = False  # x_old, g_old hold the iterate where the last step started
        self.failed = False  # postStep found the last line search failed
        self.quasi_newton = False  # the last direction used pairs of the history
        self.value = math.nan  # of the last evaluation
        self._start_value = math.nan  # at x_old
        # blend(x, g, d): a quasi-Newton d adjusted where the unit step x - d folds (blend.py)
        self.blend = None

    def objective_gradient(self, tao, x: PETSc.Vec, g: PETSc.Vec) -> float:
        self.value = self._objective(tao, x, g)
        return self.value

    def step(self, tao, x: PETSc.Vec, g: PETSc.Vec, d: PETSc.Vec) -> None:
        """d = -H g, H the shape's L-BFGS inverse Hessian; x, g saved for the pair."""
        history = self.history
        self._direction(g, d)
        slope = d.dot(g)
        if not (slope > 0.0 and math.isfinite(slope)):
            history.clear()
            self.h0(g, d)
        self.quasi_newton = len(history) > 0
        if self.quasi_newton and self.blend is not None:
            self.blend(x, g, d)
        d.scale(-1.0)
        x.copy(self.x_old)
        g.copy(self.g_old)
        self._start_value = self.value  # the evaluation at x: the start or the last search's
        self.stepped = True

    def postStep(self, tao) -> None:
        """After the line search: the pair (s, y) of the step, both of this V (in place:
        x_old and g_old are free until the next step).  A search that did not lower the
        objective failed (PETSc 3.18's loop carries on after a failed search, from its last
        trial, a fold perhaps): the TAO stops with DIVERGED_LS_FAILURE, x_old kept for
        :meth:`descend` to restore."""
        if not self.value < self._start_value:
            tao.setConvergedReason(compat.TAO_REASON.DIVERGED_LS_FAILURE)
            self.failed = True  # and counted as an iteration by TAO
            return
        s, y = self.x_old, self.g_old
        s.aypx(-1.0, tao.getSolution())
        y.aypx(-1.0, self.gradient)
        self.stepped = False
        self.history.push(s, y)

    def _direction(self, g: PETSc.Vec, d: PETSc.Vec) -> None:
        """d = H g by the two-loop recursion (MatSolve_LMVMBFGS), J0^-1 = the shape's h0."""
        history = self.history
        g.copy(d)
        alpha = [0.0] * len(history)
        for k in reversed(range(len(history))):
            alpha[k] = history.dot(k, 0, d) / history.pairs[k][2]
            history.axpy(k, 1, -alpha[k], d)
        self.h0(d, self.work)
        for k in range(len(history)):
            beta = history.dot(k, 1, self.work) / history.pairs[k][2]
            history.axpy(k, 0, alpha[k] - beta, self.work)
        self.work.copy(d)

    def descend(self, tao: PETSc.TAO, u: PETSc.Vec, history: History, h0, steps: int) -> tuple:
        """At most ``steps`` steps from u (updated in place) with this history and initial
        Hessian; after a failed line search from a quasi-Newton step, u back at the last
        iterate, the history cleared and the rest of the steps from there.  Returns (steps
        taken, a failed one not counted; TAO's reason of the last solve; the last accepted
        step length, 0 after a failure, as LMVM reports it).  Collective."""
        self.history, self.h0 = history, h0
        taken = 0
        while True:
            self.stepped = self.quasi_newton = self.failed = False
            tao.setMaximumIterations(max(steps - taken, 0))
            tao.setSolution(u)
            tao.solve(u)
            taken += tao.getIterationNumber() - int(self.failed)
            reason = tao.getConvergedReason()
            # (PETSc 3.18 turns a failure on the last allowed step into DIVERGED_MAXITS)
            if not (self.failed or reason == compat.TAO_REASON.DIVERGED_LS_FAILURE):
                return taken, reason, compat.tao_step_length(tao)
            if self.stepped:  # the line search's trial is not an iterate: back to the last
                self.x_old.copy(u)
            if not self.quasi_newton or taken >= steps:
                return taken, compat.TAO_REASON.DIVERGED_LS_FAILURE, 0.0
            history.clear()

    def destroy(self, tao=None) -> None:
        """Free the work vectors (PETSc calls it with the TAO when the TAO is destroyed)."""
        for vec in (self.x_old, self.g_old, self.work):
            vec.destroy()
