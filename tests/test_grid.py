"""Grid levels: numbering, quadrature, mass and stiffness matrices, prolongation."""

import numpy as np
import pytest
from petsc4py import PETSc

from petscavg.grid.level import create_hierarchy


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_numbering_matches_petsc_ao(dim):
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, 3, 3)[0]
    lo, shape = np.array([1] * dim), np.array([6] * dim)
    ours = lev.box_index(lo, shape).ravel()
    nodes = lev.box_nodes(lo, shape)
    natural = (nodes * np.cumprod([1] + [lev.n] * (dim - 1))).sum(axis=1)
    assert np.array_equal(lev.da.getAO().app2petsc(natural.astype(PETSc.IntType)), ours)
    assert np.array_equal(lev.petsc_index(nodes), ours)
    outside = lev.box_index(np.array([-1] * dim), np.array([2] * dim))
    assert outside.ravel()[0] == -1 and outside.ravel()[-1] >= 0


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_mass_and_stiffness(dim):
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, 3, 3)[0]
    one = lev.da.createGlobalVec()
    one.set(1.0)
    x = lev.da.createGlobalVec()
    x.setArray(lev.node_coordinates()[:, 0])
    m1, k1 = one.duplicate(), one.duplicate()
    lev.mass().mult(one, m1)
    lev.stiffness().mult(one, k1)
    assert abs(m1.sum() - 1.0) < 1e-12  # |Omega| = 1
    assert k1.norm() < 1e-12  # constants have no energy
    kx = x.duplicate()
    lev.stiffness().mult(x, kx)
    assert abs(x.dot(kx) - 1.0) < 1e-12  # int |grad x|^2 = 1


@pytest.mark.mpi
@pytest.mark.parametrize("dim, exact", [(2, 1.0 / 6.0), (3, 1.0 / 12.0)])
def test_gauss_rule_integrates_a_cubic_monomial(dim, exact):
    """The level's Gauss rule on the owned cells, summed over the ranks: int x^2 y (z) over
    Omega = 1/6 (1/12), exact for the 2-point rule (degree 3 per direction).  Wrong points,
    weights, cell origins or a cell counted twice or never would change the sum."""
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, 3, 3)[0]
    points = lev.x0[:, None, :] + lev.xq[None, :, :]  # (ncell, nq, d)
    integrand = points[..., 0] ** 2 * np.prod(points[..., 1:], axis=-1)
    local = float(np.sum(lev.wq[None, :] * integrand))
    total = lev.comm.tompi4py().allreduce(local)
    assert abs(total - exact) < 1e-14, (total, exact)
    lev.destroy()


@pytest.mark.mpi
def test_prolongation_is_exact_for_affine_fields():
    coarse, fine = create_hierarchy(PETSc.COMM_WORLD, 2, 3, 4)
    interp, _ = coarse.da.createInterpolation(fine.da)
    vc = coarse.da.createGlobalVec()
    xc = coarse.node_coordinates()
    vc.setArray(0.3 + 2 * xc[:, 0] - xc[:, 1])
    vf = fine.da.createGlobalVec()
    interp.mult(vc, vf)
    xf = fine.node_coordinates()
    assert np.allclose(vf.getArray(), 0.3 + 2 * xf[:, 0] - xf[:, 1], atol=1e-14)


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_each_rank_holds_its_block_of_the_distances(dim):
    """Rank 0 holds the raster, the others its summary; after distribute_distances every
    rank answers the signed distance at its owned nodes of every level from its block, with
    the values of the whole field, and after release_rasters no rank holds a raster."""
    from petscavg.inputs.shapes import generated_shape
    from petscavg.model.phasefields import distribute_distances, release_rasters

    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    levels = create_hierarchy(comm, dim, 2, 4)
    spec = "bar:118" if dim == 2 else "cylinder:120"
    whole = generated_shape(spec, 17)  # every rank: the reference
    shape = generated_shape(spec, 17) if mpi.rank == 0 else generated_shape(spec, 17).summary()
    assert (shape.mask is None) == (mpi.rank != 0)
    distribute_distances([shape], levels, comm)
    for level in levels:
        points = level.node_coordinates()
        assert np.array_equal(shape.signed_distance(points), whole.signed_distance(points))
    blocks = mpi.allgather(shape._local.values.size)
    if mpi.size > 1:
        assert max(blocks) < whole.mask.size  # no rank holds the whole field
    release_rasters([shape])
    assert shape.mask is None and shape.digest() == whole.digest()
