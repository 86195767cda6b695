"""A scalar operator held as the rows of its owned nodes (``grid.stencil.StencilOperator``)
against the assembled matrix of the same weights, on any number of ranks."""

from __future__ import annotations

import numpy as np
import pytest
from petsc4py import PETSc
from problems import relative_difference, small_problem, smooth_displacement, smooth_scalar

from petscavg.grid.level import create_hierarchy
from petscavg.grid.stencil import StencilOperator


def _weights(lev):
    """Mass and stiffness weights at the Gauss points, functions of their coordinates (the
    same on any partition), the stiffness 1e8 times the mass and varying by 1e4 (the
    models' soft exterior)."""
    x = lev.x0[:, None, :] + lev.xq[None, :, :]
    r = np.linalg.norm(x - 0.5, axis=2)
    mass = 1.0 + 0.5 * np.sin(7.0 * x[..., 0])
    stiff = 1e8 * np.where(r < 0.3, 1.0, 1e-4) * (1.0 + 0.3 * np.cos(5.0 * x[..., 1]))
    return mass, stiff


def _field(lev, smooth: bool) -> PETSc.Vec:
    x = lev.node_coordinates()
    k = np.array([1.0, 2.0, 3.0])[: lev.dim]
    rough = np.sin(x @ (12.9898 * np.array([3.0, 7.0, 11.0])[: lev.dim]))
    values = np.cos(np.pi * x @ k) if smooth else rough
    vec = lev.da.createGlobalVec()
    vec.setArray(values)
    return vec


@pytest.mark.mpi
@pytest.mark.parametrize("dim, level", [(2, 5), (3, 4)])
def test_rows_apply_the_assembled_operator(dim, level):
    """A x of the rows against the assembled matrix: 1e-6 relative on a rough and on a
    smooth x; the row sums A 1 as the assembled matrix's to 1e-13 of sum_o |a_ro| (rounding
    the entries alone leaves 1e-7 of it); the diagonal (which takes the rounding of the
    row's other entries) to 1e-6 of sum_o |a_ro|."""
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, level, level)[0]
    mass, stiff = _weights(lev)
    A = lev.weighted_operator(mass, stiff)
    op = StencilOperator(lev)
    lo, shape, stencil = lev.weighted_stencil(mass, stiff)
    op.set_rows(lo, shape, stencil)
    y, z = A.createVecLeft(), A.createVecLeft()
    for smooth in (False, True):
        x = _field(lev, smooth)
        A.mult(x, y)
        op.mat.mult(x, z)
        z.axpy(-1.0, y)
        assert 0 < z.norm() <= 1e-6 * y.norm(), (smooth, z.norm() / y.norm())
    one = A.createVecRight()
    one.set(1.0)
    A.mult(one, y)
    op.mat.mult(one, z)
    size = lev.owned_rows(lo, shape, np.abs(stencil), np.empty_like(op.rows, dtype=float))
    error = np.abs(z.getArray() - y.getArray())
    assert np.all(error <= 1e-13 * size), (error / size).max()
    rounded = np.abs(stencil.astype(np.float32).astype(float) - stencil).sum(axis=1)
    assert rounded.max() > 1e-9 * np.abs(stencil).sum(axis=1).max()  # the bound means something
    d1, d2 = A.getDiagonal(), op.mat.getDiagonal()  # it takes the off-diagonals' rounding
    assert np.all(np.abs(d2.getArray() - d1.getArray()) <= 1e-6 * size)
    for obj in (A, y, z, one, d1, d2):
        obj.destroy()
    op.destroy()
    lev.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim, level", [(2, 5), (3, 4)])
def test_length_and_v_system_without_a_length_matrix(dim, level):
    """L[V] from the length's element matrix cell by cell is V^T L V - (2 V - 1)^T M 1 / (4
    eps) with the assembled L = eps K + M / (4 eps) (to 1e-12), and the v-system built in
    one stencil is mu L plus the mismatch terms of the assembled C1-free construction: with
    gamma = 0 it is mu L itself (to 1e-12)."""
    problem, lev, params = small_problem(dim, level, gamma=0.0, mu=0.7)
    eps = problem.eps
    L = lev.weighted_operator(1.0 / (4.0 * eps), eps)
    V = smooth_scalar(lev, 3)
    LV = V.duplicate()
    L.mult(V, LV)
    m1 = lev.mass_times_one()
    expected = V.dot(LV) + (m1.sum() - 2.0 * V.dot(m1)) / (4.0 * eps)
    assert problem.length(V) == pytest.approx(expected, rel=1e-12)
    A, b = problem.create_vsystem()
    us = [smooth_displacement(lev, 0.02, seed=s) for s in range(problem.n_shapes)]
    problem.vsystem(us, A, b)
    L.scale(params.mu)
    A.axpy(-1.0, L)
    assert A.norm(PETSc.NormType.FROBENIUS) <= 1e-12 * L.norm(PETSc.NormType.FROBENIUS)
    for obj in [L, V, LV, m1, b] + us:
        obj.destroy()
    problem.destroy()
    lev.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_v_system_rows_are_the_assembled_matrix(dim):
    """The v-system held as the rows of the owned nodes (``create_vsystem(rows=True)``, set by
    one scatter from a box that reaches beyond the ghosts: displacements of up to 6 cells) is the
    assembled matrix to rounding, and its boundary elimination is MatZeroRowsColumns's (the
    operator and the right-hand side)."""
    level = 5 if dim == 2 else 4
    problem, lev, params = small_problem(dim, level, gamma=3.0, mu=0.7)
    us = [smooth_displacement(lev, 6 * lev.h, seed=s) for s in range(problem.n_shapes)]
    A, b = problem.create_vsystem()
    problem.vsystem(us, A, b)
    rows, c = problem.create_vsystem(rows=True)
    problem.vsystem(us, rows, c)
    assert isinstance(rows, StencilOperator)
    assert c.equal(b)
    ours = rows.assembled()
    assert relative_difference(ours, A) <= 1e-15
    x, y, z = smooth_scalar(lev, 3), b.duplicate(), b.duplicate()
    A.mult(x, y)
    rows.mult(x, z)
    z.axpy(-1.0, y)
    assert z.norm() <= 1e-14 * y.norm()
    # V = 1 on the boundary, as the v-step imposes it
    nodes = lev.box_nodes(*lev.owned_box())
    start = A.getOwnershipRange()[0]
    boundary = (start + np.flatnonzero(np.any((nodes == 0) | (nodes == lev.n - 1), axis=1))
                ).astype(PETSc.IntType)
    assert PETSc.COMM_WORLD.tompi4py().allreduce(boundary.size) > 0
    ones = b.duplicate()
    ones.set(1.0)
    A.zeroRowsColumns(boundary, diag=1.0, x=ones, b=b)
    rows.eliminate_boundary(c)
    c.axpy(-1.0, b)
    assert c.norm() <= 1e-14 * b.norm()
    eliminated = rows.assembled()
    assert relative_difference(eliminated, A) <= 1e-15
    for obj in [A, b, c, x, y, z, ones, ours, eliminated, rows] + us:
        obj.destroy()
    problem.destroy()
    lev.destroy()
