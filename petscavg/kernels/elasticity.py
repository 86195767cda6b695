"""Polyconvex hyperelastic energy density (2.1) and its first Piola-Kirchhoff stress.

    W(A) = a1 (I1 - d)^(p/2) + a2 (I2 - d)^(q/2) + a3 (I3^(-s) + s/r I3^r - (r + s)/r)

with I1 = |A|^2, I2 = |cof A|^2, I3 = det A (section 2).  Using I1 - d and I2 - d (d = 2 or 3)
makes W vanish exactly on rotations, in 2D as in 3D (where |Id|^2 = d).  For p = q = 4 and
r = s = 2 (the paper's implementation, section 5) W >= 0 with equality only on rotations.
When p/2 (q/2) is an integer the power is the plain one (p = 2: the Mooney-Rivlin term);
otherwise |x|^(p/2) is used.  det A <= 0 is infinite energy (no fold-overs).

The functions here work point-wise inside numba loops (``density_stress``) and, for tests and
output, vectorised over arrays of matrices (``density``, ``stress``).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _power(x, k):
    """x^k for integer k, |x|^k otherwise; returns (value, derivative)."""
    ki = int(k)
    if ki == k:
        if ki == 0:
            return 1.0, 0.0
        return x**ki, ki * x ** (ki - 1)
    ax = abs(x)
    if ax == 0.0:
        return 0.0, 0.0
    val = ax**k
    return val, k * val / x


@njit(cache=True)
def density_stress(F, P, dim, a1, a2, a3, p, q, r, s):
    """W(F) and, in P (d, d), dW/dF.  Returns (W, det F); W = inf and P = 0 if det F <= 0."""
    if dim == 2:
        det = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
    else:
        det = (F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1])
               - F[0, 1] * (F[1, 0] * F[2, 2] - F[1, 2] * F[2, 0])
               + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]))
    if not det > 0.0:
        for i in range(dim):
            for j in range(dim):
                P[i, j] = 0.0
        return np.inf, det
    i1 = 0.0
    for i in range(dim):
        for j in range(dim):
            i1 += F[i, j] * F[i, j]
    w1, dw1 = _power(i1 - dim, 0.5 * p)
    w3 = det ** (-s) + s / r * det**r - (r + s) / r
    dw3 = s * (det ** (r - 1.0) - det ** (-s - 1.0))
    # cofactor matrix: d det / dF
    if dim == 2:
        cof00, cof01, cof10, cof11 = F[1, 1], -F[1, 0], -F[0, 1], F[0, 0]
        for i in range(2):
            for j in range(2):
                P[i, j] = 2.0 * a1 * dw1 * F[i, j]
        P[0, 0] += a3 * dw3 * cof00
        P[0, 1] += a3 * dw3 * cof01
        P[1, 0] += a3 * dw3 * cof10
        P[1, 1] += a3 * dw3 * cof11
        w2, dw2 = 0.0, 0.0
        if a2 != 0.0:
            # in 2D |cof A| = |A|
            w2, dw2 = _power(i1 - dim, 0.5 * q)
            for i in range(2):
                for j in range(2):
                    P[i, j] += 2.0 * a2 * dw2 * F[i, j]
        return a1 * w1 + a2 * w2 + a3 * w3, det
    # 3D
    for i in range(3):
        for j in range(3):
            i_1, i_2 = (i + 1) % 3, (i + 2) % 3
            j_1, j_2 = (j + 1) % 3, (j + 2) % 3
            P[i, j] = a3 * dw3 * (F[i_1, j_1] * F[i_2, j_2] - F[i_1, j_2] * F[i_2, j_1])
            P[i, j] += 2.0 * a1 * dw1 * F[i, j]
    w2 = 0.0
    if a2 != 0.0:
        # I2 = |cof F|^2 = (I1^2 - |F^T F|^2) / 2,  dI2/dF = 2 (I1 F - F F^T F)
        C = np.zeros((3, 3))
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    C[i, j] += F[k, i] * F[k, j]
        trc2 = 0.0
        for i in range(3):
            for j in range(3):
                trc2 += C[i, j] * C[i, j]
        i2 = 0.5 * (i1 * i1 - trc2)
        w2, dw2 = _power(i2 - dim, 0.5 * q)
        for i in range(3):
            for j in range(3):
                fc = 0.0
                for k in range(3):
                    fc += F[i, k] * C[k, j]
                P[i, j] += 2.0 * a2 * dw2 * (i1 * F[i, j] - fc)
    return a1 * w1 + a2 * w2 + a3 * w3, det


@njit(cache=True)
def _density_many(F, a1, a2, a3, p, q, r, s, want_stress):
    m, dim = F.shape[0], F.shape[1]
    W = np.empty(m)
    P = np.zeros((m, dim, dim))
    buf = np.empty((dim, dim))
    for k in range(m):
        W[k], _ = density_stress(F[k], buf, dim, a1, a2, a3, p, q, r, s)
        if want_stress:
            P[k] = buf
    return W, P


def density(F: np.ndarray, params) -> np.ndarray:
    """W at each matrix of F (..., d, d); params = (a1, a2, a3, p, q, r, s)."""
    F = np.asarray(F, dtype=float)
    flat = np.ascontiguousarray(F.reshape(-1, F.shape[-2], F.shape[-1]))
    W, _ = _density_many(flat, *map(float, params), False)
    return W.reshape(F.shape[:-2])


def stress(F: np.ndarray, params) -> np.ndarray:
    """dW/dF (first Piola-Kirchhoff stress) at each matrix of F (..., d, d)."""
    F = np.asarray(F, dtype=float)
    flat = np.ascontiguousarray(F.reshape(-1, F.shape[-2], F.shape[-1]))
    _, P = _density_many(flat, *map(float, params), True)
    return P.reshape(F.shape)


def cofactor_norm(F: np.ndarray) -> np.ndarray:
    """|cof F|_2 for matrices F (..., d, d) with det F != 0 (cof F = det F F^-T)."""
    det = np.linalg.det(F)
    return np.linalg.norm(det[..., None, None] * np.linalg.inv(F).swapaxes(-1, -2), axis=(-2, -1))
