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
from ..errors import check_interrupt
from ..output import checkpoint
from ..output import fields as output
from .deformation import DeformationSolver, initial_hessian, unfold
from ..model.energy import LevelProblem
from ..grid.level import Level, create_hierarchy
from ..model.diagnostics import level_fields
from ..model.phasefields import (destroy_all, distribute_distances, input_fields,
                                 release_rasters)
from ..profiling import event
from .riesz import RieszMap
from .phasefield import PhaseFieldSolver
from .alignment import initial_displacements
from .joint import JointSegmentation
from .reduced import ReducedDescent
from .segmentation import segmented_fields
from .progress import gradient_shares, time_left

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
    gradient_norm: float = math.nan  # sqrt(g^T R^-1 g) of dE/du at V = V*(u)

    def line(self) -> str:
        fmt = lambda xs, f="{:.3g}": ",".join(f.format(x) for x in xs)  # noqa: E731
        return (f"L{self.level} it {self.iteration:3d}  E {self.energy:.6e}  "
                f"W {fmt(self.elastic)}  F {fmt(self.mismatch)}  L {self.length:.4g}  "
                f"| v {self.v_iterations} evals {sum(self.tao_evaluations)} "
                f"step {fmt(self.steps, '{:.2g}')} | det {fmt(self.min_det, '{:.3f}')} "
                f"| |g| {self.gradient_norm:.2e} change {self.change:.1e}  "
                f"{self.seconds:.2f} s")


@dataclass
class LevelSummary:
    level: int
    nodes: int
    alternations: int
    seconds: float
    converged: bool
    final_energy: float
    min_det: list = field(default_factory=list)
    reason: str = ""
    evaluations: int = 0
    v_iterations: int = 0
    gradient_norms: list = field(default_factory=list)
    # sqrt(g_i^T R^-1 g_i) of each input at the last alternation (|g| = the root of their
    # sum of squares)
    gradient_norm_by_shape: list = field(default_factory=list)


def _saved(level: int | None, mid: dict | None = None) -> str:
    """What a checkpoint holds, for the interrupt line."""
    if mid is not None:
        return f"level {mid['level']} up to alternation {mid['iteration']}"
    return f"levels up to {level}"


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
        params.resolve_level(self.dim)  # the levels by dimension, where not given
        self.history: list[Alternation] = []
        self.levels_done: list[LevelSummary] = []
        self.result: dict = {}
        self.series: output.TimeSeries | None = None
        self.levels: list[Level] = []
        self.resume: dict | None = None  # a checkpoint to continue from (-restart)
        self.fingerprint = checkpoint.fingerprint(params, shapes)
        self.saved: str | None = None  # what the newest checkpoint holds, for the user

    def run(self, write: bool = True) -> dict:
        prm = self.params
        levels = create_hierarchy(self.comm, self.dim, prm.coarse_level, prm.level)
        self.levels = levels
        distribute_distances(self.shapes, levels, self.comm)
        V_prev = None
        u_prev: list = []
        t_start = time.perf_counter()
        if write and prm.monitor_output > 0:
            self.series = output.TimeSeries(prm.outdir, self.comm.tompi4py())
        first = 0
        mid = None
        if self.resume is not None:  # continue from the checkpoint
            self.levels_done = [LevelSummary(**lv) for lv in self.resume["levels"]]
            self.history = [Alternation(**h) for h in self.resume["history"]]
            mid = self.resume.get("mid")
            numbers = [lv.level for lv in levels]
            if mid is not None:  # within a level: its fields at the checkpoint's alternation
                first = numbers.index(mid["level"])
                V_prev, u_prev = checkpoint.load_fields(checkpoint.mid_path(prm.outdir),
                                                        levels[first], len(self.shapes))
                log.info(f"restart: level {mid['level']} from alternation {mid['iteration']}"
                         f" (the checkpoint in {prm.outdir})")
                self.saved = _saved(None, mid)
            else:
                done = self.resume["level"]
                first = numbers.index(done) + 1
                V, us = checkpoint.load_fields(checkpoint.level_path(prm.outdir, done),
                                               levels[first - 1], len(self.shapes))
                if first == len(levels):
                    self.result = {"V": V, "displacements": us, "level": levels[-1]}
                else:
                    V_prev, u_prev = self._prolongate(levels[first - 1], levels[first], V, us)
                log.info(f"restart: levels {levels[0].level}..{done} from the checkpoint in "
                         f"{prm.outdir}")
                self.saved = _saved(done)
        try:
            for k, level in enumerate(levels):
                if k < first:
                    continue
                V, us, inputs, masks, summary = self._run_level(
                    level, V_prev, u_prev, mid if k == first else None, write)
                release_rasters(self.shapes)  # the rigid start of the first level read them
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
                if write:
                    self._checkpoint()
                    check_interrupt(self.comm.tompi4py())
                if finest:
                    self.result = {"V": V, "displacements": us, "level": level}
                    break
                event("prolongation").begin()
                V_prev, u_prev = self._prolongate(level, levels[k + 1], V, us)
                event("prolongation").end()
        finally:
            self.seconds = time.perf_counter() - t_start
        return self.summary()

    def _checkpoint(self, mid: dict | None = None) -> None:
        """checkpoint.json: the finished levels and, within a level, ``mid``.  Collective."""
        state = {"fingerprint": self.fingerprint,
                 "level": self.levels_done[-1].level if self.levels_done else None,
                 "levels": [asdict(lv) for lv in self.levels_done],
                 "history": [asdict(h) for h in self.history]}
        if mid is not None:
            state["mid"] = mid
        checkpoint.write(self.params.outdir, state, self.comm.tompi4py())
        self.saved = _saved(state["level"], mid)
        stale = checkpoint.mid_path(self.params.outdir)
        if mid is None and self.comm.rank == 0 and os.path.exists(stale):
            os.remove(stale)  # the level's own file supersedes it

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

    def _run_level(self, level: Level, V: PETSc.Vec | None, us: list,
                   mid: dict | None = None, write: bool = False):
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
            if prm.align in ("rigid", "similarity"):
                us = initial_displacements(level, self.shapes, prm.align, self.comm)
            else:
                us = [level.dav.createGlobalVec() for _ in self.shapes]
                for u in us:
                    u.set(0.0)
        vsolver = PhaseFieldSolver(problem, prm.average_boundary)
        riesz = RieszMap(level, prm.sigma)
        if prm.descent == "reduced":
            try:
                summary = self._descend_level(level, problem, vsolver, riesz, V, us,
                                              inputs, masks, t_level)
            finally:
                riesz.destroy()
                vsolver.destroy()
                problem.destroy()
            return V, us, inputs, masks, summary
        h0 = prm.h0_for(level.dim)
        descent = DeformationSolver(problem, riesz, prm.descent_steps, prm.descent, h0,
                                    prm.h0_scale, prm.h0_renew_for(level.dim),
                                    prm.det_floor_for(h0, level.dim),
                                    prm.blend_for(level.dim))
        joint = None
        if prm.joint:
            joint = JointSegmentation(problem, self.shapes, inputs, masks, prm, eps)
        nodes = level.n**level.dim
        V_old = V.duplicate()
        u_old = [u.duplicate() for u in us]
        converged, reason = False, "DIVERGED_MAXITS"
        quiet = 0  # consecutive alternations with a change below the threshold
        it = start = 0
        min_det: list = []
        energy = previous = math.nan
        norms: list = []
        evaluations = v_total = 0
        seconds: list = []
        every = prm.checkpoint_every if prm.descent != "sd" else 0
        if mid is not None:  # continue where the checkpoint was taken
            start, quiet, previous = mid["iteration"], mid["quiet"], mid["previous"]
            norms, v_total = list(mid["norms"]), mid["v_iterations"]
            problem.evaluations = mid["problem_evaluations"]
            descent.set_state(mid["descent"])
            t_level -= mid["seconds"]
        try:
            if mid is None:
                unfold(problem, us, V)
            if joint is not None and mid is not None:
                joint.resume(lambda targets: checkpoint.load_named(
                    checkpoint.mid_path(prm.outdir), level, targets))
            elif joint is not None:
                joint.start()
            for it in range(start + 1, prm.max_it + 1):
                t0 = time.perf_counter()
                V.copy(V_old)
                for u, uo in zip(us, u_old):
                    u.copy(uo)
                event("v-step").begin()
                v_its = vsolver.solve(us, V)
                event("v-step").end()
                v_total += v_its
                length = problem.length(V)
                # the stopping test's measure: dE/du at V = V*(u), in the H1 dual norm
                gnorm = descent.gradient_norm(us, V)
                norms.append(gnorm)
                # relative to the largest value on the level: the derivative grows from
                # the (symmetric) start before the descent brings it down
                g_ref = max(norms)
                reports, after_v = [], []
                segmentation_before = problem.segmentation_energy
                event("phi-step").begin()
                for i, u in enumerate(us):
                    report = descent.descend(i, u, V)
                    reports.append(report)
                    after_v.append(descent.first_value)
                event("phi-step").end()
                if joint is not None:
                    event("joint-step").begin()
                    joint.step(us, V)
                    event("joint-step").end()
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
                evaluations = problem.evaluations
                record = Alternation(
                    level=level.level, iteration=it, energy=energy,
                    energy_after_v=float(sum(after_v) + prm.mu * length
                                         + segmentation_before),
                    elastic=[t.elastic for t in terms], mismatch=[t.mismatch for t in terms],
                    length=length, v_iterations=v_its,
                    tao_iterations=[r.iterations for r in reports],
                    tao_evaluations=[r.evaluations for r in reports],
                    steps=[r.step for r in reports], min_det=min_det, change=change,
                    seconds=time.perf_counter() - t0, gradient_norm=gnorm)
                self.history.append(record)
                seconds.append(record.seconds)
                log.info(record.line() + time_left(norms, prm.gtol, seconds, prm.max_it - it))
                check_interrupt(self.comm.tompi4py())
                if self.series is not None and it % prm.monitor_output == 0:
                    fields = level_fields(level, V, inputs, masks, us, prm)
                    self.series.add(fields, prm, self._frame_attrs())
                    fields.destroy()
                decrease = ((previous - energy) / abs(previous) if math.isfinite(previous)
                            else math.inf)
                previous = energy
                if prm.stop == "change":
                    quiet = quiet + 1 if change < prm.threshold else 0
                    if quiet >= 2:  # twice in a row: one slow alternation is not convergence
                        converged, reason = True, "CONVERGED_CHANGE"
                        break
                elif gnorm <= prm.gtol * g_ref and decrease <= prm.ftol:
                    converged, reason = True, "CONVERGED_GRADIENT"
                    break
                if (change == 0.0 or all(r.iterations == 0 for r in reports)) \
                        and not decrease > 0:
                    reason = "DIVERGED_STALLED"  # no shape moved and the energy did not fall
                    break
                if every and it % every == 0 and it < prm.max_it:
                    # the histories restart here in every run: the checkpoint is the state
                    descent.restart_histories()
                    if write:
                        checkpoint.write_fields(checkpoint.mid_path(prm.outdir), level, V, us,
                                                joint.fields() if joint else None)
                        self._checkpoint({
                            "level": level.level, "iteration": it, "quiet": quiet,
                            "previous": previous, "norms": norms, "v_iterations": v_total,
                            "problem_evaluations": problem.evaluations,
                            "descent": descent.state(),
                            "seconds": time.perf_counter() - t_level})
        finally:
            V_old.destroy()
            destroy_all(u_old)
            if joint is not None:
                joint.destroy()
            descent.destroy()
            riesz.destroy()
            vsolver.destroy()
            problem.destroy()
        summary = LevelSummary(level=level.level, nodes=level.n, alternations=it,
                               seconds=time.perf_counter() - t_level, converged=converged,
                               final_energy=energy, min_det=min_det, reason=reason,
                               evaluations=evaluations, v_iterations=v_total,
                               gradient_norms=norms,
                               gradient_norm_by_shape=list(descent.shape_gradient_norms))
        self._report(summary, "alternations")
        return V, us, inputs, masks, summary

    def _report(self, summary: LevelSummary, unit: str) -> None:
        norms = summary.gradient_norms
        ratio = norms[-1] / max(norms) if norms and max(norms) > 0 else 0.0
        state = "converged" if summary.converged else "NOT converged"
        log.info(f"level {summary.level} ({summary.nodes}^{self.dim}): {summary.alternations} "
                 f"{unit}, {summary.evaluations} evaluations, {summary.seconds:.1f} s, "
                 f"{state} ({summary.reason}), |g|/max|g| {ratio:.1e}")
        shares = gradient_shares(summary.gradient_norm_by_shape,
                                 [os.path.basename(s.name) for s in self.shapes])
        if not summary.converged and shares:
            log.info(f"level {summary.level}: |g|^2 by input: {shares}")

    def _descend_level(self, level: Level, problem: LevelProblem, vsolver, riesz, V, us,
                       inputs, masks, t_level: float) -> LevelSummary:
        """The level by one descent of the reduced energy (:mod:`.reduced`)."""
        prm = self.params
        clock = [time.perf_counter()]
        counts = [0, 0]  # evaluations, v iterations at the previous record

        def monitor(it) -> None:
            elastic, mismatch, dets = ([t.elastic for t in it.terms],
                                       [t.mismatch for t in it.terms],
                                       [t.min_det for t in it.terms])
            now = time.perf_counter()
            record = Alternation(
                level=level.level, iteration=it.iteration, energy=it.energy,
                energy_after_v=it.energy, elastic=elastic, mismatch=mismatch,
                length=it.length, v_iterations=it.v_iterations - counts[1],
                tao_iterations=[1 if it.iteration else 0] * len(us),
                tao_evaluations=[it.evaluations - counts[0]] * len(us),
                steps=[it.step] * len(us), min_det=dets, change=math.nan,
                seconds=now - clock[0], gradient_norm=it.gradient_norm)
            clock[0] = now
            counts[:] = [it.evaluations, it.v_iterations]
            self.history.append(record)
            log.info(record.line())
            if (self.series is not None and it.iteration
                    and it.iteration % prm.monitor_output == 0):
                fields = level_fields(level, V, inputs, masks, us, prm)
                self.series.add(fields, prm, self._frame_attrs())
                fields.destroy()

        h0 = None
        if prm.h0_for(level.dim) != "metric":
            h0 = [initial_hessian(problem, i, prm.sigma, prm.h0_for(level.dim), prm.h0_scale)
                  for i in range(problem.n_shapes)]
        descent = ReducedDescent(problem, riesz, vsolver, max_it=prm.max_it, gtol=prm.gtol,
                                 ftol=prm.ftol, monitor=monitor, h0=h0)
        try:
            unfold(problem, us, V)
            outcome = descent.run(us, V)
        finally:
            descent.destroy()
            for h in h0 or []:
                h.destroy()
        last = outcome.history[-1]
        summary = LevelSummary(
            level=level.level, nodes=level.n, alternations=outcome.iterations,
            seconds=time.perf_counter() - t_level, converged=outcome.converged,
            final_energy=last.energy, min_det=[t.min_det for t in last.terms],
            reason=outcome.reason, evaluations=problem.evaluations,
            v_iterations=last.v_iterations,
            gradient_norms=[h.gradient_norm for h in outcome.history])
        self._report(summary, "iterations")
        return summary

    def summary(self) -> dict:
        return {
            "case": self.params.case,
            "dimension": self.dim,
            "shapes": [s.source or s.name for s in self.shapes],
            "ranks": self.comm.getSize(),
            "petsc_version": compat.version_string(),
            "seconds": getattr(self, "seconds", math.nan),
            "converged": bool(self.levels_done) and all(s.converged for s in self.levels_done),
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
