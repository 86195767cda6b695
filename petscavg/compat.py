"""The few PETSc/petsc4py API differences between 3.18 and current releases."""

from __future__ import annotations

from petsc4py import PETSc

VERSION = PETSc.Sys.getVersion()


def set_dm_inactive(ksp: PETSc.KSP) -> None:
    """KSP uses its DM for the hierarchy only, not to build operators."""
    try:
        ksp.setDMActive(False)
    except TypeError:  # newer petsc4py: setDMActive(flag, which)
        ksp.setDMActive(False, PETSc.KSP.DMActive.ALL)  # type: ignore[attr-defined]


def tao_step_length(tao: PETSc.TAO) -> float:
    """Length of the last accepted line-search step (getSolutionStatus works in 3.18 on)."""
    status = tao.getSolutionStatus()
    return float(status[4])


def version_string() -> str:
    return ".".join(map(str, VERSION))
