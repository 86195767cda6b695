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
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .elasticity import density_stress


@njit(cache=True, inline="always")
def _locate(phi, dim, h, n, t, xi):
    """Cell index t and local coordinate xi of the point phi; False if phi is outside Omega."""
    for k in range(dim):
        if phi[k] < 0.0 or phi[k] > 1.0:
            return False
        s = phi[k] / h
        c = int(s)
        if c > n - 2:
            c = n - 2
        t[k] = c
        xi[k] = s - c
    return True


@njit(cache=True, inline="always")
def _box_index(t, a, dim, lo, shape):
    """Flat index in the box of node t + corner offset a (corner number a)."""
    idx = 0
    stride = 1
    for k in range(dim):
        idx += (t[k] + ((a >> k) & 1) - lo[k]) * stride
        stride *= shape[k]
    return idx


@njit(cache=True, inline="always")
def _basis_at(xi, dim, a):
    """Value at xi (unit cell) of the basis function of corner a."""
    val = 1.0
    for k in range(dim):
        val *= xi[k] if (a >> k) & 1 else 1.0 - xi[k]
    return val


@njit(cache=True)
def deformed_points(u, corner, x0, xq, N, dim):
    """Phi at every Gauss point of every owned cell: (ncell, nq, d)."""
    ncell, nc = corner.shape
    nq = xq.shape[0]
    out = np.empty((ncell, nq, dim))
    for e in range(ncell):
        for q in range(nq):
            for k in range(dim):
                out[e, q, k] = x0[e, k] + xq[q, k]
            for c in range(nc):
                nc_val = N[q, c]
                node = corner[e, c]
                for k in range(dim):
                    out[e, q, k] += nc_val * u[node, k]
    return out


@njit(cache=True)
def target_bounds(u, corner, x0, xq, N, dim, h, n):
    """Smallest and largest node index (per direction) touched by deformed points in Omega."""
    ncell, nc = corner.shape
    nq = xq.shape[0]
    lo = np.full(dim, n, dtype=np.int64)
    hi = np.full(dim, -1, dtype=np.int64)
    phi = np.empty(dim)
    t = np.empty(dim, dtype=np.int64)
    xi = np.empty(dim)
    for e in range(ncell):
        for q in range(nq):
            for k in range(dim):
                phi[k] = x0[e, k] + xq[q, k]
            for c in range(nc):
                for k in range(dim):
                    phi[k] += N[q, c] * u[corner[e, c], k]
            if _locate(phi, dim, h, n, t, xi):
                for k in range(dim):
                    if t[k] < lo[k]:
                        lo[k] = t[k]
                    if t[k] + 1 > hi[k]:
                        hi[k] = t[k] + 1
    return lo, hi


@njit(cache=True)
def shape_energy(u, corner, x0, xq, wq, N, dN, omega, va, vb, vbox, lo, shape,
                 dim, h, n, params, want_grad, grad):
    """Elastic and mismatch energy of one shape on the owned cells, and their gradients.

    Returns (W, F, min det) with
        W = sum_q wq omega_q W(D Phi(x_q)),
        F = sum_q wq [ v(Phi_q)^2 va_q + vb_q (1 - v(Phi_q))^2 ]   (va = (1-v_i)^2, vb = v_i^2)
    (the factor 1/eps is applied by the caller).  If want_grad, adds dW/du to grad[:, :, 0]
    and dF/du to grad[:, :, 1] (grad has shape (n_ghost, d, 2)).
    """
    a1, a2, a3, p, q_, r, s = params
    ncell, nc = corner.shape
    nq = xq.shape[0]
    F = np.empty((dim, dim))
    P = np.empty((dim, dim))
    phi = np.empty(dim)
    t = np.empty(dim, dtype=np.int64)
    xi = np.empty(dim)
    gv = np.empty(dim)
    wsum = 0.0
    fsum = 0.0
    mindet = np.inf
    for e in range(ncell):
        for q in range(nq):
            for i in range(dim):
                phi[i] = x0[e, i] + xq[q, i]
                for j in range(dim):
                    F[i, j] = 1.0 if i == j else 0.0
            for c in range(nc):
                node = corner[e, c]
                for i in range(dim):
                    ui = u[node, i]
                    phi[i] += N[q, c] * ui
                    for j in range(dim):
                        F[i, j] += ui * dN[q, c, j]
            w = wq[q]
            dens, det = density_stress(F, P, dim, a1, a2, a3, p, q_, r, s)
            if det < mindet:
                mindet = det
            wsum += w * omega[e, q] * dens
            # composition v o Phi
            z = 1.0
            for k in range(dim):
                gv[k] = 0.0
            if _locate(phi, dim, h, n, t, xi):
                z = 0.0
                for a in range(nc):
                    va_node = vbox[_box_index(t, a, dim, lo, shape)]
                    z += _basis_at(xi, dim, a) * va_node
                    if want_grad:
                        for k in range(dim):
                            g = 1.0 if (a >> k) & 1 else -1.0
                            for m in range(dim):
                                if m != k:
                                    g *= xi[m] if (a >> m) & 1 else 1.0 - xi[m]
                            gv[k] += g * va_node / h
            A = va[e, q]
            B = vb[e, q]
            fsum += w * (z * z * A + B * (1.0 - z) * (1.0 - z))
            if want_grad:
                coef = 2.0 * w * ((A + B) * z - B)
                wo = w * omega[e, q]
                for c in range(nc):
                    node = corner[e, c]
                    for i in range(dim):
                        sw = 0.0
                        for j in range(dim):
                            sw += P[i, j] * dN[q, c, j]
                        grad[node, i, 0] += wo * sw
                        grad[node, i, 1] += coef * N[q, c] * gv[i]
    return wsum, fsum, mindet


@njit(cache=True)
def mismatch_system(u, corner, x0, xq, wq, N, va, vb, lo, shape, dim, h, n, scale,
                    stencil, rhs):
    """Add scale * P^T D P (as a 3^d stencil per box node) and scale * P^T (w vb) to rhs.

    P interpolates v's nodes at the deformed Gauss points, D = diag(w (va + vb)); rows and
    columns are box nodes; stencil[row, o] couples row with its neighbour at offset o
    (o = sum_k (off_k + 1) 3^k).  Points outside Omega do not depend on v.
    """
    ncell, nc = corner.shape
    nq = xq.shape[0]
    phi = np.empty(dim)
    t = np.empty(dim, dtype=np.int64)
    xi = np.empty(dim)
    nb = np.empty(nc)
    rows = np.empty(nc, dtype=np.int64)
    for e in range(ncell):
        for q in range(nq):
            for k in range(dim):
                phi[k] = x0[e, k] + xq[q, k]
            for c in range(nc):
                node = corner[e, c]
                for k in range(dim):
                    phi[k] += N[q, c] * u[node, k]
            if not _locate(phi, dim, h, n, t, xi):
                continue
            w = wq[q] * scale
            d_q = w * (va[e, q] + vb[e, q])
            for a in range(nc):
                nb[a] = _basis_at(xi, dim, a)
                rows[a] = _box_index(t, a, dim, lo, shape)
            for a in range(nc):
                rhs[rows[a]] += w * vb[e, q] * nb[a]
                for b in range(nc):
                    o = 0
                    stride = 1
                    for k in range(dim):
                        o += (((b >> k) & 1) - ((a >> k) & 1) + 1) * stride
                        stride *= 3
                    stencil[rows[a], o] += d_q * nb[a] * nb[b]


@njit(cache=True)
def cell_values(field, corner, N):
    """Q1 interpolation of a ghosted nodal scalar field at every Gauss point: (ncell, nq)."""
    ncell, nc = corner.shape
    nq = N.shape[0]
    out = np.zeros((ncell, nq))
    for e in range(ncell):
        for q in range(nq):
            acc = 0.0
            for c in range(nc):
                acc += N[q, c] * field[corner[e, c]]
            out[e, q] = acc
    return out


@njit(cache=True)
def cell_gradients(u, corner, dN, dim):
    """D u at every Gauss point of every owned cell: (ncell, nq, d, d)."""
    ncell, nc = corner.shape
    nq = dN.shape[0]
    out = np.zeros((ncell, nq, dim, dim))
    for e in range(ncell):
        for q in range(nq):
            for c in range(nc):
                node = corner[e, c]
                for i in range(dim):
                    for j in range(dim):
                        out[e, q, i, j] += u[node, i] * dN[q, c, j]
    return out
