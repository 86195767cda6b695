"""The few PETSc/petsc4py API differences between 3.18 and current releases."""

from __future__ import annotations

import ctypes
import os

from petsc4py import PETSc

VERSION = PETSc.Sys.getVersion()

# TAO's converged reasons: PETSc.TAO.Reason in petsc4py 3.18, TAO.ConvergedReason later
TAO_REASON = getattr(PETSc.TAO, "ConvergedReason", None) or PETSc.TAO.Reason

# What TAO is given as the energy of a fold (infinite in the model): PETSc 3.26's TAO stops
# with an error on an infinite objective, where 3.18's line searches backed off from it.
# Armijo's test fails on it as on infinity (and the step is cut by -tao_ls_armijo_beta,
# which is PETSc's factor for infinity too by default, 0.5); the margin to the largest float
# keeps differences and small multiples of it finite.
FOLD_VALUE = 1e300


def tao_step_length(tao: PETSc.TAO) -> float:
    """Length of the last accepted line-search step (getSolutionStatus works in 3.18 on)."""
    status = tao.getSolutionStatus()
    return float(status[4])


def version_string() -> str:
    return ".".join(map(str, VERSION))


def never_used(names: list[str]) -> list[str]:
    """Those of ``names`` that PETSc never read (``PetscOptionsUsed`` of the PETSc library,
    which petsc4py does not offer); [] when it cannot be asked.  Not collective."""
    if not names:
        return []
    try:
        with open("/proc/self/maps", encoding="utf-8") as f:
            paths = [p.split()[5] for p in f if len(p.split()) >= 6]
        lib = ctypes.CDLL(next(p for p in paths if os.path.basename(p).startswith("libpetsc")))
        used_fn = lib.PetscOptionsUsed
        used_fn.restype = ctypes.c_int
        used_fn.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.POINTER(ctypes.c_int)]
    except (OSError, StopIteration, AttributeError):
        return []
    out = []
    for name in names:
        used = ctypes.c_int(1)
        if used_fn(None, name.encode(), ctypes.byref(used)) == 0 and not used.value:
            out.append(name)
    return out
