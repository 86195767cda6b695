"""The alternating minimisation: v-step optimality, monotone energy, invariances."""

import math

import numpy as np
import pytest
from petsc4py import PETSc

from petscavg.solvers.multilevel import Averager
from petscavg.options import Parameters
from petscavg.inputs.shapes import generated_shape
from petscavg.solvers.phasefield import PhaseFieldSolver
from problems import small_problem, smooth_displacement


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_vstep_is_the_minimiser(dim):
    """After the solve the V-derivative of the discrete energy vanishes in every direction."""
    level = 5 if dim == 2 else 4
    problem, lev, _ = small_problem(dim, level)
    us = [smooth_displacement(lev, 0.02, seed=s) for s in (1, 2)]
    V = lev.da.createGlobalVec()
    V.set(1.0)
    solver = PhaseFieldSolver(problem)
    solver.solve(us, V)

    def energy(x):
        terms = [problem.shape_energy(i, u, x) for i, u in enumerate(us)]
        return problem.total(terms, problem.length(x))

    e0 = energy(V)
    rng = np.random.default_rng(0)
    for trial in range(3):
        dV = V.duplicate()
        dV.setArray(rng.standard_normal(dV.getLocalSize()))
        t = 1e-3
        plus, minus = V.copy(), V.copy()
        plus.axpy(t, dV)
        minus.axpy(-t, dV)
        slope = (energy(plus) - energy(minus)) / (2 * t)
        curvature = (energy(plus) + energy(minus) - 2 * e0) / t**2
        # at the minimiser the slope is zero up to the solver tolerance, the curvature positive
        assert curvature > 0
        assert abs(slope) < 1e-6 * curvature, (slope, curvature)


def _run(specs, level, coarse, **kw):
    params = Parameters(shapes=",".join(specs), level=level, coarse_level=coarse,
                        figures=False, **kw)
    shapes = [generated_shape(s, 2**level + 1) for s in specs]
    avg = Averager(params, shapes, PETSc.COMM_WORLD)
    summary = avg.run(write=False)
    return avg, summary


@pytest.mark.mpi
def test_energy_never_increases_within_a_level():
    avg, summary = _run(["bar:180", "bar:118"], 5, 4, max_it=8)
    try:
        hist = summary["history"]
        for lev in (4, 5):
            records = [h for h in hist if h["level"] == lev]
            assert len(records) >= 2
            previous = math.inf
            for rec in records:
                tol = 1e-10 * abs(rec["energy"])
                assert rec["energy_after_v"] <= previous + tol  # the v-step
                assert rec["energy"] <= rec["energy_after_v"] + tol  # the deformation steps
                assert min(rec["min_det"]) > 0
                previous = rec["energy"]
        for level_summary in summary["levels"]:
            assert min(level_summary["min_det"]) > 0
    finally:
        avg.destroy()


@pytest.mark.mpi
def test_identical_inputs_keep_the_identity():
    """Two copies of one shape: Phi_i stays the identity and V is the input's phase field."""
    errors = []
    for level in (5, 6):
        avg, summary = _run(["bar:150", "bar:150"], level, level, max_it=10)
        try:
            lev = avg.result["level"]
            for u in avg.result["displacements"]:
                assert u.norm(PETSc.NormType.INFINITY) < 0.05 * lev.h
            # L1 distance between V and v_i: the minimiser differs from v_i only across the
            # edge layer of width eps, so it must fall like h
            from petscavg.model.phasefields import input_fields

            v, chi = input_fields(lev, avg.shapes, lev.h)
            diff = avg.result["V"].copy()
            diff.axpy(-1.0, v[0])
            errors.append(diff.norm(PETSc.NormType.NORM_1) * lev.h**2)
            for vec in v + chi + [diff]:
                vec.destroy()
        finally:
            avg.destroy()
    ratio = errors[0] / errors[1]
    assert 1.7 < ratio < 2.3, errors  # first order in h


@pytest.mark.mpi
def test_homogeneous_and_weighted_variants_run():
    """The variants of figure 4.1 and section 8: finite energy, no folds, weights respected."""
    avg, summary = _run(["bar:180", "bar:118"], 4, 4, max_it=4,
                        elastic_domain="homogeneous")
    avg.destroy()
    assert all(d > 0 for d in summary["history"][-1]["min_det"])
    # all the weight on the straight bar: the average is the straight bar, which stays put
    avg, summary = _run(["bar:180", "bar:118"], 4, 4, max_it=6, weights="1,0")
    try:
        u0, u1 = avg.result["displacements"]
        assert u0.norm(PETSc.NormType.INFINITY) < 0.25 * u1.norm(PETSc.NormType.INFINITY)
    finally:
        avg.destroy()
