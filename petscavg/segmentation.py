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

:class:`GreyShape` is a grey-value input: a :class:`~petscavg.shapes.MaskShape` (Otsu's mask,
so that the signed distance and everything built on it still work) that also keeps the
scaled grey raster and answers ``phase_fields(level, eps)`` by segmenting it on the level.

Parameters (options, defaults in :data:`DEFAULTS`): ``-seg_alpha``, ``-seg_beta``, ``-seg_nu``,
``-seg_k``, ``-seg_iterations`` (maximum alternations), ``-seg_tol`` (stop when
max |v - v_old| < tol); the KSP of both systems has the options prefix ``-seg_`` (default CG
with Jacobi, which does not depend on the partition).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from typing import Optional

import numpy as np
from petsc4py import PETSc
from scipy import ndimage

from .errors import UserError
from .grid import Level
from .kernels.assembly import cell_values
from .kernels.fem import gradient_norm2, weighted_stencil
from .shapes import MaskShape
from .vstep import check_ksp

logger = logging.getLogger(__name__)

# -log_view shows the segmentation's share of the "inputs" event of the multilevel driver
EVENTS = {name: PETSc.Log.Event(f"petscavg:seg-{name}") for name in
          ("assembly", "solve", "energy")}

# Defaults for grey values in [0, 1] on Omega = [0, 1]^d with eps = h.  Only two ratios matter
# for the minimiser.  sqrt(beta / alpha) = 0.03 is the length over which u is smoothed away
# from edges (it suppresses pixel noise before the v-step sees |grad u|^2).  An edge of
# contrast J whose gradient is spread over a width w is marked (v -> 0) when
# 4 eps beta (J / w)^2 / nu >> 1, so beta / nu = 1 marks unit jumps blurred over a few cells on
# every level from 2^4 to 2^8 cells, while the smoothed noise of a 10-20 % noisy image stays far
# below the threshold.  alpha is of the paper's order (figure 3.1); the alternation converges
# fast on coarse levels and creeps on fine noisy ones, hence the cap of 10 alternations.
DEFAULTS = {
    "alpha": 1e10,
    "beta": 1e7,
    "nu": 1e7,
    "k": 0.0,
    "iterations": 10,
    "tol": 1e-3,
}

# width of the smooth threshold chi = (1 + tanh((u - t) / width)) / 2 of the segmented image,
# in normalised grey units (a unit step gives chi within 1e-4 of 0 and 1 at u = 0 and 1)
CHI_WIDTH = 0.1


@dataclass
class SegmentationParameters:
    """Weights of (4.1) and the alternation's limits.  Not collective."""

    alpha: float = DEFAULTS["alpha"]
    beta: float = DEFAULTS["beta"]
    nu: float = DEFAULTS["nu"]
    k: float = DEFAULTS["k"]
    iterations: int = DEFAULTS["iterations"]
    tol: float = DEFAULTS["tol"]

    @classmethod
    def from_options(cls) -> "SegmentationParameters":
        """``-seg_alpha`` ... ``-seg_tol`` from the options database (defaults above)."""
        opts = PETSc.Options("seg_")
        params = cls(alpha=opts.getReal("alpha", DEFAULTS["alpha"]),
                     beta=opts.getReal("beta", DEFAULTS["beta"]),
                     nu=opts.getReal("nu", DEFAULTS["nu"]),
                     k=opts.getReal("k", DEFAULTS["k"]),
                     iterations=opts.getInt("iterations", DEFAULTS["iterations"]),
                     tol=opts.getReal("tol", DEFAULTS["tol"]))
        params.validate()
        return params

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

        with Segmentation(level, eps) as seg:
            u, v = seg.run(u0)          # global vectors; the caller destroys them

    ``energies`` holds E_AT at the start and after every half-step, ``changes`` the
    max |v - v_old| of every alternation.
    """

    def __init__(self, level: Level, eps: float,
                 params: Optional[SegmentationParameters] = None):
        self.level = level
        self.eps = float(eps)
        self.params = params if params is not None else SegmentationParameters.from_options()
        self.params.validate()
        da = level.da
        self._lo = np.array([s for s, _ in level.ranges])
        self._shape = np.array(level.cell_shape) + 1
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
        lev = self.level
        EVENTS["assembly"].begin()
        stencil = weighted_stencil(mass_weight, stiff_weight, lev.wq, lev.N, lev.dN,
                                   lev.cell_index, self._lo, self._shape)
        mat.zeroEntries()
        lev.add_stencil(mat, self._lo, self._shape, stencil)
        mat.assemble()
        EVENTS["assembly"].end()

    # -----------------------------------------------------------------------------------------
    # the two linear systems

    def assemble_u_system(self, v: PETSc.Vec) -> PETSc.Mat:
        """A_u = alpha M + beta L[v^2 + k] for the given v.  Collective."""
        lev, prm = self.level, self.params
        vq = cell_values(lev.ghosted(v), lev.corner, lev.N)
        self._assemble(self.A_u, prm.alpha, prm.beta * (vq * vq + prm.k))
        return self.A_u

    def assemble_v_system(self, u: PETSc.Vec) -> PETSc.Mat:
        """A_v = beta M[|grad u|^2] + nu (eps L + M / (4 eps)) for the given u.  Collective."""
        lev, prm = self.level, self.params
        g = gradient_norm2(lev.ghosted(u), lev.corner, lev.dN)
        self._assemble(self.A_v, prm.beta * g + prm.nu / (4.0 * self.eps), prm.nu * self.eps)
        return self.A_v

    def _rhs_u(self, u0: PETSc.Vec) -> PETSc.Vec:
        self.level.mass().mult(u0, self.b_u)
        self.b_u.scale(self.params.alpha)  # alpha M u0
        return self.b_u

    def _solve(self, mat: PETSc.Mat, rhs: PETSc.Vec, x: PETSc.Vec, what: str) -> int:
        self.ksp.setOperators(mat)
        self.ksp.setInitialGuessNonzero(True)
        EVENTS["solve"].begin()
        self.ksp.solve(rhs, x)
        EVENTS["solve"].end()
        return check_ksp(self.ksp, f"segmentation {what} (-seg_)")

    def solve_u(self, u0: PETSc.Vec, v: PETSc.Vec, u: PETSc.Vec) -> int:
        """u = argmin E_AT[., v]; u on entry is the initial guess.  Returns KSP iterations."""
        self.assemble_u_system(v)
        return self._solve(self.A_u, self._rhs_u(u0), u, "u-system")

    def solve_v(self, u: PETSc.Vec, v: PETSc.Vec) -> int:
        """v = argmin E_AT[u, .]; v on entry is the initial guess.  Returns KSP iterations."""
        self.assemble_v_system(u)
        return self._solve(self.A_v, self.b_v, v, "v-system")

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
        EVENTS["energy"].begin()
        total = float(sum(self.energy_terms(u, v, u0).values()))
        EVENTS["energy"].end()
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


# ---------------------------------------------------------------------------------------------
# Grey-value inputs


@dataclass
class GreyShape(MaskShape):
    """A grey-value input placed in Omega like a MaskShape.

    ``grey`` lies on the raster of ``mask`` (same origin and spacing), scaled so that the
    background is about 0 and the object about 1 (the reader uses the means of the two phases
    of the thresholded image); ``mask`` is the image thresholded at ``threshold`` (in the
    units of ``grey``; Otsu's by default), so ``signed_distance`` is that of the thresholded
    object.  ``phase_fields`` segments the grey image on a level instead, with the parameters
    ``segmentation`` (None: read from the options on every call).  Not collective, except
    ``phase_fields``.
    """

    grey: Optional[np.ndarray] = None
    threshold: float = 0.5
    segmentation: Optional[SegmentationParameters] = None
    _smoothed: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.grey is None:
            raise UserError(f"{self.name}: a grey shape needs its grey values")
        self.grey = np.ascontiguousarray(self.grey, dtype=np.float64)
        if self.grey.shape != self.mask.shape:
            raise UserError(f"{self.name}: grey raster {self.grey.shape} and mask "
                            f"{self.mask.shape} differ")

    def grey_values(self, points: np.ndarray, spacing: float) -> np.ndarray:
        """Grey values at ``points`` (m, d) of Omega, seen at node spacing ``spacing``.

        On a grid coarser than the raster, the raster is first smoothed by a Gaussian of
        sigma = (f - 1) / 2 raster nodes for the coarsening factor f (anti-aliasing, as the
        reader does); beyond the raster the border values continue.
        """
        factor = spacing / self.spacing
        sigma = round(max(0.0, (factor - 1.0) / 2.0), 6)
        if sigma not in self._smoothed:
            self._smoothed[sigma] = (ndimage.gaussian_filter(self.grey, sigma, mode="nearest",
                                                             truncate=3.0)
                                     if sigma > 0 else self.grey)
        raster = self._smoothed[sigma]
        idx = (np.asarray(points, dtype=float) - self.origin) / self.spacing
        coords = idx[:, ::-1].T  # map_coordinates wants (z, y, x) order
        return ndimage.map_coordinates(raster, coords, order=1, mode="nearest")

    def phase_fields(self, level: Level, eps: float) -> tuple[PETSc.Vec, PETSc.Vec]:
        """Global vectors (v, chi) on ``level``: v the Ambrosio-Tortorelli edge phase field of
        the grey image, chi a smooth threshold of the segmented image u at ``threshold``.
        Collective."""
        u0 = level.da.createGlobalVec()
        u0.setArray(self.grey_values(level.node_coordinates(), level.h))
        with Segmentation(level, eps, self.segmentation) as seg:
            u, v = seg.run(u0)
            logger.info("%s: segmented on level %d in %d alternations (E_AT %.4e, "
                        "max|dv| %.1e), min v %.3f", self.name, level.level, seg.alternations,
                        seg.energies[-1], seg.changes[-1], v.min()[1])
        chi = u.duplicate()
        chi.setArray(0.5 * (1.0 + np.tanh((u.getArray(readonly=True) - self.threshold)
                                          / CHI_WIDTH)))
        u.destroy()
        u0.destroy()
        return v, chi
