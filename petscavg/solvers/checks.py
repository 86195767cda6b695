"""Converged reasons checked after every solve: a failure is a named ConvergenceError."""

from __future__ import annotations

from petsc4py import PETSc

from ..errors import ConvergenceError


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
