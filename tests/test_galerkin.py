"""Galerkin coarse stencils (kernels/galerkin.py) against dense triple products, and the
scalar V-cycles' coarse levels assembled from them against PETSc's MatPtAP."""

from __future__ import annotations

import numpy as np
import pytest
from petsc4py import PETSc

from problems import relative_difference

from petscavg.grid.level import create_hierarchy
from petscavg.grid.numbering import stencil_offsets
from petscavg.kernels.galerkin import coarse_box, galerkin_stencil
from petscavg.solvers.riesz import SAFE_DAMPING, RieszMap


def _prolongation_1d(n: int) -> np.ndarray:
    """The Q1 prolongation from (n - 1) / 2 + 1 to n nodes (dense)."""
    nc = (n - 1) // 2 + 1
    P = np.zeros((n, nc))
    for f in range(n):
        if f % 2 == 0:
            P[f, f // 2] = 1.0
        else:
            P[f, f // 2] = P[f, f // 2 + 1] = 0.5
    return P


def _dense(lo, shape, stencil, n) -> np.ndarray:
    """The box stencil as a dense matrix of the whole grid (natural numbering, x fastest);
    entries to nodes outside the grid dropped."""
    d = len(lo)
    A = np.zeros((n**d, n**d))
    offs = stencil_offsets(d)
    box = np.stack(np.meshgrid(*[np.arange(lo[k], lo[k] + shape[k]) for k in range(d)][::-1],
                               indexing="ij")[::-1], axis=-1).reshape(-1, d)
    strides = n ** np.arange(d)
    for o, off in enumerate(offs):
        nb = box + off
        inside = np.all((nb >= 0) & (nb < n), axis=1)
        np.add.at(A, ((box[inside] * strides).sum(1), (nb[inside] * strides).sum(1)),
                  stencil[inside, o])
    return A


@pytest.mark.parametrize("d, n, lo, shape", [
    (2, 17, (0, 0), (17, 17)),      # the whole grid
    (2, 17, (3, 6), (7, 9)),        # a rank's part: odd and even corners
    (3, 9, (0, 0, 0), (9, 9, 9)),
    (3, 17, (5, 2, 8), (6, 7, 9)),
])
def test_coarse_stencil_is_the_dense_triple_product_level_by_level(d, n, lo, shape):
    """P^T A P of a box's stencil (random entries, also towards nodes outside the grid,
    which are dropped) equals the dense product, and so does the next level's from it."""
    rng = np.random.default_rng(7)
    stencil = rng.standard_normal((int(np.prod(shape)), 3**d))
    P1 = _prolongation_1d(n)
    A = _dense(lo, shape, stencil, n)
    for _ in range(2):
        clo, cshape, coarse = galerkin_stencil(np.array(lo), np.array(shape), stencil, n)
        assert np.array_equal((clo, cshape), coarse_box(lo, shape))
        P = P1
        for _ in range(d - 1):
            P = np.kron(P1, P)  # x fastest: the first axis is the innermost factor
        reference = P.T @ A @ P
        nc = (n - 1) // 2 + 1
        ours = _dense(clo, cshape, coarse, nc)
        assert np.abs(ours - reference).max() <= 1e-13 * np.abs(reference).max()
        # every coarse node the box's nodes come from has its row in the coarse box
        rows = np.flatnonzero(np.abs(reference).sum(axis=1))
        lows = np.stack([(rows // nc**k) % nc for k in range(d)], axis=1)
        assert np.all(lows >= clo) and np.all(lows < clo + cshape)
        lo, shape, stencil, n, A, P1 = clo, cshape, coarse, nc, reference, _prolongation_1d(nc)
        if n < 5:
            break


@pytest.mark.mpi
@pytest.mark.parametrize("d", [2, 3])
def test_every_coarse_level_of_a_model_is_petscs_triple_product(d):
    """The scalar V-cycle of a model with weights varying over six decades (a barrier's
    spread): at set-up and after an update, every coarse level is MatPtAP of the level
    above's assembled operator to rounding, on any number of ranks."""
    lev = create_hierarchy(PETSc.COMM_WORLD, d, 2, 5 if d == 2 else 4)[-1]
    centres = lev.x0 + 0.5 * lev.h
    ncell, nq = lev.corner.shape[0], lev.wq.shape[0]

    def weights(seed):  # functions of the cells' centres: the same on any number of ranks
        phase = np.sin(centres @ (np.arange(1, d + 1) * (17.0 + seed)))
        return (np.full((ncell, nq), 3.0),
                np.repeat(10.0 ** (3.0 + 3.0 * phase)[:, None], nq, axis=1))

    model = RieszMap(lev, 0.05, scale=1.0, model=weights(0), damping=SAFE_DAMPING)
    pc = model.ksp.getPC()
    assert pc.getMGLevels() == lev.level - 1
    for seed in (0, 1):
        if seed:
            model.update(weights(seed))
        fine = lev.weighted_operator(*model._weights(weights(seed)))
        for k in range(pc.getMGLevels() - 1, 0, -1):
            reference = fine.ptap(pc.getMGInterpolation(k))
            ours, _ = pc.getMGSmoother(k - 1).getOperators()
            assert relative_difference(ours, reference) <= 1e-13
            fine.destroy()
            fine = reference
        fine.destroy()
    model.destroy()
    lev.destroy()


def test_a_v_cycle_of_one_level_has_no_coarse_levels_to_compute():
    """With the coarsest level the level itself (PCMG of one level, as -help sets one up),
    there is nothing to coarsen: the set-up and a renewal go through and the map gives a
    finite, nonzero field (before, the coarse grids of no coarse level raised a KeyError
    and -help failed)."""
    lev = create_hierarchy(PETSc.COMM_WORLD, 2, 3, 3)[-1]
    riesz = RieszMap(lev, 0.05, coarsest=lev.level)
    assert riesz.ksp.getPC().getMGLevels() == 1
    assert lev.coarse_grids(1) == []
    riesz.update((1.0, 0.0))
    b = lev.dav.createGlobalVec()
    b.set(1.0)
    x = b.duplicate()
    riesz.apply(b, x)
    assert np.all(np.isfinite(x.getArray())) and x.norm() > 0
    for obj in (b, x, riesz):
        obj.destroy()
    lev.destroy()
