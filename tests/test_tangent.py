"""-h0 tangent: the model of the Hessian of W, its compiled coupled stencil, its matrix, and
what it does for the descent."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from petsc4py import PETSc

from petscavg.grid.level import create_hierarchy
from petscavg.kernels.elasticity import cofactor, stress, tangent_model
from petscavg.kernels.fem import stencil_layout, weighted_stencil
from petscavg.kernels.quadrature import corners
from petscavg.kernels.tangent import coupled_stencil

from conftest import REPO, SHARED_DATA
from problems import galerkin_chain, relative_difference, run_cli

R = S = 2.0


def _hessian(F, params, h=1e-6):
    """d^2 W / dF^2 (d^2, d^2) by central differences of the stress, and d^2 det / dF^2."""
    d = F.shape[0]
    H = np.zeros((d * d, d * d))
    D2 = np.zeros((d * d, d * d))
    for m in range(d * d):
        E = np.zeros(d * d)
        E[m] = h
        E = E.reshape(d, d)
        H[:, m] = ((stress(F + E, params) - stress(F - E, params)) / (2 * h)).ravel()
        D2[:, m] = ((cofactor(F + E) - cofactor(F - E)) / (2 * h)).ravel()
    return H, D2


@pytest.mark.parametrize("d", [2, 3])
def test_model_is_the_hessian_less_the_indefinite_volume_part(d):
    """Stretched matrices (I1 > d, so f' >= 0) of a material without the area term: the only
    part of the Hessian left out is a3 Gamma'(det) d^2 det."""
    rng = np.random.default_rng(d)
    a3 = 0.7
    params = (1.0, 0.0, a3, 4, 4, R, S)
    for _ in range(5):
        F = 1.3 * np.eye(d) + 0.2 * rng.standard_normal((d, d))
        H, D2 = _hessian(F, params)
        det = np.linalg.det(F)
        gamma1 = a3 * S * (det ** (R - 1) - det ** (-S - 1))
        C = tangent_model(F, params)
        assert np.abs(C + gamma1 * D2 - H).max() < 1e-7 * np.abs(H).max()


@pytest.mark.parametrize("d", [2, 3])
def test_model_is_symmetric_positive_semidefinite(d):
    """Compressed, stretched and sheared matrices, integer and other exponents, with the area
    term: C = C^T >= 0 (the exact Hessian is indefinite for some of them)."""
    rng = np.random.default_rng(10 + d)
    F = np.eye(d) + 0.4 * rng.standard_normal((200, d, d))
    F = F[np.linalg.det(F) > 0.05]
    indefinite = 0
    for params in [(1.0, 0.5, 1.0, 4, 4, R, S), (1.0, 0.5, 1.0, 3, 5, 1.5, 2.5),
                   (1.0, 0.0, 1.0, 2, 2, R, S)]:
        C = tangent_model(F, params)
        assert np.allclose(C, np.swapaxes(C, -1, -2), atol=1e-12 * np.abs(C).max())
        low = np.linalg.eigvalsh(C).min(axis=-1)
        assert np.all(low >= -1e-10 * np.abs(C).max(axis=(-1, -2)))
        indefinite += sum(np.linalg.eigvalsh(_hessian(f, params)[0]).min() < 0 for f in F[:20])
    assert indefinite > 0  # the model is not vacuous: the Hessian itself is indefinite there


def tensor_stencil(tensor, wq, dN, cell_index, lo, shape):
    """Reference: the stencil of sum_q w_q grad phi_a^T S grad phi_b, S (ncell, nq, d, d),
    by einsum and np.add.at."""
    cell_row, corner_row, offset = stencil_layout(cell_index, lo, shape)
    element = np.einsum("eqij,qai,qbj,q->eab", tensor, dN, dN, wq)
    stencil = np.zeros((int(np.prod(shape)), 3 ** cell_index.shape[1]))
    rows = cell_row[:, None, None] + corner_row[None, :, None] + 0 * offset[None]
    np.add.at(stencil, (rows, np.broadcast_to(offset, rows.shape)), element)
    return stencil


def _cells(d, n):
    grids = np.meshgrid(*[np.arange(n - 1)] * d, indexing="ij")[::-1]
    return np.stack([g.ravel() for g in grids], axis=1)  # x fastest


def _box_gradient_numpy(box, n, h, points):
    """grad of the Q1 interpolant of nodal values box (n^d, x fastest) at points (m, d)."""
    m, d = points.shape
    inside = np.all((points >= 0) & (points <= 1), axis=1)
    s = np.clip(points, 0, 1) / h
    t = np.minimum(s.astype(int), n - 2)
    xi = s - t
    grad = np.zeros((m, d))
    for a in range(2**d):
        bits = [(a >> k) & 1 for k in range(d)]
        idx = sum((t[:, k] + bits[k]) * n**k for k in range(d))
        f = box[idx] / h
        for j in range(d):
            w = f * (1.0 if bits[j] else -1.0)
            for k in range(d):
                if k != j:
                    w = w * (xi[:, k] if bits[k] else 1.0 - xi[:, k])
            grad[:, j] += w
    return grad * inside[:, None]


@pytest.mark.parametrize("d, params", [(2, (1.0, 0.0, 1.0, 4, 4, R, S)),
                                       (2, (1.0, 0.5, 1.0, 4, 2, R, S)),
                                       (3, (1.0, 0.3, 1.0, 4, 4, R, S)),
                                       (3, (1.0, 0.3, 1.0, 3, 5, 1.5, 2.5))])
def test_coupled_stencil_is_the_numpy_model(d, params):
    """The compiled stencil (rank-one updates, grad V at the deformed points) against the
    model assembled from tangent_model's tensor and the Gauss-Newton term in numpy."""
    from petscavg.kernels.quadrature import corners, gauss_rule, q1_basis

    rng = np.random.default_rng(d)
    n = 5
    h = 1.0 / (n - 1)
    xq, wq = gauss_rule(d)
    N, dN = q1_basis(xq)
    xq, wq, dN = xq * h, wq * h**d, np.ascontiguousarray(dN / h)
    cells = _cells(d, n)
    corner = np.ascontiguousarray(((cells[:, None, :] + corners(d)[None]) * n ** np.arange(d))
                                  .sum(axis=-1))
    ug = 0.1 * h * rng.standard_normal((n**d, d))
    ncell, nq = cells.shape[0], wq.size
    stiff = rng.uniform(0.1, 1.0, (ncell, nq))
    w = rng.uniform(0.0, 2.0, (ncell, nq))
    box = rng.uniform(0.0, 1.0, n**d)
    x0 = cells * h
    lo, shape = np.zeros(d, dtype=int), np.full(d, n)
    got = coupled_stencil(ug, corner, x0, xq, np.ascontiguousarray(N), dN, wq, stiff, w, box,
                          lo, shape, h, n, params, cells, lo, shape)

    F = np.einsum("eck,qci->eqki", ug[corner], dN) + np.eye(d)
    C = (tangent_model(F, params) * stiff[:, :, None, None]).reshape(ncell, nq, d, d, d, d)
    points = x0[:, None, :] + xq[None] + np.einsum("qc,eck->eqk", N, ug[corner])
    g = _box_gradient_numpy(box, n, h, points.reshape(-1, d)).reshape(ncell, nq, d)
    want = np.zeros_like(got)
    for k in range(d):
        for m in range(d):
            want[:, :, k, m] = (tensor_stencil(C[:, :, k, :, m, :], wq, dN, cells, lo, shape)
                                + weighted_stencil(w * g[..., k] * g[..., m], 0.0, wq, N, dN,
                                                   cells, lo, shape))
    assert np.abs(got - want).max() < 1e-12 * np.abs(want).max()


@pytest.mark.mpi
@pytest.mark.parametrize("d", [2, 3])
def test_coupled_matrix_is_the_blockwise_one(d):
    """Level.add_coupled_stencil puts every (k, l) coupling where add_stencil's blocks do,
    on any partition."""
    lev = create_hierarchy(PETSc.COMM_WORLD, d, 3, 3)[-1]
    rng = np.random.default_rng(1)
    lo = np.array([s for s, _ in lev.ranges])
    shape = np.array(lev.cell_shape) + 1
    stencil = rng.standard_normal((int(np.prod(shape)), 3**d, d, d))
    A, B = lev.dav.createMat(), lev.dav.createMat()
    lev.add_coupled_stencil(A, lo, shape, stencil)
    for k in range(d):
        for m in range(d):
            lev.add_stencil(B, lo, shape, stencil[:, :, k, m], dof=d, block=(k, m))
    A.assemble()
    B.assemble()
    scale = B.norm()
    B.axpy(-1.0, A)
    assert B.norm() <= 1e-14 * scale
    for obj in (A, B):
        obj.destroy()
    lev.destroy()


def _level(out, k=-1):
    with open(os.path.join(out, "summary.json"), encoding="utf-8") as f:
        return json.load(f)["levels"][k]


def test_tangent_model_converges_the_bars_in_fewer_alternations(tmp_path):
    """The bars' 33^2 level from the identity: both initial Hessians reach the stopping
    test; the model at the current deformation in well under half the alternations of the
    model at the identity (measured 28-32 against 81)."""
    one = ["-level", "5", "-coarse_level", "5", "-figures", "0"]
    lv = {}
    for h0 in ("tangent", "elastic"):
        result = run_cli([*one, "-h0", h0, "-outdir", str(tmp_path / h0)], timeout=300)
        assert result.returncode == 0, result.stderr
        lv[h0] = _level(tmp_path / h0)
        assert lv[h0]["reason"] == "CONVERGED_GRADIENT", lv[h0]
        assert min(lv[h0]["min_det"]) > 0.5
    assert lv["tangent"]["alternations"] < 0.5 * lv["elastic"]["alternations"]


@pytest.mark.data
def test_apple_pair_converges_with_the_tangent_model(tmp_path):
    """MPEG-7 apple-1,2 on 33^2 (real shapes; a stalk compressed next to the soft exterior):
    the default descent converges (measured 42-68 alternations with one TAO LMVM per shape,
    86 in a later session; 224 with -descent lbfgs, which passes LMVM's stopping point at
    energy 1.7621e7 near the 80th and goes on down to 1.7478e7); with the model at the
    identity it stops at 200 with |g|/max|g| about 4e-2."""
    folder = os.path.join(SHARED_DATA, "2d", "mpeg7_ce_shape1")
    if not os.path.isdir(folder):
        pytest.skip(f"{folder} is absent")
    names = [os.path.join(folder, f"apple-{k}.gif") for k in (1, 2)]
    result = run_cli([*names, "-level", "5", "-coarse_level", "5", "-figures", "0",
                      "-max_it", "300", "-outdir", str(tmp_path)], timeout=300)
    assert result.returncode == 0, result.stderr
    lv = _level(tmp_path)
    assert lv["reason"] == "CONVERGED_GRADIENT", lv
    assert min(lv["min_det"]) > 0


def test_model_is_partition_independent():
    """The renewed model (stencil, matrix, V-cycle) at a smooth state gives the same product
    and inverse on 1 and 2 ranks, to roundoff."""
    import subprocess

    from problems import cli_command

    values = []
    for ranks in (1, 2):
        cmd, env = cli_command([], ranks, module="partition_probe")
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120,
                             cwd=os.path.dirname(__file__))
        assert out.returncode == 0, out.stderr
        values.append(json.loads(out.stdout.strip().splitlines()[-1]))
    for key in values[0]:  # measured: 7e-11 relative for the V-cycle (entries up to 1e10)
        assert abs(values[0][key] - values[1][key]) <= 1e-9 * abs(values[0][key]), key


def test_tangent_model_descends_in_3d_with_a_contracting_smoother(tmp_path):
    """The cylinders at 17^3 with -h0 tangent: every alternation after the first lowers the
    energy with nonzero steps.  With the 2D smoothers' damping 0.6 (27/8 * 0.6 > 2: the
    point-block Jacobi smoother diverges on mass-like modes of the 3D operator) the
    V-cycle is no longer positive definite and the line searches find no descent (PETSc
    3.18's TAO then stalls the level; with 3.26 one alternation's steps are 0 and the later
    ones shorter)."""
    base = ["-options_file", os.path.join(REPO, "inputs", "cylinders3d.opts"), "-level", "4",
            "-coarse_level", "4", "-h0", "tangent", "-figures", "0"]
    result = run_cli([*base, "-max_it", "12", "-outdir", str(tmp_path / "a")], timeout=300)
    assert result.returncode == 0, result.stderr
    history = json.loads((tmp_path / "a" / "summary.json").read_text())["history"]
    energies = [h["energy"] for h in history]
    assert all(b < a for a, b in zip(energies, energies[1:])), energies
    assert all(min(h["steps"]) > 0 for h in history[1:])
    result = run_cli([*base, "-max_it", "12", "-riesz_mg_levels_ksp_richardson_scale", "0.6",
                      "-outdir", str(tmp_path / "b")], timeout=300)
    history = json.loads((tmp_path / "b" / "summary.json").read_text())["history"]
    assert any(max(h["steps"]) == 0 for h in history), [h["steps"] for h in history]


@pytest.mark.parametrize("args, text", [
    (["-h0", "tangent", "-descent", "reduced"], "-descent reduced takes"),
    (["-h0_renew", "-1"], "-h0_renew -1: must be at least 1"),
])
def test_tangent_options_refused_in_one_line(tmp_path, args, text):
    result = run_cli([*args, "-level", "5", "-outdir", str(tmp_path)], timeout=120)
    assert result.returncode == 2
    assert result.stderr.count("petscavg: error:") == 1 and text in result.stderr, result.stderr


def _dominated_cells_stencil(lev, weight=1e8, seed=0):
    """The coupled stencil of weight z z^T on every other cell (in each direction), z_a =
    T grad phi_a at the cell's centre for a random T per cell: one rank-one term dominating
    each of those cells and its nodes, as a3 Gamma''(det) cof F (x) cof F does at a Gauss
    point near det = 0.  The same on any partition."""
    d = lev.dim
    lo, shape = lev.cell_box()
    cells = lev.cell_index
    cell_row, corner_row, offset = stencil_layout(cells, lo, shape)
    grad = (2.0 * corners(d) - 1.0) * 0.5 ** (d - 1) / lev.h  # grad phi_a at the centre
    n = lev.n - 1
    flat = (cells * n ** np.arange(d)).sum(axis=1)
    T = np.random.default_rng(seed).standard_normal((n**d, d, d))[flat]
    z = np.einsum("eki,ai->eak", T, grad)
    dominated = np.all(cells % 2 == 0, axis=1).astype(float)
    Ke = weight * np.einsum("e,eak,ebm->eabkm", dominated, z, z)
    stencil = np.zeros((int(np.prod(shape)), 3**d, d, d))
    rows = cell_row[:, None, None] + corner_row[None, :, None] + 0 * offset[None]
    np.add.at(stencil, (rows, np.broadcast_to(offset, rows.shape)), Ke)
    return [(lo, shape, stencil)]


def _contraction(model, lev, sweeps=40):
    """The spectral radius of I - B A (A the model, B its V-cycle) by power iteration."""
    x = lev.dav.createGlobalVec()
    x.setArray(np.random.default_rng(1 + lev.comm.rank).standard_normal(x.getLocalSize()))
    ax, bax = x.duplicate(), x.duplicate()
    rho = 0.0
    for _ in range(sweeps):
        x.scale(1.0 / x.norm())
        model.mult(x, ax)
        model.apply(ax, bax)
        x.axpy(-1.0, bax)
        rho = x.norm()
    for vec in (x, ax, bax):
        vec.destroy()
    return rho


@pytest.mark.mpi
@pytest.mark.parametrize("d", [2, 3])
def test_tangent_v_cycle_contracts_where_one_rank_one_term_dominates_cells(d):
    """With point-block Jacobi, lambda_max(D^-1 A) reaches 2^d where one rank-one term
    dominates a cell: the smoothers' damping SAFE_DAMPING (1.9 / 2^d) keeps the model's
    V-cycle contracting (so H^-1 positive definite); the damping of the metric's V-cycles
    (0.6, 0.4) does not (measured on a KiTS19 kidney at det 0.018 on 65^3: rho 64, and
    g^T H^-1 g < 0, so every line search of that shape failed)."""
    from petscavg.solvers.riesz import DAMPING, SAFE_DAMPING, TangentModel

    lev = create_hierarchy(PETSc.COMM_WORLD, d, 2, 4 if d == 3 else 5)[-1]
    parts = _dominated_cells_stencil(lev)
    rho = {}
    for name, damping in (("safe", None), ("metric's", DAMPING[d])):
        opts = PETSc.Options()
        if damping is not None:
            opts["riesz_mg_levels_ksp_richardson_scale"] = damping
        try:
            model = TangentModel(lev, 0.05, 1.0)
        finally:
            if damping is not None:
                opts.delValue("riesz_mg_levels_ksp_richardson_scale")
        model.update(iter(parts))
        rho[name] = _contraction(model, lev)
        model.destroy()
    lev.destroy()
    assert float(SAFE_DAMPING[d]) * 2**d < 2.0
    # at most 1: the modes of the dominated cells across z are the weak ones, which the
    # V-cycle reduces slowly (measured 1 + 2e-5 in 2D, from roundoff with entries 1e8 apart)
    assert rho["safe"] <= 1.0 + 1e-3, rho
    assert rho["metric's"] > 2.0, rho  # the test sees the failure it guards against


def _check_renewals(lev, model, matrix, renewals) -> None:
    """Renew ``model`` (its operator the attribute named ``matrix``, or the matrix that
    ``matrix()`` assembles) with each ``renew()`` of ``renewals`` and check, after each,
    that every coarse level of its V-cycle is P^T A P of the new operator and that the
    V-cycle gives the same numbers bit for bit as the ``fresh(x, y)`` that the renewal
    returned (a V-cycle set up afresh).  Destroys model."""
    pc = model.ksp.getPC()
    x = lev.dav.createGlobalVec()
    x.setArray(np.cos(np.arange(x.getLocalSize()) + x.getOwnershipRange()[0]))
    ours, fresh = x.duplicate(), x.duplicate()

    def chain_of_fine():
        A = matrix() if callable(matrix) else getattr(model, matrix).copy()
        out = galerkin_chain(pc, A)
        if out is not A:
            A.destroy()
        return out

    previous = chain_of_fine()
    for renew in renewals:
        reference, apply_fresh = renew()
        chain = chain_of_fine()
        coarse, _ = pc.getMGCoarseSolve().getOperators()
        assert relative_difference(previous, chain) > 1e-2  # the update changed the levels
        assert relative_difference(coarse, chain) <= 1e-12
        model.apply(x, ours)
        apply_fresh(x, fresh)
        assert np.array_equal(ours.getArray(), fresh.getArray())
        for obj in (previous, reference):
            obj.destroy()
        previous = chain
    for obj in (previous, x, ours, fresh, model):
        obj.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("d", [2, 3])
def test_update_renews_every_level_of_the_v_cycle(d):
    """After each update, every coarse level of the model's V-cycle is P^T A P of the new
    matrix, and the V-cycle gives the same numbers bit for bit as one set up afresh on it
    (so no level keeps an old operator, residual matrix or smoother: a stale inverse block
    diagonal made such a V-cycle diverge)."""
    from petscavg.solvers.riesz import SAFE_DAMPING, TangentModel, _vcycle

    lev = create_hierarchy(PETSc.COMM_WORLD, d, 2, 4 if d == 3 else 5)[-1]
    model = TangentModel(lev, 0.05, 1.0)

    def renewal(seed):
        def renew():
            model.update(iter(_dominated_cells_stencil(lev, seed=seed)))
            reference = _vcycle("riesz_", model.matrix, lev, model.ksp.getPC().getMGLevels(),
                                dof=d, smoother="pbjacobi", damping=SAFE_DAMPING)
            return reference, reference.solve
        return renew

    _check_renewals(lev, model, "matrix", [renewal(0), renewal(1)])
    lev.destroy()

@pytest.mark.parametrize("d", [2, 3])
def test_trace_stiffness_is_the_tangent_models_trace_per_component(d):
    """-h0 trace's stiffness at a Gauss point is the weight times tr C(F) / d of the tangent
    model at F = Id + D u (compressed, stretched and sheared points, with and without the
    area term), and at the identity the stretch modulus of -h0 elastic, 8 a1 + 8 a3."""
    from petscavg.kernels.tangent import trace_stiffness

    rng = np.random.default_rng(d)
    nc, nq, ncell, nodes = 2**d, 2**d, 6, 40
    corner = rng.integers(0, nodes, size=(ncell, nc))
    dN = rng.standard_normal((nq, nc, d))
    weight = rng.random((ncell, nq))
    for params in ((1e8, 0.0, 1e7, 4, 4, R, S), (1.0, 0.5, 2.0, 3, 4, 1.5, 2.5)):
        for scale in (0.05, 0.2):
            ug = scale * rng.standard_normal((nodes, d))
            F = np.eye(d) + np.einsum("eck,qci->eqki", ug[corner], dN)
            expected = weight * np.trace(tangent_model(F, params), axis1=-2, axis2=-1) / d
            got = trace_stiffness(ug, corner, dN, weight, params)
            np.testing.assert_allclose(got, expected, rtol=1e-12)
        assert np.ptp(got / weight) > 0.1 * np.max(got / weight)  # the points differ
    defaults = (1e10, 0.0, 1e10, 4, 4, R, S)
    identity = trace_stiffness(np.zeros((nodes, d)), corner, dN, np.ones((ncell, nq)), defaults)
    np.testing.assert_allclose(identity, 8e10 + 8e10, rtol=1e-14)


@pytest.mark.mpi
@pytest.mark.parametrize("d, area", [(2, 0.0), (2, 0.5), (3, 0.0), (3, 0.3)])
def test_model_stencil_is_the_weighted_stencil_of_the_models_weights(d, area):
    """The renewal's stencil, its weights computed cell by cell inside the loop
    (``LevelProblem.model_stencil``), is ``Level.weighted_stencil`` of the weights at the
    Gauss points (``hessian_model`` plus R's shifts) bit for bit: the trace model at a
    deformation that compresses and stretches cells, and the elastic model at the
    identity, with and without the area term (its 3D trace is computed point by point)."""
    from problems import small_problem, smooth_displacement

    problem, lev, _ = small_problem(d, 4, a2=area)
    u = smooth_displacement(lev, 3.0 * lev.h)
    shifts = (1.7, 0.013)
    for i in range(problem.n_shapes):
        for disp in (u, None):
            lo, shape, got = problem.model_stencil(i, disp, *shifts)
            m, s = problem.hessian_model(i, disp)
            want = lev.weighted_stencil(m + shifts[0], s + shifts[1])
            assert np.array_equal(lo, want[0]) and np.array_equal(shape, want[1])
            assert np.array_equal(got, want[2])
    m, s = problem.hessian_model(0, u)
    assert np.ptp(s) > 0.5 * np.max(s)  # the deformation moved the stiffness
    problem.destroy()
    lev.destroy()


@pytest.mark.mpi
def test_trace_model_update_renews_its_v_cycle():
    """-h0 trace renews its scalar operator in place: after an update the matrix is that of
    a model built afresh at the new stiffness, every coarse level its P^T A P, and the
    V-cycle gives the same numbers bit for bit as one set up afresh."""
    from petscavg.solvers.riesz import SAFE_DAMPING, RieszMap

    lev = create_hierarchy(PETSc.COMM_WORLD, 3, 2, 4)[-1]
    ncell, nq = lev.corner.shape[0], lev.wq.shape[0]
    rng = np.random.default_rng(PETSc.COMM_WORLD.getRank())
    mass = np.full((ncell, nq), 3.0)
    model = RieszMap(lev, 0.05, scale=1.0, model=(mass, 1.0), damping=SAFE_DAMPING)

    current = [(mass, 1.0)]

    def assembled():  # the operator whose rows the model holds, as a matrix
        return lev.weighted_operator(*model._weights(current[0]))

    def renew():
        stiff = 10.0 ** rng.uniform(0, 6, size=(ncell, nq))  # a barrier's spread
        model.update((mass, stiff))
        current[0] = (mass, stiff)
        reference = RieszMap(lev, 0.05, scale=1.0, model=(mass, stiff), damping=SAFE_DAMPING)
        assert np.array_equal(model.operator.rows, reference.operator.rows)
        assert model.operator.diagonal.equal(reference.operator.diagonal)
        return reference, reference.apply

    _check_renewals(lev, model, assembled, [renew, renew])
    lev.destroy()
