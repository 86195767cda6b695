"""Per-cell loops of the discrete energy (4.2), compiled with numba.

All routines work on one rank's share of the grid: the cells it owns (lowest corner owned),
their 2^d Gauss points, and, for the composition v o Phi_i, a dense box of v's nodal values
gathered from wherever they live (see ``composition.py``).  Names:

    u       ghosted displacement, flat (n_ghost_nodes, d): Phi(x) = x + u(x)
    corner  (ncell, 2^d) flat ghosted index of each corner of each owned cell
    x0      (ncell, d) coordinates of each owned cell's lowest corner
    xq, wq  Gauss points on the unit cell (nq, d) and weights times h^d (nq,)
    N, dN   basis values (nq, 2^d) and physical gradients (nq, 2^d, d) at the Gauss points
    vbox    v on the node box [lo, lo + shape) of the global grid (x fastest)

A deformed point Phi(x_q) falls into the global cell t = floor(Phi / h) with local coordinate
xi = Phi / h - t; points outside Omega see v = 1 (the paper extends v by 1).

The public functions take dim and dispatch once per call to kernels written out for d = 2
and d = 3; they need 2^d quadrature points per cell (the tables xq, wq, N, dN are read as
given).  How the kernels are organised, for speed:

- Per cell, the corner displacements are loaded once (scalars).  Everything the loops over
  the cell's 2^d points touch lives in one scratch buffer B of rows of width Q = 2^d: the
  quadrature tables (row ``_T_N2 + c`` holds N[:, c], ...), the cell's omega, va, vb
  (interpolated from the nodal v_i and chi_i when the cell is taken: 2 doubles per node
  and shape stay in memory instead of 3 per point), and
  the per-point results.  Such a loop reads and writes one array at constant offsets, which
  lets LLVM vectorise it across the points (or, for the gradient, across the corners).
- shape_energy, per cell: (1) Phi, D Phi, W and w omega dW/dF at the points (vectorised);
  (2) the target cells of the deformed points (vectorised), the box values of v at their
  nodes (scalar loads, the only data-dependent accesses), v o Phi, its gradient and the
  mismatch terms (vectorised), and the sums of the energies in the order of a plain loop
  over cells and points; (3) the cell's gradient, a small product of the per-point
  stresses with the basis-gradient tables (vectorised over corners), added to its nodes.
- The density is evaluated without branches (selects) when its exponents are small integers
  (``elasticity.simd_exponents``, true for the defaults); otherwise by the general scalar
  function.  Each variant is its own compiled kernel, so only the ones used get compiled.
- No fast-math: every sum and product is rounded as written.  Phi, D Phi, det D Phi and
  v o Phi are computed exactly as by a plain loop over cells, points and corners (Phi / h is
  taken as Phi * (1 / h), the same number for h = 2^-level), the energies are summed in its
  order, and the stencil of mismatch_system is bit-identical; W and the gradients differ
  from it by rounding only (integer powers by multiplication, another order of the
  gradient sums).  det <= 0 gives W = inf and zero stress; points outside Omega see v = 1
  and contribute no gradient.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .elasticity import (density_stress_2d, density_stress_2d_simd, density_stress_3d,
                         density_stress_3d_simd, material_constants, simd_exponents)

_OPTS = dict(cache=True, error_model="numpy")
# helpers, inlined by LLVM (numba's own inlining, inline="always", compiles much slower)
_INLINE = dict(cache=True, error_model="numpy", forceinline=True)


def _material(params):
    return material_constants(*map(float, params))


def _check(dim, corner, xq, N):
    if dim not in (2, 3):
        raise ValueError(f"dimension {dim} is not supported (2 or 3)")
    nc = 2**dim
    if corner.shape[1] != nc or xq.shape[0] != nc or N.shape != (nc, nc):
        raise ValueError("the kernels need 2^d corners and 2^d quadrature points per cell")


# ---------------------------------------------------------------------------------------------
# helpers


@njit(cache=True, forceinline=True)
def _cell_coord(p, invh, nm2):
    """Cell index (clamped to n - 2) and local coordinate of the coordinate p in [0, 1]."""
    s = p * invh
    c = int(s)
    if c > nm2:
        c = nm2
    return c, s - c


@njit(cache=True, forceinline=True)
def _fmin(a, b):
    return a if a < b else b


@njit(cache=True, forceinline=True)
def _fmax(a, b):
    return a if a > b else b


@njit(cache=True, forceinline=True)
def _outside2(px, py):
    return px < 0.0 or px > 1.0 or py < 0.0 or py > 1.0


@njit(cache=True, forceinline=True)
def _outside3(px, py, pz):
    return px < 0.0 or px > 1.0 or py < 0.0 or py > 1.0 or pz < 0.0 or pz > 1.0


# ---------------------------------------------------------------------------------------------
# scratch buffer layout (row numbers; a row has Q = 2^d entries, one per point or corner)

# 2D, Q = 4
_Q2 = 4
_T_N2 = 0  # N[q, c], row per corner c
_T_DX2 = 4  # dN[q, c, 0]
_T_DY2 = 8  # dN[q, c, 1]
_T_X2 = 12  # xq[q, k], row per direction k (2 rows)
_T_W2 = 14  # wq
_R_OM2 = 15  # omega of the cell
_R_P2 = 16  # w omega dW/dF: P00, P01, P10, P11 (4 rows)
_R_PHI2 = 20  # Phi (2 rows)
_R_WD2 = 22  # w omega W
_R_DET2 = 23  # det D Phi
_R_CG2 = 24  # 2 w ((va + vb) v - vb) grad v (2 rows)
_C_DX2 = 26  # dN[q, c, 0], row per point q (corner-major tables, 4 rows each)
_C_DY2 = 30
_C_N2 = 34
# rows 42-45 free
_R_IDX2 = 46  # box index of the target cell's lowest node (-1: outside Omega)
_R_XI2 = 47  # local coordinates in the target cell (2 rows)
_R_V2 = 49  # v at the target cell's 4 nodes (4 rows)
_R_VA2 = 53  # va, vb of the cell
_R_VB2 = 54
_R_FT2 = 55  # w [v(Phi)^2 va + vb (1 - v(Phi))^2]
_ROWS2 = 56

# 3D, Q = 8
_Q3 = 8
_T_N3 = 0
_T_DX3 = 8
_T_DY3 = 16
_T_DZ3 = 24
_T_X3 = 32  # 3 rows
_T_W3 = 35
_R_OM3 = 36
_R_P3 = 37  # 9 rows, row-major
_R_PHI3 = 46  # 3 rows
_R_WD3 = 49
_R_DET3 = 50
_R_CG3 = 51  # 3 rows
_C_DX3 = 54  # 8 rows each
_C_DY3 = 62
_C_DZ3 = 70
_C_N3 = 78
# rows 92-97 free
_R_IDX3 = 98  # box index of the target cell's lowest node (-1: outside Omega)
_R_XI3 = 99  # local coordinates in the target cell (3 rows)
_R_V3 = 102  # v at the target cell's 8 nodes (8 rows)
_R_VA3 = 110  # va, vb of the cell
_R_VB3 = 111
_R_FT3 = 112  # w [v(Phi)^2 va + vb (1 - v(Phi))^2]
_ROWS3 = 113



# The kernels' per-point inputs of one cell, computed from nodal fields when the cell is
# taken (nothing per point is stored between calls): the Q1 interpolation of
# ``fem.cell_values`` in its order of sums (0 + N0 f0 = N0 f0 exactly), so the values are
# those of interpolating first and storing, bit for bit.  The corner values are loaded once
# as scalars and each point's sum is one expression, vectorised across the points.


@njit(**_INLINE)
def _interp_2d(B, row, f, corner, e):
    """B[row] = the Q1 interpolation at the points of cell e of the ghosted nodal f."""
    Q = _Q2
    f0, f1, f2, f3 = (f[corner[e, 0]], f[corner[e, 1]], f[corner[e, 2]], f[corner[e, 3]])
    for q in range(Q):
        B[row * Q + q] = (B[_T_N2 * Q + q] * f0 + B[(_T_N2 + 1) * Q + q] * f1
                          + B[(_T_N2 + 2) * Q + q] * f2 + B[(_T_N2 + 3) * Q + q] * f3)


@njit(**_INLINE)
def _interp_3d(B, row, f, corner, e):
    """B[row] = the Q1 interpolation at the points of cell e of the ghosted nodal f."""
    Q = _Q3
    f0, f1, f2, f3 = (f[corner[e, 0]], f[corner[e, 1]], f[corner[e, 2]], f[corner[e, 3]])
    f4, f5, f6, f7 = (f[corner[e, 4]], f[corner[e, 5]], f[corner[e, 6]], f[corner[e, 7]])
    for q in range(Q):
        B[row * Q + q] = (B[_T_N3 * Q + q] * f0 + B[(_T_N3 + 1) * Q + q] * f1
                          + B[(_T_N3 + 2) * Q + q] * f2 + B[(_T_N3 + 3) * Q + q] * f3
                          + B[(_T_N3 + 4) * Q + q] * f4 + B[(_T_N3 + 5) * Q + q] * f5
                          + B[(_T_N3 + 6) * Q + q] * f6 + B[(_T_N3 + 7) * Q + q] * f7)


@njit(**_INLINE)
def _v_terms(B, Q, R_VA, R_VB, mis):
    """va = mis (1 - v_i)^2 and vb = mis v_i^2 from v_i at the points (row R_VB)."""
    for q in range(Q):
        vq = B[R_VB * Q + q]
        t = 1.0 - vq
        B[R_VA * Q + q] = mis * (t * t)
        B[R_VB * Q + q] = mis * (vq * vq)


@njit(**_INLINE)
def _v_values_2d(B, vn, mis, corner, e):
    """va, vb at the points of cell e (rows _R_VA2, _R_VB2) from the nodal v_i."""
    _interp_2d(B, _R_VB2, vn, corner, e)
    _v_terms(B, _Q2, _R_VA2, _R_VB2, mis)


@njit(**_INLINE)
def _v_values_3d(B, vn, mis, corner, e):
    """va, vb at the points of cell e (rows _R_VA3, _R_VB3) from the nodal v_i."""
    _interp_3d(B, _R_VB3, vn, corner, e)
    _v_terms(B, _Q3, _R_VA3, _R_VB3, mis)


@njit(**_INLINE)
def _omega_terms(B, Q, R_OM, delta):
    a = 1.0 - delta
    for q in range(Q):
        B[R_OM * Q + q] = a * B[R_OM * Q + q] + delta


@njit(**_INLINE)
def _omega_2d(B, cn, delta, corner, e):
    """omega = (1 - delta) chi_i + delta at the points of cell e (row _R_OM2)."""
    _interp_2d(B, _R_OM2, cn, corner, e)
    _omega_terms(B, _Q2, _R_OM2, delta)


@njit(**_INLINE)
def _omega_3d(B, cn, delta, corner, e):
    """omega = (1 - delta) chi_i + delta at the points of cell e (row _R_OM3)."""
    _interp_3d(B, _R_OM3, cn, corner, e)
    _omega_terms(B, _Q3, _R_OM3, delta)


@njit(**_OPTS)
def _point_tables_2d(xq, N):
    """A 2D scratch buffer holding the point-major tables of N and xq."""
    Q = _Q2
    B = np.zeros(_ROWS2 * Q)
    for q in range(Q):
        for c in range(Q):
            B[(_T_N2 + c) * Q + q] = N[q, c]
        B[_T_X2 * Q + q] = xq[q, 0]
        B[(_T_X2 + 1) * Q + q] = xq[q, 1]
    return B


@njit(**_OPTS)
def _buffer_2d(xq, wq, N, dN):
    """A 2D scratch buffer with all quadrature tables."""
    Q = _Q2
    B = _point_tables_2d(xq, N)
    for q in range(Q):
        for c in range(Q):
            B[(_T_DX2 + c) * Q + q] = dN[q, c, 0]
            B[(_T_DY2 + c) * Q + q] = dN[q, c, 1]
            B[(_C_N2 + q) * Q + c] = N[q, c]
            B[(_C_DX2 + q) * Q + c] = dN[q, c, 0]
            B[(_C_DY2 + q) * Q + c] = dN[q, c, 1]
        B[_T_W2 * Q + q] = wq[q]
    return B


@njit(**_OPTS)
def _point_tables_3d(xq, N):
    """A 3D scratch buffer holding the point-major tables of N and xq."""
    Q = _Q3
    B = np.zeros(_ROWS3 * Q)
    for q in range(Q):
        for c in range(Q):
            B[(_T_N3 + c) * Q + q] = N[q, c]
        for k in range(3):
            B[(_T_X3 + k) * Q + q] = xq[q, k]
    return B


@njit(**_OPTS)
def _buffer_3d(xq, wq, N, dN):
    """A 3D scratch buffer with all quadrature tables."""
    Q = _Q3
    B = _point_tables_3d(xq, N)
    for q in range(Q):
        for c in range(Q):
            B[(_T_DX3 + c) * Q + q] = dN[q, c, 0]
            B[(_T_DY3 + c) * Q + q] = dN[q, c, 1]
            B[(_T_DZ3 + c) * Q + q] = dN[q, c, 2]
            B[(_C_N3 + q) * Q + c] = N[q, c]
            B[(_C_DX3 + q) * Q + c] = dN[q, c, 0]
            B[(_C_DY3 + q) * Q + c] = dN[q, c, 1]
            B[(_C_DZ3 + q) * Q + c] = dN[q, c, 2]
        B[_T_W3 * Q + q] = wq[q]
    return B


@njit(**_INLINE)
def _corners_2d(u, corner, x0, e):
    """(u_x at the 4 corners, u_y at the 4 corners, lowest corner x, y) of cell e."""
    c0, c1, c2, c3 = corner[e, 0], corner[e, 1], corner[e, 2], corner[e, 3]
    return (u[c0, 0], u[c1, 0], u[c2, 0], u[c3, 0], u[c0, 1], u[c1, 1], u[c2, 1], u[c3, 1],
            x0[e, 0], x0[e, 1])


@njit(**_INLINE)
def _corners_3d(u, corner, x0, e):
    """(u_x, u_y, u_z at the 8 corners, lowest corner x, y, z) of cell e."""
    c0, c1, c2, c3 = corner[e, 0], corner[e, 1], corner[e, 2], corner[e, 3]
    c4, c5, c6, c7 = corner[e, 4], corner[e, 5], corner[e, 6], corner[e, 7]
    return (u[c0, 0], u[c1, 0], u[c2, 0], u[c3, 0], u[c4, 0], u[c5, 0], u[c6, 0], u[c7, 0],
            u[c0, 1], u[c1, 1], u[c2, 1], u[c3, 1], u[c4, 1], u[c5, 1], u[c6, 1], u[c7, 1],
            u[c0, 2], u[c1, 2], u[c2, 2], u[c3, 2], u[c4, 2], u[c5, 2], u[c6, 2], u[c7, 2],
            x0[e, 0], x0[e, 1], x0[e, 2])


@njit(**_INLINE)
def _sum4(init, a0, a1, a2, a3, b0, b1, b2, b3):
    """init + a0 b0 + ... + a3 b3, left to right (the order of a plain loop)."""
    return init + a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3


@njit(**_INLINE)
def _sum8(init, a0, a1, a2, a3, a4, a5, a6, a7, b0, b1, b2, b3, b4, b5, b6, b7):
    """init + a0 b0 + ... + a7 b7, left to right."""
    return (init + a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 + a4 * b4 + a5 * b5 + a6 * b6
            + a7 * b7)


@njit(**_INLINE)
def _phi_2d(B, q, ul):
    """Phi at point q of the cell ul (``_corners_2d``): x0 + xq + sum_c N_c u_c."""
    Q = _Q2
    n0, n1, n2, n3 = (B[(_T_N2 + 0) * Q + q], B[(_T_N2 + 1) * Q + q], B[(_T_N2 + 2) * Q + q],
                      B[(_T_N2 + 3) * Q + q])
    return (_sum4(ul[8] + B[_T_X2 * Q + q], n0, n1, n2, n3, ul[0], ul[1], ul[2], ul[3]),
            _sum4(ul[9] + B[(_T_X2 + 1) * Q + q], n0, n1, n2, n3, ul[4], ul[5], ul[6], ul[7]))


@njit(**_INLINE)
def _phi_3d(B, q, ul):
    """Phi at point q of the cell ul (``_corners_3d``)."""
    Q = _Q3
    n0, n1, n2, n3 = (B[(_T_N3 + 0) * Q + q], B[(_T_N3 + 1) * Q + q], B[(_T_N3 + 2) * Q + q],
                      B[(_T_N3 + 3) * Q + q])
    n4, n5, n6, n7 = (B[(_T_N3 + 4) * Q + q], B[(_T_N3 + 5) * Q + q], B[(_T_N3 + 6) * Q + q],
                      B[(_T_N3 + 7) * Q + q])
    return (_sum8(ul[24] + B[_T_X3 * Q + q], n0, n1, n2, n3, n4, n5, n6, n7,
                  ul[0], ul[1], ul[2], ul[3], ul[4], ul[5], ul[6], ul[7]),
            _sum8(ul[25] + B[(_T_X3 + 1) * Q + q], n0, n1, n2, n3, n4, n5, n6, n7,
                  ul[8], ul[9], ul[10], ul[11], ul[12], ul[13], ul[14], ul[15]),
            _sum8(ul[26] + B[(_T_X3 + 2) * Q + q], n0, n1, n2, n3, n4, n5, n6, n7,
                  ul[16], ul[17], ul[18], ul[19], ul[20], ul[21], ul[22], ul[23]))


@njit(**_INLINE)
def _gradient_2d(B, q, ul):
    """D Phi at point q: I + sum_c u_c dN_c, summed left to right."""
    Q = _Q2
    x0, x1, x2, x3 = (B[(_T_DX2 + 0) * Q + q], B[(_T_DX2 + 1) * Q + q],
                      B[(_T_DX2 + 2) * Q + q], B[(_T_DX2 + 3) * Q + q])
    y0, y1, y2, y3 = (B[(_T_DY2 + 0) * Q + q], B[(_T_DY2 + 1) * Q + q],
                      B[(_T_DY2 + 2) * Q + q], B[(_T_DY2 + 3) * Q + q])
    return (_sum4(1.0, ul[0], ul[1], ul[2], ul[3], x0, x1, x2, x3),
            _sum4(0.0, ul[0], ul[1], ul[2], ul[3], y0, y1, y2, y3),
            _sum4(0.0, ul[4], ul[5], ul[6], ul[7], x0, x1, x2, x3),
            _sum4(1.0, ul[4], ul[5], ul[6], ul[7], y0, y1, y2, y3))


@njit(**_INLINE)
def _gradient_3d(B, q, ul):
    """D Phi at point q of the cell ul (``_corners_3d``)."""
    Q = _Q3
    x0, x1, x2, x3, x4, x5, x6, x7 = (
        B[(_T_DX3 + 0) * Q + q], B[(_T_DX3 + 1) * Q + q], B[(_T_DX3 + 2) * Q + q],
        B[(_T_DX3 + 3) * Q + q], B[(_T_DX3 + 4) * Q + q], B[(_T_DX3 + 5) * Q + q],
        B[(_T_DX3 + 6) * Q + q], B[(_T_DX3 + 7) * Q + q])
    y0, y1, y2, y3, y4, y5, y6, y7 = (
        B[(_T_DY3 + 0) * Q + q], B[(_T_DY3 + 1) * Q + q], B[(_T_DY3 + 2) * Q + q],
        B[(_T_DY3 + 3) * Q + q], B[(_T_DY3 + 4) * Q + q], B[(_T_DY3 + 5) * Q + q],
        B[(_T_DY3 + 6) * Q + q], B[(_T_DY3 + 7) * Q + q])
    z0, z1, z2, z3, z4, z5, z6, z7 = (
        B[(_T_DZ3 + 0) * Q + q], B[(_T_DZ3 + 1) * Q + q], B[(_T_DZ3 + 2) * Q + q],
        B[(_T_DZ3 + 3) * Q + q], B[(_T_DZ3 + 4) * Q + q], B[(_T_DZ3 + 5) * Q + q],
        B[(_T_DZ3 + 6) * Q + q], B[(_T_DZ3 + 7) * Q + q])
    return (_sum8(1.0, ul[0], ul[1], ul[2], ul[3], ul[4], ul[5], ul[6], ul[7],
                  x0, x1, x2, x3, x4, x5, x6, x7),
            _sum8(0.0, ul[0], ul[1], ul[2], ul[3], ul[4], ul[5], ul[6], ul[7],
                  y0, y1, y2, y3, y4, y5, y6, y7),
            _sum8(0.0, ul[0], ul[1], ul[2], ul[3], ul[4], ul[5], ul[6], ul[7],
                  z0, z1, z2, z3, z4, z5, z6, z7),
            _sum8(0.0, ul[8], ul[9], ul[10], ul[11], ul[12], ul[13], ul[14], ul[15],
                  x0, x1, x2, x3, x4, x5, x6, x7),
            _sum8(1.0, ul[8], ul[9], ul[10], ul[11], ul[12], ul[13], ul[14], ul[15],
                  y0, y1, y2, y3, y4, y5, y6, y7),
            _sum8(0.0, ul[8], ul[9], ul[10], ul[11], ul[12], ul[13], ul[14], ul[15],
                  z0, z1, z2, z3, z4, z5, z6, z7),
            _sum8(0.0, ul[16], ul[17], ul[18], ul[19], ul[20], ul[21], ul[22], ul[23],
                  x0, x1, x2, x3, x4, x5, x6, x7),
            _sum8(0.0, ul[16], ul[17], ul[18], ul[19], ul[20], ul[21], ul[22], ul[23],
                  y0, y1, y2, y3, y4, y5, y6, y7),
            _sum8(1.0, ul[16], ul[17], ul[18], ul[19], ul[20], ul[21], ul[22], ul[23],
                  z0, z1, z2, z3, z4, z5, z6, z7))


# ---------------------------------------------------------------------------------------------
# target_bounds


@njit(**_OPTS)
def _node_bounds(u, ghost_shape, start, cells, first, h, n):
    """(lo, hi) node indices from the extremes of Phi at the nodes of the owned cells' box."""
    dim = u.shape[1]
    lo = np.full(dim, n, dtype=np.int64)
    hi = np.full(dim, -1, dtype=np.int64)
    for k in range(dim):
        if cells[k] == 0:
            return lo, hi
    gx = ghost_shape[0]
    gy = ghost_shape[1]
    nz = cells[2] + 1 if dim == 3 else 1
    sz = start[2] if dim == 3 else 0
    fz = first[2] if dim == 3 else 0
    cmin = np.full(dim, np.inf)
    cmax = np.full(dim, -np.inf)
    for k in range(dim):  # one axis at a time: the extremes stay in registers
        lo_k, hi_k = np.inf, -np.inf
        for kz in range(nz):
            for jy in range(cells[1] + 1):
                row = start[0] + gx * (start[1] + jy + gy * (sz + kz))
                if k == 0:
                    for i in range(cells[0] + 1):
                        p = (first[0] + i) * h + u[row + i, 0]
                        lo_k = _fmin(lo_k, p)
                        hi_k = _fmax(hi_k, p)
                else:
                    x = ((first[1] + jy) if k == 1 else (fz + kz)) * h
                    for i in range(cells[0] + 1):
                        p = x + u[row + i, k]
                        lo_k = _fmin(lo_k, p)
                        hi_k = _fmax(hi_k, p)
        cmin[k], cmax[k] = lo_k, hi_k
    invh = 1.0 / h
    for k in range(dim):
        a = _fmax(cmin[k], 0.0)
        b = _fmin(cmax[k], 1.0)
        if not a <= b:  # no point of this layer of Omega: none at all
            return np.full(dim, n, dtype=np.int64), np.full(dim, -1, dtype=np.int64)
        # a node more on either side: a point's coordinate, rounded, may lie beyond the
        # rounded corners' where it is a convex combination of them
        ta, _ = _cell_coord(a, invh, n - 2)
        tb, _ = _cell_coord(b, invh, n - 2)
        lo[k] = max(ta - 1, 0)
        hi[k] = min(tb + 2, n - 1)
    return lo, hi


def target_bounds(u, ghost_shape, start, cells, first, h, n):
    """Smallest and largest node index (per direction) that V o Phi may read at the Gauss
    points of the owned cells (hi < lo: none).

    Phi is multilinear on a cell, so its value at a Gauss point is a convex combination of
    its values at the cell's corners, and the box of the corners (cut to Omega) holds every
    deformed point in Omega: one pass over the nodes of the cells' box (``cells`` cells per
    axis from the node ``first``, natural index, at ``start`` in the ghosted array of shape
    ``ghost_shape``; x, y, z order), an eighth of a pass over every cell's corners, which took
    a tenth of an evaluation at 65^3 (35 ns per cell; and placing the points themselves
    before that, 2.2 of 37 s of a run on a 33^3 level)."""
    d = u.shape[1]
    pad = [0] * (3 - d)
    return _node_bounds(u, np.array(list(ghost_shape) + [1] * (3 - d), dtype=np.int64),
                        np.array(list(start) + pad, dtype=np.int64),
                        np.array(list(cells) + pad, dtype=np.int64),
                        np.array(list(first) + pad, dtype=np.int64), float(h), int(n))


# ---------------------------------------------------------------------------------------------
# shape_energy


@njit(**_INLINE)
def _density_2d_general(F00, F01, F10, F11, mc):
    return density_stress_2d(F00, F01, F10, F11, mc, True)


@njit(**_INLINE)
def _phase1_2d(B, ul, mc, density):
    """Phi, det, w omega W and w omega dW/dF at the points of the cell ul, into B.

    density: ``density_stress_2d_simd`` or ``_density_2d_general``."""
    Q = _Q2
    for q in range(Q):
        px, py = _phi_2d(B, q, ul)
        F00, F01, F10, F11 = _gradient_2d(B, q, ul)
        dens, det, P00, P01, P10, P11 = density(F00, F01, F10, F11, mc)
        wo = B[_T_W2 * Q + q] * B[_R_OM2 * Q + q]
        B[_R_PHI2 * Q + q] = px
        B[(_R_PHI2 + 1) * Q + q] = py
        B[_R_WD2 * Q + q] = wo * dens
        B[_R_DET2 * Q + q] = det
        B[_R_P2 * Q + q] = wo * P00
        B[(_R_P2 + 1) * Q + q] = wo * P01
        B[(_R_P2 + 2) * Q + q] = wo * P10
        B[(_R_P2 + 3) * Q + q] = wo * P11


@njit(**_OPTS)
def _phase3_2d(B, G, nc):
    """The cell's gradient per corner (G rows: elastic x, y, mismatch x, y) from B.

    Points outside, corners inside: the corner tables are rows of B contiguous in the
    corner, so the inner loop is one SIMD operation over the 4 corners.  nc (= 4) is passed
    at run time: a loop of constant length 4 would be unrolled instead of vectorised."""
    Q = _Q2
    for k in range(4 * Q):
        G[k] = 0.0
    for q in range(Q):
        p00 = B[_R_P2 * Q + q]
        p01 = B[(_R_P2 + 1) * Q + q]
        p10 = B[(_R_P2 + 2) * Q + q]
        p11 = B[(_R_P2 + 3) * Q + q]
        c0 = B[_R_CG2 * Q + q]
        c1 = B[(_R_CG2 + 1) * Q + q]
        for c in range(nc):
            dx = B[(_C_DX2 + q) * Q + c]
            dy = B[(_C_DY2 + q) * Q + c]
            nn = B[(_C_N2 + q) * Q + c]
            G[c] += p00 * dx + p01 * dy
            G[Q + c] += p10 * dx + p11 * dy
            G[2 * Q + c] += c0 * nn
            G[3 * Q + c] += c1 * nn


@njit(**_INLINE)
def _locate_2d(B, nq, invh, nm2, lo0, lo1, sh0):
    """Target cell (box index, -1 outside Omega) and local coordinates of the points.

    nq (= Q) is passed at run time: a loop of constant length 4 would be unrolled instead
    of vectorised.  Integers are carried as (exact) floats."""
    Q = _Q2
    for q in range(nq):
        px = B[_R_PHI2 * Q + q]
        py = B[(_R_PHI2 + 1) * Q + q]
        sx = px * invh
        sy = py * invh
        tx = _fmin(np.floor(sx), nm2)
        ty = _fmin(np.floor(sy), nm2)
        B[_R_XI2 * Q + q] = sx - tx
        B[(_R_XI2 + 1) * Q + q] = sy - ty
        b = (tx - lo0) + (ty - lo1) * sh0
        B[_R_IDX2 * Q + q] = -1.0 if _outside2(px, py) else b


@njit(**_INLINE)
def _mismatch_2d(B, nq, invh):
    """v o Phi, the mismatch energy and its gradient factor at the points (see _locate_2d)."""
    Q = _Q2
    for q in range(nq):
        xx = B[_R_XI2 * Q + q]
        yy = B[(_R_XI2 + 1) * Q + q]
        v0 = B[_R_V2 * Q + q]
        v1 = B[(_R_V2 + 1) * Q + q]
        v2 = B[(_R_V2 + 2) * Q + q]
        v3 = B[(_R_V2 + 3) * Q + q]
        bx0 = 1.0 - xx
        by0 = 1.0 - yy
        z = bx0 * by0 * v0 + xx * by0 * v1 + bx0 * yy * v2 + xx * yy * v3
        gx = (by0 * (v1 - v0) + yy * (v3 - v2)) * invh
        gy = (bx0 * (v2 - v0) + xx * (v3 - v1)) * invh
        if not B[_R_IDX2 * Q + q] >= 0.0:
            z = 1.0
            gx = 0.0
            gy = 0.0
        A = B[_R_VA2 * Q + q]
        Bq = B[_R_VB2 * Q + q]
        w = B[_T_W2 * Q + q]
        B[_R_FT2 * Q + q] = w * (z * z * A + Bq * (1.0 - z) * (1.0 - z))
        coef = 2.0 * w * ((A + Bq) * z - Bq)
        B[_R_CG2 * Q + q] = coef * gx
        B[(_R_CG2 + 1) * Q + q] = coef * gy


@njit(**_INLINE)
def _shape_energy_2d(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h, n,
                     mc, want_grad, grad, density):
    Q = _Q2
    B = _buffer_2d(xq, wq, N, dN)
    G = np.empty(4 * Q)
    nc = corner.shape[1]
    invh = 1.0 / h
    sh0 = shape[0]
    nq = xq.shape[0]
    wsum = 0.0
    fsum = 0.0
    mindet = np.inf
    for e in range(corner.shape[0]):
        _omega_2d(B, cn, delta, corner, e)
        _v_values_2d(B, vn, mis, corner, e)
        _phase1_2d(B, _corners_2d(u, corner, x0, e), mc, density)
        _locate_2d(B, nq, invh, float(n - 2), float(lo[0]), float(lo[1]), float(sh0))
        for q in range(Q):
            b = B[_R_IDX2 * Q + q]
            if b >= 0.0:
                i = int(b)
                B[_R_V2 * Q + q] = vbox[i]
                B[(_R_V2 + 1) * Q + q] = vbox[i + 1]
                B[(_R_V2 + 2) * Q + q] = vbox[i + sh0]
                B[(_R_V2 + 3) * Q + q] = vbox[i + sh0 + 1]
        _mismatch_2d(B, nq, invh)
        for q in range(Q):  # the sums in the order of a plain loop
            wsum += B[_R_WD2 * Q + q]
            fsum += B[_R_FT2 * Q + q]
            det = B[_R_DET2 * Q + q]
            if det < mindet:
                mindet = det
        if want_grad:
            _phase3_2d(B, G, nc)
            for c in range(Q):
                node = corner[e, c]
                grad[node, 0, 0] += G[c]
                grad[node, 1, 0] += G[Q + c]
                grad[node, 0, 1] += G[2 * Q + c]
                grad[node, 1, 1] += G[3 * Q + c]
    return wsum, fsum, mindet


@njit(**_INLINE)
def _density_3d_simd(F00, F01, F02, F10, F11, F12, F20, F21, F22, mc):
    return density_stress_3d_simd(F00, F01, F02, F10, F11, F12, F20, F21, F22, mc, False)


@njit(**_INLINE)
def _density_3d_simd_a2(F00, F01, F02, F10, F11, F12, F20, F21, F22, mc):
    return density_stress_3d_simd(F00, F01, F02, F10, F11, F12, F20, F21, F22, mc, True)


@njit(**_INLINE)
def _density_3d_general(F00, F01, F02, F10, F11, F12, F20, F21, F22, mc):
    return density_stress_3d(F00, F01, F02, F10, F11, F12, F20, F21, F22, mc, True)


@njit(**_INLINE)
def _phase1_3d(B, ul, mc, density):
    """Phi, det, w omega W and w omega dW/dF at the points of the cell ul, into B.

    density: one of the ``_density_3d_*`` above."""
    Q = _Q3
    for q in range(Q):
        px, py, pz = _phi_3d(B, q, ul)
        F00, F01, F02, F10, F11, F12, F20, F21, F22 = _gradient_3d(B, q, ul)
        res = density(F00, F01, F02, F10, F11, F12, F20, F21, F22, mc)
        wo = B[_T_W3 * Q + q] * B[_R_OM3 * Q + q]
        B[_R_PHI3 * Q + q] = px
        B[(_R_PHI3 + 1) * Q + q] = py
        B[(_R_PHI3 + 2) * Q + q] = pz
        B[_R_WD3 * Q + q] = wo * res[0]
        B[_R_DET3 * Q + q] = res[1]
        B[_R_P3 * Q + q] = wo * res[2]
        B[(_R_P3 + 1) * Q + q] = wo * res[3]
        B[(_R_P3 + 2) * Q + q] = wo * res[4]
        B[(_R_P3 + 3) * Q + q] = wo * res[5]
        B[(_R_P3 + 4) * Q + q] = wo * res[6]
        B[(_R_P3 + 5) * Q + q] = wo * res[7]
        B[(_R_P3 + 6) * Q + q] = wo * res[8]
        B[(_R_P3 + 7) * Q + q] = wo * res[9]
        B[(_R_P3 + 8) * Q + q] = wo * res[10]


@njit(**_OPTS)
def _phase3_3d(B, G, nc):
    """The cell's gradient per corner (G rows: elastic x, y, z, mismatch x, y, z) from B.

    The inner loop, over the nc (= 8, passed at run time) corners, is the vectorised one,
    with a run-time check that G and B do not overlap."""
    Q = _Q3
    for c in range(nc):
        for k in range(6):
            G[k * Q + c] = 0.0
    for q in range(Q):
        p00 = B[_R_P3 * Q + q]
        p01 = B[(_R_P3 + 1) * Q + q]
        p02 = B[(_R_P3 + 2) * Q + q]
        p10 = B[(_R_P3 + 3) * Q + q]
        p11 = B[(_R_P3 + 4) * Q + q]
        p12 = B[(_R_P3 + 5) * Q + q]
        p20 = B[(_R_P3 + 6) * Q + q]
        p21 = B[(_R_P3 + 7) * Q + q]
        p22 = B[(_R_P3 + 8) * Q + q]
        cx = B[_R_CG3 * Q + q]
        cy = B[(_R_CG3 + 1) * Q + q]
        cz = B[(_R_CG3 + 2) * Q + q]
        for c in range(nc):
            dx = B[(_C_DX3 + q) * Q + c]
            dy = B[(_C_DY3 + q) * Q + c]
            dz = B[(_C_DZ3 + q) * Q + c]
            nn = B[(_C_N3 + q) * Q + c]
            G[c] += p00 * dx + p01 * dy + p02 * dz
            G[Q + c] += p10 * dx + p11 * dy + p12 * dz
            G[2 * Q + c] += p20 * dx + p21 * dy + p22 * dz
            G[3 * Q + c] += cx * nn
            G[4 * Q + c] += cy * nn
            G[5 * Q + c] += cz * nn


@njit(**_INLINE)
def _locate_3d(B, nq, invh, nm2, lo0, lo1, lo2, sx, sxy):
    """Target cell (box index, -1 outside Omega) and local coordinates of the points."""
    Q = _Q3
    for q in range(nq):
        px = B[_R_PHI3 * Q + q]
        py = B[(_R_PHI3 + 1) * Q + q]
        pz = B[(_R_PHI3 + 2) * Q + q]
        s_x = px * invh
        s_y = py * invh
        s_z = pz * invh
        tx = _fmin(np.floor(s_x), nm2)
        ty = _fmin(np.floor(s_y), nm2)
        tz = _fmin(np.floor(s_z), nm2)
        B[_R_XI3 * Q + q] = s_x - tx
        B[(_R_XI3 + 1) * Q + q] = s_y - ty
        B[(_R_XI3 + 2) * Q + q] = s_z - tz
        b = (tx - lo0) + (ty - lo1) * sx + (tz - lo2) * sxy
        B[_R_IDX3 * Q + q] = -1.0 if _outside3(px, py, pz) else b


@njit(**_INLINE)
def _mismatch_3d(B, nq, invh):
    """v o Phi, the mismatch energy and its gradient factor at the points."""
    Q = _Q3
    for q in range(nq):
        xx = B[_R_XI3 * Q + q]
        yy = B[(_R_XI3 + 1) * Q + q]
        zz = B[(_R_XI3 + 2) * Q + q]
        v0 = B[_R_V3 * Q + q]
        v1 = B[(_R_V3 + 1) * Q + q]
        v2 = B[(_R_V3 + 2) * Q + q]
        v3 = B[(_R_V3 + 3) * Q + q]
        v4 = B[(_R_V3 + 4) * Q + q]
        v5 = B[(_R_V3 + 5) * Q + q]
        v6 = B[(_R_V3 + 6) * Q + q]
        v7 = B[(_R_V3 + 7) * Q + q]
        bx0 = 1.0 - xx
        by0 = 1.0 - yy
        bz0 = 1.0 - zz
        z = (bx0 * by0 * bz0 * v0 + xx * by0 * bz0 * v1 + bx0 * yy * bz0 * v2
             + xx * yy * bz0 * v3 + bx0 * by0 * zz * v4 + xx * by0 * zz * v5
             + bx0 * yy * zz * v6 + xx * yy * zz * v7)
        gx = (by0 * bz0 * (v1 - v0) + yy * bz0 * (v3 - v2)
              + by0 * zz * (v5 - v4) + yy * zz * (v7 - v6)) * invh
        gy = (bx0 * bz0 * (v2 - v0) + xx * bz0 * (v3 - v1)
              + bx0 * zz * (v6 - v4) + xx * zz * (v7 - v5)) * invh
        gz = (bx0 * by0 * (v4 - v0) + xx * by0 * (v5 - v1)
              + bx0 * yy * (v6 - v2) + xx * yy * (v7 - v3)) * invh
        if not B[_R_IDX3 * Q + q] >= 0.0:
            z = 1.0
            gx = 0.0
            gy = 0.0
            gz = 0.0
        A = B[_R_VA3 * Q + q]
        Bq = B[_R_VB3 * Q + q]
        w = B[_T_W3 * Q + q]
        B[_R_FT3 * Q + q] = w * (z * z * A + Bq * (1.0 - z) * (1.0 - z))
        coef = 2.0 * w * ((A + Bq) * z - Bq)
        B[_R_CG3 * Q + q] = coef * gx
        B[(_R_CG3 + 1) * Q + q] = coef * gy
        B[(_R_CG3 + 2) * Q + q] = coef * gz


@njit(**_INLINE)
def _shape_energy_3d(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h, n,
                     mc, want_grad, grad, density):
    Q = _Q3
    B = _buffer_3d(xq, wq, N, dN)
    G = np.empty(6 * Q)
    nc = corner.shape[1]
    nq = xq.shape[0]
    invh = 1.0 / h
    sx = shape[0]
    sxy = shape[0] * shape[1]
    wsum = 0.0
    fsum = 0.0
    mindet = np.inf
    for e in range(corner.shape[0]):
        _omega_3d(B, cn, delta, corner, e)
        _v_values_3d(B, vn, mis, corner, e)
        _phase1_3d(B, _corners_3d(u, corner, x0, e), mc, density)
        _locate_3d(B, nq, invh, float(n - 2), float(lo[0]), float(lo[1]), float(lo[2]),
                   float(sx), float(sxy))
        for q in range(Q):
            b = B[_R_IDX3 * Q + q]
            if b >= 0.0:
                i = int(b)
                B[_R_V3 * Q + q] = vbox[i]
                B[(_R_V3 + 1) * Q + q] = vbox[i + 1]
                B[(_R_V3 + 2) * Q + q] = vbox[i + sx]
                B[(_R_V3 + 3) * Q + q] = vbox[i + sx + 1]
                B[(_R_V3 + 4) * Q + q] = vbox[i + sxy]
                B[(_R_V3 + 5) * Q + q] = vbox[i + sxy + 1]
                B[(_R_V3 + 6) * Q + q] = vbox[i + sxy + sx]
                B[(_R_V3 + 7) * Q + q] = vbox[i + sxy + sx + 1]
        _mismatch_3d(B, nq, invh)
        for q in range(Q):  # the sums in the order of a plain loop
            wsum += B[_R_WD3 * Q + q]
            fsum += B[_R_FT3 * Q + q]
            det = B[_R_DET3 * Q + q]
            if det < mindet:
                mindet = det
        if want_grad:
            _phase3_3d(B, G, nc)
            for c in range(Q):
                node = corner[e, c]
                for i in range(3):
                    grad[node, i, 0] += G[i * Q + c]
                    grad[node, i, 1] += G[(3 + i) * Q + c]
    return wsum, fsum, mindet


# one compiled kernel per variant of the density, so that only the variants used get compiled


@njit(**_OPTS)
def _shape_energy_2d_simd(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h, n,
                          mc, want_grad, grad):
    return _shape_energy_2d(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h,
                            n, mc, want_grad, grad, density_stress_2d_simd)


@njit(**_OPTS)
def _shape_energy_2d_general(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h,
                             n, mc, want_grad, grad):
    return _shape_energy_2d(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h,
                            n, mc, want_grad, grad, _density_2d_general)


@njit(**_OPTS)
def _shape_energy_3d_simd(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h, n,
                          mc, want_grad, grad):
    return _shape_energy_3d(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h,
                            n, mc, want_grad, grad, _density_3d_simd)


@njit(**_OPTS)
def _shape_energy_3d_simd_a2(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h,
                             n, mc, want_grad, grad):
    return _shape_energy_3d(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h,
                            n, mc, want_grad, grad, _density_3d_simd_a2)


@njit(**_OPTS)
def _shape_energy_3d_general(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h,
                             n, mc, want_grad, grad):
    return _shape_energy_3d(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h,
                            n, mc, want_grad, grad, _density_3d_general)


def shape_energy(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape,
                 dim, h, n, params, want_grad, grad):
    """Elastic and mismatch energy of one shape on the owned cells, and their gradients.

    Returns (W, F, min det) with
        W = sum_q wq omega_q W(D Phi(x_q)),
        F = mis sum_q wq [ v(Phi_q)^2 va_q + vb_q (1 - v(Phi_q))^2 ]
    with va = (1 - v_i)^2, vb = v_i^2 and omega = (1 - delta) chi_i + delta at the points,
    interpolated in each cell from the ghosted nodal v_i (``vn``) and chi_i (``cn``); mis = 1,
    or 0 for the elastic part alone (the factor 1/eps is applied by the caller).  If want_grad, adds dW/du to grad[:, :, 0]
    and dF/du to grad[:, :, 1] (grad has shape (n_ghost, d, 2)).
    """
    _check(dim, corner, xq, N)
    mc = _material(params)
    simd = simd_exponents(mc)
    if dim == 2:
        kernel = _shape_energy_2d_simd if simd else _shape_energy_2d_general
    elif not simd:
        kernel = _shape_energy_3d_general
    else:
        kernel = _shape_energy_3d_simd_a2 if mc[1] != 0.0 else _shape_energy_3d_simd
    return kernel(u, corner, x0, xq, wq, N, dN, vn, cn, delta, mis, vbox, lo, shape, h, n, mc,
                  bool(want_grad), grad)


# ---------------------------------------------------------------------------------------------
# mismatch_system


@njit(**_OPTS)
def _deformed_2d(B, ul):
    """Phi at the points of the cell ul into B (rows _R_PHI2)."""
    Q = _Q2
    for q in range(Q):
        px, py = _phi_2d(B, q, ul)
        B[_R_PHI2 * Q + q] = px
        B[(_R_PHI2 + 1) * Q + q] = py


@njit(**_OPTS)
def _deformed_3d(B, ul):
    """Phi at the points of the cell ul into B (rows _R_PHI3)."""
    Q = _Q3
    for q in range(Q):
        px, py, pz = _phi_3d(B, q, ul)
        B[_R_PHI3 * Q + q] = px
        B[(_R_PHI3 + 1) * Q + q] = py
        B[(_R_PHI3 + 2) * Q + q] = pz


@njit(**_OPTS)
def _mismatch_system_2d(u, corner, x0, xq, wq, N, vn, lo, shape, h, n, scale, stencil,
                        rhs):
    Q = _Q2
    B = _point_tables_2d(xq, N)
    invh = 1.0 / h
    nm2 = n - 2
    lo0, lo1 = lo[0], lo[1]
    sh0 = shape[0]
    for e in range(corner.shape[0]):
        _deformed_2d(B, _corners_2d(u, corner, x0, e))
        _v_values_2d(B, vn, 1.0, corner, e)
        for q in range(Q):
            px = B[_R_PHI2 * Q + q]
            py = B[(_R_PHI2 + 1) * Q + q]
            if _outside2(px, py):
                continue
            tx, xx = _cell_coord(px, invh, nm2)
            ty, yy = _cell_coord(py, invh, nm2)
            w = wq[q] * scale
            va = B[_R_VA2 * Q + q]
            vb = B[_R_VB2 * Q + q]
            d_q = w * (va + vb)
            wb = w * vb
            bx0 = 1.0 - xx
            by0 = 1.0 - yy
            n0 = bx0 * by0
            n1 = xx * by0
            n2 = bx0 * yy
            n3 = xx * yy
            r0 = (tx - lo0) + (ty - lo1) * sh0
            r1 = r0 + 1
            r2 = r0 + sh0
            r3 = r2 + 1
            # stencil offsets o(a, b) = (b_x - a_x + 1) + 3 (b_y - a_y + 1)
            rhs[r0] += wb * n0
            da = d_q * n0
            stencil[r0, 4] += da * n0
            stencil[r0, 5] += da * n1
            stencil[r0, 7] += da * n2
            stencil[r0, 8] += da * n3
            rhs[r1] += wb * n1
            da = d_q * n1
            stencil[r1, 3] += da * n0
            stencil[r1, 4] += da * n1
            stencil[r1, 6] += da * n2
            stencil[r1, 7] += da * n3
            rhs[r2] += wb * n2
            da = d_q * n2
            stencil[r2, 1] += da * n0
            stencil[r2, 2] += da * n1
            stencil[r2, 4] += da * n2
            stencil[r2, 5] += da * n3
            rhs[r3] += wb * n3
            da = d_q * n3
            stencil[r3, 0] += da * n0
            stencil[r3, 1] += da * n1
            stencil[r3, 3] += da * n2
            stencil[r3, 4] += da * n3


_OFF3 = np.array([[sum((((b >> k) & 1) - ((a >> k) & 1) + 1) * 3**k for k in range(3))
                   for b in range(8)] for a in range(8)], dtype=np.int64)


@njit(**_INLINE)
def _stencil_row_3d(stencil, rhs, ra, a, wb, d_q, na, n0, n1, n2, n3, n4, n5, n6, n7):
    """Row ra (corner a, a constant) of one point's contribution, in the original order."""
    rhs[ra] += wb * na
    da = d_q * na
    stencil[ra, _OFF3[a, 0]] += da * n0
    stencil[ra, _OFF3[a, 1]] += da * n1
    stencil[ra, _OFF3[a, 2]] += da * n2
    stencil[ra, _OFF3[a, 3]] += da * n3
    stencil[ra, _OFF3[a, 4]] += da * n4
    stencil[ra, _OFF3[a, 5]] += da * n5
    stencil[ra, _OFF3[a, 6]] += da * n6
    stencil[ra, _OFF3[a, 7]] += da * n7


@njit(**_OPTS)
def _mismatch_system_3d(u, corner, x0, xq, wq, N, vn, lo, shape, h, n, scale, stencil,
                        rhs):
    Q = _Q3
    B = _point_tables_3d(xq, N)
    invh = 1.0 / h
    nm2 = n - 2
    lo0, lo1, lo2 = lo[0], lo[1], lo[2]
    sx = shape[0]
    sxy = shape[0] * shape[1]
    for e in range(corner.shape[0]):
        _deformed_3d(B, _corners_3d(u, corner, x0, e))
        _v_values_3d(B, vn, 1.0, corner, e)
        for q in range(Q):
            px = B[_R_PHI3 * Q + q]
            py = B[(_R_PHI3 + 1) * Q + q]
            pz = B[(_R_PHI3 + 2) * Q + q]
            if _outside3(px, py, pz):
                continue
            tx, xx = _cell_coord(px, invh, nm2)
            ty, yy = _cell_coord(py, invh, nm2)
            tz, zz = _cell_coord(pz, invh, nm2)
            w = wq[q] * scale
            va = B[_R_VA3 * Q + q]
            vb = B[_R_VB3 * Q + q]
            d_q = w * (va + vb)
            wb = w * vb
            bx0 = 1.0 - xx
            by0 = 1.0 - yy
            bz0 = 1.0 - zz
            n0 = bx0 * by0 * bz0
            n1 = xx * by0 * bz0
            n2 = bx0 * yy * bz0
            n3 = xx * yy * bz0
            n4 = bx0 * by0 * zz
            n5 = xx * by0 * zz
            n6 = bx0 * yy * zz
            n7 = xx * yy * zz
            r = (tx - lo0) + (ty - lo1) * sx + (tz - lo2) * sxy
            _stencil_row_3d(stencil, rhs, r, 0, wb, d_q, n0, n0, n1, n2, n3, n4, n5, n6, n7)
            _stencil_row_3d(stencil, rhs, r + 1, 1, wb, d_q, n1, n0, n1, n2, n3, n4, n5, n6,
                            n7)
            _stencil_row_3d(stencil, rhs, r + sx, 2, wb, d_q, n2, n0, n1, n2, n3, n4, n5, n6,
                            n7)
            _stencil_row_3d(stencil, rhs, r + sx + 1, 3, wb, d_q, n3, n0, n1, n2, n3, n4, n5,
                            n6, n7)
            _stencil_row_3d(stencil, rhs, r + sxy, 4, wb, d_q, n4, n0, n1, n2, n3, n4, n5, n6,
                            n7)
            _stencil_row_3d(stencil, rhs, r + sxy + 1, 5, wb, d_q, n5, n0, n1, n2, n3, n4, n5,
                            n6, n7)
            _stencil_row_3d(stencil, rhs, r + sxy + sx, 6, wb, d_q, n6, n0, n1, n2, n3, n4,
                            n5, n6, n7)
            _stencil_row_3d(stencil, rhs, r + sxy + sx + 1, 7, wb, d_q, n7, n0, n1, n2, n3,
                            n4, n5, n6, n7)


def mismatch_system(u, corner, x0, xq, wq, N, vn, lo, shape, dim, h, n, scale,
                    stencil, rhs):
    """Add scale * P^T D P (as a 3^d stencil per box node) and scale * P^T (w vb) to rhs.

    P interpolates v's nodes at the deformed Gauss points, D = diag(w (va + vb)) with va, vb
    from the ghosted nodal v_i (``vn``) as in :func:`shape_energy`; rows and
    columns are box nodes; stencil[row, o] couples row with its neighbour at offset o
    (o = sum_k (off_k + 1) 3^k).  Points outside Omega do not depend on v.
    """
    _check(dim, corner, xq, N)
    kernel = _mismatch_system_2d if dim == 2 else _mismatch_system_3d
    kernel(u, corner, x0, xq, wq, N, vn, lo, shape, h, n, float(scale), stencil, rhs)
