"""Command line: ``python -m petscavg [FILE ...] [options]`` (also the ``petscavg`` script).

petsc4py is initialised here, first, with the options (input files come before them).
"""

from __future__ import annotations

import glob
import os
import sys


def _find_petsc_dir() -> None:
    """Debian's petsc4py needs PETSC_DIR: use the installed PETSc when it is not set."""
    if os.environ.get("PETSC_DIR"):
        return
    found = sorted(glob.glob("/usr/lib/petscdir/petsc*/*-real"))
    if found:
        os.environ["PETSC_DIR"] = found[-1]


def split_argv(argv: list[str]) -> tuple[list[str], list[str]]:
    """Input files (the leading arguments that are not options) and PETSc's argv."""
    files = []
    k = 1
    while k < len(argv) and not argv[k].startswith("-"):
        files.append(argv[k])
        k += 1
    return files, [argv[0]] + argv[k:]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    files, petsc_argv = split_argv(argv)
    _find_petsc_dir()
    os.environ.setdefault("H5PY_ALWAYS_USE_MPI", "1")
    want_help = any(a in ("-help", "--help", "-h") for a in petsc_argv[1:])
    if want_help:
        petsc_argv = [a for a in petsc_argv if a not in ("-help", "--help", "-h")]
    import petsc4py

    petsc4py.init(petsc_argv)
    from .cli import run

    return run(files, want_help)


if __name__ == "__main__":
    sys.exit(main())
