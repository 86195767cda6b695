"""Taylor tests: the remainder E(x + t dx) - E(x) - t <dE, dx> must decay like t^2."""

import numpy as np
import pytest

from petscavg.kernels import elasticity
from problems import small_problem, smooth_displacement, smooth_scalar

MATERIALS = [(1.0, 0.0, 1.0, 4.0, 4.0, 2.0, 2.0), (1.0, 0.7, 0.5, 4.0, 4.0, 2.0, 2.0),
             (1.0, 1.0, 1.0, 2.0, 2.0, 1.0, 1.0), (2.0, 1.0, 1.0, 3.0, 5.0, 1.5, 2.5)]


def convergence_order(f, df_dx, ts):
    """Observed orders of the Taylor remainders |f(t) - f(0) - t df| at the ts."""
    f0 = f(0.0)
    rem = np.array([abs(f(t) - f0 - t * df_dx) for t in ts])
    return np.log(rem[:-1] / rem[1:]) / np.log(ts[:-1] / ts[1:]), rem


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("material", MATERIALS)
def test_density_derivative(dim, material):
    rng = np.random.default_rng(dim)
    A = np.eye(dim) + 0.3 * rng.standard_normal((dim, dim))
    if np.linalg.det(A) < 0:
        A[0] *= -1
    B = rng.standard_normal((dim, dim))
    P = elasticity.stress(A, material)
    orders, _ = convergence_order(lambda t: float(elasticity.density(A + t * B, material)),
                                  float(np.sum(P * B)), np.array([1e-2, 5e-3, 2.5e-3, 1.25e-3]))
    assert np.all(orders > 1.9), orders


# V o Phi by the bilinear V (2D and 3D) and by its C1 reconstruction (2D)
COMPOSITIONS = [(2, "q1"), (2, "c1"), (3, "q1")]


@pytest.mark.mpi
@pytest.mark.parametrize("dim, composition", COMPOSITIONS)
@pytest.mark.parametrize("homogeneous", [False, True])
def test_shape_energy_gradient(dim, composition, homogeneous):
    """d/du (lambda W + gamma/n F) at a deformation away from the identity, both terms."""
    level = 4 if dim == 2 else 3
    problem, lev, params = small_problem(
        dim, level, elastic_domain="homogeneous" if homogeneous else "object",
        gamma=1.0, a1=1.0, a2=0.5 if dim == 3 else 0.0, a3=1.0, mu=1.0,
        composition=composition)
    u = smooth_displacement(lev, 0.03, seed=2)  # |D u| about 0.2: far from id, no fold
    du = smooth_displacement(lev, 1.0, seed=3)
    V = smooth_scalar(lev)
    g = u.duplicate()
    problem.shape_energy(1, u, V, grad=g)
    lam, fac = problem.weights[1], problem.mismatch_factor

    def energy(t):
        x = u.copy()
        x.axpy(t, du)
        e = problem.shape_energy(1, x, V)
        x.destroy()
        return lam * e.elastic + fac * e.mismatch

    ts = np.array([1e-3, 5e-4, 2.5e-4, 1.25e-4]) * lev.h
    orders, rem = convergence_order(energy, g.dot(du), ts)
    assert np.all(orders > 1.8), (orders, rem)


@pytest.mark.mpi
@pytest.mark.parametrize("dim, composition", COMPOSITIONS)
def test_phase_field_gradient(dim, composition):
    """The v-system is the Hessian of E in V: E(V + t dV) - E(V) - t (2 (A V - b), dV) = O(t^2)."""
    level = 4 if dim == 2 else 3
    problem, lev, params = small_problem(dim, level, gamma=10.0, mu=0.5,
                                         composition=composition)
    us = [smooth_displacement(lev, 0.03, seed=s) for s in (5, 6)]
    V, dV = smooth_scalar(lev, 7), smooth_scalar(lev, 8)
    A, b = problem.create_vsystem()
    problem.vsystem(us, A, b)
    r = V.duplicate()
    A.mult(V, r)
    r.axpy(-1.0, b)

    def energy(t):
        x = V.copy()
        x.axpy(t, dV)
        terms = [problem.shape_energy(i, u, x) for i, u in enumerate(us)]
        value = problem.total(terms, problem.length(x))
        x.destroy()
        return value

    ts = np.array([1e-1, 5e-2, 2.5e-2, 1.25e-2])
    orders, rem = convergence_order(energy, 2.0 * r.dot(dV), ts)
    assert np.all(np.abs(orders - 2.0) < 0.05), (orders, rem)


@pytest.mark.parametrize("dim", [2, 3])
def test_corner_rule_against_a_plain_reference(dim):
    """kernels.corners.corner_volume (edge differences, unrolled) equals the corner rule written
    with numpy from the basis gradients at the corners; its gradient passes a Taylor test."""
    from petscavg.kernels.corners import corner_volume
    from petscavg.kernels.quadrature import corners, q1_basis

    n = 9
    h = 1.0 / (n - 1)
    cs = corners(dim)
    cells = np.indices((n - 1,) * dim).reshape(dim, -1).T
    stride = np.cumprod(np.r_[1, [n] * (dim - 1)])
    corner = np.ascontiguousarray(((cells[:, None, :] + cs[None]) * stride).sum(2),
                                  dtype=np.int64)
    rng = np.random.default_rng(4)
    u = rng.normal(scale=0.15 * h, size=(n**dim, dim))
    omega = rng.uniform(0.5, 1.0, size=n**dim)
    r, s, weight = 2.0, 3.0, 0.3
    _, dnc = q1_basis(cs.astype(float))  # (corner a, basis c, k) on the unit cell
    F = np.eye(dim) + np.einsum("eci,ack->eaik", u[corner], dnc / h)
    det = np.linalg.det(F)
    gamma = det ** (-s) + s / r * det**r - (r + s) / r
    reference = float(np.sum(weight * omega[corner] * gamma))
    grad = np.zeros((n**dim, dim))
    value, best = corner_volume(u, corner, h, omega, weight, r, s, True, grad)
    assert value == pytest.approx(reference, rel=1e-13)
    assert best == pytest.approx(det.min(), rel=1e-13)

    du = rng.normal(size=u.shape)

    def energy(t):
        dummy = np.zeros((1, dim))
        return corner_volume(u + t * du, corner, h, omega, weight, r, s, False, dummy)[0]

    ts = np.array([1e-3, 5e-4, 2.5e-4, 1.25e-4]) * h
    orders, rem = convergence_order(energy, float(np.sum(grad * du)), ts)
    assert np.all(orders > 1.8), (orders, rem)
