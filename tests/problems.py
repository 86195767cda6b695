"""Small problems shared by the tests (generated shapes; no data files)."""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from petscavg.model.energy import LevelProblem
from petscavg.grid.level import create_hierarchy
from petscavg.options import Parameters
from petscavg.model.phasefields import input_fields
from petscavg.inputs.shapes import generated_shape
from petscavg.post.bars import bend_angle  # noqa: F401  (the tests import it from here)


def small_problem(dim: int = 2, level: int = 4, specs=None, **overrides):
    """A LevelProblem on one level with generated shapes; returns (problem, level, params)."""
    if specs is None:
        specs = ["bar:180", "bar:118"] if dim == 2 else ["cylinder:180", "cylinder:120"]
    params = Parameters(level=level, coarse_level=level, **overrides)
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, level, level)[0]
    shapes = [generated_shape(s, 2**level + 1) for s in specs]
    v, chi = input_fields(lev, shapes, params.eps_factor * lev.h)
    return LevelProblem(lev, params, v, chi), lev, params


def identity_start(problem, lev, params):
    """The identity (zero displacements) and V optimal for the undeformed shapes, where a
    shape is not at its optimum; returns (displacements, V, the v-step's solver)."""
    from petscavg.solvers.phasefield import PhaseFieldSolver

    us = [lev.dav.createGlobalVec() for _ in range(problem.n_shapes)]
    for u in us:
        u.set(0.0)
    V = lev.da.createGlobalVec()
    V.set(1.0)
    vsolver = PhaseFieldSolver(problem, params.average_boundary)
    vsolver.solve(us, V)
    return us, V, vsolver


def smooth_displacement(lev, amplitude: float, seed: int = 0) -> PETSc.Vec:
    """A smooth displacement field (a few sines), the same on any number of ranks."""
    rng = np.random.default_rng(seed)
    x = lev.node_coordinates()
    d = lev.dim
    out = np.zeros((x.shape[0], d))
    for comp in range(d):
        for _ in range(3):
            k = rng.integers(1, 4, size=d)
            phase = rng.uniform(0, 2 * np.pi)
            out[:, comp] += np.sin(np.pi * (x @ k) + phase)
    u = lev.dav.createGlobalVec()
    u.setArray((amplitude / 3.0 * out).ravel())
    return u


def smooth_scalar(lev, seed: int = 1) -> PETSc.Vec:
    rng = np.random.default_rng(seed)
    x = lev.node_coordinates()
    k = rng.integers(1, 4, size=lev.dim)
    v = lev.da.createGlobalVec()
    v.setArray(0.5 + 0.4 * np.cos(np.pi * (x @ k)))
    return v


def galerkin_chain(pc: PETSc.PC, fine: PETSc.Mat) -> PETSc.Mat:
    """P^T A P down PCMG's own interpolations, to the coarsest level (a new matrix)."""
    A = fine
    for k in range(pc.getMGLevels() - 1, 0, -1):
        coarse = A.ptap(pc.getMGInterpolation(k))
        if A is not fine:
            A.destroy()
        A = coarse
    return A


def relative_difference(A: PETSc.Mat, B: PETSc.Mat) -> float:
    """||A - B||_F / ||B||_F."""
    diff = A.copy()
    diff.axpy(-1.0, B)
    error = diff.norm(PETSc.NormType.FROBENIUS)
    diff.destroy()
    return error / B.norm(PETSc.NormType.FROBENIUS)


def run_cli(args, ranks: int = 1, timeout: float = 600, cwd=None, module: str = "petscavg"):
    """Run ``python -m petscavg`` (or another module) as a user does (under mpirun for
    ranks > 1)."""
    import subprocess

    cmd, env = cli_command(args, ranks, module)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                          cwd=cwd)


def cli_command(args, ranks: int = 1, module: str = "petscavg"):
    """(command, environment) of ``python -m petscavg`` as a user runs it."""
    import os
    import sys

    env = dict(os.environ)
    env.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", H5PY_ALWAYS_USE_MPI="1")
    # a test already running under mpirun must not hand its MPI environment to the child
    for key in list(env):
        if key.startswith(("OMPI_COMM_WORLD", "PMIX_", "OMPI_MCA_ess", "OMPI_MCA_orte",
                           "OMPI_MCA_pmix")):
            del env[key]
    cmd = [sys.executable, "-m", module, *args]
    if ranks > 1:
        cmd = ["mpirun", "-n", str(ranks), *cmd]
    return cmd, env
