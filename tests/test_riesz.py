"""The H1 Riesz map (7.4) and its use by the deformation descent.

R = M + sigma^2/2 K per component, inverted by KSP (prefix ``riesz_``) with PCMG over the DMDA
hierarchy and Galerkin coarse operators; TAO LMVM's initial Hessian applies R^-1 through a
PCPYTHON.  Right-hand sides are functions of the node coordinates, so every test marked
``mpi`` solves the same problem on any number of ranks.
"""

from __future__ import annotations

import ctypes

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from problems import galerkin_chain, identity_start, relative_difference, small_problem

from petscavg import compat
from petscavg.grid.level import create_hierarchy
from petscavg.solvers.deformation import DeformationSolver
from petscavg.solvers.defaults import solver_defaults
from petscavg.solvers.riesz import DAMPING, RieszMap, RieszPC, _vcycle

SIGMA = 0.05  # the default -sigma


def dual_vector(lev) -> PETSc.Vec:
    """A dof-d vector with smooth and grid-scale parts, a function of the coordinates."""
    x = lev.node_coordinates()
    d = lev.dim
    comps = []
    for k in range(d):
        rough = np.sin(x @ (12.9898 * (k + 1) * np.array([3.0, 7.0, 11.0])[:d]))
        smooth = np.cos(np.pi * (k + 1) * (x @ np.array([1.0, 2.0, 3.0])[:d]))
        comps.append(0.5 * rough + smooth)
    vec = lev.dav.createGlobalVec()
    vec.setArray(np.stack(comps, axis=1).ravel())
    return vec


def _relative_residual(riesz: RieszMap, x: PETSc.Vec, b: PETSc.Vec) -> float:
    r = b.duplicate()
    riesz.mult(x, r)
    r.axpy(-1.0, b)
    value = r.norm() / b.norm()
    r.destroy()
    return value


@pytest.mark.mpi
def test_solved_to_a_tolerance_with_level_independent_iterations():
    """With CG to rtol 1e-10 (options), R x = b holds to 1e-8, and the number of
    MG-preconditioned CG iterations does not grow with the level (4, 5, 6: within 2)."""
    opts = PETSc.Options()
    opts["riesz_ksp_type"] = "cg"
    opts["riesz_ksp_rtol"] = "1e-10"
    counts = {}
    for level in (4, 5, 6):
        lev = create_hierarchy(PETSc.COMM_WORLD, 2, level, level)[0]
        riesz = RieszMap(lev, SIGMA)
        assert riesz.ksp.getType() == "cg"
        b = dual_vector(lev)
        x = b.duplicate()
        its = []
        component, solution = lev.da.createGlobalVec(), lev.da.createGlobalVec()
        for k in range(lev.dim):  # what apply() does, with the count of every component
            b.strideGather(k, component)
            riesz.ksp.solve(component, solution)
            assert riesz.ksp.getConvergedReason() > 0
            its.append(riesz.ksp.getIterationNumber())
        component.destroy()
        solution.destroy()
        riesz.apply(b, x)
        residual = _relative_residual(riesz, x, b)
        counts[level] = its
        print(f"\nlevel {level}: CG iterations per component {its}, "
              f"|R x - b| / |b| {residual:.1e}")
        assert residual < 1e-8
        for vec in (b, x):
            vec.destroy()
        riesz.destroy()
        lev.destroy()
    flat = [n for its in counts.values() for n in its]
    assert min(flat) > 1  # it iterated (the default is a single V-cycle)
    assert max(flat) - min(flat) <= 2, counts


@pytest.mark.mpi
def test_the_default_is_one_v_cycle_that_reduces_the_residual():
    """Without options: preonly, one V-cycle per component, which reduces the residual of R
    by well over a factor 10 (the measured factor is about 1e-2)."""
    lev = create_hierarchy(PETSc.COMM_WORLD, 2, 5, 5)[0]
    riesz = RieszMap(lev, SIGMA)
    assert riesz.ksp.getType() == "preonly"
    b = dual_vector(lev)
    x = b.duplicate()
    riesz.apply(b, x)
    residual = _relative_residual(riesz, x, b)
    print(f"\none V-cycle: |R x - b| / |b| {residual:.2e}")
    assert residual < 0.1
    for obj in (b, x, riesz):
        obj.destroy()
    lev.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim, level, coarsest", [(2, 5, 2), (2, 6, 3), (3, 4, 2)])
def test_multigrid_levels_and_galerkin_coarse_operator(dim, level, coarsest):
    """PCMG has level - coarsest + 1 levels; its coarse operator has the coarse grid's size and
    is P^T R P (Galerkin) of the assembled R, not a rediscretisation or the fine operator
    (whose rows are held in single precision); the smoothers are the
    defaults (Richardson + Jacobi); and none of the defaults given as options remains in the
    options database afterwards."""
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, level, level)[0]
    before = set(PETSc.Options().getAll())
    riesz = RieszMap(lev, SIGMA, coarsest=coarsest)
    assert set(PETSc.Options().getAll()) == before
    pc = riesz.ksp.getPC()
    assert pc.getType() == "mg"
    assert pc.getMGLevels() == level - coarsest + 1
    coarse_op, _ = pc.getMGCoarseSolve().getOperators()
    nodes = (2**coarsest + 1) ** dim
    assert coarse_op.getSize() == (nodes, nodes)
    assembled = lev.weighted_operator(1.0, 0.5 * SIGMA**2)
    reference = galerkin_chain(pc, assembled)
    assert relative_difference(coarse_op, reference) <= 1e-12
    for k in range(1, pc.getMGLevels()):
        smoother = pc.getMGSmoother(k)
        assert smoother.getType() == "richardson"
        assert smoother.getPC().getType() == "jacobi"
    for obj in (reference, assembled, riesz):
        obj.destroy()
    lev.destroy()


def _heap_in_use() -> int:
    """Bytes of the C heap in use (glibc's mallinfo2: PETSc's objects are there)."""
    class Info(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
            "uordblks", "fordblks", "keepcost")]
    libc = ctypes.CDLL("libc.so.6")
    if not hasattr(libc, "mallinfo2"):
        pytest.skip("no glibc mallinfo2 here")
    libc.mallinfo2.restype = Info
    info = libc.mallinfo2()
    return info.uordblks + info.hblkhd


@pytest.mark.mpi
def test_v_cycle_keeps_no_intermediate_data_of_its_galerkin_products():
    """A 3D V-cycle holds about 85 bytes per owned node besides its operator (the Galerkin
    operators, work vectors).  PCMG's own Galerkin option (-riesz_pc_mg_galerkin both) also
    keeps the intermediate data of PETSc's parallel triple products on them: measured 480
    bytes per node on 2 ranks, 80 on 1 (where the test sees no difference)."""
    lev = create_hierarchy(PETSc.COMM_WORLD, 3, 5, 5)[0]
    lev.interpolations(lev.level - 1)  # shared by the V-cycles of the level: built first
    A = lev.weighted_operator(1.0, 0.5 * SIGMA**2)
    owned = A.getLocalSize()[0]
    held = {}
    opts = PETSc.Options()
    for name, galerkin in (("ours", None), ("PCMG's", "both")):
        if galerkin is not None:
            opts["riesz_pc_mg_galerkin"] = galerkin
        before = _heap_in_use()
        try:
            ksp = _vcycle("riesz_", A, lev, lev.level - 1)
        finally:
            if galerkin is not None:
                opts.delValue("riesz_pc_mg_galerkin")
        held[name] = PETSc.COMM_WORLD.tompi4py().allreduce(
            (_heap_in_use() - before) / owned, op=MPI.MAX)
        ksp.destroy()
    A.destroy()
    lev.destroy()
    assert held["ours"] < 150, held
    if PETSc.COMM_WORLD.getSize() > 1:
        assert held["PCMG's"] > 300, held  # the test sees what it guards against


def _dm_vcycle(operator: PETSc.Mat, dm: PETSc.DM, levels: int) -> PETSc.KSP:
    """The V-cycle as PCMG builds it from the DM (its own coarse DMDAs and interpolations),
    with the defaults of ``riesz._vcycle``: the reference for the shared hierarchy."""
    ksp = PETSc.KSP().create(comm=operator.getComm())
    ksp.setOptionsPrefix("reference_")
    ksp.setOperators(operator)
    ksp.setDM(dm)
    if hasattr(PETSc.KSP, "DMActive"):  # newer petsc4py: setDMActive(which, flag)
        ksp.setDMActive(PETSc.KSP.DMActive.ALL, False)
    else:
        ksp.setDMActive(False)
    ksp.setType("preonly")
    pc = ksp.getPC()
    pc.setType("mg")
    pc.setMGLevels(levels)
    with solver_defaults("reference_", {"pc_mg_galerkin": "both",
                                        "mg_levels_ksp_type": "richardson",
                                        "mg_levels_ksp_richardson_scale": DAMPING[dm.getDim()],
                                        "mg_levels_pc_type": "jacobi"}):
        ksp.setFromOptions()
        ksp.setUp()
    return ksp


@pytest.mark.mpi
@pytest.mark.parametrize("dim, level, user_levels", [(2, 5, None), (3, 4, None), (2, 5, 3)])
def test_v_cycles_share_the_levels_interpolations_and_match_the_dm_hierarchy(
        dim, level, user_levels):
    """Every V-cycle on a level uses the level's one set of interpolations (the same
    matrices, not copies), which are those PCMG builds from the DM: a V-cycle gives the
    numbers of PCMG given the DM and the assembled operator to 1e-6 (the finest operator's
    off-diagonal entries are single precision, ``grid/stencil.py``).  A user's
    -riesz_pc_mg_levels is honoured (the hierarchy then has that many levels)."""
    opts = PETSc.Options()
    if user_levels is not None:
        opts["riesz_pc_mg_levels"] = user_levels
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, level, level)[0]
    try:
        metric = RieszMap(lev, SIGMA)
        model = RieszMap(lev, SIGMA, model=(2.0, 0.3))
    finally:
        if user_levels is not None:
            del opts["riesz_pc_mg_levels"]
    levels = user_levels or level - 1
    shared = lev.interpolations(levels)
    assert len(shared) == levels - 1
    b = dual_vector(lev)
    b0 = lev.da.createGlobalVec()
    b.strideGather(0, b0)
    for riesz, weights in ((metric, (1.0, 0.5 * SIGMA**2)),
                           (model, model._weights((2.0, 0.3)))):
        pc = riesz.ksp.getPC()
        assert pc.getMGLevels() == levels
        for k in range(1, levels):
            assert pc.getMGInterpolation(k).handle == shared[k - 1].handle
        assembled = lev.weighted_operator(*weights)
        reference = _dm_vcycle(assembled, lev.da, levels)
        for k in range(1, levels):  # the DM's own interpolations: equal, but not the same
            P = reference.getPC().getMGInterpolation(k)
            assert P.handle != shared[k - 1].handle and P.equal(shared[k - 1])
        ours, theirs = b0.duplicate(), b0.duplicate()
        riesz.ksp.solve(b0, ours)
        reference.solve(b0, theirs)
        ours.axpy(-1.0, theirs)
        assert 0 < ours.norm() <= 1e-6 * theirs.norm()
        for obj in (reference, assembled, ours, theirs):
            obj.destroy()
    for obj in (b, b0, metric, model):
        obj.destroy()
    lev.destroy()


def test_user_options_win_over_the_defaults_and_stay():
    """An option the user gave is used (not the default) and is not removed."""
    opts = PETSc.Options()
    opts["riesz_mg_levels_pc_type"] = "none"
    lev = create_hierarchy(PETSc.COMM_SELF, 2, 4, 4)[0]
    try:
        riesz = RieszMap(lev, SIGMA)
        pc = riesz.ksp.getPC()
        assert pc.getMGSmoother(1).getPC().getType() == "none"
        assert opts.getString("riesz_mg_levels_pc_type") == "none"
        assert not opts.hasName("riesz_pc_mg_galerkin")
        riesz.destroy()
    finally:
        del opts["riesz_mg_levels_pc_type"]
    lev.destroy()


@pytest.mark.mpi
def test_lmvm_initial_hessian_applies_the_riesz_map():
    """TAO's initial-Hessian KSP of the deformation solver is a PCPYTHON whose context is the
    RieszPC of the solver's Riesz map, and solving with it gives R^-1 b; TAO's defaults given
    as options (the line search) do not remain in the options database."""
    problem, lev, params = small_problem(2, 5)
    riesz = RieszMap(lev, params.sigma)
    before = set(PETSc.Options().getAll())
    solver = DeformationSolver(problem, riesz, 5, "lmvm")
    assert set(PETSc.Options().getAll()) == before
    assert not PETSc.Options().hasName("phi_tao_ls_type")
    assert solver.taos[0].getType() == "lmvm"
    ksp = solver.taos[0].getLMVMH0KSP()
    pc = ksp.getPC()
    assert pc.getType() == "python"
    context = pc.getPythonContext()
    assert isinstance(context, RieszPC) and context.riesz is riesz
    b = dual_vector(lev)
    through_tao, direct = b.duplicate(), b.duplicate()
    ksp.solve(b, through_tao)
    riesz.apply(b, direct)
    through_tao.axpy(-1.0, direct)
    assert through_tao.norm() <= 1e-12 * direct.norm()
    for obj in (b, through_tao, direct, solver, riesz, problem):
        obj.destroy()
    lev.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_lmvm_without_the_diagonal_scaling_takes_the_same_steps(dim):
    """TAO LMVM with our J0 never applies PETSc's scaling of J0, so the descent keeps none
    (PETSc 3.18's default, a diagonal one, holds 10 vectors per shape): three descents of a
    shape give the same deformation bit for bit as with the diagonal or the scalar scaling
    asked for (an option the LMVM matrix read)."""
    problem, lev, params = small_problem(dim, 4)
    riesz = RieszMap(lev, params.sigma)
    zeros, V, vsolver = identity_start(problem, lev, params)
    opts = PETSc.Options()
    name = "phi_tao_lmvm_mat_lmvm_scale_type"
    results = []
    # PETSc 3.18 applies no scaling to a J0 of ours whatever is asked; later versions apply
    # the scaling asked for (and its scalar one needs the norm of J0): there only the default
    scales = (None, "diagonal", "scalar") if compat.VERSION[:2] <= (3, 18) else (None,)
    for scale in scales:
        if scale is not None:
            opts[name] = scale
        try:
            solver = DeformationSolver(problem, riesz, 2, "lmvm", "elastic")
            if scale is not None:
                assert compat.never_used([name]) == []
        finally:
            if scale is not None:
                del opts[name]
        u = lev.dav.createGlobalVec()
        u.set(0.0)
        for _ in range(3):
            solver.descend(0, u, V)
        results.append(u.getArray().copy())
        assert np.abs(results[-1]).max() > 0.0
        u.destroy()
        solver.destroy()
    for other in results[1:]:
        assert np.array_equal(results[0], other)
    for obj in (*zeros, V, vsolver, riesz, problem):
        obj.destroy()
    lev.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_coupled_model_couples_the_components_by_the_tensor(dim):
    """-h0 anisotropic: scale R + K[s] + M[w g g^T].  With g = e_0 everywhere the tensor is
    M[w] on component 0 only: the operator is the componentwise model (w, s) on component 0
    and (0, s) on the others; with g = (e_0 + e_1)/sqrt 2 it couples 0 and 1 by M[w]/2."""
    from petscavg.solvers.riesz import CoupledModel

    lev = create_hierarchy(PETSc.COMM_WORLD, dim, 2, 3 if dim == 3 else 4)[-1]
    shape = lev.wq.shape
    ncell = lev.num_cells
    w = np.full((ncell,) + shape, 3.0)
    s = np.full((ncell,) + shape, 0.7)
    x = dual_vector(lev)

    def product(op, vec):
        y = vec.duplicate()
        op.mult(vec, y)
        return y.getArray().reshape(-1, dim).copy()

    g = np.zeros((ncell,) + shape + (dim,))
    g[..., 0] = 1.0
    coupled = CoupledModel(lev, SIGMA, (w, g, s), scale=2.0)
    along = RieszMap(lev, SIGMA, scale=2.0, model=(w, s))
    across = RieszMap(lev, SIGMA, scale=2.0, model=(0.0, s))
    got = product(coupled, x)
    # the scalar models hold their off-diagonal entries in single precision (grid/stencil.py)
    assert np.allclose(got[:, 0], product(along, x)[:, 0], rtol=1e-6, atol=1e-9)
    assert np.allclose(got[:, 1:], product(across, x)[:, 1:], rtol=1e-6, atol=1e-9)
    for op in (coupled, along, across):
        op.destroy()

    # a diagonal direction: the (0, 1) block is M[w / 2]
    g = np.zeros((ncell,) + shape + (dim,))
    g[..., 0] = g[..., 1] = np.sqrt(0.5)
    coupled = CoupledModel(lev, SIGMA, (w, g, 0.0 * s), scale=1.0)
    plain = RieszMap(lev, SIGMA, scale=1.0, model=(0.5 * w, 0.0 * s))
    only0 = x.duplicate()
    arr = x.getArray().reshape(-1, dim).copy()
    arr[:, 1:] = 0.0
    only0.setArray(arr.ravel())
    got = product(coupled, only0)
    # row 1 sees only the coupling M[w/2] x_0; row 0 sees (R + M[w/2]) x_0
    mass = lev.mass()
    x0 = lev.da.createGlobalVec()
    x0.setArray(arr[:, 0].copy())
    m0 = x0.duplicate()
    mass.mult(x0, m0)
    assert np.allclose(got[:, 1], 0.5 * 3.0 * m0.getArray(), rtol=1e-12, atol=1e-12)
    assert np.allclose(got[:, 0], product(plain, only0)[:, 0], rtol=1e-6, atol=1e-9)
    for obj in (coupled, plain, only0, x0, m0, x):
        obj.destroy()


def test_a_smoother_that_needs_the_finest_matrix_is_refused_in_one_line():
    """The finest level of the scalar V-cycles holds rows, not a matrix: SOR there is a
    UserError naming the option, not a PETSc error at the first solve."""
    from petscavg.errors import UserError

    lev = create_hierarchy(PETSc.COMM_WORLD, 2, 4, 4)[0]
    opts = PETSc.Options()
    opts["riesz_mg_levels_pc_type"] = "sor"
    try:
        with pytest.raises(UserError, match="-riesz_mg_levels_pc_type sor: .*jacobi"):
            RieszMap(lev, SIGMA)
    finally:
        del opts["riesz_mg_levels_pc_type"]
    lev.destroy()
