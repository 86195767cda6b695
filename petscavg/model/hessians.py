"""The models of a shape's Hessian that the descent takes as its initial Hessians (``-h0``):
weights at the Gauss points, the stencil of the trace and elastic models computed cell by
cell, the tangent model's coupled stencil.  A mixin of :class:`.energy.LevelProblem`, whose
level, inputs and parameters they read."""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from ..kernels.elasticity import density
from ..kernels.fem import cell_values, gradient_norm2
from ..kernels.tangent import coupled_stencil, model_stencil, trace_stiffness


class HessianModels:
    """The Hessian models of :class:`.energy.LevelProblem` (its attributes ``level``,
    ``material``, ``weights``, ``v_nodes``, ``chi_nodes``, ``delta``, ``eps``,
    ``mismatch_factor``, ``_box_values``)."""

    def stretch_modulus(self) -> float:
        """d^2/dt^2 W(I + t e1 e1^T) at t = 0: the stiffness of W at the identity under a
        uniaxial stretch (8 a1 + 8 a3 for the defaults, 2 a1 + 8 a3 for p = 2)."""
        t = 1e-3
        F = np.repeat(np.eye(self.level.dim)[None], 3, axis=0)
        F[:, 0, 0] += np.array([-t, 0.0, t])
        w = density(F, self.material)
        return float((w[0] - 2.0 * w[1] + w[2]) / t**2)

    def hessian_model(self, i: int, u: PETSc.Vec | None = None) -> tuple:
        """Weights (mass, stiffness) at the Gauss points of a model of the Hessian of shape i's
        objective lambda_i W_i + gamma/n F_i at the identity: the elastic stiffness
        lambda_i c omega_i (c the stretch modulus) and the Gauss-Newton term of the mismatch,
        2 gamma / (n eps) (va + vb) |grad v_i|^2 (grad v o Phi_i is close to grad v_i where
        the shapes match).  With ``u`` the stiffness is at the deformation x + u, lambda_i
        omega_i tr C(D Phi) / d with C the tangent model's (``trace_stiffness``), which is c
        at the identity.  Collective then.  The renewals take :meth:`model_stencil`, the
        same numbers without these arrays (this is its reference in the tests)."""
        w, stiff = self._hessian_weights(i, modulus=u is None)
        lev = self.level
        if u is not None:
            stiff = trace_stiffness(lev.ghosted(u, dof=lev.dim), lev.corner, lev.dN, stiff,
                                    self.material)
        return w * gradient_norm2(self.v_nodes[i], lev.corner, lev.dN), stiff

    def model_stencil(self, i: int, u: PETSc.Vec | None = None, mass_shift: float = 0.0,
                      stiff_shift: float = 0.0) -> tuple:
        """(lo, shape, stencil) of M[m + mass_shift] + K[s + stiff_shift] over the owned
        cells, (m, s) the weights of :meth:`hessian_model` (i, u): the same numbers bit for
        bit as ``Level.weighted_stencil`` of them, without their arrays at the Gauss points
        (``kernels.tangent.model_stencil``; a renewal of the trace model took 0.39 s per
        shape at 65^3 on 2 ranks, 0.22 s of it in those arrays and their stencil).
        Collective with ``u``."""
        lev = self.level
        c = 1.0 if u is not None else self.stretch_modulus()
        ug = lev.ghosted(u, dof=lev.dim) if u is not None else None
        lo, shape = lev.cell_box()
        return lo, shape, model_stencil(
            ug, self.v_nodes[i], self.chi_nodes[i], lev.corner, lev.N, lev.dN, lev.wq,
            2.0 * self.mismatch_factor / self.eps, self.weights[i] * c, self.delta,
            mass_shift, stiff_shift, self.material, lev.cell_index, lo, shape)

    def _hessian_weights(self, i: int, modulus: bool = True) -> tuple:
        """At the Gauss points: the Gauss-Newton weight 2 gamma / (n eps) (va + vb) of the
        mismatch, the elastic stiffness lambda_i c omega_i (without ``modulus``: no c)."""
        va, vb = self._point_v(i)
        w = (2.0 * self.mismatch_factor / self.eps) * (va + vb)
        c = self.stretch_modulus() if modulus else 1.0
        return w, self.weights[i] * c * self._point_omega(i)

    def _point_v(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """va = (1 - v_i)^2 and vb = v_i^2 at the Gauss points (ncell, nq), computed when
        asked (the kernels compute their own)."""
        lev = self.level
        vq = cell_values(self.v_nodes[i], lev.corner, lev.N)
        return (1.0 - vq) ** 2, vq**2

    def _point_omega(self, i: int) -> np.ndarray:
        """omega_i = (1 - delta) chi_i + delta at the Gauss points (ncell, nq)."""
        lev = self.level
        return (1.0 - self.delta) * cell_values(self.chi_nodes[i], lev.corner, lev.N) \
            + self.delta

    def hessian_tensor_model(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The model of :meth:`hessian_model` with the Gauss-Newton term of the mismatch as
        the tensor it is, 2 gamma / (n eps) (va + vb) grad v_i grad v_i^T, instead of its
        trace on every component: only motion across the edges of v_i is stiff, motion
        along them is not.  Returns (w, g, stiffness) at the Gauss points: w (ncell, nq),
        g = grad v_i (ncell, nq, d) and the elastic stiffness (ncell, nq)."""
        lev = self.level
        g = np.einsum("ec,qck->eqk", self.v_nodes[i][lev.corner], lev.dN)
        w, stiff = self._hessian_weights(i)
        return w, g, stiff

    def tangent_stencil(self, i: int, u: PETSc.Vec, V: PETSc.Vec) -> tuple:
        """A model of the Hessian of shape i's objective at (u, V): the elastic stiffness at
        the deformation x + u, lambda_i omega_i C(D Phi) at the Gauss points with C the parts
        of known sign of the Hessian of W (``elasticity.tangent_model``, the whole volume term
        at the Gauss points), plus the Gauss-Newton term of the mismatch, 2 gamma / (n eps)
        (va + vb) grad V grad V^T at Phi(x).  Returns (lo, shape, stencil) for
        ``Level.add_coupled_stencil``, one per slab of cell layers (along the last axis) of
        about ``SLAB_NODES`` nodes: the stencil is 3^d d^2 values per node, 1.9 kB in 3D, and
        its insertion several times that in index arrays, so a whole box of it would be the
        peak of a renewal.  Collective when called (the
        ghost update of u, the box of V); the slabs are then computed as they are taken."""
        lev = self.level
        ug = lev.ghosted(u, dof=lev.dim)
        vbox, blo, bshape = self._box_values(i, ug, V)
        w, stiff = self._hessian_weights(i, modulus=False)
        lo, shape = lev.cell_box()
        per_layer = int(np.prod(lev.cell_shape[:-1]))
        layers = lev.cell_shape[-1]
        step = max(1, self.SLAB_NODES // int(np.prod(shape[:-1])))

        def slabs():
            for first in range(0, layers, step):
                last = min(first + step, layers)
                cells = slice(first * per_layer, last * per_layer)
                slo, sshape = lo.copy(), shape.copy()
                slo[-1] += first
                sshape[-1] = last - first + 1
                yield slo, sshape, coupled_stencil(
                    ug, lev.corner[cells], lev.x0[cells], lev.xq, lev.N, lev.dN, lev.wq,
                    stiff[cells], w[cells], vbox, blo, bshape, lev.h, lev.n, self.material,
                    lev.cell_index[cells], slo, sshape)
        return slabs()

    SLAB_NODES = 4096  # nodes per slab of the tangent stencil
