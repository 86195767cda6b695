"""The coupled stencil of the tangent model of a shape's Hessian, compiled with numba.

At each Gauss point of the owned cells, with F = D Phi = Id + D u, the model
(``elasticity.tangent_model``, which is the plain numpy reference of this kernel) is

    C = alpha Id + sum_r c_r V_r (x) V_r        (V_r in R^{d x d}, c_r >= 0)

with alpha = 2 f'_+ (+ 2 g'_+ I1 in 3D) and the rank-one terms (4 f''_+, F), (a3 Gamma''(det),
cof F) and, in 3D, (g''_+, d I2 / dF).  Its stiffness between component k of node a and
component l of node b is

    sum_q w_q s_q [alpha dphi_a . dphi_b delta_kl + sum_r c_r z^r_ak z^r_bl],
    z^r_ak = sum_i V_r[k, i] dphi_a / dx_i,

and the Gauss-Newton term of the mismatch adds sum_q w_q m_q g_k g_l phi_a phi_b (m the
weight, g = grad V at the deformed point, from V's nodal values on a box).  So a point costs a few rank-one updates of the (2^d d)^2 element
matrix instead of the d^4 entries of C contracted with basis gradients.  The result is the
stencil (nodes, 3^d, d, d) over the box of the owned cells (``Level.add_coupled_stencil``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .elasticity import _ipow, exponent_code
from .fem import point_element_matrices, stencil_layout

_OPTS = dict(cache=True, error_model="numpy")


@njit(cache=True, forceinline=True)
def _slopes(x, weight, half):
    """(f', f'') of weight |x|^half (x^half for integer half), each clipped at 0 from below."""
    if weight == 0.0:
        return 0.0, 0.0
    n = int(half)
    if n == half:
        first = weight * half * _ipow(x, n - 1) if n >= 1 else 0.0
        second = weight * half * (half - 1.0) * _ipow(x, n - 2) if n >= 2 else 0.0
    else:
        ax = max(abs(x), 1e-12)
        first = weight * half * ax ** (half - 1.0) * (1.0 if x > 0.0 else -1.0)
        second = weight * half * (half - 1.0) * ax ** (half - 2.0)
    return max(first, 0.0), max(second, 0.0)


@njit(cache=True, forceinline=True)
def _gamma_second(det, r, s, rc, sc):
    """Gamma''(det) = s (s + 1) det^(-s-2) + s (r - 1) det^(r-2), by multiplication for
    integer exponents (codes rc, sc >= 0; pow is slow here)."""
    if sc >= 0:
        low = _ipow(1.0 / det, sc + 2)
    else:
        low = det ** (-s - 2.0)
    if rc >= 2:
        high = _ipow(det, rc - 2)
    elif rc == 1:
        high = 1.0 / det
    else:
        high = det ** (r - 2.0)
    return s * (s + 1.0) * low + s * (r - 1.0) * high


@njit(cache=True, forceinline=True)
def _di2(F, i1, out):
    """d I2 / dF = 2 (I1 F - F F^T F) of a 3 x 3 F (I1 = |F|^2) into ``out``."""
    for k in range(3):
        for i in range(3):
            acc = 0.0
            for m in range(3):
                fft = 0.0
                for j in range(3):
                    fft += F[k, j] * F[m, j]
                acc += fft * F[m, i]
            out[k, i] = 2.0 * (i1 * F[k, i] - acc)


@njit(cache=True, forceinline=True)
def _box_gradient(box, lo, shape, p, d, h, n, t, xi, grad):
    """grad of the box's Q1 interpolant at p into ``grad`` (0 along a direction where p is
    outside Omega: V is extended by a constant there); t, xi are scratch of size d."""
    for k in range(d):
        grad[k] = 0.0
    for k in range(d):
        if p[k] < 0.0 or p[k] > 1.0:
            return
        sk = p[k] / h
        c = min(int(sk), n - 2)
        t[k] = c - lo[k]
        xi[k] = sk - c
    for a in range(2**d):
        idx = 0
        stride = 1
        for k in range(d):
            idx += (t[k] + ((a >> k) & 1)) * stride
            stride *= shape[k]
        f = box[idx] / h
        for j in range(d):
            w = f
            for k in range(d):
                if k == j:
                    w = w if (a >> k) & 1 else -w
                else:
                    w *= xi[k] if (a >> k) & 1 else 1.0 - xi[k]
            grad[j] += w


@njit(**_OPTS)
def _coupled_stencil(ug, corner, x0, xq, N, dN, wq, stiff, gn_w, vbox, blo, bshape, h, n,
                     material, cell_row, corner_row, offset, stencil):
    a1, a2, a3, hp, hq, r, s, rc, sc = material
    ncell, nc = corner.shape
    nq, d = N.shape[0], ug.shape[1]
    uc = np.empty((nc, d))
    F = np.empty((d, d))
    V = np.empty((3, d, d))  # the rank-one directions F, cof F, d I2 / dF
    c = np.empty(3)
    z = np.empty((4, nc, d))
    Ke = np.empty((nc, nc, d, d))
    p = np.empty(d)
    grad = np.empty(d)
    t_ = np.empty(d, dtype=np.int64)
    xi = np.empty(d)
    gg = np.zeros((nq, nc, nc))
    for q in range(nq):
        for a in range(nc):
            for b in range(nc):
                for i in range(d):
                    gg[q, a, b] += dN[q, a, i] * dN[q, b, i]
    for e in range(ncell):
        Ke[:] = 0.0
        for a in range(nc):
            for k in range(d):
                uc[a, k] = ug[corner[e, a], k]
        for q in range(nq):
            for k in range(d):
                acc = x0[e, k] + xq[q, k]
                for a in range(nc):
                    acc += N[q, a] * uc[a, k]
                p[k] = acc
                for i in range(d):
                    acc = 1.0 if k == i else 0.0
                    for a in range(nc):
                        acc += uc[a, k] * dN[q, a, i]
                    F[k, i] = acc
            _box_gradient(vbox, blo, bshape, p, d, h, n, t_, xi, grad)
            i1 = 0.0
            for k in range(d):
                for i in range(d):
                    i1 += F[k, i] * F[k, i]
            f1, f2 = _slopes(i1 - d, a1, hp)
            if d == 2:
                if a2 != 0.0:
                    g1, g2 = _slopes(i1 - d, a2, hq)
                    f1 += g1
                    f2 += g2
                V[1, 0, 0] = F[1, 1]
                V[1, 0, 1] = -F[1, 0]
                V[1, 1, 0] = -F[0, 1]
                V[1, 1, 1] = F[0, 0]
            else:
                for k in range(3):
                    k1, k2 = (k + 1) % 3, (k + 2) % 3
                    for i in range(3):
                        j1, j2 = (i + 1) % 3, (i + 2) % 3
                        V[1, k, i] = F[k1, j1] * F[k2, j2] - F[k1, j2] * F[k2, j1]
            det = 0.0
            for i in range(d):
                det += F[0, i] * V[1, 0, i]
            if det < 1e-3:
                det = 1e-3
            alpha = 2.0 * f1
            nr = 2
            for k in range(d):
                for i in range(d):
                    V[0, k, i] = F[k, i]
            c[0] = 4.0 * f2
            c[1] = a3 * _gamma_second(det, r, s, rc, sc)
            if d == 3 and a2 != 0.0:
                i2 = 0.0
                for k in range(3):
                    for i in range(3):
                        i2 += V[1, k, i] * V[1, k, i]
                g1, g2 = _slopes(i2 - 3.0, a2, hq)
                alpha += 2.0 * g1 * i1
                _di2(F, i1, V[2])
                c[2] = g2
                nr = 3
            ws = wq[q] * stiff[e, q]
            for t in range(nr):
                ct = np.sqrt(ws * c[t])
                for a in range(nc):
                    for k in range(d):
                        acc = 0.0
                        for i in range(d):
                            acc += V[t, k, i] * dN[q, a, i]
                        z[t, a, k] = ct * acc
            sm = np.sqrt(max(wq[q] * gn_w[e, q], 0.0))
            for a in range(nc):
                for k in range(d):
                    z[nr, a, k] = sm * grad[k] * N[q, a]
            wa = ws * alpha
            for a in range(nc):
                for b in range(a, nc):
                    g_ab = wa * gg[q, a, b]
                    for k in range(d):
                        for m in range(d):
                            acc = g_ab if k == m else 0.0
                            for t in range(nr + 1):
                                acc += z[t, a, k] * z[t, b, m]
                            Ke[a, b, k, m] += acc
        base = cell_row[e]
        for a in range(nc):
            row_a = base + corner_row[a]
            for b in range(a, nc):
                o = offset[a, b]
                for k in range(d):
                    for m in range(d):
                        stencil[row_a, o, k, m] += Ke[a, b, k, m]
                if b != a:
                    row_b = base + corner_row[b]
                    o = offset[b, a]
                    for k in range(d):
                        for m in range(d):
                            stencil[row_b, o, m, k] += Ke[a, b, k, m]


def coupled_stencil(ug: np.ndarray, corner: np.ndarray, x0: np.ndarray, xq: np.ndarray,
                    N: np.ndarray, dN: np.ndarray, wq: np.ndarray, stiff: np.ndarray,
                    gn_weight: np.ndarray, vbox: np.ndarray, box_lo: np.ndarray,
                    box_shape: np.ndarray, h: float, n: int, params, cell_index: np.ndarray,
                    lo: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """Stencil (prod(shape), 3^d, d, d) of the tangent model at the displacement ``ug``
    (ghosted, (nodes, d)): elastic weight ``stiff`` (ncell, nq), Gauss-Newton weight
    ``gn_weight`` (ncell, nq) along the gradient of V (nodal values ``vbox`` on the node box
    [box_lo, box_lo + box_shape) of the grid of n nodes per direction, spacing h) at the
    deformed Gauss points x0 + xq + u; ``params`` = (a1, a2, a3, p, q, r, s); [lo, lo + shape)
    the node box of the owned cells (``cell_index``), as for ``fem.weighted_stencil``."""
    ncell, dim = cell_index.shape
    cell_row, corner_row, offset = stencil_layout(cell_index, lo, shape)
    a1, a2, a3, p, q, r, s = map(float, params)
    material = (a1, a2, a3, 0.5 * p, 0.5 * q, r, s, exponent_code(r), exponent_code(s))
    stencil = np.zeros((int(np.prod(shape)), 3**dim, dim, dim))
    nq = wq.shape[0]
    _coupled_stencil(np.ascontiguousarray(ug, dtype=float), corner, x0, xq, N, dN, wq,
                     np.ascontiguousarray(np.broadcast_to(stiff, (ncell, nq)), dtype=float),
                     np.ascontiguousarray(np.broadcast_to(gn_weight, (ncell, nq)), dtype=float),
                     np.ascontiguousarray(vbox, dtype=float),
                     np.asarray(box_lo, dtype=np.int64), np.asarray(box_shape, dtype=np.int64),
                     float(h), int(n), material, cell_row, corner_row, offset, stencil)
    return stencil


@njit(cache=True, forceinline=True)
def _trace_of(i1, i2, det, d, material):
    """tr C of the tangent model from F's invariants |F|^2, |cof F|^2 and det, without the
    3D area term (which needs F itself, :func:`_trace_at`)."""
    a1, a2, a3, hp, hq, r, s, rc, sc = material
    f1, f2 = _slopes(i1 - d, a1, hp)
    if d == 2 and a2 != 0.0:
        g1, g2 = _slopes(i1 - d, a2, hq)
        f1 += g1
        f2 += g2
    trace = 2.0 * f1 * d * d + 4.0 * f2 * i1
    return trace + a3 * _gamma_second(max(det, 1e-3), r, s, rc, sc) * i2


@njit(cache=True, forceinline=True)
def _trace_at(uc, dN, q, material, F, cof, dI2):
    """tr C(F) of the tangent model at Gauss point q of a cell whose corner displacements
    are ``uc`` (2^d, d), F = Id + D u (F, cof, dI2: d x d scratch)."""
    a2, hq = material[1], material[4]
    nc, d = uc.shape
    for k in range(d):
        for i in range(d):
            acc = 1.0 if k == i else 0.0
            for a in range(nc):
                acc += uc[a, k] * dN[q, a, i]
            F[k, i] = acc
    if d == 2:
        cof[0, 0], cof[0, 1], cof[1, 0], cof[1, 1] = F[1, 1], -F[1, 0], -F[0, 1], F[0, 0]
    else:
        for k in range(3):
            k1, k2 = (k + 1) % 3, (k + 2) % 3
            for i in range(3):
                j1, j2 = (i + 1) % 3, (i + 2) % 3
                cof[k, i] = F[k1, j1] * F[k2, j2] - F[k1, j2] * F[k2, j1]
    i1 = 0.0
    i2 = 0.0
    det = 0.0
    for k in range(d):
        det += F[0, k] * cof[0, k]
        for i in range(d):
            i1 += F[k, i] * F[k, i]
            i2 += cof[k, i] * cof[k, i]
    trace = _trace_of(i1, i2, det, d, material)
    if d == 3 and a2 != 0.0:
        g1, g2 = _slopes(i2 - 3.0, a2, hq)
        trace += 2.0 * g1 * i1 * d * d
        _di2(F, i1, dI2)
        norm2 = 0.0
        for k in range(3):
            for i in range(3):
                norm2 += dI2[k, i] * dI2[k, i]
        trace += g2 * norm2
    return trace


@njit(cache=True, forceinline=True)
def _trace_points(uc, dN, dNT, material, F, cof, i1, i2, det, out):
    """out[q] = out[q] tr C(F_q) / d at every Gauss point q of a cell (corner displacements
    ``uc`` (2^d, d), ``dN`` (points, 2^d, d), ``dNT`` (2^d, d, points)): the numbers of
    :func:`_trace_at`, each point's operations in its order, the points side by side (F,
    cof (d, d, points), i1, i2, det (points) scratch); with the 3D area term (a2 != 0) the
    points one after the other."""
    a2 = material[1]
    nc, d = uc.shape
    nq = out.shape[0]
    if d == 3 and a2 != 0.0:
        Fq = np.empty((3, 3))
        cq = np.empty((3, 3))
        dI2 = np.empty((3, 3))
        for q in range(nq):
            out[q] = out[q] * _trace_at(uc, dN, q, material, Fq, cq, dI2) / d
        return
    for k in range(d):
        for i in range(d):
            for q in range(nq):
                F[k, i, q] = 1.0 if k == i else 0.0
            for a in range(nc):
                w = uc[a, k]
                for q in range(nq):
                    F[k, i, q] += w * dNT[a, i, q]
    if d == 2:
        for q in range(nq):
            cof[0, 0, q] = F[1, 1, q]
            cof[0, 1, q] = -F[1, 0, q]
            cof[1, 0, q] = -F[0, 1, q]
            cof[1, 1, q] = F[0, 0, q]
    else:
        for k in range(3):
            k1, k2 = (k + 1) % 3, (k + 2) % 3
            for i in range(3):
                j1, j2 = (i + 1) % 3, (i + 2) % 3
                for q in range(nq):
                    cof[k, i, q] = F[k1, j1, q] * F[k2, j2, q] - F[k1, j2, q] * F[k2, j1, q]
    for q in range(nq):
        i1[q] = 0.0
        i2[q] = 0.0
        det[q] = 0.0
    for k in range(d):
        for q in range(nq):
            det[q] += F[0, k, q] * cof[0, k, q]
        for i in range(d):
            for q in range(nq):
                i1[q] += F[k, i, q] * F[k, i, q]
                i2[q] += cof[k, i, q] * cof[k, i, q]
    for q in range(nq):
        out[q] = out[q] * _trace_of(i1[q], i2[q], det[q], d, material) / d


@njit(**_OPTS)
def _trace_stiffness(ug, corner, dN, stiff, material, out):
    ncell, nc = corner.shape
    nq, d = dN.shape[0], ug.shape[1]
    F = np.empty((d, d))
    cof = np.empty((d, d))
    dI2 = np.empty((d, d))
    uc = np.empty((nc, d))
    for e in range(ncell):
        for a in range(nc):
            for k in range(d):
                uc[a, k] = ug[corner[e, a], k]
        for q in range(nq):
            out[e, q] = stiff[e, q] * _trace_at(uc, dN, q, material, F, cof, dI2) / d


def trace_stiffness(ug: np.ndarray, corner: np.ndarray, dN: np.ndarray, stiff: np.ndarray,
                    params) -> np.ndarray:
    """The tangent model reduced to one stiffness per Gauss point: ``stiff`` (ncell, nq)
    times tr C(F) / d, C = ``elasticity.tangent_model`` at F = Id + D u (``ug`` ghosted,
    (nodes, d)).  At the identity tr C / d is the stretch modulus of -h0 elastic (8 a1 + 8 a3
    for the defaults); where a region is compressed it grows with the barrier's
    a3 Gamma''(det) |cof F|^2 / d, which the model at the identity does not see."""
    ncell = corner.shape[0]
    a1, a2, a3, p, q, r, s = map(float, params)
    material = (a1, a2, a3, 0.5 * p, 0.5 * q, r, s, exponent_code(r), exponent_code(s))
    out = np.empty((ncell, dN.shape[0]))
    _trace_stiffness(np.ascontiguousarray(ug, dtype=float), corner, dN,
                     np.ascontiguousarray(np.broadcast_to(stiff, out.shape), dtype=float),
                     material, out)
    return out


@njit(**_OPTS)
def _model_stencil(ug, trace, v_nodes, chi_nodes, corner, NT, dN, dNT, wnn, wgg, gn_coef,
                   stiff_coef, delta, mass_shift, stiff_shift, material, cell_row,
                   corner_row, offset, stencil):
    """Each sum over a cell's corners runs in the order of ``fem.cell_values`` and
    ``fem.gradient_norm2``, as a loop over the corners outside one over the Gauss points
    (``NT`` (corners, points), ``dNT`` (corners, d, points)); the element matrix is summed
    over the points in their order, each point added to all (2^d)^2 entries at once."""
    ncell, nc = corner.shape
    nq, d = dN.shape[0], dN.shape[2]
    F = np.empty((d, d, nq))
    cof = np.empty((d, d, nq))
    i1 = np.empty(nq)
    i2 = np.empty(nq)
    det = np.empty(nq)
    uc = np.zeros((nc, d))
    vq = np.empty(nq)
    chq = np.empty(nq)
    grad = np.empty((d, nq))
    m = np.empty(nq)
    s = np.empty(nq)
    acc = np.empty(nc * nc)
    outside = 1.0 - delta
    for e in range(ncell):
        for q in range(nq):
            vq[q] = 0.0
            chq[q] = 0.0
        for k in range(d):
            for q in range(nq):
                grad[k, q] = 0.0
        for a in range(nc):
            node = corner[e, a]
            va_ = v_nodes[node]
            ca_ = chi_nodes[node]
            for q in range(nq):
                vq[q] += NT[a, q] * va_
            for q in range(nq):
                chq[q] += NT[a, q] * ca_
            for k in range(d):
                for q in range(nq):
                    grad[k, q] += va_ * dNT[a, k, q]
            if trace:
                for k in range(d):
                    uc[a, k] = ug[node, k]
        for q in range(nq):
            g2 = 0.0
            for k in range(d):
                g2 += grad[k, q] * grad[k, q]
            va = (1.0 - vq[q]) * (1.0 - vq[q])
            vb = vq[q] * vq[q]
            m[q] = gn_coef * (va + vb) * g2 + mass_shift
            s[q] = stiff_coef * (outside * chq[q] + delta)
        if trace:
            _trace_points(uc, dN, dNT, material, F, cof, i1, i2, det, s)
        for q in range(nq):
            s[q] += stiff_shift
        for ab in range(nc * nc):
            acc[ab] = 0.0
        for q in range(nq):
            mq, sq = m[q], s[q]
            for ab in range(nc * nc):
                acc[ab] += mq * wnn[q, ab] + sq * wgg[q, ab]
        base = cell_row[e]
        for a in range(nc):
            row = base + corner_row[a]
            for b in range(nc):
                stencil[row, offset[a, b]] += acc[a * nc + b]


def model_stencil(ug, v_nodes: np.ndarray, chi_nodes: np.ndarray, corner: np.ndarray,
                  N: np.ndarray, dN: np.ndarray, wq: np.ndarray, gn_coef: float,
                  stiff_coef: float, delta: float, mass_shift: float, stiff_shift: float,
                  params, cell_index: np.ndarray, lo: np.ndarray,
                  shape: np.ndarray) -> np.ndarray:
    """Stencil (prod(shape), 3^d) of M[m] + K[s] over the owned cells, the weights computed
    per Gauss point inside the loop over the cells (no (ncell, nq) arrays), the same
    numbers bit for bit as ``fem.weighted_stencil`` of the weights
    m = gn_coef ((1 - v)^2 + v^2) |grad v|^2 + mass_shift and
    s = stiff_coef ((1 - delta) chi + delta) [tr C(F) / d] + stiff_shift, v and chi
    interpolated from the ghosted nodal fields ``v_nodes`` and ``chi_nodes``; the factor
    tr C(F) / d of :func:`trace_stiffness` only with a displacement ``ug`` (ghosted,
    (nodes, d); None: without it)."""
    dim = cell_index.shape[1]
    cell_row, corner_row, offset = stencil_layout(cell_index, lo, shape)
    a1, a2, a3, p, q, r, s = map(float, params)
    material = (a1, a2, a3, 0.5 * p, 0.5 * q, r, s, exponent_code(r), exponent_code(s))
    nq, nc = N.shape
    wnn, wgg = (w.reshape(nq, nc * nc) for w in point_element_matrices(wq, N, dN))
    stencil = np.zeros((int(np.prod(shape)), 3**dim))
    trace = ug is not None
    u = (np.ascontiguousarray(ug, dtype=float) if trace else np.zeros((1, dim)))
    NT = np.ascontiguousarray(N.T)
    dNT = np.ascontiguousarray(dN.transpose(1, 2, 0))
    _model_stencil(u, trace, v_nodes, chi_nodes, corner, NT, dN, dNT, np.ascontiguousarray(wnn),
                   np.ascontiguousarray(wgg), float(gn_coef), float(stiff_coef), float(delta),
                   float(mass_shift), float(stiff_shift), material, cell_row, corner_row,
                   offset, stencil)
    return stencil
