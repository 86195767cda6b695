"""The multilevel alternating minimisation of section 7.

    Phi_i = id on level l0
    for l = l0 .. L:
        rebuild v_i, chi_i with eps = C h_l
        repeat: V = argmin E (KSP);  K descent steps for each Phi_i (TAO)
        until the change of (V, Phi_i) is below the threshold or max_it alternations
        prolongate V and u_i = Phi_i - x to level l + 1 (DMDA interpolation)
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from petsc4py import PETSc

from .. import compat
from ..output import fields as output
from .deformation import DeformationSolver
from ..model.energy import LevelProblem
from ..grid.level import Level, create_hierarchy
from ..model.diagnostics import level_fields
from ..model.phasefields import destroy_all, input_fields
from ..profiling import event
from .riesz import RieszMap
from .phasefield import PhaseFieldSolver
from .segmentation import segmented_fields

log = logging.getLogger(__name__)



@dataclass
class Alternation:
    """One alternation (v-step + deformation steps), as reported and stored in summary.json."""

    level: int
    iteration: int
    energy: float
    energy_after_v: float
    elastic: list
    mismatch: list
    length: float
    v_iterations: int
    tao_iterations: list
    tao_evaluations: list
    steps: list
    min_det: list
    change: float
    seconds: float

    def line(self) -> str:
        fmt = lambda xs, f="{:.3g}": ",".join(f.format(x) for x in xs)  # noqa: E731
        return (f"L{self.level} it {self.iteration:3d}  E {self.energy:.6e}  "
                f"W {fmt(self.elastic)}  F {fmt(self.mismatch)}  L {self.length:.4g}  "
                f"| v {self.v_iterations} tao {fmt(self.tao_iterations, '{}')} "
                f"step {fmt(self.steps, '{:.2g}')} | det {fmt(self.min_det, '{:.3f}')} "
                f"| change {self.change:.2e}  {self.seconds:.2f} s")


@dataclass
class LevelSummary:
    level: int
    nodes: int
    alternations: int
    seconds: float
    converged: bool
    final_energy: float
    min_det: list = field(default_factory=list)


def _rms(vec: PETSc.Vec, nodes: int) -> float:
    """Root mean square over nodes: a discrete L2(Omega) norm, independent of resolution."""
    return vec.norm() / math.sqrt(nodes)


class Averager:
    """Runs the whole multilevel scheme for given shapes and parameters.  Collective."""

    def __init__(self, params, shapes: list, comm=PETSc.COMM_WORLD):
        self.params = params
        self.shapes = shapes
        self.comm = comm
        self.dim = shapes[0].dim
        self.history: list[Alternation] = []
        self.levels_done: list[LevelSummary] = []
        self.result: dict = {}
        self.series: output.TimeSeries | None = None
        self.levels: list[Level] = []

    def run(self, write: bool = True) -> dict:
        prm = self.params
        levels = create_hierarchy(self.comm, self.dim, prm.coarse_level, prm.level)
        self.levels = levels
        V_prev = None
        u_prev: list = []
        t_start = time.perf_counter()
        if write and prm.monitor_output > 0:
            self.series = output.TimeSeries(prm.outdir, self.comm.tompi4py())
        try:
            for k, level in enumerate(levels):
                V, us, inputs, masks, summary = self._run_level(level, V_prev, u_prev)
                self.levels_done.append(summary)
                finest = k == len(levels) - 1
                if write:
                    if self.comm.rank == 0:
                        os.makedirs(prm.outdir, exist_ok=True)
                    self.comm.tompi4py().Barrier()
                    stems = [os.path.join(prm.outdir, f"average_level{level.level}")]
                    if finest:
                        stems.append(os.path.join(prm.outdir, "average"))
                    event("output").begin()
                    fields = level_fields(level, V, inputs, masks, us, prm)
                    for stem in stems:
                        output.write_level(stem, fields, prm, self._frame_attrs())
                    fields.destroy()
                    event("output").end()
                destroy_all(inputs + masks)
                if finest:
                    self.result = {"V": V, "displacements": us, "level": level}
                    break
                event("prolongation").begin()
                V_prev, u_prev = self._prolongate(level, levels[k + 1], V, us)
                event("prolongation").end()
        finally:
            self.seconds = time.perf_counter() - t_start
        return self.summary()

    def _frame_attrs(self) -> dict:
        attrs = {}
        for i, s in enumerate(self.shapes):
            attrs[f"source_{i}"] = s.source or s.name
            attrs[f"frame_matrix_{i}"] = s.frame.matrix
            attrs[f"frame_offset_{i}"] = s.frame.offset
            attrs[f"frame_units_{i}"] = s.frame.units
            if s.input_shape is not None:
                attrs[f"input_shape_{i}"] = np.asarray(s.input_shape)
                attrs[f"input_affine_{i}"] = np.asarray(s.input_affine)
        return attrs

    def _prolongate(self, coarse: Level, fine: Level, V: PETSc.Vec, us: list):
        interp, _ = coarse.da.createInterpolation(fine.da)
        Vf = fine.da.createGlobalVec()
        interp.mult(V, Vf)
        interp.destroy()
        interpv, _ = coarse.dav.createInterpolation(fine.dav)
        ufs = []
        for u in us:
            uf = fine.dav.createGlobalVec()
            interpv.mult(u, uf)
            ufs.append(uf)
            u.destroy()
        interpv.destroy()
        V.destroy()
        return Vf, ufs

    def _run_level(self, level: Level, V: PETSc.Vec | None, us: list):
        prm = self.params
        t_level = time.perf_counter()
        eps = prm.eps_factor * level.h
        event("inputs").begin()
        inputs, masks = input_fields(level, self.shapes, eps, self._segment)
        problem = LevelProblem(level, prm, inputs, masks)
        event("inputs").end()
        if V is None:
            V = level.da.createGlobalVec()
            V.set(1.0)
            us = [level.dav.createGlobalVec() for _ in self.shapes]
            for u in us:
                u.set(0.0)
        vsolver = PhaseFieldSolver(problem)
        riesz = RieszMap(level, prm.sigma)
        descent = DeformationSolver(problem, riesz, prm.descent_steps, prm.descent)
        nodes = level.n**level.dim
        V_old = V.duplicate()
        u_old = [u.duplicate() for u in us]
        converged = False
        quiet = 0  # consecutive alternations with a change below the threshold
        it = 0
        min_det: list = []
        energy = math.nan
        try:
            for it in range(1, prm.max_it + 1):
                t0 = time.perf_counter()
                V.copy(V_old)
                for u, uo in zip(us, u_old):
                    u.copy(uo)
                event("v-step").begin()
                v_its = vsolver.solve(us, V)
                event("v-step").end()
                length = problem.length(V)
                reports, after_v = [], []
                event("phi-step").begin()
                for i, u in enumerate(us):
                    report = descent.descend(i, u, V)
                    reports.append(report)
                    after_v.append(descent.first_value)
                event("phi-step").end()
                event("energy").begin()
                terms = [problem.shape_energy(i, u, V) for i, u in enumerate(us)]
                event("energy").end()
                energy = problem.total(terms, length)
                V_old.aypx(-1.0, V)
                change = _rms(V_old, nodes)
                for u, uo in zip(us, u_old):
                    uo.aypx(-1.0, u)
                    change += _rms(uo, nodes)
                min_det = [t.min_det for t in terms]
                record = Alternation(
                    level=level.level, iteration=it, energy=energy,
                    energy_after_v=float(sum(after_v) + prm.mu * length),
                    elastic=[t.elastic for t in terms], mismatch=[t.mismatch for t in terms],
                    length=length, v_iterations=v_its,
                    tao_iterations=[r.iterations for r in reports],
                    tao_evaluations=[r.evaluations for r in reports],
                    steps=[r.step for r in reports], min_det=min_det, change=change,
                    seconds=time.perf_counter() - t0)
                self.history.append(record)
                log.info(record.line())
                if self.series is not None and it % prm.monitor_output == 0:
                    fields = level_fields(level, V, inputs, masks, us, prm)
                    self.series.add(fields, prm, self._frame_attrs())
                    fields.destroy()
                quiet = quiet + 1 if change < prm.threshold else 0
                if quiet >= 2:  # twice in a row: a single slow alternation is not convergence
                    converged = True
                    break
        finally:
            V_old.destroy()
            destroy_all(u_old)
            descent.destroy()
            riesz.destroy()
            vsolver.destroy()
            problem.destroy()
        summary = LevelSummary(level=level.level, nodes=level.n, alternations=it,
                               seconds=time.perf_counter() - t_level, converged=converged,
                               final_energy=energy, min_det=min_det)
        log.info(f"level {level.level} ({level.n}^{level.dim}): {it} alternations, "
                 f"{summary.seconds:.1f} s, {'converged' if converged else 'not converged'}")
        return V, us, inputs, masks, summary

    def summary(self) -> dict:
        return {
            "case": self.params.case,
            "dimension": self.dim,
            "shapes": [s.source or s.name for s in self.shapes],
            "ranks": self.comm.getSize(),
            "petsc_version": compat.version_string(),
            "seconds": getattr(self, "seconds", math.nan),
            "levels": [asdict(s) for s in self.levels_done],
            "history": [asdict(h) for h in self.history],
            "parameters": self.params.as_dict(),
        }

    def _segment(self, level: Level, shape, eps: float):
        """Input phase fields of a grey input: its segmentation on the level."""
        return segmented_fields(level, shape, eps, self.params.segmentation())

    def destroy(self) -> None:
        """Destroy the result and the grid hierarchy.  Collective."""
        if self.result:
            self.result["V"].destroy()
            destroy_all(self.result["displacements"])
            self.result = {}
        for level in self.levels:
            level.destroy()
        self.levels = []
