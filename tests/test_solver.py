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


def _direction(lev, trial: int, boundary: str = "natural") -> PETSc.Vec:
    """A direction with smooth and grid-scale parts, a function of the node coordinates (the
    same on any number of ranks); zero on the boundary of Omega for ``boundary="one"`` (the
    v-step's space when V = 1 is imposed there)."""
    x = lev.node_coordinates()
    d = lev.dim
    rough = np.sin(x @ (12.9898 * (trial + 1) * np.array([3.0, 7.0, 11.0])[:d]))
    smooth = np.cos(np.pi * (trial + 1) * (x @ np.array([1.0, 2.0, 3.0])[:d]))
    values = 0.5 * rough + smooth
    if boundary == "one":
        values *= np.prod(np.minimum(1.0, 4.0 * x * (1.0 - x) / (4 * lev.h)), axis=1)
    vec = lev.da.createGlobalVec()
    vec.setArray(values)
    return vec


@pytest.mark.mpi
@pytest.mark.parametrize("boundary", ["one", "natural"])
@pytest.mark.parametrize("dim", [2, 3])
def test_vstep_is_the_minimiser(dim, boundary):
    """After the solve the V-derivative of the discrete energy vanishes in every direction
    (that keeps V = 1 on the boundary of Omega, for ``-average_boundary one``).

    gamma and mu are chosen so that the mismatch and the length term both carry a good share
    (checked: 20-80 %) of the curvature of the energy in V.  With the defaults (gamma 1e7,
    mu 1e-2) the length term is 1e-9 of it, and a length term 10 % wrong in the v-system went
    unseen; with these weights, 1 % wrong (the system's length matrix scaled by 1.01, the
    energy left alone) gives |slope| / curvature of 5e-7 to 7e-5, against 1e-12 here.
    """
    level = 5 if dim == 2 else 4
    problem, lev, params = small_problem(dim, level, gamma=3.0, mu=1.0)
    us = [smooth_displacement(lev, 0.02, seed=s) for s in (1, 2)]
    V = lev.da.createGlobalVec()
    V.set(1.0)
    solver = PhaseFieldSolver(problem, boundary)
    solver.solve(us, V)
    if boundary == "one":
        on_boundary = _direction(lev, 0, "one").getArray() == 0.0
        assert on_boundary.any() and np.all(V.getArray()[on_boundary] == 1.0)

    def mismatch(x):
        return sum(problem.mismatch_factor * problem.shape_energy(i, u, x).mismatch
                   for i, u in enumerate(us))

    def length(x):
        return params.mu * problem.length(x)

    # the elastic energy does not depend on V: leaving it out keeps its large constant from
    # drowning the differences below in rounding
    def energy(x):
        return mismatch(x) + length(x)

    e0, l0 = energy(V), length(V)
    t = 1e-3
    for trial in range(3):
        dV = _direction(lev, trial, boundary)
        plus, minus = V.copy(), V.copy()
        plus.axpy(t, dV)
        minus.axpy(-t, dV)
        slope = (energy(plus) - energy(minus)) / (2 * t)
        curvature = (energy(plus) + energy(minus) - 2 * e0) / t**2
        share = (length(plus) + length(minus) - 2 * l0) / t**2 / curvature
        print(f"\n{dim}D direction {trial}: |slope| / curvature {abs(slope) / curvature:.2e}, "
              f"length share of the curvature {share:.2f}")
        assert 0.2 < share < 0.8  # both terms matter in the v-system
        # at the minimiser the slope is zero up to the solver tolerance, the curvature positive
        assert curvature > 0
        assert abs(slope) < 1e-8 * curvature, (slope, curvature)
        for vec in (dV, plus, minus):
            vec.destroy()
    for vec in us + [V]:
        vec.destroy()
    solver.destroy()
    problem.destroy()
    lev.destroy()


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
            # the identity is close to, not at, the minimiser (the optimal V differs from v_i
            # across the edge layer, and a small deformation lowers the mismatch): the default
            # descent moves by 0.065 h in 10 alternations on 33^2, to a lower energy than the
            # model at the identity reaches (7.920769e6 against 7.920814e6)
            for u in avg.result["displacements"]:
                assert u.norm(PETSc.NormType.INFINITY) < 0.1 * lev.h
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
    # most of the weight on the straight bar: the average moves towards it, so the straight
    # bar stores far less of the elastic energy than with equal weights (measured at 30
    # alternations: W_0 / W_1 = 0.033 against 1.14)
    ratios = {}
    for weights in ("0.9,0.1", ""):
        avg, summary = _run(["bar:180", "bar:118"], 4, 4, max_it=30, weights=weights)
        avg.destroy()
        w0, w1 = summary["history"][-1]["elastic"]
        ratios[weights] = w0 / w1
    assert ratios["0.9,0.1"] < 0.1 * ratios[""], ratios
