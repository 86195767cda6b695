"""The command-line run: options -> shapes -> multilevel averaging -> output.

User mistakes (:class:`UserError`) are found on every rank before any collective work, or
agreed on collectively, and end the run with one line on stderr and exit status 2.  A solver
failure ends with exit status 3.  Anything else is a bug: its traceback is printed and MPI is
aborted so that no rank waits forever.
"""

from __future__ import annotations

import logging
import sys
import time
import traceback

from petsc4py import PETSc

from .errors import ConvergenceError, UserError
from .logs import configure_logging

log = logging.getLogger("petscavg")


def agree(comm, error: Exception | None) -> None:
    """Collective: if any rank failed, raise the first failure's error on every rank."""
    message = f"{error}" if error is not None else ""
    kind = type(error).__name__ if error is not None else ""
    failures = comm.allgather((kind, message))
    for kind, message in failures:
        if kind:
            if kind == "UserError":
                raise UserError(message)
            raise RuntimeError(message)


def load_shapes(params, comm) -> list:
    """The input shapes, as MaskShape objects, checked collectively.  Collective."""
    from .inputs.shapes import GENERATORS, generated_shape

    shapes, error = [], None
    try:
        specs = params.shape_list()
        resolution = params.resolution or 2**params.level + 1
        generated = [s for s in specs if s.partition(":")[0] in GENERATORS]
        files = [s for s in specs if s.partition(":")[0] not in GENERATORS]
        if generated and files:
            raise UserError("mix of generated shapes and files: give one kind")
        if generated:
            shapes = [generated_shape(s, resolution) for s in specs]
        else:
            from .inputs.paths import expand_inputs
            from .inputs.readers import read_shapes

            shapes = read_shapes(
                expand_inputs(files), resolution=resolution, margin=params.margin,
                align=params.align, label=params.label, components=params.components,
                threshold=None if params.grey_threshold == -1.0 else params.grey_threshold,
                grey=bool(params.grey))
        dims = {s.dim for s in shapes}
        if len(dims) > 1:
            raise UserError("inputs mix 2D and 3D shapes")
        if len(shapes) < 1:
            raise UserError("no input shapes")
        params.weights_for(len(shapes))
        if shapes[0].dim == 3 and params.level > 9:
            raise UserError(f"-level {params.level}: 3D grids finer than 513^3 exceed "
                            "PETSc's 32-bit indices")
    except UserError as exc:
        error = exc
    except Exception as exc:  # an unreadable file may fail in a library: still one line
        error = UserError(f"reading the inputs failed: {exc}")
    agree(comm, error)
    return shapes


def performance(mpi, params) -> dict:
    """Peak memory per rank, kernel throughput and (with -bench) the triad bandwidth."""
    from .output.performance import peak_memory_mb, triad_bandwidth
    from .model.energy import KERNEL_STATS as k

    perf = {
        "peak_memory_mb_per_rank": mpi.allgather(peak_memory_mb()),
        "kernel_calls_per_rank": mpi.allgather(k.calls),
        "kernel_points_per_rank": mpi.allgather(k.points),
        "kernel_seconds_per_rank": mpi.allgather(k.seconds),
        "kernel_ns_per_point": 1e9 * k.seconds / max(k.points, 1),
        "kernel_gb_per_s": k.bytes / max(k.seconds, 1e-30) / 1e9,
        "kernel_per_level": {str(lv): {"calls": c, "points": p, "ns_per_point": 1e9 * s / max(p, 1)}
                             for lv, (c, p, s) in k.per_level.items()},
    }
    if params.bench:
        perf["triad_gb_per_s_per_rank"] = mpi.allgather(triad_bandwidth())
    return perf


def run(files: list[str], want_help: bool) -> int:
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    configure_logging(mpi.rank)
    from .options import read_parameters, usage

    if want_help:
        if mpi.rank == 0:
            print(usage())
            print("\nPETSc options of the solvers (with their current values):", flush=True)
        from .solvers.help import print_solver_help

        print_solver_help(comm)
        return 0
    t0 = time.perf_counter()
    averager = None
    try:
        params = read_parameters(files)
        params.validate()
        shapes = load_shapes(params, mpi)
        from .solvers.multilevel import Averager
        from .output import fields as output
        import os

        log.info(f"petscavg: {len(shapes)} shapes ({shapes[0].dim}D), levels "
                 f"{params.coarse_level}..{params.level} ({2**params.level + 1}^"
                 f"{shapes[0].dim}), {mpi.size} ranks, output {params.outdir}")
        averager = Averager(params, shapes, comm)
        summary = averager.run(write=True)
        unconverged = [f"{lv['level']} ({lv['reason']})" for lv in summary["levels"]
                       if not lv["converged"]]
        if unconverged and mpi.rank == 0:
            log.warning("petscavg: warning: not converged on level " + ", ".join(unconverged)
                        + f" (stopping test -stop {params.stop}); see summary.json")
        summary["performance"] = performance(mpi, params)
        summary["complete"] = False  # until the pictures and surfaces are written too
        path = os.path.join(params.outdir, "summary.json")
        output.write_summary(path, summary, mpi)
        from .post.postprocess import postprocess

        postprocess(params.outdir, mpi, figures=params.figures)
        summary["complete"] = True
        output.write_summary(path, summary, mpi)
        log.info(f"done in {time.perf_counter() - t0:.1f} s: {params.outdir}")
        return 0
    except UserError as exc:
        sys.stderr.write(f"petscavg: error: {exc}\n")
        sys.stderr.flush()
        return 2
    except ConvergenceError as exc:
        sys.stderr.write(f"petscavg: solver failure: {exc}\n")
        sys.stderr.flush()
        return 3
    except Exception:
        traceback.print_exc()
        sys.stderr.flush()
        mpi.Abort(1)
        return 1
    finally:
        if averager is not None:
            averager.destroy()
