"""Command line: ``python -m petscavg [FILE ...] [options]`` (also the ``petscavg`` script).

petsc4py is initialised here, first, with the options (input files come before them).
"""

from __future__ import annotations

import glob
import os
import sys


def _find_petsc_dir() -> None:
    """Debian's petsc4py is found through PETSC_DIR, read when Python starts (a .pth file):
    when it was not set, use the newest installed real-scalar PETSc and put its petsc4py on
    the path."""
    if not os.environ.get("PETSC_DIR"):
        found = sorted(glob.glob("/usr/lib/petscdir/petsc*/*-real"))
        if not found:
            return
        os.environ["PETSC_DIR"] = found[-1]
    path = os.path.join(os.environ["PETSC_DIR"], "lib", "python3", "dist-packages")
    if os.path.isdir(path) and path not in sys.path:
        sys.path.append(path)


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
