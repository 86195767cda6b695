"""The energy density (2.1): frame indifference, zero exactly on rotations, folds infinite."""

import numpy as np
import pytest

from petscavg.kernels import elasticity

PAPER = (1.0, 0.0, 1.0, 4.0, 4.0, 2.0, 2.0)
WITH_AREA = (1.0, 0.5, 1.0, 4.0, 4.0, 2.0, 2.0)


def rotation(dim, rng):
    q, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("material", [PAPER, WITH_AREA])
def test_frame_indifference_and_isometries(dim, material):
    rng = np.random.default_rng(dim)
    for _ in range(20):
        A = np.eye(dim) + 0.3 * rng.standard_normal((dim, dim))
        if np.linalg.det(A) <= 0:
            continue
        Q = rotation(dim, rng)
        w = elasticity.density(A, material)
        assert w > 0  # not an isometry
        assert abs(elasticity.density(Q @ A, material) - w) <= 1e-12 * w
        assert abs(elasticity.density(Q, material)) < 1e-12  # rotations are stress free
        assert np.abs(elasticity.stress(Q, material)).max() < 1e-12


@pytest.mark.parametrize("dim", [2, 3])
def test_folds_are_infinite(dim):
    A = np.eye(dim)
    A[0, 0] = -0.5
    assert elasticity.density(A, PAPER) == np.inf
    assert np.all(elasticity.stress(A, PAPER) == 0)
    assert elasticity.density(np.zeros((dim, dim)), PAPER) == np.inf


# ---------------------------------------------------------------------------------------------
# Every specialised kernel against one plain reference of (2.1)
#
#   W(F) = a1 (I1 - d)^(p/2) + a2 (I2 - d)^(q/2) + a3 (det^(-s) + s/r det^r - (r + s)/r),
#   I1 = |F|^2, I2 = |cof F|^2, det = det F; x^k for integer k, |x|^k otherwise; det <= 0: inf.

# (a1, a2, a3, p, q, r, s) and what each one exercises
MATERIALS = {
    "paper": PAPER,  # branch-free kernels, a2 = 0
    "with_area": WITH_AREA,  # branch-free kernels, a2 > 0
    "small_integers": (1.0, 0.5, 1.0, 2.0, 6.0, 1.0, 3.0),  # branch-free: p/2 = 1, q/2 = 3
    "large_integers": (1.0, 0.5, 1.0, 12.0, 10.0, 5.0, 6.0),  # integer powers beyond 4
    "general": (1.0, 0.5, 1.0, 3.0, 5.0, 1.5, 2.5),  # pow with non-integer exponents
    "general_no_area": (1.0, 0.0, 1.0, 3.0, 3.0, 1.5, 2.5),
}


def _power(x, k):
    """(x^k, d/dx) as (2.1) means it: the plain power for integer k, |x|^k otherwise."""
    if float(k).is_integer():
        k = int(k)
        return x**k, (k * x ** (k - 1) if k else 0.0)
    return abs(x) ** k, k * abs(x) ** (k - 1) * np.sign(x)


def reference_density_stress(F, material):
    """W(F) and dW/dF for one d x d matrix, any d, in plain numpy (no numba)."""
    a1, a2, a3, p, q, r, s = material
    d = F.shape[0]
    det = np.linalg.det(F)
    if not det > 0:
        return np.inf, np.zeros_like(F)
    inv_t = np.linalg.inv(F).T
    cof = det * inv_t
    i1, i2 = np.sum(F * F), np.sum(cof * cof)
    w1, dw1 = _power(i1 - d, p / 2)
    w2, dw2 = _power(i2 - d, q / 2)
    w3 = det**-s + s / r * det**r - (r + s) / r
    dw3 = s * (det ** (r - 1) - det ** (-s - 1))
    # dI1/dF = 2 F; d det/dF = cof F; dI2/dF = 2 det [(cof : F^-T) F^-T - F^-T cof^T F^-T]
    di2 = 2.0 * det * (np.sum(cof * inv_t) * inv_t - inv_t @ cof.T @ inv_t)
    W = a1 * w1 + a2 * w2 + a3 * w3
    P = a1 * dw1 * 2.0 * F + a2 * dw2 * di2 + a3 * dw3 * cof
    return W, P


def _size(F, material):
    """The magnitude of the terms of W at F (rounding errors are relative to it)."""
    a1, a2, a3, p, q, r, s = material
    d = F.shape[0]
    det = abs(np.linalg.det(F))
    cof2 = np.sum(np.linalg.inv(F) ** 2) * det**2
    return (a1 * abs(np.sum(F * F) - d) ** (p / 2) + a2 * abs(cof2 - d) ** (q / 2)
            + a3 * (det**-s + s / r * det**r + (r + s) / r))


def sample_matrices(dim, seed=0):
    """F near the identity (I + 0.03 G), away from it (I + 0.4 G, rotated), and folds."""
    rng = np.random.default_rng(seed)
    near = [np.eye(dim) + 0.03 * rng.standard_normal((dim, dim)) for _ in range(8)]
    far = []
    while len(far) < 8:
        A = rotation(dim, rng) @ (np.eye(dim) + 0.4 * rng.standard_normal((dim, dim)))
        if np.linalg.det(A) > 0.05:
            far.append(A)
    folded = np.eye(dim)
    folded[0, 0] = -0.5
    flat = np.eye(dim)
    flat[-1] = flat[0]  # det = 0
    mirror = np.eye(dim)
    mirror[-1, -1] = -1.0  # det = -1, |F| and |cof F| those of a rotation
    return near + far, [folded, flat, mirror]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_reference_stress_is_the_derivative(dim, name):
    """The reference's own check: its stress is the central difference of its density."""
    material = MATERIALS[name]
    good, _ = sample_matrices(dim, seed=1)
    step = 1e-6
    for F in good:
        _, P = reference_density_stress(F, material)
        fd = np.zeros_like(F)
        for a in range(dim):
            for b in range(dim):
                E = np.zeros_like(F)
                E[a, b] = step
                fd[a, b] = (reference_density_stress(F + E, material)[0]
                            - reference_density_stress(F - E, material)[0]) / (2 * step)
        assert np.allclose(fd, P, rtol=1e-6, atol=1e-7 * _size(F, material)), (F, fd, P)


def _scalar_kernels(dim, material):
    """Every point-wise kernel that applies to the material: name -> F -> (W, det, P)."""
    mc = elasticity.material_constants(*map(float, material))
    a2 = float(material[1])
    kernels = {}
    if dim == 2:
        def general(F, want):
            res = elasticity.density_stress_2d(F[0, 0], F[0, 1], F[1, 0], F[1, 1], mc, want)
            return res[0], res[1], np.array(res[2:]).reshape(2, 2)

        kernels["density_stress_2d"] = lambda F: general(F, True)
        kernels["density_stress_2d(no stress)"] = lambda F: general(F, False)
        if elasticity.simd_exponents(mc):
            def simd(F):
                res = elasticity.density_stress_2d_simd(F[0, 0], F[0, 1], F[1, 0], F[1, 1], mc)
                return res[0], res[1], np.array(res[2:]).reshape(2, 2)

            kernels["density_stress_2d_simd"] = simd
    else:
        def general(F, want):
            res = elasticity.density_stress_3d(*F.ravel(), mc, want)
            return res[0], res[1], np.array(res[2:]).reshape(3, 3)

        kernels["density_stress_3d"] = lambda F: general(F, True)
        kernels["density_stress_3d(no stress)"] = lambda F: general(F, False)
        if elasticity.simd_exponents(mc):
            def simd(F):
                res = elasticity.density_stress_3d_simd(*F.ravel(), mc, a2 != 0.0)
                return res[0], res[1], np.array(res[2:]).reshape(3, 3)

            kernels["density_stress_3d_simd"] = simd

    def generic(F):
        P = np.zeros((dim, dim))
        W, det = elasticity.density_stress(np.ascontiguousarray(F), P, dim,
                                           *map(float, material))
        return W, det, P

    kernels["density_stress"] = generic
    kernels["density/stress"] = lambda F: (elasticity.density(F, material), np.linalg.det(F),
                                           elasticity.stress(F, material))
    return kernels


def test_every_branch_free_variant_is_covered():
    """The materials above reach the branch-free kernels with and without a2, and the general
    ones with integer and non-integer exponents."""
    simd = {name: bool(elasticity.simd_exponents(elasticity.material_constants(*m)))
            for name, m in MATERIALS.items()}
    assert simd == {"paper": True, "with_area": True, "small_integers": True,
                    "large_integers": False, "general": False, "general_no_area": False}


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_kernels_match_the_reference(dim, name):
    material = MATERIALS[name]
    good, folds = sample_matrices(dim)
    for kernel_name, kernel in _scalar_kernels(dim, material).items():
        wants_stress = "no stress" not in kernel_name
        for F in good:
            W_ref, P_ref = reference_density_stress(F, material)
            W, det, P = kernel(F)
            size = _size(F, material)
            assert abs(W - W_ref) <= 1e-12 * size, (kernel_name, F, W, W_ref)
            assert abs(det - np.linalg.det(F)) <= 1e-14 * np.abs(F).max() ** dim
            expected = P_ref if wants_stress else np.zeros_like(P_ref)
            assert np.allclose(P, expected, rtol=1e-11, atol=1e-12 * size), (kernel_name, F)
        for F in folds:
            W, det, P = kernel(F)
            assert W == np.inf and det <= 0 and np.all(P == 0), (kernel_name, F)


def _assembly_level(dim):
    from petsc4py import PETSc

    from petscavg.grid.level import create_hierarchy

    return create_hierarchy(PETSc.COMM_SELF, dim, 3 if dim == 2 else 2, 3 if dim == 2 else 2)[0]


@pytest.mark.parametrize("dim", [2, 3])
def test_fold_cells_agree_with_the_corner_rule(dim):
    """fold_cells and lowest_det_of see the corner dets of corner_volume: the same smallest
    det, the cells whose corners fold, and a NaN displacement as a fold."""
    from problems import smooth_displacement

    from petscavg.kernels.corners import corner_volume, fold_cells, lowest_det_of

    lev = _assembly_level(dim)
    u = smooth_displacement(lev, 0.3, seed=2)
    ug = lev.ghosted(u, dof=dim)
    u.destroy()
    omega = np.ones(lev.num_ghost)
    _, best = corner_volume(ug, lev.corner, lev.h, omega, 1.0, 2.0, 2.0, False,
                            np.zeros((1, dim)))
    every = np.arange(lev.num_cells)
    assert lowest_det_of(ug, lev.corner, lev.h, every) == best
    barrier = np.quantile([lowest_det_of(ug, lev.corner, lev.h, every[e:e + 1])
                           for e in every], 0.2)
    out = np.empty(lev.num_cells, dtype=np.int64)
    found = out[:fold_cells(ug, lev.corner, lev.h, barrier, out)]
    expected = [e for e in every if not lowest_det_of(ug, lev.corner, lev.h, every[e:e + 1])
                > barrier]
    assert len(found) and list(found) == expected
    ug[lev.corner[3, 0], 0] = np.nan
    assert np.isnan(lowest_det_of(ug, lev.corner, lev.h, every))
    assert 3 in out[:fold_cells(ug, lev.corner, lev.h, barrier, out)]


@pytest.mark.parametrize("order", ["sorted", "shuffled"])
def test_corner_rule_on_any_table_of_cells(order):
    """The 3D corner rule and fold test take a table's cells in runs along x: on a subset of
    a level's cells (runs of every length, or none when shuffled) they give the corner rule
    written with numpy per cell (value, gradient, smallest det) and the folding cells."""
    from problems import smooth_displacement

    from petscavg.kernels.corners import corner_volume, fold_cells, lowest_det_of
    from petscavg.kernels.quadrature import corners, q1_basis

    lev = _assembly_level(3)
    u = smooth_displacement(lev, 0.04, seed=6)
    ug = lev.ghosted(u, dof=3)
    u.destroy()
    rng = np.random.default_rng(7)
    cells = np.sort(rng.choice(lev.num_cells, lev.num_cells // 2, replace=False))
    if order == "shuffled":
        rng.shuffle(cells)
    table = np.ascontiguousarray(lev.corner[cells])
    omega = rng.uniform(0.5, 1.0, size=lev.num_ghost)
    r, s, weight = 2.0, 2.0, 0.7
    _, dnc = q1_basis(corners(3).astype(float))
    F = np.eye(3) + np.einsum("eci,ack->eaik", ug[table], dnc / lev.h)
    det = np.linalg.det(F)
    assert det.min() > 0  # the reference's gradient below needs no fold
    gamma = det ** (-s) + s / r * det**r - (r + s) / r
    slope = s * (det ** (r - 1) - det ** (-s - 1))
    cof = det[..., None, None] * np.linalg.inv(F).transpose(0, 1, 3, 2)
    reference = np.zeros_like(ug)
    dg = (weight * omega[table] * slope)[..., None, None] * cof  # (cell, corner, i, k)
    np.add.at(reference, table.ravel(), np.einsum("eaik,ack->eci", dg, dnc / lev.h)
              .reshape(-1, 3))
    grad = np.zeros_like(ug)
    value, best = corner_volume(ug, table, lev.h, omega, weight, r, s, True, grad)
    assert value == pytest.approx(float(np.sum(weight * omega[table] * gamma)), rel=1e-13)
    assert best == pytest.approx(det.min(), rel=1e-14)
    assert np.abs(grad - reference).max() <= 1e-12 * np.abs(reference).max()
    barrier = np.quantile(det.min(axis=1), 0.3)
    out = np.empty(len(cells), dtype=np.int64)
    found = out[:fold_cells(ug, table, lev.h, barrier, out)]
    expected = [k for k in range(len(cells))
                if not lowest_det_of(ug, table, lev.h, np.array([k])) > barrier]
    assert len(found) and list(found) == expected


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("amplitude", [0.04, 0.3])
def test_target_bounds_hold_every_deformed_gauss_point(dim, amplitude):
    """The box of nodes that target_bounds gives (from Phi at the cells' nodes) holds the
    target cell of every deformed Gauss point in Omega, and is at most a node wider on each
    side than the smallest such box (the larger amplitude moves points out of Omega)."""
    from problems import smooth_displacement

    from petscavg.kernels import assembly

    lev = _assembly_level(dim)
    u = smooth_displacement(lev, amplitude, seed=4)
    ug = lev.ghosted(u, dof=dim)
    u.destroy()
    lo, hi = assembly.target_bounds(ug, lev.ghost_shape, lev.cell_start, lev.cell_shape,
                                    lev.cell_box()[0], lev.h, lev.n)
    phi = lev.x0[:, None, :] + lev.xq[None] + np.einsum("qc,eck->eqk", lev.N, ug[lev.corner])
    points = phi.reshape(-1, dim)
    points = points[np.all((points >= 0.0) & (points <= 1.0), axis=1)]
    assert len(points)
    cells = np.minimum((points / lev.h).astype(int), lev.n - 2)
    assert np.all(lo <= cells.min(axis=0)) and np.all(hi >= cells.max(axis=0) + 1)
    assert np.all(lo >= cells.min(axis=0) - 2) and np.all(hi <= cells.max(axis=0) + 3)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", ["paper", "with_area", "large_integers", "general"])
def test_assembled_elastic_energy_and_gradient(dim, name):
    """assembly.shape_energy (the variant it picks for the material) integrates the reference
    W at the Gauss points, and its gradient is sum_q w_q omega_q P(F_q) : D(basis)."""
    from problems import smooth_displacement

    from petscavg.kernels import assembly
    from petscavg.kernels.fem import cell_values

    material = MATERIALS[name]
    lev = _assembly_level(dim)
    try:
        u = smooth_displacement(lev, 0.04, seed=3)
        ug = lev.ghosted(u, dof=dim)
        u.destroy()
        rng = np.random.default_rng(5)
        nq = lev.wq.size
        chi = rng.uniform(0.1, 1.0, size=lev.num_ghost)  # omega = chi (delta = 0)
        omega = cell_values(chi, lev.corner, lev.N)
        vn = rng.uniform(0.0, 1.0, size=lev.num_ghost)  # left out: mis = 0
        lo, hi = assembly.target_bounds(ug, lev.ghost_shape, lev.cell_start, lev.cell_shape,
                                        lev.cell_box()[0], lev.h, lev.n)
        shape = hi - lo + 1
        vbox = np.ones(int(np.prod(shape)))
        grad = np.zeros((lev.num_ghost, dim, 2))
        W, F_mis, mindet = assembly.shape_energy(
            ug, lev.corner, lev.x0, lev.xq, lev.wq, lev.N, lev.dN, vn, chi, 0.0, 0.0, vbox,
            lo, shape, dim, lev.h, lev.n, material, True, grad)
        # the reference: D Phi at each Gauss point, then W and P point by point
        F = np.einsum("eca,qcb->eqab", ug[lev.corner], lev.dN) + np.eye(dim)
        W_ref, expected = 0.0, np.zeros((lev.num_ghost, dim))
        sizes = 0.0
        for e in range(lev.num_cells):
            for q in range(nq):
                w, P = reference_density_stress(F[e, q], material)
                weight = lev.wq[q] * omega[e, q]
                W_ref += weight * w
                sizes += weight * _size(F[e, q], material)
                np.add.at(expected, lev.corner[e], weight * lev.dN[q] @ P.T)
        dets = np.linalg.det(F)
        print(f"\n|F - I| up to {np.abs(F - np.eye(dim)).max():.2f}, det F in "
              f"[{dets.min():.3f}, {dets.max():.3f}]")
        assert dets.min() > 0 and np.abs(F - np.eye(dim)).max() > 0.1  # no fold, not near I
        assert abs(W - W_ref) <= 1e-12 * sizes, (W, W_ref)
        assert F_mis == 0.0 and np.all(grad[:, :, 1] == 0.0)
        assert mindet == pytest.approx(dets.min(), rel=1e-13)
        scale = np.abs(expected).max()
        assert np.abs(grad[:, :, 0] - expected).max() <= 1e-11 * scale
        # a fold (Phi mirrors x: det D Phi = -1 everywhere): infinite energy
        fold = np.zeros_like(ug)
        fold[:, 0] = -2.0 * lev.node_coordinates()[:, 0]  # serial: ghosted = global order
        W_fold, _, mindet = assembly.shape_energy(
            fold, lev.corner, lev.x0, lev.xq, lev.wq, lev.N, lev.dN, vn, chi, 0.0, 0.0,
            vbox, lo, shape, dim, lev.h, lev.n, material, False, np.zeros((1, dim, 2)))
        assert W_fold == np.inf and mindet <= 0
    finally:
        lev.destroy()
