"""Rigid (or similarity) start of the deformations: each input registered to the running
average by the overlap of the masks (``-align rigid``, ``-align similarity``).

W is frame indifferent, so a deformation that starts as a rigid motion stores no energy; but a
descent that starts at the identity cannot find a large turn (a silhouette rotated by 36
degrees against the others).  Template builders register rigidly before their deformable
stage; here the rigid motions become the starting deformations of the coarsest level:

    Phi_i(x) = s_i R_i (x - c_i) + c + b_i,

with c_i the centroid of mask i, c the mean centroid, R_i a rotation, b_i a translation and
s_i a scale (1 for ``rigid``; for ``similarity`` the scales are normalised to a geometric mean
of 1, so the average keeps the inputs' mean size).  Phi_i maps input i's domain to the
average's; the registration minimises int (m_i o Phi_i^-1 - A)^2 dy with A the running
average mask (for rigid motions: maximises the overlap of m_i and A o Phi_i).
Starting from the centroid placement, A is the mean of the masks carried onto the average
(m_j o Phi_j^-1); each round registers every input to A, then updates A (``ROUNDS``).

2D: in the first round the angle is searched on a grid of ``ANGLES`` values, and the two
best are refined with the translation (and scale) by a local optimiser (Powell's); later
rounds refine each input's motion against the updated average.  3D: the local optimiser starts from the identity and the
rotations onto the reference's principal axes.  All on rank 0 on a coarse raster (``GRID``
nodes per direction), deterministic; the parameters are broadcast.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy import ndimage, optimize
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)

ROUNDS = 3
ANGLES = 72
GRID = {2: 65, 3: 33}


def _raster(shape, n: int) -> np.ndarray:
    """Mask of ``shape`` sampled at the n^d nodes of Omega (C order), slightly smoothed."""
    d = shape.dim
    index = (_nodes(n, d) - shape.origin) / shape.spacing  # x, y, z order
    values = ndimage.map_coordinates(shape.mask.astype(float), index[:, ::-1].T, order=1,
                                     cval=0.0)
    return ndimage.gaussian_filter(values.reshape((n,) * d), 0.7)


def _nodes(n: int, d: int) -> np.ndarray:
    axes = np.linspace(0.0, 1.0, n)
    grids = np.meshgrid(*([axes] * d), indexing="ij")
    return np.stack([g.ravel() for g in grids[::-1]], axis=1)  # x, y, z order


def _sample(field: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Linear interpolation of a C-order raster on Omega at points (x, y, z order); 0 outside."""
    n = field.shape[0]
    return ndimage.map_coordinates(field, (pts[:, ::-1] * (n - 1)).T, order=1, cval=0.0)


def _centroid(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    w = mask.ravel()
    return (pts * w[:, None]).sum(axis=0) / w.sum()


def _rotation(params: np.ndarray, d: int) -> np.ndarray:
    if d == 2:
        c, s = math.cos(params[0]), math.sin(params[0])
        return np.array([[c, -s], [s, c]])
    return Rotation.from_rotvec(params[:3]).as_matrix()


class _Motion:
    """s R (x - c_i) + c + b from a parameter vector (angle(s), translation, log scale)."""

    def __init__(self, d: int, similarity: bool):
        self.d, self.similarity = d, similarity
        self.nrot = 1 if d == 2 else 3

    def size(self) -> int:
        return self.nrot + self.d + (1 if self.similarity else 0)

    def split(self, p: np.ndarray):
        R = _rotation(p[:self.nrot], self.d)
        b = p[self.nrot:self.nrot + self.d]
        s = math.exp(p[-1]) if self.similarity else 1.0
        return s, R, b


def _mismatch(p, motion, mask, ref, pts, ci, c):
    """int (m_i o Phi^-1 - A)^2 dy over the average's domain (for rigid motions the same as
    maximising the overlap int m_i A o Phi dx; for similarities well posed)."""
    s, R, b = motion.split(p)
    back = ((pts - c - b) @ R) / s + ci  # Phi^-1(y) = R^T (y - c - b) / s + c_i
    diff = _sample(mask, back) - ref.ravel()
    return float(np.dot(diff, diff))


def _register(motion, mask, ref, pts, ci, c, starts) -> np.ndarray:
    best = None
    for p0 in starts:
        res = optimize.minimize(_mismatch, p0, args=(motion, mask, ref, pts, ci, c),
                                method="Powell", options={"xtol": 1e-3, "ftol": 1e-6})
        if best is None or res.fun < best.fun:
            best = res
    return best.x


def _starts(motion, mask, ref, pts, ci, c) -> list:
    d = motion.d
    zero = np.zeros(motion.size())
    if d == 2:
        # the best angles of a grid search, each refined
        values = []
        for a in np.linspace(0.0, 2.0 * math.pi, ANGLES, endpoint=False):
            p = zero.copy()
            p[0] = a
            values.append((_mismatch(p, motion, mask, ref, pts, ci, c), a))
        values.sort()
        out = []
        for _, a in values[:2]:
            p = zero.copy()
            p[0] = a
            out.append(p)
        return out
    # 3D: the identity and the rotations taking the mask's principal axes onto the reference's
    out = [zero]
    axes_m = _principal_axes(mask, pts, ci)
    axes_r = _principal_axes(ref, pts, _centroid(ref, pts))
    for signs in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]):
        R = axes_r @ np.diag(signs) @ axes_m.T
        if np.linalg.det(R) < 0:
            continue
        p = zero.copy()
        p[:3] = Rotation.from_matrix(R).as_rotvec()
        out.append(p)
    return out


def _principal_axes(mask: np.ndarray, pts: np.ndarray, centre: np.ndarray) -> np.ndarray:
    w = mask.ravel()
    x = pts - centre
    cov = (x * w[:, None]).T @ x / w.sum()
    _, vecs = np.linalg.eigh(cov)
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] = -vecs[:, 0]
    return vecs


def rigid_motions(shapes: list, kind: str) -> list[tuple[float, np.ndarray, np.ndarray,
                                                          np.ndarray]]:
    """(s_i, R_i, c_i, t_i) with Phi_i(x) = s_i R_i (x - c_i) + t_i for every shape (t_i =
    c + b_i).  Not collective: call on one rank and broadcast."""
    d = shapes[0].dim
    n = GRID[d]
    pts = _nodes(n, d)
    masks = [_raster(s, n) for s in shapes]
    cents = [_centroid(m, pts) for m in masks]
    c = np.mean(cents, axis=0)
    motion = _Motion(d, kind == "similarity")
    params = [np.zeros(motion.size()) for _ in shapes]
    for round_ in range(ROUNDS):
        ref = _average(masks, cents, c, params, motion, pts, n)
        # the global search in the first round; then each input refines its own motion
        params = [_register(motion, m, ref, pts, ci, c,
                            _starts(motion, m, ref, pts, ci, c) if round_ == 0 else [p])
                  for m, ci, p in zip(masks, cents, params)]
        if motion.similarity:  # geometric mean of the scales 1: the average keeps the size
            mean_log = np.mean([p[-1] for p in params])
            for p in params:
                p[-1] -= mean_log
    out = []
    for p, ci in zip(params, cents):
        s, R, b = motion.split(p)
        out.append((s, R, ci, c + b))
    return out


def _average(masks, cents, c, params, motion, pts, n) -> np.ndarray:
    """Mean of the masks carried onto the average: m_i o Phi_i^-1."""
    acc = np.zeros(len(pts))
    for m, ci, p in zip(masks, cents, params):
        s, R, b = motion.split(p)
        back = ((pts - c - b) @ R) / s + ci  # Phi_i^-1(y) = R^T (y - c - b) / s + c_i
        acc += _sample(m, back)
    return (acc / len(masks)).reshape((n,) * motion.d)


def initial_displacements(level, shapes: list, kind: str, comm) -> list:
    """The displacements u_i = Phi_i(x) - x of the rigid (similarity) start on ``level``.
    Collective: rank 0 registers, every rank fills its owned nodes."""
    mpi = comm.tompi4py()
    motions = rigid_motions(shapes, kind) if mpi.rank == 0 else None
    motions = mpi.bcast(motions, root=0)
    x = level.node_coordinates()
    us = []
    for i, (s, R, ci, t) in enumerate(motions):
        if level.dim == 2:
            turn = f"{math.degrees(math.atan2(R[1, 0], R[0, 0])):+.1f} degrees"
        else:
            turn = f"{math.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())):.1f} degrees"
        log.info(f"align {kind}: shape {i} turned by {turn}, moved by "
                 f"{np.linalg.norm(t - ci):.3f}" + (f", scaled by {s:.3f}" if kind == "similarity"
                                                    else ""))
        u = level.dav.createGlobalVec()
        u.setArray((s * (x - ci) @ R.T + t - x).ravel())
        us.append(u)
    return us
