"""Converged reasons checked after every solve: a failure is a named ConvergenceError; a
solver that PETSc cannot set up (from the options it was given) is a UserError."""

from __future__ import annotations

from petsc4py import PETSc

from ..errors import ConvergenceError, UserError


def check_ksp(ksp: PETSc.KSP, what: str) -> int:
    """Raise ConvergenceError with the reason's name unless ksp converged; returns its."""
    reason = ksp.getConvergedReason()
    its = ksp.getIterationNumber()
    if reason < 0:
        names = {v: k for k, v in vars(PETSc.KSP.ConvergedReason).items()
                 if isinstance(v, int)}
        raise ConvergenceError(f"{what}: KSP diverged ({names.get(reason, reason)}) "
                               f"after {its} iterations")
    return its


def set_up(solver, prefix: str) -> None:
    """``solver.setUp()`` (a KSP or TAO); a PETSc error there, such as an option the solver
    cannot take (``-riesz_mg_levels_ksp_type chebyshev`` with
    ``-riesz_mg_levels_ksp_chebyshev_esteig_noisy 0``), becomes one line with PETSc's own
    message.  Collective: every rank sets up the same solver from the same options, so every
    rank raises."""
    try:
        solver.setUp()
    except PETSc.Error as exc:
        lines = [line.split("] ", 1)[-1].strip() for line in str(exc).splitlines()[1:]]
        detail = lines[-1] if lines and lines[-1] else f"error code {exc.ierr}"
        raise UserError(f"the -{prefix} solver cannot be set up with these options: "
                        f"{detail} (PETSc error {exc.ierr})") from None
