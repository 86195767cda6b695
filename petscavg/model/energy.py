"""The discrete energy (4.2) on one level and its derivatives.

    E[V, (u_i)] = sum_i ( lambda_i W_i[u_i] + gamma / n F_i[u_i, V] ) + mu L[V]

    W_i = sum_q w_q ((1 - delta) chi_i + delta)(x_q) W(I + D u_i(x_q))          (2.1), section 4
    F_i = 1/eps sum_q w_q [ V(Phi_i(x_q))^2 (1 - v_i(x_q))^2 + v_i(x_q)^2 (1 - V(Phi_i(x_q)))^2 ]
    L   = eps V^T K V + 1/(4 eps) (V - 1)^T M (V - 1)

with Q1 functions, the 2-point Gauss rule per direction on the reference grid, and V extended
by 1 outside Omega.  lambda_i = 1/n gives (4.2); other weights give the weighted average of
section 8 (weights on the elastic energy only, gamma/n on the mismatch, as in the paper).

V enters only through V o Phi_i at the same quadrature points in both half-steps, so the
v-step (``vsystem``) is the exact minimiser of the very energy the deformation step descends.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from .composition import BoxGather
from ..grid.level import Level
from ..grid.stencil import StencilOperator
from .hessians import HessianModels
from ..errors import UserError
from ..kernels import assembly, smooth
from ..kernels.corners import corner_volume, fold_cells, lowest_det_of
from ..kernels.fem import element_quadratic
from ..kernels.quadrature import reference_matrices


@dataclass
class ShapeEnergy:
    """Energy terms of one shape: W (elastic), F (mismatch, with 1/eps), min det D Phi (over
    the Gauss points and the cell corners; W is infinite where it is not positive, or at a
    corner not above CORNER_DET_MIN h)."""

    elastic: float
    mismatch: float
    min_det: float


@dataclass
class KernelStats:
    """Work of the energy-and-gradient kernel on this rank (for the benchmark)."""

    calls: int = 0
    points: int = 0
    seconds: float = 0.0
    bytes: float = 0.0
    per_level: dict = field(default_factory=dict)


KERNEL_STATS = KernelStats()

# The Gauss points do not see a cell corner collapse, and the line search would stop a step
# short of det = 0 there; a corner kept at det ~ 1e-16 becomes det = 0 after prolongation (in
# 2D det D Phi is affine on a cell, so the finer level's corners repeat the coarser level's
# values).  So the barrier at the corners is CORNER_DET_MIN h: it halves with every
# refinement, and a prolongated deformation stays admissible on the finer level.
CORNER_DET_MIN = 1e-4

# The volume term of W is integrated by the mean of the Gauss rule and the corner
# (trapezoidal) rule: both are exact for the bilinear det of a 2D cell, and the corners make
# the energy itself repel a corner from det = 0 (det^-s), instead of leaving the line search
# to stop at the barrier above (measured: on the MPEG-7 device0 stars the descent pressed
# corners onto it from level 7 on, and every line search failed).
CORNER_SHARE = 0.5


class LevelProblem(HessianModels):
    """Fixed inputs (v_i, chi_i) on one level and the energy as a function of V and u_i.

    Collective on the level's communicator.
    """

    def __init__(self, level: Level, params, input_fields: list, mask_fields: list):
        self.level = level
        self.params = params
        self.n_shapes = len(input_fields)
        # V o Phi_i: the bilinear V, or its C1 reconstruction (kernels.smooth, 2D)
        self.c1 = params.composition == "c1"
        if self.c1 and level.dim != 2:
            raise UserError("-composition c1 is built for 2D inputs only; use q1 in 3D")
        self.eps = params.eps_factor * level.h
        self.material = (params.a1, params.a2, params.a3, params.p, params.q, params.r,
                         params.s)
        # at the Gauss points, the volume term's share of the Gauss rule
        self._gauss_material = (params.a1, params.a2, (1.0 - CORNER_SHARE) * params.a3,
                                params.p, params.q, params.r, params.s)
        self._corner_weight = CORNER_SHARE * params.a3 * level.h**level.dim / 2**level.dim
        self.weights = np.asarray(params.weights_for(self.n_shapes))
        # per shape only nodal fields (ghosted): v_i, chi_i and omega_i; the kernels
        # interpolate them at the points of each cell they take
        self.delta = 1.0 if params.homogeneous else params.delta
        self.v_nodes, self.chi_nodes, self.omega_nodes = [], [], []
        for v_i, chi_i in zip(input_fields, mask_fields):
            self.v_nodes.append(level.ghosted(v_i))
            cg = np.ones(level.num_ghost) if params.homogeneous else level.ghosted(chi_i)
            self.chi_nodes.append(cg)
            self.omega_nodes.append((1.0 - self.delta) * cg + self.delta)
        # the Ambrosio-Tortorelli energies (4.1) of the joint model (4.3), with their weight
        # 1/n: set by the joint segmentation step, 0 otherwise
        self.segmentation_energy = 0.0
        self.gathers = [BoxGather(level) for _ in range(self.n_shapes)]
        self._memo: list = [None] * self.n_shapes  # [u, V, terms, gradient or None]
        # per shape, the owned cells where its last folding evaluation folded
        self._folded = [np.zeros(0, dtype=np.int64) for _ in range(self.n_shapes)]
        self.folds = [0] * self.n_shapes  # and how many of its evaluations folded
        # per shape, a det floor above the barrier while a descent runs (0: none)
        self.det_floor = [0.0] * self.n_shapes
        self.evaluations = 0  # of one shape's energy (computed, not remembered)
        # L[V] = V^T (eps K + M / (4 eps)) V - (2 V - 1)^T M 1 / (4 eps): the length's
        # element matrix and M 1 are all it needs (no matrix, except the C1 v-system's)
        eps, (m, k), h, d = self.eps, reference_matrices(level.dim), level.h, level.dim
        self.length_element = m * h**d / (4 * eps) + eps * k * h**(d - 2)
        self.length_matrix = level.weighted_operator(1.0 / (4.0 * eps), eps) if self.c1 else None
        self._ones = level.da.createGlobalVec()
        self._ones.set(1.0)
        self._m1 = level.mass_times_one()

    def set_input(self, i: int, v_i: PETSc.Vec, chi_i: PETSc.Vec) -> None:
        """New input fields of shape i (the joint model's v_i-step): the nodal fields the
        kernels read are refreshed and the remembered evaluation of shape i is dropped.
        Collective."""
        lev = self.level
        self.v_nodes[i] = lev.ghosted(v_i)
        if not self.params.homogeneous:
            self.chi_nodes[i] = lev.ghosted(chi_i)
            self.omega_nodes[i] = (1.0 - self.delta) * self.chi_nodes[i] + self.delta
        self._forget(i)

    def _forget(self, i: int) -> None:
        """Drop the remembered evaluation of shape i (its vectors destroyed)."""
        memo, self._memo[i] = self._memo[i], None
        if memo is not None:
            for vec in (memo[0], memo[1], memo[3]):
                if vec is not None:
                    vec.destroy()

    def composed_values(self, i: int, u: PETSc.Vec, V: PETSc.Vec) -> np.ndarray:
        """V(Phi_i(x_q)) at the Gauss points of the owned cells (ncell, nq): the Q1 V,
        1 outside Omega, as the energy sees it.  Collective."""
        lev = self.level
        ug = lev.ghosted(u, dof=lev.dim)
        vbox, lo, shape = self._box_values(i, ug, V)
        if vbox.size == 0:  # every point of this rank outside Omega
            return np.ones((lev.num_cells, lev.wq.size))
        phi = (lev.x0[:, None, :] + lev.xq[None]
               + np.einsum("eck,qc->eqk", ug[lev.corner], lev.N))
        outside = np.any((phi < 0.0) | (phi > 1.0), axis=2)
        s = phi * (1.0 / lev.h)
        t = np.minimum(s.astype(np.int64), lev.n - 2)
        xi = s - t
        stride = np.cumprod([1] + [int(k) for k in shape[:-1]])
        base = ((t - lo) * stride).sum(axis=2)
        value = np.zeros(base.shape)
        for c in range(2**lev.dim):
            bits = [(c >> k) & 1 for k in range(lev.dim)]
            w = np.ones(base.shape)
            for k, b in enumerate(bits):
                w *= xi[..., k] if b else 1.0 - xi[..., k]
            offset = int(sum(b * stride[k] for k, b in enumerate(bits)))
            value += w * vbox[np.where(outside, 0, base + offset)]
        return np.where(outside, 1.0, value)

    @property
    def mismatch_factor(self) -> float:
        """gamma / n: weight of each F_i in (4.2)."""
        return self.params.gamma / self.n_shapes

    # -----------------------------------------------------------------------------------------

    def _bounds(self, ug: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The grid nodes V o Phi reads at the deformed points (hi < lo: none)."""
        lev = self.level
        if self.c1:
            return smooth.bounds_2d(ug, lev.corner, lev.x0, lev.xq, lev.N, lev.h, lev.n)
        return assembly.target_bounds(ug, lev.ghost_shape, lev.cell_start, lev.cell_shape,
                                      lev.cell_box()[0], lev.h, lev.n)

    def _box_values(self, i: int, ug: np.ndarray, V: PETSc.Vec):
        lo, hi = self._bounds(ug)
        lo, shape = self.gathers[i].box(lo, hi)
        return self.gathers[i].gather(V), lo, shape

    def shape_energy(self, i: int, u: PETSc.Vec, V: PETSc.Vec,
                     grad: PETSc.Vec | None = None) -> ShapeEnergy:
        """W_i, F_i and min det for displacement u; if grad is given, set it to
        d/du (lambda_i W_i + gamma/n F_i).  Collective.

        The last evaluation of each shape is remembered: the alternation asks again for the
        energy where the descent ended and for the gradient where the next one starts, at
        the same (u, V), and gets the same numbers without recomputing them."""
        memo = self._memo[i]
        barrier = self.barrier(i)
        # a remembered evaluation holds under another floor where its answer cannot change
        same_answer = memo is not None and (memo[4] == barrier or (
            memo[2].elastic < np.inf and memo[2].min_det > max(barrier, memo[4])))
        if (same_answer and (grad is None or memo[3] is not None)
                and memo[0].equal(u) and memo[1].equal(V)):
            if grad is not None:
                memo[3].copy(grad)
            return memo[2]
        terms = self._shape_energy(i, u, V, grad)
        self.evaluations += 1
        if memo is None:
            memo = self._memo[i] = [u.duplicate(), V.duplicate(), None, None, barrier]
        u.copy(memo[0])
        V.copy(memo[1])
        memo[2] = terms
        memo[4] = barrier
        if grad is not None:
            if memo[3] is None:
                memo[3] = grad.duplicate()
            grad.copy(memo[3])
        elif memo[3] is not None:
            memo[3].destroy()
            memo[3] = None
        return terms

    def _shape_energy(self, i: int, u: PETSc.Vec, V: PETSc.Vec,
                      grad: PETSc.Vec | None) -> ShapeEnergy:
        lev = self.level
        comm = lev.comm.tompi4py()
        ug = lev.ghosted(u, dof=lev.dim)
        want = grad is not None
        barrier = self.barrier(i)
        # Folds first: a corner at det <= barrier is infinite energy whatever the rest, and
        # most trial steps of the line searches fold (a quarter of the evaluations of two
        # kidneys at 33^3, most of those early on a 65^3 level).  A line search backs off
        # along one direction, so its next trial mostly folds where the last one did: the
        # cells that folded last are checked before anything else.
        seen = lowest_det_of(ug, lev.corner, lev.h, self._folded[i])
        lowest = self._reduce_folds(seen > barrier, seen)
        if lowest is not None:
            return self._fold(i, grad, lowest)
        t0 = time.perf_counter()
        gc = np.zeros((lev.num_ghost, lev.dim)) if want else np.zeros((1, lev.dim))
        wc, corner_det = corner_volume(ug, lev.corner, lev.h, self.omega_nodes[i],
                                       self._corner_weight, self.params.r, self.params.s,
                                       want, gc)
        seconds = time.perf_counter() - t0
        ok = wc < np.inf and corner_det > barrier
        lowest = self._reduce_folds(ok, corner_det)
        if lowest is not None:
            out = np.empty(16, dtype=np.int64)  # only where this rank's own cells fold
            count = 0 if ok else fold_cells(ug, lev.corner, lev.h, barrier, out)
            self._folded[i] = out[:count].copy()
            return self._fold(i, grad, lowest)
        vbox, lo, shape = self._box_values(i, ug, V)
        g = np.zeros((lev.num_ghost, lev.dim, 2)) if want else np.zeros((1, lev.dim, 2))
        t0 = time.perf_counter()
        # with the C1 composition the Q1 kernel gives the elastic part alone (mis = 0)
        w, f, mindet = assembly.shape_energy(
            ug, lev.corner, lev.x0, lev.xq, lev.wq, lev.N, lev.dN, self.v_nodes[i],
            self.chi_nodes[i], self.delta, 0.0 if self.c1 else 1.0, vbox, lo, shape, lev.dim,
            lev.h, lev.n, self._gauss_material, want, g)
        if self.c1:
            gm = np.zeros((lev.num_ghost, lev.dim)) if want else np.zeros((1, lev.dim))
            va, vb = self._point_v(i)
            f = smooth.mismatch_2d(ug, lev.corner, lev.x0, lev.xq, lev.wq, lev.N, va, vb,
                                   vbox, lo, shape, lev.h, lev.n, want, gm)
            if want:
                g[:, :, 1] += gm
        # the kernels' time (the folds' corner passes, not followed by the rest, left out)
        self._count(seconds + time.perf_counter() - t0, ug, g if want else None)
        w += wc
        if want:
            g[:, :, 0] += gc
        mindet = min(mindet, corner_det)
        w, f = comm.allreduce(np.array([w, f]), op=MPI.SUM)
        mindet = comm.allreduce(mindet, op=MPI.MIN)
        if want:
            combined = self.weights[i] * g[:, :, 0] + self.mismatch_factor / self.eps * g[:, :, 1]
            loc = lev.dav.getLocalVec()
            loc.setArray(combined.ravel())
            grad.set(0.0)
            lev.dav.localToGlobal(loc, grad, addv=PETSc.InsertMode.ADD_VALUES)
            lev.dav.restoreLocalVec(loc)
        return ShapeEnergy(float(w), float(f) / self.eps, float(mindet))

    def barrier(self, i: int) -> float:
        """The det at or below which a corner is a fold for shape i."""
        return max(CORNER_DET_MIN * self.level.h, self.det_floor[i])

    def _fold(self, i: int, grad: PETSc.Vec | None, lowest: float) -> ShapeEnergy:
        """The energy of shape i's fold: infinite, with a zero gradient."""
        self.folds[i] += 1
        if grad is not None:
            grad.set(0.0)
        return ShapeEnergy(np.inf, np.nan, lowest)

    def _reduce_folds(self, ok: bool, det: float) -> float | None:
        """The smallest det over the ranks if some rank folds (not ok), else None.  Collective."""
        both = np.array([det, float(ok)])
        self.level.comm.tompi4py().Allreduce(MPI.IN_PLACE, both, op=MPI.MIN)
        return None if both[1] else float(both[0])

    def _count(self, seconds: float, ug: np.ndarray, g) -> None:
        lev = self.level
        points = lev.num_cells * lev.wq.size
        stats = KERNEL_STATS
        stats.calls += 1
        stats.points += points
        stats.seconds += seconds
        # compulsory traffic: u, the nodal inputs (v_i, chi_i), corner table, gradient
        traffic = ug.nbytes + 2 * 8 * lev.num_ghost + lev.corner.nbytes + (
            g.nbytes if g is not None else 0)
        stats.bytes += traffic
        per = stats.per_level.setdefault(lev.level, [0, 0, 0.0])
        per[0] += 1
        per[1] += points
        per[2] += seconds

    def length(self, V: PETSc.Vec) -> float:
        """L[V] (without the factor mu).  Collective."""
        own = element_quadratic(self.level.ghosted(V), self.level.corner, self.length_element)
        quadratic = self.level.comm.tompi4py().allreduce(own, op=MPI.SUM)
        return float(quadratic + (self._m1.sum() - 2.0 * V.dot(self._m1)) / (4.0 * self.eps))

    def objective(self, i: int, terms: ShapeEnergy) -> float:
        """lambda_i W_i + gamma/n F_i; infinite for a fold even when lambda_i = 0."""
        if not np.isfinite(terms.elastic):
            return float(np.inf)
        return float(self.weights[i] * terms.elastic + self.mismatch_factor * terms.mismatch)

    def total(self, terms: list[ShapeEnergy], length: float) -> float:
        """The total energy (4.2) from its terms."""
        return float(sum(self.objective(i, t) for i, t in enumerate(terms))
                     + self.params.mu * length + self.segmentation_energy)

    # -----------------------------------------------------------------------------------------

    def create_vsystem(self, rows: bool = False) -> tuple:
        """:meth:`vsystem`'s operator, filled anew at each call, and right-hand side.  The
        operator is the level's scratch matrix, with the C1 composition one of stencil width
        2, or with ``rows`` (except C1) a ``grid.stencil.StencilOperator`` of double
        precision: the rows of the owned nodes, no matrix (set from the stencil by one
        scatter, where inserting the 3^d entries of each node into a matrix cost more than
        the kernels).  Collective."""
        if rows and not self.c1:
            return StencilOperator(self.level, dtype=float), self.level.da.createGlobalVec()
        if self.c1:
            wide = self.level.da.duplicate(stencil_width=2)
            A = wide.createMat()
            wide.destroy()
            A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
            return A, self.level.da.createGlobalVec()
        return self.level.scratch_matrix(), self.level.da.createGlobalVec()

    def vsystem(self, displacements: list, A: PETSc.Mat, b: PETSc.Vec) -> None:
        """Assemble the SPD system A V = b whose solution minimises E over V:

            A = sum_i gamma/(n eps) P_i^T D_i P_i + mu (eps K + M / (4 eps)),
            b = sum_i gamma/(n eps) P_i^T (w v_i^2) + mu / (4 eps) M 1,

        D_i = diag(w_q ((1 - v_i)^2 + v_i^2)), P_i the Q1 interpolation at Phi_i(x_q).
        Collective.
        """
        lev = self.level
        d = lev.dim
        matrix = isinstance(A, PETSc.Mat)
        if matrix:
            A.zeroEntries()  # mu (eps K + M / 4 eps): with C1 the length matrix, else below
        if self.c1:
            A.axpy(self.params.mu, self.length_matrix,
                   structure=PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
        b.set(0.0)
        scale = self.mismatch_factor / self.eps
        radius = 2 if self.c1 else 1
        # every shape's contribution into one stencil over the box that holds all their
        # targets, inserted once: the insertion (MatSetValues of 3^d entries per node) cost
        # more than the kernels when it was done shape by shape
        ghosted = [lev.ghosted(u, dof=d) for u in displacements]
        bounds = [self._bounds(ug) for ug in ghosted]
        touched = [i for i, (lo, hi) in enumerate(bounds) if not np.any(hi < lo)]
        # ... and, except with C1, over the owned cells' box, where the length term goes
        boxes = [bounds[i] for i in touched] + ([] if self.c1 else [lev.cell_bounds()])
        if boxes:
            lo = np.min([first for first, _ in boxes], axis=0)
            shape = np.max([last for _, last in boxes], axis=0) - lo + 1
            stencil = np.zeros((int(np.prod(shape)), (2 * radius + 1)**d))
            rhs = np.zeros(int(np.prod(shape)))
            if not self.c1:
                lev.add_element_stencil(self.params.mu * self.length_element, lo, shape, stencil)
            for i in touched:
                ug = ghosted[i]
                if self.c1:
                    va, vb = self._point_v(i)
                    smooth.system_2d(ug, lev.corner, lev.x0, lev.xq, lev.wq, lev.N, va, vb,
                                     lo, shape, lev.h, lev.n, scale, stencil, rhs)
                else:
                    assembly.mismatch_system(ug, lev.corner, lev.x0, lev.xq, lev.wq, lev.N,
                                             self.v_nodes[i], lo, shape, d, lev.h, lev.n,
                                             scale, stencil, rhs)
            del ghosted
            index = lev.box_index(lo, shape).ravel()  # the box's nodes, once
            if matrix:
                lev.add_stencil(A, lo, shape, stencil, radius=radius)
                del stencil
            else:  # the box's stencil freed before the rows are laid out
                owned = A.box_rows(index, stencil)
                del stencil
                A.set_node_rows(owned)
                del owned
            b.setValues(index.astype(PETSc.IntType), rhs, addv=PETSc.InsertMode.ADD_VALUES)
        if matrix:
            A.assemble()
        b.assemble()
        b.axpy(self.params.mu / (4.0 * self.eps), self._m1)

    def destroy(self) -> None:
        for g in self.gathers:
            g.destroy()
        for i in range(self.n_shapes):
            self._forget(i)
        for obj in (self.length_matrix, self._ones, self._m1):
            if obj is not None:
                obj.destroy()
