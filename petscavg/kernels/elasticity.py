"""Polyconvex hyperelastic energy density (2.1) and its first Piola-Kirchhoff stress.

    W(A) = a1 (I1 - d)^(p/2) + a2 (I2 - d)^(q/2) + a3 (I3^(-s) + s/r I3^r - (r + s)/r)

with I1 = |A|^2, I2 = |cof A|^2, I3 = det A (section 2).  Using I1 - d and I2 - d (d = 2 or 3)
makes W vanish exactly on rotations, in 2D as in 3D (where |Id|^2 = d).  For p = q = 4 and
r = s = 2 (the paper's implementation, section 5) W >= 0 with equality only on rotations.
When p/2 (q/2) is an integer the power is the plain one (p = 2: the Mooney-Rivlin term);
otherwise |x|^(p/2) is used.  det A <= 0 is infinite energy (no fold-overs).

The functions here work point-wise inside numba loops and, for tests and output, vectorised
over arrays of matrices (``density``, ``stress``):

``material_constants(a1, a2, a3, p, q, r, s)``
    the material as the tuple the point-wise kernels take: the weights and exponents plus,
    computed once, the exponents p/2, q/2, r, s as small integers where they are (-1 where
    not) and the constants s/r and (r + s)/r.  Integer exponents are evaluated by
    multiplication, the others by ``pow``; both give the same values up to rounding.
``density_stress_2d(F00, F01, F10, F11, mc, want_stress)``, ``density_stress_3d(F00, ..., F22,
mc, want_stress)``
    W, det and the stress entries (row-major) of one matrix given by scalars; the stress is
    zero if not wanted or if det <= 0 (then W = inf).
``density_stress_2d_simd``, ``density_stress_3d_simd``
    the same without branches on the data (selects only), for loops the compiler vectorises;
    they need ``simd_exponents(mc)``: p/2, q/2, s in 0..4 and r in 1..4 (the defaults are).
``density_stress(F, P, dim, a1, a2, a3, p, q, r, s)``
    the same on small arrays for any dim (2 or 3).
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: largest exponent evaluated by repeated multiplication
MAX_INT_EXPONENT = 16


@njit(cache=True, forceinline=True, error_model="numpy")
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


@njit(cache=True, forceinline=True, error_model="numpy")
def exponent_code(k):
    """k as an integer if it is one in [0, MAX_INT_EXPONENT], else -1."""
    if k >= 0.0 and k <= MAX_INT_EXPONENT and int(k) == k:
        return int(k)
    return -1


@njit(cache=True, forceinline=True, error_model="numpy")
def _ipow(x, n):
    """x^n for an integer 0 <= n, by multiplication (the same products as numba's x**n)."""
    if n == 0:
        return 1.0
    if n == 1:
        return x
    if n == 2:
        return x * x
    if n == 3:
        return x * (x * x)
    if n == 4:
        x2 = x * x
        return x2 * x2
    r = 1.0
    a = x
    e = n
    while e != 0:
        if e & 1:
            r *= a
        e >>= 1
        if e != 0:
            a *= a
    return r


@njit(cache=True, forceinline=True, error_model="numpy")
def _power_coded(x, k, code):
    """``_power(x, k)`` with k's ``exponent_code``: plain multiplications for small integers."""
    if code >= 1:
        xm = _ipow(x, code - 1)
        return xm * x, code * xm
    if code == 0:
        return 1.0, 0.0
    return _power(x, k)


@njit(cache=True)
def material_constants(a1, a2, a3, p, q, r, s):
    """The material tuple of the point-wise kernels (see the module docstring)."""
    hp = 0.5 * p
    hq = 0.5 * q
    rc = exponent_code(r)
    if rc == 0:
        rc = -1  # r = 0 is not a material; leave it to pow
    return (a1, a2, a3, hp, hq, r, s, exponent_code(hp), exponent_code(hq), rc,
            exponent_code(s), s / r, (r + s) / r)


@njit(cache=True, forceinline=True, error_model="numpy")
def _volume_term(det, mc):
    """det^(-s) + s/r det^r - (r + s)/r and its derivative s (det^(r-1) - det^(-s-1))."""
    r, s, rc, sc, c_sr, c_rs = mc[5], mc[6], mc[9], mc[10], mc[11], mc[12]
    if rc >= 1:
        drm1 = _ipow(det, rc - 1)
        dr = drm1 * det
    else:
        dr = det**r
        drm1 = det ** (r - 1.0)
    if sc >= 0:
        inv = 1.0 / det
        dms = _ipow(inv, sc)
        dms1 = dms * inv
    else:
        dms = det ** (-s)
        dms1 = det ** (-s - 1.0)
    return dms + c_sr * dr - c_rs, s * (drm1 - dms1)


@njit(cache=True, forceinline=True, error_model="numpy")
def density_stress_2d(F00, F01, F10, F11, mc, want_stress):
    """(W, det, P00, P01, P10, P11) of the 2x2 matrix F; P = 0 if not want_stress."""
    det = F00 * F11 - F01 * F10
    if not det > 0.0:
        return np.inf, det, 0.0, 0.0, 0.0, 0.0
    a1, a2, a3, hp, hq = mc[0], mc[1], mc[2], mc[3], mc[4]
    i1 = F00 * F00 + F01 * F01 + F10 * F10 + F11 * F11
    w1, dw1 = _power_coded(i1 - 2.0, hp, mc[7])
    w3, dw3 = _volume_term(det, mc)
    w2 = 0.0
    dw2 = 0.0
    if a2 != 0.0:
        # in 2D |cof A| = |A|
        if hq == hp:
            w2, dw2 = w1, dw1
        else:
            w2, dw2 = _power_coded(i1 - 2.0, hq, mc[8])
    W = a1 * w1 + a2 * w2 + a3 * w3
    if not want_stress:
        return W, det, 0.0, 0.0, 0.0, 0.0
    kf = 2.0 * a1 * dw1
    if a2 != 0.0:
        kf += 2.0 * a2 * dw2
    k3 = a3 * dw3
    # P = kf F + k3 cof F
    return (W, det, kf * F00 + k3 * F11, kf * F01 - k3 * F10, kf * F10 - k3 * F01,
            kf * F11 + k3 * F00)


@njit(cache=True, forceinline=True, error_model="numpy")
def density_stress_3d(F00, F01, F02, F10, F11, F12, F20, F21, F22, mc, want_stress):
    """(W, det, P00, P01, ..., P22) of the 3x3 matrix F; P = 0 if not want_stress."""
    c00 = F11 * F22 - F12 * F21
    c01 = F12 * F20 - F10 * F22
    c02 = F10 * F21 - F11 * F20
    det = F00 * c00 + F01 * c01 + F02 * c02
    if not det > 0.0:
        return (np.inf, det, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    a1, a2, a3, hp, hq = mc[0], mc[1], mc[2], mc[3], mc[4]
    i1 = (F00 * F00 + F01 * F01 + F02 * F02 + F10 * F10 + F11 * F11 + F12 * F12
          + F20 * F20 + F21 * F21 + F22 * F22)
    w1, dw1 = _power_coded(i1 - 3.0, hp, mc[7])
    w3, dw3 = _volume_term(det, mc)
    w2 = 0.0
    dw2 = 0.0
    # I2 = |cof F|^2 = (I1^2 - |F^T F|^2) / 2,  dI2/dF = 2 (I1 F - F F^T F)
    C00 = C01 = C02 = C11 = C12 = C22 = 0.0
    if a2 != 0.0:
        C00 = F00 * F00 + F10 * F10 + F20 * F20
        C01 = F00 * F01 + F10 * F11 + F20 * F21
        C02 = F00 * F02 + F10 * F12 + F20 * F22
        C11 = F01 * F01 + F11 * F11 + F21 * F21
        C12 = F01 * F02 + F11 * F12 + F21 * F22
        C22 = F02 * F02 + F12 * F12 + F22 * F22
        trc2 = (C00 * C00 + C11 * C11 + C22 * C22
                + 2.0 * (C01 * C01 + C02 * C02 + C12 * C12))
        i2 = 0.5 * (i1 * i1 - trc2)
        w2, dw2 = _power_coded(i2 - 3.0, hq, mc[8])
    W = a1 * w1 + a2 * w2 + a3 * w3
    if not want_stress:
        return (W, det, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    k1 = 2.0 * a1 * dw1
    k3 = a3 * dw3
    c10 = F21 * F02 - F22 * F01
    c11 = F22 * F00 - F20 * F02
    c12 = F20 * F01 - F21 * F00
    c20 = F01 * F12 - F02 * F11
    c21 = F02 * F10 - F00 * F12
    c22 = F00 * F11 - F01 * F10
    P00 = k3 * c00 + k1 * F00
    P01 = k3 * c01 + k1 * F01
    P02 = k3 * c02 + k1 * F02
    P10 = k3 * c10 + k1 * F10
    P11 = k3 * c11 + k1 * F11
    P12 = k3 * c12 + k1 * F12
    P20 = k3 * c20 + k1 * F20
    P21 = k3 * c21 + k1 * F21
    P22 = k3 * c22 + k1 * F22
    if a2 != 0.0:
        k2 = 2.0 * a2 * dw2
        # F C, C symmetric
        P00 += k2 * (i1 * F00 - (F00 * C00 + F01 * C01 + F02 * C02))
        P01 += k2 * (i1 * F01 - (F00 * C01 + F01 * C11 + F02 * C12))
        P02 += k2 * (i1 * F02 - (F00 * C02 + F01 * C12 + F02 * C22))
        P10 += k2 * (i1 * F10 - (F10 * C00 + F11 * C01 + F12 * C02))
        P11 += k2 * (i1 * F11 - (F10 * C01 + F11 * C11 + F12 * C12))
        P12 += k2 * (i1 * F12 - (F10 * C02 + F11 * C12 + F12 * C22))
        P20 += k2 * (i1 * F20 - (F20 * C00 + F21 * C01 + F22 * C02))
        P21 += k2 * (i1 * F21 - (F20 * C01 + F21 * C11 + F22 * C12))
        P22 += k2 * (i1 * F22 - (F20 * C02 + F21 * C12 + F22 * C22))
    return (W, det, P00, P01, P02, P10, P11, P12, P20, P21, P22)


# ---------------------------------------------------------------------------------------------
# branch-free variants (small integer exponents) for vectorised loops

#: largest exponent code of the branch-free variants
SIMD_MAX_EXPONENT = 4


@njit(cache=True, forceinline=True, error_model="numpy")
def simd_exponents(mc):
    """True if the branch-free kernels handle the material's exponents."""
    m = SIMD_MAX_EXPONENT
    return (0 <= mc[7] <= m and 0 <= mc[8] <= m and 1 <= mc[9] <= m and 0 <= mc[10] <= m)


@njit(cache=True, forceinline=True, error_model="numpy")
def _ipow_small(x, n):
    """x^n for n in 0..4 (selects, no branches once compiled)."""
    x2 = x * x
    r = 1.0
    if n == 1:
        r = x
    if n == 2:
        r = x2
    if n == 3:
        r = x * x2
    if n == 4:
        r = x2 * x2
    return r


@njit(cache=True, forceinline=True, error_model="numpy")
def _power_small(x, n):
    """(x^n, n x^(n-1)) for n in 0..4."""
    xm = _ipow_small(x, n - 1 if n > 0 else 0)
    val = xm * x
    der = n * xm
    if n == 0:
        val = 1.0
        der = 0.0
    return val, der


@njit(cache=True, forceinline=True, error_model="numpy")
def _volume_term_small(det, mc):
    """``_volume_term`` for r in 1..4, s in 0..4, det > 0 (garbage otherwise)."""
    drm1 = _ipow_small(det, mc[9] - 1)
    inv = 1.0 / det
    dms = _ipow_small(inv, mc[10])
    return dms + mc[11] * (drm1 * det) - mc[12], mc[6] * (drm1 - dms * inv)


@njit(cache=True, forceinline=True, error_model="numpy")
def density_stress_2d_simd(F00, F01, F10, F11, mc):
    """``density_stress_2d(..., want_stress=True)`` without branches; needs simd_exponents."""
    a1, a2, a3 = mc[0], mc[1], mc[2]
    det = F00 * F11 - F01 * F10
    i1 = F00 * F00 + F01 * F01 + F10 * F10 + F11 * F11
    w1, dw1 = _power_small(i1 - 2.0, mc[7])
    w2, dw2 = _power_small(i1 - 2.0, mc[8])
    w3, dw3 = _volume_term_small(det, mc)
    if a2 == 0.0:
        w2 = 0.0
        dw2 = 0.0
    W = a1 * w1 + a2 * w2 + a3 * w3
    kf = 2.0 * a1 * dw1 + 2.0 * a2 * dw2
    k3 = a3 * dw3
    P00 = kf * F00 + k3 * F11
    P01 = kf * F01 - k3 * F10
    P10 = kf * F10 - k3 * F01
    P11 = kf * F11 + k3 * F00
    if not det > 0.0:
        W = np.inf
        P00 = P01 = P10 = P11 = 0.0
    return W, det, P00, P01, P10, P11


@njit(cache=True, forceinline=True, error_model="numpy")
def density_stress_3d_simd(F00, F01, F02, F10, F11, F12, F20, F21, F22, mc, with_a2):
    """``density_stress_3d(..., want_stress=True)`` without branches; needs simd_exponents.

    with_a2 (a constant at the call site) must be a2 != 0."""
    a1, a2, a3 = mc[0], mc[1], mc[2]
    c00 = F11 * F22 - F12 * F21
    c01 = F12 * F20 - F10 * F22
    c02 = F10 * F21 - F11 * F20
    det = F00 * c00 + F01 * c01 + F02 * c02
    i1 = (F00 * F00 + F01 * F01 + F02 * F02 + F10 * F10 + F11 * F11 + F12 * F12
          + F20 * F20 + F21 * F21 + F22 * F22)
    w1, dw1 = _power_small(i1 - 3.0, mc[7])
    w3, dw3 = _volume_term_small(det, mc)
    w2 = 0.0
    dw2 = 0.0
    C00 = C01 = C02 = C11 = C12 = C22 = 0.0
    if with_a2:
        # I2 = |cof F|^2 = (I1^2 - |F^T F|^2) / 2,  dI2/dF = 2 (I1 F - F F^T F)
        C00 = F00 * F00 + F10 * F10 + F20 * F20
        C01 = F00 * F01 + F10 * F11 + F20 * F21
        C02 = F00 * F02 + F10 * F12 + F20 * F22
        C11 = F01 * F01 + F11 * F11 + F21 * F21
        C12 = F01 * F02 + F11 * F12 + F21 * F22
        C22 = F02 * F02 + F12 * F12 + F22 * F22
        trc2 = (C00 * C00 + C11 * C11 + C22 * C22
                + 2.0 * (C01 * C01 + C02 * C02 + C12 * C12))
        w2, dw2 = _power_small(0.5 * (i1 * i1 - trc2) - 3.0, mc[8])
    W = a1 * w1 + a2 * w2 + a3 * w3
    k1 = 2.0 * a1 * dw1
    k2 = 2.0 * a2 * dw2
    k3 = a3 * dw3
    P00 = k3 * c00 + k1 * F00
    P01 = k3 * c01 + k1 * F01
    P02 = k3 * c02 + k1 * F02
    P10 = k3 * (F21 * F02 - F22 * F01) + k1 * F10
    P11 = k3 * (F22 * F00 - F20 * F02) + k1 * F11
    P12 = k3 * (F20 * F01 - F21 * F00) + k1 * F12
    P20 = k3 * (F01 * F12 - F02 * F11) + k1 * F20
    P21 = k3 * (F02 * F10 - F00 * F12) + k1 * F21
    P22 = k3 * (F00 * F11 - F01 * F10) + k1 * F22
    if with_a2:
        P00 += k2 * (i1 * F00 - (F00 * C00 + F01 * C01 + F02 * C02))
        P01 += k2 * (i1 * F01 - (F00 * C01 + F01 * C11 + F02 * C12))
        P02 += k2 * (i1 * F02 - (F00 * C02 + F01 * C12 + F02 * C22))
        P10 += k2 * (i1 * F10 - (F10 * C00 + F11 * C01 + F12 * C02))
        P11 += k2 * (i1 * F11 - (F10 * C01 + F11 * C11 + F12 * C12))
        P12 += k2 * (i1 * F12 - (F10 * C02 + F11 * C12 + F12 * C22))
        P20 += k2 * (i1 * F20 - (F20 * C00 + F21 * C01 + F22 * C02))
        P21 += k2 * (i1 * F21 - (F20 * C01 + F21 * C11 + F22 * C12))
        P22 += k2 * (i1 * F22 - (F20 * C02 + F21 * C12 + F22 * C22))
    if not det > 0.0:
        W = np.inf
        P00 = P01 = P02 = P10 = P11 = P12 = P20 = P21 = P22 = 0.0
    return (W, det, P00, P01, P02, P10, P11, P12, P20, P21, P22)


@njit(cache=True, forceinline=True, error_model="numpy")
def _density_stress_mc(F, P, dim, mc):
    if dim == 2:
        W, det, P00, P01, P10, P11 = density_stress_2d(F[0, 0], F[0, 1], F[1, 0], F[1, 1],
                                                       mc, True)
        P[0, 0] = P00
        P[0, 1] = P01
        P[1, 0] = P10
        P[1, 1] = P11
        return W, det
    res = density_stress_3d(F[0, 0], F[0, 1], F[0, 2], F[1, 0], F[1, 1], F[1, 2],
                            F[2, 0], F[2, 1], F[2, 2], mc, True)
    P[0, 0] = res[2]
    P[0, 1] = res[3]
    P[0, 2] = res[4]
    P[1, 0] = res[5]
    P[1, 1] = res[6]
    P[1, 2] = res[7]
    P[2, 0] = res[8]
    P[2, 1] = res[9]
    P[2, 2] = res[10]
    return res[0], res[1]


@njit(cache=True, error_model="numpy")
def density_stress(F, P, dim, a1, a2, a3, p, q, r, s):
    """W(F) and, in P (d, d), dW/dF.  Returns (W, det F); W = inf and P = 0 if det F <= 0."""
    return _density_stress_mc(F, P, dim, material_constants(a1, a2, a3, p, q, r, s))


@njit(cache=True, error_model="numpy")
def _density_many(F, a1, a2, a3, p, q, r, s, want_stress):
    m, dim = F.shape[0], F.shape[1]
    mc = material_constants(a1, a2, a3, p, q, r, s)
    W = np.empty(m)
    P = np.zeros((m, dim, dim))
    buf = np.empty((dim, dim))
    for k in range(m):
        W[k], _ = _density_stress_mc(F[k], buf, dim, mc)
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


def _invariant_slopes(x: np.ndarray, weight: float, half: float) -> tuple:
    """The first and second derivatives of weight |x|^half (x^half for integer half), clipped
    at zero from below: the convex parts of the invariant terms of W."""
    if weight == 0.0:
        return np.zeros_like(x), np.zeros_like(x)
    if float(half).is_integer():
        first = weight * half * x ** (half - 1) if half >= 1 else np.zeros_like(x)
        second = weight * half * (half - 1) * x ** (half - 2) if half >= 2 else np.zeros_like(x)
    else:
        ax = np.maximum(np.abs(x), 1e-12)
        first = weight * half * ax ** (half - 1) * np.sign(x)
        second = weight * half * (half - 1) * ax ** (half - 2)
    return np.maximum(first, 0.0), np.maximum(second, 0.0)


def cofactor(F: np.ndarray) -> np.ndarray:
    """cof F = d det F / dF for matrices F (..., d, d), d = 2 or 3."""
    if F.shape[-1] == 2:
        return np.stack([np.stack([F[..., 1, 1], -F[..., 1, 0]], -1),
                         np.stack([-F[..., 0, 1], F[..., 0, 0]], -1)], -2)
    rows = [F[..., k, :] for k in range(3)]
    return np.stack([np.cross(rows[1], rows[2]), np.cross(rows[2], rows[0]),
                     np.cross(rows[0], rows[1])], -2)


def tangent_model(F: np.ndarray, params) -> np.ndarray:
    """A positive semidefinite model of the Hessian of W at each matrix of F (..., d, d):
    C (..., d^2, d^2) with C[k d + i, l d + j] ~ d^2 W / dF_ki dF_lj (params as in
    ``density``).  Of each term of W only the parts of known sign are kept:

        length   f(I1), f = a1 (I1 - d)^(p/2):   2 f'_+ Id + 4 f''_+ F (x) F
        area     g(I2), g = a2 (I2 - d)^(q/2):   g''_+ dI2 (x) dI2 + 2 g'_+ I1 Id  (3D;
                 in 2D |cof F| = |F| and the term is the length term's with a2, q)
        volume   a3 Gamma(det):                  a3 Gamma''(det) cof F (x) cof F

    (x_+ = max(x, 0)).  Left out are the parts whose sign changes: f' and g' where negative
    (compressed fibres), g' times the rest of d^2 I2, and a3 Gamma'(det) d^2 det (whose
    eigenvalues are +-|Gamma'|).  Where det <= 0 Gamma'' is taken at det = 1e-3: a
    preconditioner, not an energy.  C is exact where the dropped parts vanish, e.g. for
    pure dilations of the defaults' length term with the volume term at det = 1.
    """
    F = np.asarray(F, dtype=float)
    a1, a2, a3, p, q, r, s = map(float, params)
    d = F.shape[-1]
    lead = F.shape[:-2]
    flat = F.reshape(lead + (d * d,))
    eye = np.eye(d * d)
    i1 = np.einsum("...k,...k->...", flat, flat)
    f1, f2 = _invariant_slopes(i1 - d, a1, 0.5 * p)
    if d == 2 and a2 != 0.0:
        g1, g2 = _invariant_slopes(i1 - d, a2, 0.5 * q)
        f1, f2 = f1 + g1, f2 + g2
    C = 2.0 * f1[..., None, None] * eye + 4.0 * f2[..., None, None] * (
        flat[..., :, None] * flat[..., None, :])
    cof = cofactor(F).reshape(lead + (d * d,))
    if d == 3 and a2 != 0.0:
        i2 = np.einsum("...k,...k->...", cof, cof)
        g1, g2 = _invariant_slopes(i2 - d, a2, 0.5 * q)
        dI2 = 2.0 * (i1[..., None, None] * F - F @ np.swapaxes(F, -1, -2) @ F)
        dI2 = dI2.reshape(lead + (d * d,))
        C += g2[..., None, None] * (dI2[..., :, None] * dI2[..., None, :])
        C += 2.0 * (g1 * i1)[..., None, None] * eye
    det = np.einsum("...k,...k->...", flat[..., :d], cof[..., :d])
    det = np.where(det > 1e-3, det, 1e-3)
    gamma2 = a3 * (s * (s + 1.0) * det ** (-s - 2.0) + s * (r - 1.0) * det ** (r - 2.0))
    C += gamma2[..., None, None] * (cof[..., :, None] * cof[..., None, :])
    return C
