"""Push-forward of the object masks onto the average: chi_i o Phi_i^-1.

Each deformed mask shows where object i lands under its deformation; their mean is the
average object, whose boundary is the average shape (the surface written for 3D results, the
masks written as NIfTI).  Every rank inverts Phi_i at its own nodes, gathering the displacement
and the mask on the box its preimages can reach (|x - y| <= max |u|).
"""

from __future__ import annotations

import math

import numpy as np
from petsc4py import PETSc

from .composition import BoxGather
from ..grid.level import Level
from ..kernels.interpolation import pullback_inverse


def _affine_fit(level: Level, u: PETSc.Vec) -> tuple[np.ndarray, np.ndarray]:
    """(A^-1, b) of the affine map A x + b closest to Phi = x + u in the least squares over
    the nodes (the start of the inversion; the identity if Phi is degenerate).  Collective."""
    d = level.dim
    x = level.node_coordinates()
    phi = x + u.getArray(readonly=True).reshape(-1, d)
    X = np.hstack([x, np.ones((x.shape[0], 1))])
    comm = level.comm.tompi4py()
    gram = comm.allreduce(X.T @ X)
    cross = comm.allreduce(X.T @ phi)
    try:
        coef = np.linalg.solve(gram, cross)  # (d + 1, d): rows A^T then b
        A, b = coef[:d].T, coef[d]
        return np.ascontiguousarray(np.linalg.inv(A)), np.ascontiguousarray(b)
    except np.linalg.LinAlgError:
        return np.eye(d), np.zeros(d)


def deformed_mask(level: Level, u: PETSc.Vec, chi: PETSc.Vec) -> PETSc.Vec:
    """chi o Phi^-1 at the nodes, with Phi = x + u.  Collective."""
    d = level.dim
    reach = u.norm(PETSc.NormType.INFINITY)
    margin = int(math.ceil(reach / level.h)) + 2
    lo_own, shape_own = level.owned_box()
    lo = np.maximum(0, lo_own - margin)
    hi = np.minimum(level.n - 1, lo_own + shape_own - 1 + margin)
    gather = BoxGather(level)
    box_lo, box_shape = gather.box(lo, hi)
    comps = []
    component = level.da.createGlobalVec()
    for k in range(d):
        u.strideGather(k, component)
        comps.append(gather.gather(component))
    component.destroy()
    ubox = np.ascontiguousarray(np.stack(comps))
    fbox = gather.gather(chi)
    gather.destroy()
    A_inv, b = _affine_fit(level, u)
    values = pullback_inverse(level.node_coordinates(), ubox, fbox, box_lo, box_shape, d,
                              level.h, level.n, 50, A_inv, b)
    out = level.da.createGlobalVec()
    out.setArray(values)
    return out
