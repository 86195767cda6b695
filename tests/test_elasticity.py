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
