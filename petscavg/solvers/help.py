"""PETSc's own help for every solver prefix of petscavg (``python -m petscavg -help``).

The solvers are created on a tiny grid with their prefixes, types and defaults, and read
their options with ``-help`` set, so that PETSc lists what each accepts: ``-v_`` (phase-field
system), ``-riesz_`` (H1 Riesz map with its PCMG levels), ``-phi_`` (deformation descent),
``-seg_`` (segmentation of grey images).
"""

from __future__ import annotations

from petsc4py import PETSc

from ..grid.level import create_hierarchy
from .defaults import solver_defaults
from .riesz import RieszMap


def print_solver_help(comm, level_number: int = 2) -> None:
    """Let PETSc print the options of each solver prefix, on a 2D grid of level
    ``level_number`` (3: a Riesz map of two multigrid levels, whose coarse solver's options
    are then listed too).  Collective."""
    opts = PETSc.Options()
    added = not opts.hasName("help")
    if added:
        opts.setValue("help", "")
    level = create_hierarchy(comm, 2, level_number, level_number)[0]
    objects = []
    try:
        for prefix in ("v_", "seg_"):
            ksp = PETSc.KSP().create(comm=comm)
            objects.append(ksp)
            ksp.setOptionsPrefix(prefix)
            ksp.setType("cg")
            ksp.getPC().setType("jacobi")
            ksp.setFromOptions()
        riesz = RieszMap(level, 0.05)
        objects.append(riesz)
        tao = PETSc.TAO().create(comm=comm)
        objects.append(tao)
        tao.setOptionsPrefix("phi_")
        tao.setType("lmvm")
        with solver_defaults("phi_", {"tao_ls_type": "armijo"}):
            tao.setFromOptions()
    finally:
        for obj in objects:
            obj.destroy()
        level.destroy()
        if added:
            opts.delValue("help")
