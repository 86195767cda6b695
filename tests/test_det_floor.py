"""The det floor of the descents (``-det_floor``): a trial step whose smallest det falls below
a fraction of the smallest det where the descent started is rejected like a fold.

The shapes are generated and the fields are functions of the node coordinates, so the tests
marked ``mpi`` give the same numbers on any number of ranks.
"""

from __future__ import annotations

import math

import pytest
from problems import identity_start, run_cli, small_problem, smooth_displacement

from petscavg.options import DEFAULT_DET_FLOOR, Parameters
from petscavg.solvers.deformation import DeformationSolver
from petscavg.solvers.riesz import RieszMap


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_floor_rejects_like_a_fold_and_the_memo_follows_it(dim):
    """Above the floor the energy is the same numbers, from the remembered evaluation; a
    floor above every det makes the same displacement a fold (infinite, zero gradient),
    although a finite evaluation of it is remembered; without the floor it is finite again."""
    problem, lev, _ = small_problem(dim, 3 if dim == 3 else 4)
    u = smooth_displacement(lev, 0.05)
    V = lev.da.createGlobalVec()
    V.set(0.5)
    g = u.duplicate()
    free = problem.shape_energy(0, u, V, grad=g)
    assert math.isfinite(free.elastic) and 0.0 < free.min_det < 1.0
    count = problem.evaluations
    problem.det_floor[0] = 0.5 * free.min_det  # below every det: the remembered answer
    again = problem.shape_energy(0, u, V, grad=g)
    assert again == free and problem.evaluations == count
    problem.det_floor[0] = 10.0  # above every det
    folded = problem.shape_energy(0, u, V, grad=g)
    assert folded.elastic == math.inf and g.norm() == 0.0
    assert problem.evaluations == count + 1
    problem.det_floor[0] = 0.0
    back = problem.shape_energy(0, u, V, grad=g)
    assert back == free and g.norm() > 0.0
    for obj in (u, V, g, problem):
        obj.destroy()
    lev.destroy()


def _descents(problem, lev, params, floor: float, count: int = 3):
    """Shape 1's smallest det before and after each of ``count`` descents of the elastic
    model from the identity (V optimal for the undeformed shapes), and its energies."""
    riesz = RieszMap(lev, params.sigma)
    us, V, vsolver = identity_start(problem, lev, params)
    solver = DeformationSolver(problem, riesz, 2, "lmvm", "elastic", det_floor=floor)
    out = []
    for _ in range(count):
        start = problem.shape_energy(1, us[1], V)
        report = solver.descend(1, us[1], V)
        end = problem.shape_energy(1, us[1], V)
        out.append((start.min_det, end.min_det, problem.objective(1, start),
                    problem.objective(1, end), report.step))
        assert problem.det_floor[1] == 0.0  # the floor holds within a descent only
    for obj in (*us, V, solver, vsolver, riesz):
        obj.destroy()
    return out


@pytest.mark.mpi
def test_descent_keeps_the_floor_and_still_descends():
    """With the floor at 0.99 the bent bar's descents from the identity keep every det
    above 0.99 of where each started, and the energy still falls at every descent; without
    it the first descents go below that (so the floor was reached and cut the steps)."""
    problem, lev, params = small_problem(2, 5)
    free = _descents(problem, lev, params, 0.0)
    problem.destroy()
    problem, lev2, params = small_problem(2, 5)
    held = _descents(problem, lev2, params, 0.99)
    problem.destroy()
    assert any(end < 0.99 * start for start, end, *_ in free), free
    for start, end, e0, e1, step in held:
        assert end >= 0.99 * start, held
        assert e1 < e0 and step > 0.0, held
    assert held != free
    lev.destroy()
    lev2.destroy()


def test_default_floor_follows_the_initial_hessian():
    """-1 (the default): the floor for the models at the identity and for the tangent model
    in 3D, none for the tangent model in 2D and for the metric; a value given is used with
    any model."""
    params = Parameters()
    for dim in (2, 3):
        assert params.det_floor_for("elastic", dim) == DEFAULT_DET_FLOOR
        assert params.det_floor_for("anisotropic", dim) == DEFAULT_DET_FLOOR
        assert params.det_floor_for("metric", dim) == 0.0
    assert params.det_floor_for("tangent", 2) == 0.0
    assert params.det_floor_for("tangent", 3) == DEFAULT_DET_FLOOR
    assert Parameters(det_floor=0.5).det_floor_for("tangent", 2) == 0.5
    assert Parameters(det_floor=0.0).det_floor_for("elastic", 3) == 0.0


@pytest.mark.parametrize("args, text", [
    (["-det_floor", "1"], "-det_floor 1: expected a fraction in [0, 1)"),
    (["-det_floor", "-0.5"], "-det_floor -0.5: expected a fraction in [0, 1)"),
    (["-det_floor", "0.5", "-descent", "reduced"], "-det_floor applies to"),
])
def test_det_floor_refused_in_one_line(tmp_path, args, text):
    result = run_cli([*args, "-level", "5", "-outdir", str(tmp_path)], timeout=120)
    assert result.returncode == 2
    assert result.stderr.count("petscavg: error:") == 1 and text in result.stderr, result.stderr



@pytest.mark.mpi
def test_a_folding_start_is_damped_and_said_once(caplog):
    """A start that folds (Phi = (-x, y)) is halved towards the identity until it does not
    (twice: (0, y) still folds, det = 0), and the warning is logged by rank 0 only: the
    same on every rank."""
    import logging

    import numpy as np
    from petsc4py import PETSc

    from petscavg.solvers.deformation import unfold

    problem, lev, params = small_problem(2, 4)
    V = lev.da.createGlobalVec()
    V.set(1.0)
    us = []
    for _ in range(problem.n_shapes):
        u = lev.dav.createGlobalVec()
        x = lev.node_coordinates()
        u.setArray(np.stack([-2.0 * x[:, 0], 0.0 * x[:, 1]], axis=1).ravel())
        us.append(u)
    with caplog.at_level(logging.WARNING, logger="petscavg"):
        unfold(problem, us, V)
    records = [r.getMessage() for r in caplog.records if "folds at the start" in r.getMessage()]
    rank = PETSc.COMM_WORLD.getRank()
    assert records == ([] if rank else [f"level 4: deformation {i} folds at the start; damped "
                                        "by 2^-2 towards the identity"
                                        for i in range(problem.n_shapes)])
    x = lev.node_coordinates()
    assert np.allclose(us[0].getArray().reshape(-1, 2)[:, 0], -0.5 * x[:, 0])
    for obj in us + [V]:
        obj.destroy()
    problem.destroy()
    lev.destroy()
