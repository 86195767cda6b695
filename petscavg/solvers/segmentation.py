"""Segmentation of grey-value inputs: the Ambrosio-Tortorelli energy (4.1) on a grid level.

For a grey image u0 (scaled to [0, 1]: background 0, object 1) the input phase field v_i of
the average is the edge set of a minimiser of

    E_AT[u, v] = alpha int (u - u0)^2 + beta int (v^2 + k) |grad u|^2
                 + nu int eps |grad v|^2 + (v - 1)^2 / (4 eps)                          (4.1)

("segment the images (U_i^0) to obtain phase fields (V_i)", the algorithm of section 7).  E_AT
is quadratic in u for fixed v and in v for fixed u, and both conditions of section 5,
<delta_u E_AT, zeta> = 0 and <delta_v E_AT, theta> = 0, are SPD linear systems:

    (alpha M + beta L[v^2 + k]) u = alpha M u0,
    (beta M[|grad u|^2] + nu (eps L + M / (4 eps))) v = nu / (4 eps) M 1,

with the Q1 weighted mass M[m] and stiffness L[s] (``kernels.fem``).  :class:`Segmentation`
alternates the two exact minimisations on one level, starting from v = 1, so E_AT never
increases.  Only the input path is built: the v_i are segmented once per level and then held
fixed (the coupling term gamma delta_{v_i} F of the joint model (4.3) is not included).

:func:`segmented_fields` gives the input phase fields of a grey input
(:class:`~petscavg.inputs.grey.GreyShape`) on a level by segmenting its grey image there.

Parameters (options, defaults in the table of :mod:`petscavg.options`): ``-seg_alpha``, ``-seg_beta``, ``-seg_nu``,
``-seg_k``, ``-seg_iterations`` (maximum alternations), ``-seg_tol`` (stop when
max |v - v_old| < tol); the KSP of both systems has the options prefix ``-seg_`` (default CG
with Jacobi, which does not depend on the partition).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np
from petsc4py import PETSc

from ..errors import UserError
from ..grid.level import Level
from ..kernels.fem import cell_values, gradient_norm2
from ..inputs.grey import GreyShape
from ..profiling import event
from .checks import check_ksp, set_up

logger = logging.getLogger(__name__)


# width of the smooth threshold chi = (1 + tanh((u - t) / width)) / 2 of the segmented image,
# in normalised grey units (a unit step gives chi within 1e-4 of 0 and 1 at u = 0 and 1)
CHI_WIDTH = 0.1


@dataclass
class SegmentationParameters:
    """Weights of (4.1) and the alternation's limits (options ``-seg_*``; defaults in the
    options table of :mod:`petscavg.options`).  Not collective."""

    alpha: float
    beta: float
    nu: float
    k: float
    iterations: int
    tol: float

    def validate(self) -> None:
        for name in ("alpha", "beta", "nu"):
            if not getattr(self, name) > 0:
                raise UserError(f"-seg_{name} {getattr(self, name)}: must be positive")
        if not self.k >= 0:
            raise UserError(f"-seg_k {self.k}: must be non-negative")
        if self.iterations < 1:
            raise UserError(f"-seg_iterations {self.iterations}: must be at least 1")
        if not self.tol >= 0:
            raise UserError(f"-seg_tol {self.tol}: must be non-negative")

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class Segmentation:
    """Alternating minimisation of E_AT (4.1) on one level.  Collective on the level's comm.

    ::

        with Segmentation(level, eps, params) as seg:
            u, v = seg.run(u0)          # global vectors; the caller destroys them

    ``energies`` holds E_AT at the start and after every half-step, ``changes`` the
    max |v - v_old| of every alternation.
    """

    def __init__(self, level: Level, eps: float, params: SegmentationParameters):
        self.level = level
        self.eps = float(eps)
        self.params = params
        self.params.validate()
        da = level.da
        self.A_u = self._create_matrix()
        self.A_v = self._create_matrix()
        self.b_u = da.createGlobalVec()
        self.b_v = da.createGlobalVec()
        one = da.createGlobalVec()
        one.set(1.0)
        level.mass().mult(one, self.b_v)
        self.b_v.scale(self.params.nu / (4.0 * self.eps))  # nu / (4 eps) M 1
        one.destroy()
        self.ksp = PETSc.KSP().create(comm=level.comm)
        self.ksp.setOptionsPrefix("seg_")
        self.ksp.setType("cg")
        self.ksp.getPC().setType("jacobi")
        self.ksp.setTolerances(rtol=1e-10, atol=1e-50, max_it=10000)
        self.ksp.setFromOptions()
        self.energies: list[float] = []
        self.changes: list[float] = []
        self.ksp_iterations: list[tuple[int, int]] = []

    def __enter__(self) -> "Segmentation":
        return self

    def __exit__(self, *exc) -> None:
        self.destroy()

    def _create_matrix(self) -> PETSc.Mat:
        mat = self.level.da.createMat()
        mat.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        return mat

    def _assemble(self, mat: PETSc.Mat, mass_weight, stiff_weight) -> None:
        event("seg-assembly").begin()
        mat.zeroEntries()
        self.level.add_weighted(mat, mass_weight, stiff_weight)
        mat.assemble()
        event("seg-assembly").end()

    # -----------------------------------------------------------------------------------------
    # the two linear systems

    def assemble_u_system(self, v: PETSc.Vec) -> PETSc.Mat:
        """A_u = alpha M + beta L[v^2 + k] for the given v.  Collective."""
        lev, prm = self.level, self.params
        vq = cell_values(lev.ghosted(v), lev.corner, lev.N)
        self._assemble(self.A_u, prm.alpha, prm.beta * (vq * vq + prm.k))
        return self.A_u

    def assemble_v_system(self, u: PETSc.Vec, extra_mass=0.0) -> PETSc.Mat:
        """A_v = beta M[|grad u|^2] + nu (eps L + M / (4 eps)) + M[extra_mass] for the given
        u (``extra_mass`` at the Gauss points: the joint model's coupling).  Collective."""
        lev, prm = self.level, self.params
        g = gradient_norm2(lev.ghosted(u), lev.corner, lev.dN)
        self._assemble(self.A_v, prm.beta * g + prm.nu / (4.0 * self.eps) + extra_mass,
                       prm.nu * self.eps)
        return self.A_v

    def _rhs_u(self, u0: PETSc.Vec) -> PETSc.Vec:
        self.level.mass().mult(u0, self.b_u)
        self.b_u.scale(self.params.alpha)  # alpha M u0
        return self.b_u

    def _solve(self, mat: PETSc.Mat, rhs: PETSc.Vec, x: PETSc.Vec, what: str) -> int:
        self.ksp.setOperators(mat)
        self.ksp.setInitialGuessNonzero(True)
        set_up(self.ksp, "seg_")
        event("seg-solve").begin()
        self.ksp.solve(rhs, x)
        event("seg-solve").end()
        return check_ksp(self.ksp, f"segmentation {what} (-seg_)")

    def solve_u(self, u0: PETSc.Vec, v: PETSc.Vec, u: PETSc.Vec) -> int:
        """u = argmin E_AT[., v]; u on entry is the initial guess.  Returns KSP iterations."""
        self.assemble_u_system(v)
        return self._solve(self.A_u, self._rhs_u(u0), u, "u-system")

    def solve_v(self, u: PETSc.Vec, v: PETSc.Vec, coupling: tuple | None = None) -> int:
        """v = argmin E_AT[u, .]; v on entry is the initial guess.  Returns KSP iterations.

        ``coupling`` = (m, r) at the Gauss points adds int m v^2 - 2 r v to E_AT (the joint
        model's mismatch with the average): M[m] in the matrix, M[r] 1 on the right."""
        if coupling is None:
            self.assemble_v_system(u)
            return self._solve(self.A_v, self.b_v, v, "v-system")
        mass, load = coupling
        self.assemble_v_system(u, mass)
        rhs = self.level.weighted_load(self.params.nu / (4.0 * self.eps) + load)
        try:
            return self._solve(self.A_v, rhs, v, "joint v_i-system")
        finally:
            rhs.destroy()

    # -----------------------------------------------------------------------------------------
    # energy and derivatives

    def energy_terms(self, u: PETSc.Vec, v: PETSc.Vec, u0: PETSc.Vec) -> dict:
        """The three integrals of (4.1), each with its weight.  Collective.

        Integrated by the Gauss rule of the level, independently of the assembled systems.
        """
        lev, prm = self.level, self.params
        mass, stiff = lev.mass(), lev.stiffness()
        diff = u.copy()
        diff.axpy(-1.0, u0)
        work = diff.duplicate()
        mass.mult(diff, work)
        fidelity = prm.alpha * diff.dot(work)
        vq = cell_values(lev.ghosted(v), lev.corner, lev.N)
        g = gradient_norm2(lev.ghosted(u), lev.corner, lev.dN)
        local = float(np.sum(lev.wq * (vq * vq + prm.k) * g))
        smoothness = prm.beta * lev.comm.tompi4py().allreduce(local)
        stiff.mult(v, work)
        grad_term = v.dot(work)
        v.copy(diff)
        diff.shift(-1.0)
        mass.mult(diff, work)
        well = diff.dot(work)
        length = prm.nu * (self.eps * grad_term + well / (4.0 * self.eps))
        diff.destroy()
        work.destroy()
        return {"fidelity": fidelity, "smoothness": smoothness, "length": length}

    def energy(self, u: PETSc.Vec, v: PETSc.Vec, u0: PETSc.Vec) -> float:
        """E_AT[u, v] (4.1) for the image u0.  Collective."""
        event("seg-energy").begin()
        total = float(sum(self.energy_terms(u, v, u0).values()))
        event("seg-energy").end()
        return total

    def gradient_u(self, u: PETSc.Vec, v: PETSc.Vec, u0: PETSc.Vec, out: PETSc.Vec) -> None:
        """Nodal derivative of E_AT in u: 2 (alpha M (u - u0) + beta L[v^2 + k] u)."""
        self.assemble_u_system(v).mult(u, out)
        out.axpy(-1.0, self._rhs_u(u0))
        out.scale(2.0)

    def gradient_v(self, u: PETSc.Vec, v: PETSc.Vec, out: PETSc.Vec) -> None:
        """Nodal derivative of E_AT in v:
        2 (beta M[|grad u|^2] v + nu (eps L v + M (v - 1) / (4 eps)))."""
        self.assemble_v_system(u).mult(v, out)
        out.axpy(-1.0, self.b_v)
        out.scale(2.0)

    # -----------------------------------------------------------------------------------------

    def run(self, u0: PETSc.Vec, v: Optional[PETSc.Vec] = None) -> tuple[PETSc.Vec, PETSc.Vec]:
        """Alternate u- and v-steps from (u0, v = 1) until max |v - v_old| < tol or
        ``iterations`` alternations; returns new global vectors (u, v).  Collective."""
        prm = self.params
        u = u0.copy()
        if v is None:
            v = u0.duplicate()
            v.set(1.0)
        else:
            v = v.copy()
        v_old = v.duplicate()
        self.energies = [self.energy(u, v, u0)]
        self.changes, self.ksp_iterations = [], []
        try:
            for it in range(1, prm.iterations + 1):
                v.copy(v_old)
                its_u = self.solve_u(u0, v, u)
                self.energies.append(self.energy(u, v, u0))
                its_v = self.solve_v(u, v)
                self.energies.append(self.energy(u, v, u0))
                v_old.axpy(-1.0, v)
                change = v_old.norm(PETSc.NormType.INFINITY)
                self.changes.append(change)
                self.ksp_iterations.append((its_u, its_v))
                logger.debug("segmentation alternation %d: E_AT %.6e, max|dv| %.2e, "
                             "KSP its %d + %d", it, self.energies[-1], change, its_u, its_v)
                if change < prm.tol:
                    break
        finally:
            v_old.destroy()
        return u, v

    @property
    def alternations(self) -> int:
        return len(self.changes)

    def destroy(self) -> None:
        for obj in (self.ksp, self.A_u, self.A_v, self.b_u, self.b_v):
            obj.destroy()


def segmented_fields(level: Level, shape: GreyShape, eps: float,
                     params: SegmentationParameters) -> tuple[PETSc.Vec, PETSc.Vec]:
    """Global vectors (v, chi) of a grey input on ``level``: v the Ambrosio-Tortorelli edge
    phase field of its grey image, chi a smooth threshold of the segmented image u at the
    shape's ``threshold``.  Collective."""
    u0 = level.da.createGlobalVec()
    u0.setArray(shape.grey_values(level.node_coordinates(), level.h))
    with Segmentation(level, eps, params) as seg:
        u, v = seg.run(u0)
        logger.info("%s: segmented on level %d in %d alternations (E_AT %.4e, "
                    "max|dv| %.1e), min v %.3f", shape.name, level.level, seg.alternations,
                    seg.energies[-1], seg.changes[-1], v.min()[1])
    chi = u.duplicate()
    chi.setArray(0.5 * (1.0 + np.tanh((u.getArray(readonly=True) - shape.threshold)
                                      / CHI_WIDTH)))
    u.destroy()
    u0.destroy()
    return v, chi
