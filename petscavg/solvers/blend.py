"""The quasi-Newton direction where its unit step would fold: blended towards H_i^-1 g there
(``-blend``, ``-descent lbfgs``).

A shape that the descent compresses towards det = 0 limits every step of its line search:
the L-BFGS direction d, good elsewhere, is too long on the few cells at the bottom of the
volume term's barrier, and the step along the whole of d is halved until those cells stay
above the det floor (``-det_floor``).  Measured on five KiTS19 kidneys at 65^3 (level 6 from
one level-5 result, 2 ranks): the worst input's steps were 2^-4 to 2^-7 of d at every
alternation, every rejected trial of the line searches (all of them) a fold or the floor,
none Armijo's; that input held 78 % of the stopping test's |g|^2 after 200 alternations.
The initial Hessian's direction d0 = H_i^-1 g on its own takes whole steps there (no history:
every step accepted at length 1), the pairs of the history are what stretch d.

So before the line search, where the unit step x - d folds a cell or takes it below the
floor, the direction on that cell's nodes becomes d0, and on the ring of nodes around them
(d0 + d) / 2; the cells that still fold are added, at most ``ROUNDS`` times; the line search
then runs along the blended direction as before (and backs off from whatever still folds).
Elsewhere d is unchanged, and where nothing folds at the unit step (the bars, all of their
steps) the direction is d, bit for bit.  A blend that is no longer a descent direction
(g^T d <= 0) is dropped.  The pair (s, y) that the step gives the history is the step taken,
as always, so the history stays one of BFGS.  A stationary point is one with the blend or
without it: the blend only changes the directions.

Measured (2 ranks, the default settings otherwise; README "Steps that fold"): five KiTS19
kidneys with inputs/kidneys3d.opts at the default levels 4-6, one run after the other,
516.5 s with the blend as it is against 675.7 s without it (65^3 converged in 122
alternations and 2069 evaluations against 172 and 3787, to energy 6.733539e6 against
6.733544e6; mean / worst Dice 0.972 / 0.960 both), and in an earlier run 778.4 s with
every unit step checked (no ``QUIET``, below; 142 alternations, 2518 evaluations); two
cylinders (inputs/cylinders3d.opts) 106.4 s against 103.5 s, 62 alternations at 65^3 either
way, the same energy to 1e-6.  In 2D, where a unit step folds only at det 0 (no floor with the
tangent model), it went both ways, and the quiet shapes below made it worse (with every
step checked in brackets): MPEG-7 Bone-1, 10, 11 68.1 s (29.0 s) against 43.2 s without,
level 7 at the 200-alternation cap in the first and the last, every level converged in
the second; apple-1,2 63.8 s (33.5 s) against 29.0 s, two levels at the cap (two) against
none; horse-1,2 14.8 s (18.3 s) against 21.6 s, every level converged in all three.
So ``-blend auto`` (the default) is on in 3D and off in 2D.

Cost: an application of H_i^-1 (one V-cycle) and a pass over the cells' corners for a step
whose unit trial folds, and a pass over the changed cells per round.  The check itself is a
pass over the corners (about 130 ns per cell in 3D when this was measured, 35 since the corners
are taken in runs of cells, ``kernels/corners.py``):
on five kidneys at 33^3 it took 8.1 s of the descents' 61 s, and 167 of its 3900 checks
found a fold.  So a shape whose last ``QUIET`` checks found none is checked again only after
a trial of its line searches has folded (the energy counts them, ``LevelProblem.folds``):
3.2 s there.  The counts start afresh with the quasi-Newton histories, so that a level
continued from a checkpoint goes on exactly as one never interrupted.
Memory: three vectors of the level, shared by every shape.
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc
from scipy import ndimage

from ..kernels.corners import fold_cells
from ..profiling import event

# rounds of blending (each adds the cells that still fold)
ROUNDS = 6
# a shape whose unit steps folded at none of its last QUIET checks is checked again only
# after a trial of one of its line searches folds
QUIET = 8


class FoldBlend:
    """``blend(i, x, g, d)``: d (the direction of the step x - d, d = H g) blended in place
    towards ``h0[i]``'s H_i^-1 g on the cells where the unit step folds.  Collective."""

    def __init__(self, problem, h0: list):
        self.problem = problem
        self.h0 = h0
        lev = problem.level
        self.trial = lev.dav.createGlobalVec()
        self.d0 = lev.dav.createGlobalVec()
        self.marks = lev.da.createGlobalVec()
        # the owned nodes within the ghosted local array (z, y, x order)
        self._owned = tuple(slice(s - gs, e - gs) for (s, e), (gs, _)
                            in zip(lev.ranges[::-1], lev.ghost_ranges[::-1]))
        self._out = np.empty(max(lev.num_cells, 1), dtype=np.int64)
        self._box = np.ones((3,) * lev.dim, dtype=bool)  # a node and its 3^d - 1 neighbours
        self.blended = 0  # directions blended (counts for the tests and for profiling)
        self.checked = 0  # unit steps checked for folds
        self.restart()

    def restart(self) -> None:
        """Every shape checked from its next step on (with the quasi-Newton histories: a
        level continued from a checkpoint goes on as one never interrupted)."""
        self.quiet = [0] * self.problem.n_shapes  # checks since the last that found a fold
        self._folds = list(self.problem.folds)  # the shapes' folded evaluations so far

    def _folding(self, i: int, x: PETSc.Vec, d: PETSc.Vec, cells=None) -> tuple:
        """The owned cells (of ``cells``, or all) where x - d folds or falls below shape i's
        floor, and how many over all ranks."""
        lev = self.problem.level
        self.trial.waxpy(-1.0, d, x)
        ug = lev.ghosted(self.trial, dof=lev.dim)
        corner = lev.corner if cells is None else np.ascontiguousarray(lev.corner[cells])
        count = fold_cells(ug, corner, lev.h, self.problem.barrier(i), self._out)
        found = self._out[:count].copy()
        total = lev.comm.tompi4py().allreduce(count)
        return (found if cells is None else cells[found]), total

    def _ghosted_marks(self, marked: np.ndarray) -> np.ndarray:
        """The nodes marked on any rank (``marked``: this rank's ghosted marks, 0 or 1),
        as a ghosted boolean array in (z, y, x) order."""
        lev = self.problem.level
        loc = lev.da.getLocalVec()
        loc.setArray(marked)
        self.marks.set(0.0)
        lev.da.localToGlobal(loc, self.marks, addv=PETSc.InsertMode.ADD_VALUES)
        lev.da.globalToLocal(self.marks, loc)
        out = loc.getArray(readonly=True).reshape(lev.ghost_shape[::-1]) > 0
        lev.da.restoreLocalVec(loc)
        return out

    def __call__(self, i: int, x: PETSc.Vec, g: PETSc.Vec, d: PETSc.Vec) -> None:
        with event("blend"):  # -log_view
            self._blend(i, x, g, d)

    def _blend(self, i: int, x: PETSc.Vec, g: PETSc.Vec, d: PETSc.Vec) -> None:
        folded = self.problem.folds[i] != self._folds[i]  # since shape i's last step
        self._folds[i] = self.problem.folds[i]
        if self.quiet[i] >= QUIET and not folded:
            return
        self.checked += 1
        cells, total = self._folding(i, x, d)
        if total == 0:
            self.quiet[i] += 1
            return
        self.quiet[i] = 0
        lev = self.problem.level
        self.h0[i].apply(g, self.d0)
        dq = d.getArray(readonly=True).reshape(-1, lev.dim).copy()
        d0 = self.d0.getArray(readonly=True).reshape(-1, lev.dim)
        marked = np.zeros(lev.num_ghost)
        for _ in range(ROUNDS):
            marked[lev.corner[cells].ravel()] = 1.0
            core = self._ghosted_marks(marked)
            marked[:] = core.ravel()
            ring = ndimage.binary_dilation(core, self._box)  # within one node (box) of one
            alpha = (1.0 - 0.5 * (core.astype(float) + ring))[self._owned].ravel()
            d.setArray((d0 + alpha.reshape(-1, 1) * (dq - d0)).ravel())
            # only the cells with a changed corner can fold anew (alpha of the ghosts from
            # their owners: a ghost's ring may hold nodes this rank does not see)
            self.marks.setArray(alpha)
            changed = np.flatnonzero((lev.ghosted(self.marks)[lev.corner] < 1.0).any(axis=1))
            cells, total = self._folding(i, x, d, changed)
            if total == 0:
                break
        if d.dot(g) > 0.0:
            self.blended += 1
        else:  # not a descent direction: the quasi-Newton one after all
            d.setArray(dq.ravel())

    def destroy(self) -> None:
        for vec in (self.trial, self.d0, self.marks):
            vec.destroy()
