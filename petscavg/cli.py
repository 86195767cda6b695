"""The command-line run: options -> output folder -> shapes -> multilevel averaging -> output.

Before any work every option is checked (:func:`check_options`), the memory the run needs is
estimated and compared with what the machine has available (:func:`check_memory`), and the
output folder is created, tested for writing on every rank and emptied of an earlier run's
files (:func:`prepare_outdir`; refused without ``-overwrite``).

User mistakes (:class:`UserError`) are found on every rank before any collective work, or
agreed on collectively, and end the run with one line on stderr (printed by rank 0) and exit
status 2 on every rank.  A solver failure ends with exit status 3.  Anything else is a bug: its
traceback is printed and MPI is aborted so that no rank waits forever.
"""

from __future__ import annotations

import ctypes
import logging
import os
import re
import sys
import time
import traceback

from petsc4py import PETSc

from .compat import never_used
from .errors import ConvergenceError, Interrupted, UserError, catch_signals, check_interrupt
from .logs import ALWAYS, configure_logging, log_to_file, set_quiet, to_file_only

log = logging.getLogger("petscavg")


def agree(comm, error: Exception | None) -> None:
    """Collective: if any rank failed, raise the first failure's error on every rank (a
    UserError stays one)."""
    message = f"{error}" if error is not None else ""
    kind = type(error).__name__ if error is not None else ""
    failures = comm.allgather((kind, message))
    for kind, message in failures:
        if kind:
            if kind == "UserError":
                raise UserError(message)
            raise RuntimeError(message)


def collectively(mpi, step, *args):
    """``step(*args)`` on every rank, its failure (a UserError or a bug) agreed on.
    Collective."""
    result, error = None, None
    try:
        result = step(*args)
    except UserError as exc:
        error = exc
    except Exception as exc:  # noqa: BLE001 - a bug: shown here, re-raised on every rank
        traceback.print_exc()
        error = exc
    agree(mpi, error)
    return result


def load_shapes(params, comm) -> list:
    """The input shapes, as MaskShape objects, checked collectively: read on rank 0, the
    others get their summaries (no rasters; the solver sends each rank its part of the
    distances).  Collective."""
    shapes = _read_on_root(params, comm)
    summaries = comm.bcast([s.summary() for s in shapes] if comm.rank == 0 else None, root=0)
    return shapes if comm.rank == 0 else summaries


def _read_on_root(params, comm) -> list:
    """The shapes on rank 0 ([] elsewhere), their errors agreed on.  Collective."""
    from .inputs.shapes import GENERATORS, generated_shape
    from .options import DEFAULT_LEVEL

    shapes, error = [], None
    if comm.rank != 0:
        agree(comm, None)
        return shapes
    try:
        specs = params.shape_list()
        resolution = params.resolution or 2**(params.level or DEFAULT_LEVEL[2]) + 1
        generated = [s for s in specs if s.partition(":")[0] in GENERATORS]
        files = [s for s in specs if s.partition(":")[0] not in GENERATORS]
        if generated and files:
            raise UserError("mix of generated shapes and files: give one kind")
        if generated:
            shapes = [generated_shape(s, resolution) for s in specs]
        else:
            from .inputs.paths import expand_inputs
            from .inputs.readers import read_shapes

            window, percentiles = params.grey_range()
            shapes = read_shapes(
                expand_inputs(files), resolution=resolution, margin=params.margin,
                align=params.align, label=params.label, components=params.components,
                threshold=None if params.grey_threshold == -1.0 else params.grey_threshold,
                grey=bool(params.grey), grey_window=window, grey_percentiles=percentiles)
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
    except MemoryError:
        error = UserError("reading the inputs ran out of memory: lower -level or -resolution")
    except Exception as exc:  # an unreadable file may fail in a library: still one line
        error = UserError(f"reading the inputs failed: {exc}")
    agree(comm, error)
    return shapes


def performance(mpi, params, n_shapes: int, dim: int) -> dict:
    """Peak memory per rank (and the estimate made before the run), kernel throughput and,
    for the finest level's energy-and-gradient kernel, its flops per Gauss point (counted,
    ``output.performance.KERNEL_FLOPS``), GFLOP/s, GB/s and flops per byte.  With -bench
    also, measured on every rank, the triad bandwidth and the FMA peak of one core, and the
    kernel's fractions of both and the bound that applies (the larger fraction: the
    roofline).  The finest level's GFLOP/s count every call as one with the gradient (the
    descents' calls are; the few energy-only ones, such as the fold checks at the start of a
    level, make it a slight upper bound) and its bytes are the estimate's bytes per point
    over all levels (exact with one level).  Scalars over ranks are means of the per-rank
    figures (one core each).  Collective."""
    from .inputs.memory import estimate_mb
    from .output.performance import (cpu_simd_flags, fma_peak, kernel_flops_per_point,
                                     mean_of, peak_memory_mb, roofline, triad_bandwidth)
    from .model.energy import KERNEL_STATS as k

    perf = {
        "peak_memory_mb_per_rank": mpi.allgather(peak_memory_mb()),
        "estimated_memory_mb_per_rank": estimate_mb(params.level, dim, n_shapes, mpi.size,
                                                    params.h0_for(dim) == "tangent",
                                                    params.descent),
        "kernel_calls_per_rank": mpi.allgather(k.calls),
        "kernel_points_per_rank": mpi.allgather(k.points),
        "kernel_seconds_per_rank": mpi.allgather(k.seconds),
        "kernel_ns_per_point": 1e9 * k.seconds / max(k.points, 1),
        "kernel_gb_per_s": k.bytes / max(k.seconds, 1e-30) / 1e9,
        "kernel_per_level": {str(lv): {"calls": c, "points": p, "ns_per_point": 1e9 * s / max(p, 1)}
                             for lv, (c, p, s) in k.per_level.items()},
    }
    flops = kernel_flops_per_point(dim, params)
    finest = max(mpi.allgather(max(k.per_level, default=-1)))
    _, points, seconds = k.per_level.get(finest, (0, 0, 0.0))
    nbytes = k.bytes * points / max(k.points, 1)
    perf.update({
        "kernel_flops_per_point": flops,
        "kernel_flops_per_point_energy_only": kernel_flops_per_point(dim, params, False),
        "kernel_finest_level": finest,
        "kernel_finest_bytes_per_point": mean_of(mpi.allgather(nbytes / points if points
                                                               else None)),
    })
    if flops is not None and perf["kernel_finest_bytes_per_point"]:
        perf["kernel_finest_flop_per_byte"] = flops / perf["kernel_finest_bytes_per_point"]
    peak = triad = 0.0
    if params.bench:
        triad, peak = triad_bandwidth(), fma_peak()
        perf["triad_gb_per_s_per_rank"] = mpi.allgather(triad)
        perf["fma_peak_gflop_per_s_per_rank"] = mpi.allgather(peak)
        perf["cpu_simd_flags"] = cpu_simd_flags()
        perf["machine_balance_flop_per_byte"] = mean_of(mpi.allgather(peak / triad))
    if flops is None:
        return perf
    rates = mpi.allgather(roofline(flops * points, nbytes, seconds, peak, triad)
                          if seconds > 0 else None)
    keys = ("gflop_per_s", "gb_per_s") + (("fraction_of_peak", "fraction_of_triad")
                                           if params.bench else ())
    for key in keys:
        per_rank = [None if r is None else r[key] for r in rates]
        perf[f"kernel_finest_{key}_per_rank"] = per_rank
        perf[f"kernel_finest_{key}"] = mean_of(per_rank)
    if params.bench and perf["kernel_finest_fraction_of_peak"] is not None:
        f_peak = perf["kernel_finest_fraction_of_peak"]
        f_triad = perf["kernel_finest_fraction_of_triad"]
        perf["kernel_bound"] = "flop" if not f_triad > f_peak else "memory"
        perf["kernel_fraction_of_bound"] = max(f_peak, f_triad)
    return perf


# ---------------------------------------------------------------------------------------------
# Every option heard


def solver_option_names(comm) -> list[str]:
    """The names (without the dash) of the options the solvers list with ``-help``, read from
    PETSc's help text (captured from rank 0's standard output, then sent to all).
    Collective."""
    import io
    import tempfile

    from .solvers.help import print_solver_help

    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    python_out, saved_stdout = io.StringIO(), sys.stdout
    with tempfile.TemporaryFile() as tmp:
        saved = os.dup(1)
        try:  # PETSc prints with C stdio, or through Python's sys.stdout (newer petsc4py)
            libc.fflush(None)
            os.dup2(tmp.fileno(), 1)
            sys.stdout = python_out
            print_solver_help(comm, 3)
            libc.fflush(None)
        finally:
            sys.stdout = saved_stdout
            os.dup2(saved, 1)
            os.close(saved)
        tmp.seek(0)
        text = tmp.read().decode("utf-8", errors="replace") + python_out.getvalue()
    names = sorted(set(re.findall(r"(?<![\w-])-((?:v|phi|riesz|seg)_\w+)", text)))
    return comm.tompi4py().bcast(names, root=0)


def check_options(comm) -> list[str]:
    """UserError naming the options of the database that the program does not know (with
    the nearest valid names); returns the solver options that could be neither confirmed nor
    refused (:func:`petscavg.optionnames.check_option_names`).  Collective."""
    from .optionnames import SOLVER_PREFIXES, check_option_names, unknown_options_message
    from .options import option_kinds

    names = list(PETSc.Options().getAll())
    errors, _ = check_option_names(names)
    table = option_kinds()
    prefixed = [n for n in names if n.startswith(SOLVER_PREFIXES) and n not in table]
    if not errors and not prefixed:
        return []
    try:
        listed = solver_option_names(comm)
    except Exception:  # noqa: BLE001 - no list: the solver options are asked about at the end
        if comm.getRank() == 0:  # every rank gets here (the solvers' set-up is collective)
            log.warning("petscavg: warning: the solvers' options could not be listed; "
                        "unknown solver options are reported at the end")
        listed = None
    errors, unverified = check_option_names(names, listed)
    if errors:
        raise UserError(unknown_options_message(errors))
    return unverified if listed is not None else prefixed


# ---------------------------------------------------------------------------------------------
# Memory known before it is used


def count_and_dimension(params) -> tuple[int, int | None]:
    """The number of inputs and their (largest) dimension, without reading them; a missing,
    empty or unreadable input file is a UserError here, before the output folder exists."""
    from .inputs.memory import input_dimension
    from .inputs.shapes import GENERATORS

    specs = params.shape_list()
    generated = [s for s in specs if s.partition(":")[0] in GENERATORS]
    if generated:
        return len(specs), max(2 if s.startswith("bar") else 3 for s in generated)
    from .inputs.paths import check_file, expand_inputs, split_dataset

    files = expand_inputs(specs)
    for path in files:
        check_file(split_dataset(path)[0])
    return len(files), input_dimension(files)


def check_memory(params, n_shapes: int, dim: int, mpi) -> None:
    """Log the estimated peak memory per rank; UserError (on every rank) if the ranks on one
    machine need more than it has available, unless -memory_check 0.  Collective."""
    from mpi4py import MPI

    from .inputs.memory import available_mb, describe, estimate_mb

    if dim == 3 and params.level > 9:
        raise UserError(f"-level {params.level}: 3D grids finer than 513^3 exceed PETSc's "
                        "32-bit indices")
    per_rank = estimate_mb(params.level, dim, n_shapes, mpi.size, params.h0_for(dim) == "tangent",
                           params.descent)
    node = mpi.Split_type(MPI.COMM_TYPE_SHARED)
    here, first = node.size, node.rank == 0
    node.Free()
    need = per_rank * here
    available = available_mb()
    shown = f", {describe(available)} available" if available is not None else ""
    together = f", {describe(need)} for the {here} ranks on this machine" if here > 1 else ""
    log.info(f"memory: about {describe(per_rank)} per rank estimated ({dim}D level "
             f"{params.level}, {n_shapes} shapes, {mpi.size} rank{'s' if mpi.size > 1 else ''})"
             f"{together}{shown}")
    error = None
    if params.memory_check and first and available is not None and need > available:
        where = f" ({describe(per_rank)} per rank, {here} ranks on {os.uname().nodename})" \
            if here > 1 else ""
        error = UserError(
            f"-level {params.level}: the run needs about {describe(need)} of memory{where} but "
            f"{describe(available)} is available; lower -level, spread the ranks over more "
            "machines, or give -memory_check 0 to try anyway")
    agree(mpi, error)


# ---------------------------------------------------------------------------------------------
# The output folder


def prepare_outdir(params, mpi) -> list[str]:
    """Create the output folder, check that every rank can write in it, and refuse a folder
    holding an earlier run's files unless -overwrite (then rank 0 removes them; what a run
    that failed before any result left is removed anyway).  Returns the removed files.
    Collective."""
    from .output import fields as output

    output.check_parallel_hdf5(mpi.size)

    outdir = params.outdir

    def failure(exc: OSError) -> UserError:
        if isinstance(exc, NotADirectoryError) and str(exc).startswith("-outdir"):
            return UserError(str(exc))
        return UserError(f"-outdir {outdir}: cannot write there ({exc.strerror or exc})")

    def create():
        if mpi.rank == 0:
            try:
                output.make_outdir(outdir)
            except OSError as exc:
                raise failure(exc) from None

    def probe():
        if not os.path.isdir(outdir):
            raise UserError(f"-outdir {outdir}: rank {mpi.rank} ({os.uname().nodename}) does "
                            "not see the folder: give one that all ranks share")
        try:
            output.probe_outdir(outdir, mpi.rank)
        except OSError as exc:
            raise failure(exc) from None

    def clean():
        if mpi.rank != 0 or params.restart:  # a restart continues the folder's run
            return []
        files = output.run_files(outdir)
        if files and not params.overwrite and not output.only_leftovers(files):
            raise UserError(f"-outdir {outdir} holds {output.describe_run(outdir, files)}: "
                            "give -overwrite to replace them, or another -outdir")
        try:
            output.remove_run_files(outdir, files)
        except OSError as exc:
            raise UserError(f"-outdir {outdir}: cannot remove the earlier run's files "
                            f"({exc.strerror or exc})") from None
        return files

    collectively(mpi, create)
    collectively(mpi, probe)
    return collectively(mpi, clean)


# ---------------------------------------------------------------------------------------------
# The run


def _error_line(kind: str, exc: BaseException, rank: int) -> None:
    """The one line of a failed run, on rank 0's stderr (and in its log file)."""
    if rank == 0:
        line = f"petscavg: {kind}: {' '.join(str(exc).split())}"
        to_file_only(line)
        sys.stderr.write(line + "\n")
        sys.stderr.flush()


def prepare(files: list[str], problems: list[str], mpi):
    """Everything before the solve, in this order: the command line and the option names,
    the parameters, the memory, the output folder (and the log file in it), the inputs.
    Returns the parameters, the shapes and the solver options to look at after the run.
    Collective."""
    from .options import read_parameters

    def command_line():
        if problems:
            raise UserError("; ".join(problems))

    def parameters():
        params = read_parameters(files)
        params.validate()
        return params

    collectively(mpi, command_line)
    unverified = collectively(mpi, check_options, PETSc.COMM_WORLD) or []
    params = collectively(mpi, parameters)
    set_quiet(params.quiet and mpi.rank == 0)
    n_shapes, dim = collectively(mpi, count_and_dimension, params)
    if dim is not None:
        params.resolve_level(dim)
        check_memory(params, n_shapes, dim, mpi)
    removed = prepare_outdir(params, mpi)
    if mpi.rank == 0:
        log_to_file(os.path.join(params.outdir, "petscavg.log"))
        if removed:
            log.info(f"removed {len(removed)} file{'s' if len(removed) > 1 else ''} of an "
                     f"earlier run from {params.outdir}")
    shapes = load_shapes(params, mpi)
    if shapes[0].dim != dim:
        params.resolve_level(shapes[0].dim)
        check_memory(params, len(shapes), shapes[0].dim, mpi)
    return params, shapes, unverified


def resume_point(params, fingerprint: str, mpi) -> dict:
    """The checkpoint that -restart continues from, checked against this run.  Collective."""
    from .output import checkpoint

    state = mpi.bcast(checkpoint.read(params.outdir) if mpi.rank == 0 else None, root=0)
    if state is None:
        raise UserError(f"-restart {params.outdir}: no checkpoint there (a run leaves one "
                        "after each finished level)")
    if state.get("fingerprint") != fingerprint:
        raise UserError(f"-restart {params.outdir}: the checkpoint is of another case, other "
                        "inputs or other parameters; give those of the interrupted run")
    return state


def run(files: list[str], want_help: bool, problems: list[str] | None = None) -> int:
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    catch_signals()
    configure_logging(mpi.rank)
    from .options import usage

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
        params, shapes, unverified = prepare(files, problems or [], mpi)
        from .solvers.multilevel import Averager
        from .output import fields as output

        log.info(f"petscavg: {len(shapes)} shapes ({shapes[0].dim}D), levels "
                 f"{params.coarse_level}..{params.level} ({2**params.level + 1}^"
                 f"{shapes[0].dim}), {mpi.size} ranks, output {params.outdir}")
        averager = Averager(params, shapes, comm)
        if params.restart:
            averager.resume = collectively(mpi, resume_point, params, averager.fingerprint, mpi)
        summary = averager.run(write=True)
        check_interrupt(mpi)
        unconverged = [f"{lv['level']} ({lv['reason']})" for lv in summary["levels"]
                       if not lv["converged"]]
        if unconverged and mpi.rank == 0:
            log.warning("petscavg: warning: not converged on level " + ", ".join(unconverged)
                        + f" (stopping test -stop {params.stop}); see summary.json")
        summary["performance"] = performance(mpi, params, len(shapes), shapes[0].dim)
        summary["complete"] = False  # until the pictures and surfaces are written too
        path = os.path.join(params.outdir, "summary.json")
        output.write_summary(path, summary, mpi)
        from .post.postprocess import postprocess

        postprocess(params.outdir, mpi, figures=params.figures)
        summary["complete"] = True
        output.write_summary(path, summary, mpi)
        unused = never_used(unverified)
        if unused and mpi.rank == 0:
            log.warning("petscavg: warning: no solver read the option"
                        + ("s " if len(unused) > 1 else " ")
                        + ", ".join("-" + n for n in unused) + " (see -help)")
        log.info(f"done in {time.perf_counter() - t0:.1f} s: {params.outdir}", extra=ALWAYS)
        return 0
    except UserError as exc:
        _error_line("error", exc, mpi.rank)
        return 2
    except ConvergenceError as exc:
        _error_line("solver failure", exc, mpi.rank)
        return 3
    except Interrupted as exc:
        saved = averager.saved if averager is not None else None
        where = (f"{saved} saved in {params.outdir}; resume with the same "
                 f"command and -restart {params.outdir}" if saved is not None
                 else "no checkpoint was written yet, nothing to resume")
        _error_line("interrupted", UserError(f"signal {exc.signum}: {where}"), mpi.rank)
        return 128 + exc.signum
    except Exception:
        traceback.print_exc()
        sys.stderr.flush()
        mpi.Abort(1)
        return 1
    finally:
        if averager is not None:
            averager.destroy()
