"""The blend of the quasi-Newton direction where its unit step folds (``-blend``,
solvers/blend.py): the cells that fold get the initial Hessian's direction, the ring around
them half of it, the rest keeps the quasi-Newton direction bit for bit, and nothing folds
after; a direction whose unit step folds nowhere is left alone.  On 1 and 2 ranks."""

from __future__ import annotations

import numpy as np
import pytest
from petsc4py import PETSc

from problems import identity_start, small_problem, smooth_displacement

from petscavg.options import Parameters
from petscavg.solvers.blend import QUIET, FoldBlend
from petscavg.solvers.riesz import RieszMap


def _setup(dim):
    problem, lev, params = small_problem(dim=dim, level=4)
    riesz = RieszMap(lev, params.sigma)
    x = smooth_displacement(lev, 0.05 * lev.h, seed=4)
    g = smooth_displacement(lev, 1.0, seed=5)  # a dual vector
    d0 = lev.dav.createGlobalVec()
    riesz.apply(g, d0)
    scale = 0.1 * lev.h / d0.norm(PETSc.NormType.INFINITY)  # max |d0| = h / 10
    g.scale(scale)
    riesz.apply(g, d0)  # H^-1 g of this g, as the blend computes it
    return problem, lev, riesz, x, g, d0


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_folding_cells_get_the_initial_hessians_direction(dim):
    problem, lev, riesz, x, g, d0 = _setup(dim)
    blend = FoldBlend(problem, [riesz])
    try:
        dist = _centre_distance(lev)
        d = d0.duplicate()
        d0.copy(d)
        dq = d.getArray().reshape(-1, dim)
        dq[dist < 0.5, 0] += 2.0 * lev.h  # x - d moves the centre node 2 h: its cells fold
        d.setArray(dq.ravel())
        quasi = dq.copy()
        assert blend._folding(0, x, d)[1] > 0
        assert d.dot(g) > 0
        blend(0, x, g, d)
        assert blend._folding(0, x, d)[1] == 0  # nothing folds at the unit step
        assert blend.blended == 1
        out = d.getArray().reshape(-1, dim)
        initial = d0.getArray().reshape(-1, dim)
        core, ring, far = dist < 1.5, (dist > 1.5) & (dist < 2.5), dist > 2.5
        assert np.array_equal(out[core], initial[core])
        assert np.allclose(out[ring], 0.5 * (initial[ring] + quasi[ring]), rtol=0, atol=1e-15)
        assert np.array_equal(out[far], quasi[far])
        assert d.dot(g) > 0
    finally:
        blend.destroy()
        riesz.destroy()
        problem.destroy()


@pytest.mark.mpi
def test_a_direction_that_folds_nowhere_is_left_alone():
    problem, lev, riesz, x, g, d0 = _setup(3)
    blend = FoldBlend(problem, [riesz])
    try:
        before = d0.getArray().copy()
        blend(0, x, g, d0)
        assert np.array_equal(d0.getArray(), before)
        assert blend.blended == 0
    finally:
        blend.destroy()
        riesz.destroy()
        problem.destroy()


@pytest.mark.mpi
def test_a_quiet_shape_is_checked_again_after_a_fold():
    """After QUIET checks that found no fold, a shape's steps go unchecked until one of its
    evaluations folds; restart() (with the histories) checks every shape again."""
    problem, lev, riesz, x, g, d0 = _setup(3)
    blend = FoldBlend(problem, [riesz, riesz])
    try:
        for _ in range(QUIET + 3):
            blend(0, x, g, d0)
        assert blend.checked == QUIET
        blend(1, x, g, d0)  # the other shape has its own count
        assert blend.checked == QUIET + 1
        assert np.isinf(problem.shape_energy(0, _folded(lev), _average(lev)).elastic)
        assert problem.folds == [1, 0]
        blend(0, x, g, d0)
        assert blend.checked == QUIET + 2  # checked after the fold, and found none
        blend(0, x, g, d0)
        assert blend.checked == QUIET + 2
        blend.restart()
        blend(0, x, g, d0)
        assert blend.checked == QUIET + 3
    finally:
        blend.destroy()
        riesz.destroy()
        problem.destroy()


def _centre_distance(lev):
    """Each owned node's distance from the centre of the box, in nodes (max norm)."""
    return np.max(np.abs(lev.node_coordinates() - 0.5), axis=1) / lev.h


def _folded(lev):
    """The centre node moved by 2 h along x: its cells fold."""
    u = lev.dav.createGlobalVec()
    dist = _centre_distance(lev)
    arr = np.zeros((dist.size, lev.dim))
    arr[dist < 0.5, 0] = 2.0 * lev.h
    u.setArray(arr.ravel())
    return u


def _average(lev):
    V = lev.da.createGlobalVec()
    V.set(1.0)
    return V


def test_blend_is_on_in_3d_by_default_and_checked():
    from petscavg.errors import UserError

    assert Parameters().blend_for(3) and not Parameters().blend_for(2)
    assert Parameters(blend="on").blend_for(2) and not Parameters(blend="off").blend_for(3)
    with pytest.raises(UserError, match="-blend maybe: expected on, off or auto"):
        Parameters(blend="maybe").validate()


@pytest.mark.mpi
def test_the_counts_restart_with_the_histories():
    """restart_histories (at every checkpoint, interrupted or not) starts every shape's
    count afresh: what a run restarted from a checkpoint has at its start."""
    from petscavg.solvers.deformation import DeformationSolver

    problem, lev, params = small_problem(dim=3, level=4)
    riesz = RieszMap(lev, params.sigma)
    zeros, V, vsolver = identity_start(problem, lev, params)
    solver = DeformationSolver(problem, riesz, 2, "lbfgs", "elastic", blend=True)
    u = lev.dav.createGlobalVec()
    try:
        u.set(0.0)
        for _ in range(3):
            solver.descend(0, u, V)
        blend = solver.fold_blend
        assert blend.checked > 0  # quasi-Newton steps were checked
        blend.quiet = [QUIET] * problem.n_shapes
        problem.folds[1] += 1
        solver.restart_histories()
        assert blend.quiet == [0] * problem.n_shapes and blend._folds == problem.folds
    finally:
        for obj in (u, solver, *zeros, V, vsolver, riesz, problem):
            obj.destroy()
        lev.destroy()
