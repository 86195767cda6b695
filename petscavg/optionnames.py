"""Option names: every option of the database must be heard.

A name is one of the table's (:mod:`petscavg.options`), one of PETSc's options for any
program, or one that the solvers list with ``-help`` under their prefixes; anything else is
refused with the nearest valid names (:func:`check_option_names`).
"""

from __future__ import annotations

import difflib
import re

from .options import option_kinds

# the prefixes of the solvers' own PETSc options (phase field, deformations, Riesz map,
# segmentation)
SOLVER_PREFIXES = ("v_", "phi_", "riesz_", "seg_")

# PETSc's options for any program (those ``-help`` lists at PetscInitialize, 3.18 to 3.22, and
# a few more that it reads at start or at the end)
PETSC_GENERIC = frozenset("""
help version options_file options_file_yaml options_string_yaml options_left options_monitor
options_monitor_cancel options_view options_suppress_deprecated_warnings prefix_push prefix_pop
skip_petscrc log_view log_view_memory log_view_gpu_time log_trace log_exclude log_all log
log_mpe log_perfstubs log_nvtx log_sync log_summary info info_exclude malloc malloc_debug
malloc_dump malloc_view malloc_view_threshold malloc_info malloc_test malloc_requested_size
malloc_coalesce malloc_hbw malloc_log memory_view check_pointer_intensity fp_trap
on_error_abort on_error_attach_debugger on_error_emacs on_error_mpiabort start_in_debugger
stop_for_debugger debugger_ranks debugger_nodes debugger_pause no_signal_handler
mpi_return_on_error get_total_flops petsc_sleep display nox nox_warning x_virtual geometry tmp
shared_tmp not_shared_tmp objects_dump use_gpu_aware_mpi history device_enable device_select
device_view device_view_host default_device_type root_device_context_device_type
root_device_context_stream_type
""".split())

# families of PETSc options taken whole (viewers and accelerator set-up)
PETSC_GENERIC_PREFIXES = ("viewer_", "device_", "cuda_", "hip_", "sycl_", "kokkos_", "saws_",
                          "draw_")

# options that PETSc reads without listing them in a solver's -help (at the end of a solve)
_UNLISTED = {"ksp_": ("ksp_view", "ksp_converged_reason", "ksp_view_pre"),
             "tao_": ("tao_view", "tao_converged_reason")}


def _normal(name: str) -> str:
    """A solver option's name with its multigrid level number dropped
    (``riesz_mg_levels_3_ksp_type`` -> ``riesz_mg_levels_ksp_type``, also a PCMG option)."""
    return re.sub(r"mg_levels_\d+_", "mg_levels_", name)


def solver_candidates(listed) -> set:
    """The names of the solvers' options (``listed``: those their ``-help`` printed), with the
    forms of :func:`_normal` and the options PETSc reads without listing them."""
    out = {_normal(n) for n in listed}
    for name in list(out):
        for tail, extra in _UNLISTED.items():
            if name.endswith(tail + "type"):
                head = name[: -len(tail + "type")]
                out.update(head + e for e in extra)
    return out


def check_option_names(names, listed=None) -> tuple[list, list]:
    """Check the names of the options database (without the dash) against the table, PETSc's
    generic options and ``listed``, the options the solvers accept (their ``-help``; None: not
    known yet).

    Returns (errors, unverified): ``errors`` describe the unknown names with the nearest valid
    ones, ``unverified`` are solver-prefixed names that the solvers did not list but that
    resemble none of their options (PETSc may still read them; the run warns at the end if
    it never did).  Not collective."""
    table = set(option_kinds())
    solver = solver_candidates(listed or ())
    errors, unverified = [], []
    for name in sorted(set(names)):
        if name in table or name in PETSC_GENERIC or name.startswith(PETSC_GENERIC_PREFIXES):
            continue
        if name.startswith(SOLVER_PREFIXES):
            if listed is None or _normal(name) in solver:
                continue
            near = difflib.get_close_matches(_normal(name), sorted(solver), n=3, cutoff=0.85)
            if not near:
                unverified.append(name)
                continue
        else:
            pool = sorted(table | PETSC_GENERIC | solver)
            near = difflib.get_close_matches(name, pool, n=3, cutoff=0.6)
        hint = f" (did you mean {' or '.join('-' + n for n in near)}?)" if near else ""
        errors.append(f"-{name}{hint}")
    return errors, unverified


def unknown_options_message(errors: list) -> str:
    """One line naming the unknown options."""
    what = "unknown option" if len(errors) == 1 else "unknown options"
    return (f"{what} {', '.join(errors)}; python -m petscavg -help lists the options; solver "
            f"options take the prefixes {', '.join('-' + p for p in SOLVER_PREFIXES)}")
