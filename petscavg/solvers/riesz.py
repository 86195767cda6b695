"""The H1 Riesz map of the deformation descent (7.4).

The metric (Psi1, Psi2)_sigma = (Psi1, Psi2)_L2 + sigma^2/2 (D Psi1, D Psi2)_L2 has the matrix
R = M + sigma^2/2 K on each displacement component.  The Riesz map turns the derivative (a dual
vector) into the gradient (a displacement): solve R g = dE.  KSP prefix ``riesz_``; by default a
single multigrid V-cycle (the paper: enough) with PCMG and Galerkin coarse operators on the
level's DMDA hierarchy (its interpolations, shared by every V-cycle on the level; the
coarse operators computed here, from the stencils, :func:`stencil_levels`, or from a
matrix, :func:`galerkin_levels`).  The finest operator of the scalar
V-cycles (R and the scalar models of -h0 elastic and trace) is not a matrix but a
``grid.stencil.StencilOperator``: preconditioners that need the matrix's entries (SOR, ILU,
GAMG) cannot be asked for on their finest level (``-riesz_mg_levels_pc_type``), Jacobi and
Chebyshev can.
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from ..errors import UserError
from ..grid.level import Level
from ..grid.stencil import StencilOperator
from ..kernels.galerkin import galerkin_stencil
from .checks import check_ksp, set_up
from .defaults import solver_defaults


class RieszMap:
    """R = M + sigma^2/2 K per component and its inverse by KSP + PCMG.  Collective.

    R is block diagonal (the same scalar operator on every component), so it is stored and
    solved as the scalar operator on the phase-field DMDA, applied component by component:
    d times fewer nonzeros than the coupled dof-d operator and d times less work per V-cycle.
    The finest level is held as the rows of the owned nodes (``grid.stencil``: 116 bytes
    per node in 3D against about 330 for an assembled matrix); the coarser levels are
    Galerkin's, computed from the fine stencil of the rank's cells (``kernels.galerkin``,
    :func:`stencil_levels`) at set-up and at each ``update``: no fine matrix.
    """

    prefix = "riesz_"

    def __init__(self, level: Level, sigma: float, coarsest: int = 2, scale: float = 1.0,
                 model: tuple | None = None, damping: dict | None = None):
        self.level = level
        self.sigma = sigma
        self.scale = scale
        # the finest level as the rows of its owned nodes (grid/stencil.py), the coarser ones
        # Galerkin's from the same stencil (kernels/galerkin.py)
        self.operator = StencilOperator(level)
        self.scalar = self.operator.mat
        stencil = (self.level.weighted_stencil(1.0, 0.5 * sigma**2) if model is None
                   else self._stencil(model))
        self.operator.set_rows(*stencil)
        try:
            self.ksp = _vcycle(self.prefix, self.scalar, level, level.level - coarsest + 1,
                               damping=damping or DAMPING, galerkin=stencil)
        except UserError:
            self.operator.destroy()
            raise
        self._in = level.da.createGlobalVec()
        self._out = level.da.createGlobalVec()
        # the dof-d operator as a matrix (for TAO's initial Hessian), applied per component
        n_local = self._in.getLocalSize() * level.dim
        self.matrix = PETSc.Mat().createPython(((n_local, None), (n_local, None)),
                                               _ComponentwiseOperator(self), comm=level.comm)
        self.matrix.setUp()

    def _componentwise(self, operation, x: PETSc.Vec, y: PETSc.Vec) -> None:
        """y = the scalar ``operation`` on each displacement component of x.  The components
        are taken from the arrays (node after node, d values each), not by the vectors'
        block size: PETSc 3.26's LMVM hands R^-1 vectors of block size 1."""
        d = self.level.dim
        values = x.getArray(readonly=True).reshape(-1, d)
        with y as out:
            out = out.reshape(-1, d)
            for k in range(d):
                with self._in as component:
                    component[:] = values[:, k]
                operation(self._in, self._out)
                out[:, k] = self._out.getArray(readonly=True)

    def _weights(self, model: tuple, consume: bool = False) -> tuple:
        """(mass, stiffness) weights of scale R + M[m] + K[s]: the metric plus a model (m, s)
        of the energy's Hessian; ``consume``: in the model's arrays (at 129^3 each is 64 MB
        per rank, whose copies would add to the peak of a renewal)."""
        m, s = model
        shift = self.scale * 0.5 * self.sigma**2
        if consume and isinstance(m, np.ndarray) and isinstance(s, np.ndarray):
            return np.add(m, self.scale, out=m), np.add(s, shift, out=s)
        return self.scale + m, shift + s

    def _stencil(self, model, consume: bool = False) -> tuple:
        """(lo, shape, stencil) of :meth:`_weights`, the model given as its weights at the
        Gauss points or as a function of the shifts (mass, stiffness) to add to them that
        returns the stencil itself (``LevelProblem.model_stencil``)."""
        if callable(model):
            return model(self.scale, self.scale * 0.5 * self.sigma**2)
        weights = self._weights(model, consume)
        del model
        return self.level.weighted_stencil(*weights)

    def update(self, model, consume: bool = False) -> None:
        """scale R + M[m] + K[s] with a new model (m, s) (or the function of
        :meth:`_stencil`), and the V-cycle's coarse levels from it (set up again on the next
        solve); ``consume``: the model's arrays are overwritten and let go of before the
        Galerkin products.  Collective."""
        stencil = self._stencil(model, consume)
        del model
        self.operator.set_rows(*stencil)
        self.ksp.setOperators(self.scalar)
        stencil_levels(self.ksp.getPC(), self.level, stencil, update=True)

    def apply(self, dual: PETSc.Vec, primal: PETSc.Vec) -> None:
        """primal = R^-1 dual."""
        def solve(b: PETSc.Vec, x: PETSc.Vec) -> None:
            self.ksp.solve(b, x)
            check_ksp(self.ksp, "H1 Riesz map (-riesz_)")
        self._componentwise(solve, dual, primal)

    def mult(self, x: PETSc.Vec, y: PETSc.Vec) -> None:
        """y = R x."""
        self._componentwise(self.scalar.mult, x, y)

    def inner(self, a: PETSc.Vec, b: PETSc.Vec) -> float:
        """(a, b)_sigma for displacements a, b."""
        rb = b.duplicate()
        self.mult(b, rb)
        value = a.dot(rb)
        rb.destroy()
        return float(value)

    def destroy(self) -> None:
        for obj in (self.ksp, self.matrix, self._in, self._out):
            obj.destroy()
        self.operator.destroy()


DAMPING = {2: "0.6", 3: "0.4"}  # the smoothers' Richardson scale (_vcycle)
# ... and the scale that keeps the smoother contracting for any operator assembled from
# positive semidefinite element matrices (the models at the current deformation): with
# (point-block) Jacobi, lambda_max(D^-1 A) <= max_e lambda_max(D_e^-1 A_e) <= 2^d, the nodes
# of a cell, reached where one Gauss point's rank-one term dominates a cell (the volume
# term a3 Gamma''(det) cof F (x) cof F near det = 0).  So 1.9 / 2^d; the Galerkin coarse
# operators keep the bound (a fine cell lies in one coarse cell).  With 0.4 the tangent
# model's V-cycle diverged (rho(I - BA) = 64 for a kidney at det 0.018 on 65^3), g^T H^-1 g
# was negative there, and every line search of that kidney failed.
SAFE_DAMPING = {2: "0.475", 3: "0.2375"}


def _vcycle(prefix: str, operator: PETSc.Mat, level: Level, levels: int, dof: int = 1,
            smoother: str = "jacobi", damping: dict = DAMPING,
            galerkin: PETSc.Mat | tuple | None = None) -> PETSc.KSP:
    """One multigrid V-cycle for ``operator`` (on dof-``dof`` fields of ``level``) with the
    level's shared interpolations (:meth:`Level.interpolations`).  Collective.

    The coarse operators are Galerkin's, P^T A P level by level: of ``galerkin`` (default
    the operator) as a matrix (:func:`galerkin_levels`) or as the stencil (lo, shape, values)
    of the rank's owned cells (:func:`stencil_levels`).
    The smoothers of the levels exist only once PCMG is set up: their defaults are given as
    options.  Smoothers that do not depend on the partition (parallel SOR is block-local,
    and Chebyshev estimates eigenvalues from a random right-hand side), so that the descent directions are the same on any number of ranks:
    damped (point-block) Jacobi.  Its damping keeps the smoother contracting where the
    operator is mass-like (the Gauss-Newton and rank-one terms of the models): the largest
    eigenvalue of D^-1 M for the Q1 mass matrix is 9/4 on squares and 27/8 on cubes, so
    0.6 in 2D and 0.4 in 3D (both 1.35 < 2).  With 0.6 in 3D the smoother diverges on
    those modes and the V-cycle of the tangent model gave the kidneys' line searches no
    descent.  ``damping`` = SAFE_DAMPING for the models at the current deformation,
    whose largest eigenvalue is bounded only by the number of a cell's nodes."""
    ksp = PETSc.KSP().create(comm=operator.getComm())
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(operator)
    ksp.setType("preonly")
    pc = ksp.getPC()
    pc.setType("mg")
    pc.setMGLevels(max(1, levels))
    with solver_defaults(prefix, {"mg_levels_ksp_type": "richardson",
                                  "mg_levels_ksp_richardson_scale": damping[level.dim],
                                  "mg_levels_pc_type": smoother}):
        ksp.setFromOptions()
        # after the options: -<prefix>pc_mg_levels may have changed the number of levels
        for k, interpolation in enumerate(level.interpolations(pc.getMGLevels(), dof)):
            pc.setMGInterpolation(k + 1, interpolation)
        if isinstance(galerkin, tuple):
            stencil_levels(pc, level, galerkin)
        else:
            galerkin_levels(pc, operator if galerkin is None else galerkin)
        set_up(ksp, prefix)
    if operator.getType() == PETSc.Mat.Type.PYTHON:  # a StencilOperator: no entries
        kind = pc.getMGSmoother(pc.getMGLevels() - 1).getPC().getType()
        if kind not in ("jacobi", "none"):
            ksp.destroy()
            raise UserError(f"-{prefix}mg_levels_pc_type {kind}: the finest level of the scalar "
                            "V-cycles is not an assembled matrix (grid/stencil.py); it takes "
                            "jacobi (the default) or none")
    return ksp


def galerkin_levels(pc: PETSc.PC, operator: PETSc.Mat, update: bool = False) -> None:
    """Give PCMG's coarser levels the Galerkin operators P^T A P of ``operator``, from the
    finest level down (``update``: the new values into the levels' matrices, which PCMG's
    residuals keep from its first set-up).  Collective.

    PCMG's own Galerkin option (``-pc_mg_galerkin``) keeps, on each coarse operator, the
    intermediate data of PETSc's parallel triple product for a later numeric-only update
    (measured on 2 ranks at 65^3: about 480 bytes per fine node and V-cycle, against 80
    on 1 rank).  Here each product is copied (the values only) and freed.  The copies are
    the same numbers bit for bit."""
    fine = operator
    for k in range(pc.getMGLevels() - 1, 0, -1):
        product = fine.ptap(pc.getMGInterpolation(k))
        smoother = pc.getMGSmoother(k - 1)
        if update:  # PCMG's residuals keep the matrices of the first set-up: the same ones
            coarse, _ = smoother.getOperators()
            product.copy(coarse, PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
            coarse.assemble()  # else the matrix keeps its cached (inverse) block diagonal
        else:
            coarse = product.copy()
        smoother.setOperators(coarse)  # the smoother's PC is set up again on the next solve
        product.destroy()
        fine = coarse


def stencil_levels(pc: PETSc.PC, level: Level, stencil: tuple, update: bool = False) -> None:
    """Give the coarser levels of a scalar V-cycle on ``level`` the Galerkin operators of
    the fine operator whose owned cells' part is ``stencil`` (lo, shape, values), computed
    from the stencils level by level (``kernels.galerkin``) and assembled on the coarse
    DMDAs of the level's interpolations (``update``: into the levels' matrices of the first
    set-up, as :func:`galerkin_levels`).  Neither the fine matrix nor PETSc's triple
    product: the same operators to rounding.  Collective."""
    levels = pc.getMGLevels()
    grids = level.coarse_grids(levels)
    lo, shape, values = stencil
    n = level.n  # nodes per direction of the level being coarsened
    for k in range(levels - 1, 0, -1):
        lo, shape, values = galerkin_stencil(lo, shape, values, n)
        smoother = pc.getMGSmoother(k - 1)
        grid = grids[k - 1]
        n = grid.n
        if update:
            coarse, _ = smoother.getOperators()
            coarse.zeroEntries()
        else:
            coarse = grid.da.createMat()
            coarse.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        grid.add_stencil(coarse, lo, shape, values)
        coarse.assemble()  # new values: the smoother's PC is set up again on the next solve
        smoother.setOperators(coarse)


class CoupledModel:
    """The initial Hessian scale R + K[s] + M[w g g^T] on the displacements (dof d), with
    the components coupled by the tensor w g g^T, and its inverse by one V-cycle.  Collective.

    The interface of :class:`RieszMap` (``apply``, ``mult``, ``matrix``, ``destroy``).
    ``model`` = (w, g, s) at the Gauss points (``LevelProblem.hessian_tensor_model``).
    """

    prefix = "riesz_"

    def __init__(self, level: Level, sigma: float, model: tuple, coarsest: int = 2,
                 scale: float = 1.0):
        self.level = level
        self.sigma = sigma
        w, g, stiff = model
        d = level.dim
        A = level.dav.createMat()
        level.add_weighted(A, scale, scale * 0.5 * sigma**2 + stiff, dof=d)
        for k in range(d):
            for m in range(d):
                level.add_weighted(A, w * g[..., k] * g[..., m], 0.0, dof=d, block=(k, m))
        A.assemble()
        self.matrix = A
        self.ksp = _vcycle(self.prefix, A, level, level.level - coarsest + 1, dof=d,
                           smoother="pbjacobi")

    def apply(self, dual: PETSc.Vec, primal: PETSc.Vec) -> None:
        """primal = H^-1 dual (one V-cycle)."""
        self.ksp.solve(dual, primal)
        check_ksp(self.ksp, "initial Hessian (-riesz_)")

    def mult(self, x: PETSc.Vec, y: PETSc.Vec) -> None:
        self.matrix.mult(x, y)

    def destroy(self) -> None:
        for obj in (self.ksp, self.matrix):
            obj.destroy()


class TangentModel(CoupledModel):
    """scale R + floor K[s] + the tangent model of a shape's Hessian at its current
    deformation (``LevelProblem.tangent_stencil``), renewed by :meth:`update`, and its
    inverse by one V-cycle.  Collective.

    s is the elastic stiffness at the identity on every component (``-h0 elastic``'s) and
    ``floor`` its share (0.1): W's Hessian at the identity has no shear stiffness
    (the length term is quartic in a shear for p = 4), and without a floor the model lets a
    descent step far along those nearly free directions (two copies of one bar drifted by
    0.35 h in 10 alternations)."""

    def __init__(self, level: Level, sigma: float, stiffness, coarsest: int = 2,
                 scale: float = 1.0, floor: float = 0.1):
        self.level = level
        self.sigma = sigma
        # the metric's weights, added again at each update (a copy of the assembled metric
        # would cost as much memory as the model's matrix: 81 entries per node in 3D)
        self._weights = (scale, scale * 0.5 * sigma**2 + floor * stiffness)
        self.matrix = level.dav.createMat()
        level.add_weighted(self.matrix, *self._weights, dof=level.dim)
        self.matrix.assemble()  # the model goes in at update
        self.ksp = _vcycle(self.prefix, self.matrix, level, level.level - coarsest + 1,
                           dof=level.dim, smoother="pbjacobi", damping=SAFE_DAMPING)

    def update(self, parts, consume: bool = False) -> None:
        """The metric plus the coupled stencil of the model, given as (lo, shape, stencil)
        parts over node boxes (``LevelProblem.tangent_stencil``); the V-cycle is set up
        again on the next solve (``consume``: RieszMap's, the parts are made as they are
        used anyway).  Collective."""
        self.matrix.zeroEntries()
        self.level.add_weighted(self.matrix, *self._weights, dof=self.level.dim)
        for lo, shape, stencil in parts:
            self.level.add_coupled_stencil(self.matrix, lo, shape, stencil)
        self.matrix.assemble()
        self.ksp.setOperators(self.matrix)
        galerkin_levels(self.ksp.getPC(), self.matrix, update=True)


class _ComponentwiseOperator:
    """MATPYTHON context: R on dof-d vectors."""

    def __init__(self, riesz: RieszMap):
        self.riesz = riesz

    def mult(self, mat, x, y) -> None:
        self.riesz.mult(x, y)


class RieszPC:
    """A PCPYTHON context that applies R^-1 (TAO LMVM's initial Hessian inverse)."""

    def __init__(self, riesz: RieszMap):
        self.riesz = riesz

    def apply(self, pc: PETSc.PC, x: PETSc.Vec, y: PETSc.Vec) -> None:
        self.riesz.apply(x, y)
