"""Command line: ``python -m petscavg [FILE ...] [options]`` (also the ``petscavg`` script).

petsc4py is initialised here, first, with the options; input files may come before, between or
after them (:func:`split_argv`).
"""

from __future__ import annotations

import glob
import os
import re
import sys
from dataclasses import dataclass, field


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


# viewer specifications (``-log_view ascii:log.txt``) are values, whatever their suffix
_VIEWER = re.compile(r"^(?:ascii|binary|draw|socket|hdf5|vtk|saws|matlab|glvis|adios|"
                     r"exodusii|cgns|mathematica|stdout|stderr|python|pythonviewer)?:")
# PETSc options that always take a value, even one that looks like an input file
_PETSC_WITH_VALUE = ("options_file", "options_file_yaml", "prefix_push")
_BOOL_WORDS = ("0", "1", "true", "false", "yes", "no", "on", "off")


def is_option(arg: str) -> bool:
    """Whether PETSc reads ``arg`` as an option name (a dash and a letter, not a number such as
    ``-1`` or ``-1e-3``; ``--name`` is ``-name``)."""
    if not arg.startswith("-") or len(arg) < 2:
        return False
    body = arg[2:] if arg.startswith("--") else arg[1:]
    if not body[:1].isalpha():
        return False
    try:
        float(arg)
    except ValueError:
        return True
    return False  # -inf, -nan


def looks_like_input(arg: str) -> bool:
    """Whether a bare argument is an input (file, list, glob or generated shape)."""
    from .inputs.memory import MESH_SUFFIXES
    from .inputs.paths import ARRAY_SUFFIXES, GIFTI_SUFFIXES, IMAGE_SUFFIXES, NIFTI_SUFFIXES

    if _VIEWER.match(arg):
        return False
    low = arg.lower()
    if re.match(r"^(bar|cylinder):", low) or glob.has_magic(arg):
        return True
    low = re.sub(r"\.(h5|hdf5|npz):.*$", r".\1", low)  # file.h5:/dataset
    suffixes = (IMAGE_SUFFIXES + NIFTI_SUFFIXES + ARRAY_SUFFIXES + GIFTI_SUFFIXES
                + MESH_SUFFIXES + (".txt",))
    return low.endswith(suffixes)


@dataclass
class CommandLine:
    """The command line split: input files, PETSc's argv (the options and their values, in
    order) and the mistakes found (reported once PETSc runs, on rank 0)."""

    files: list = field(default_factory=list)
    petsc_argv: list = field(default_factory=list)
    problems: list = field(default_factory=list)


def split_argv(argv: list[str]) -> CommandLine:
    """Input files may come before, between or after the options.

    An option of the table (:data:`petscavg.options.OPTIONS`) that is not a flag takes the
    next argument as its value, always.  A flag (``-figures``, ``-grey``, ...) takes the next
    argument only if it is a truth value (0 1 true false yes no on off): ``-grey a.png b.png``
    reads two images in grey.  Any other option (PETSc's, a solver's ``-phi_tao_monitor``)
    takes at most one value: the next argument, unless that looks like an input (an input
    file's suffix, a glob, bar:ANGLE or cylinder:ANGLE).  Every other bare argument is an
    input."""
    from .options import option_kinds

    kinds = option_kinds()
    out = CommandLine(petsc_argv=[argv[0]])
    k = 1
    while k < len(argv):
        arg = argv[k]
        k += 1
        if not is_option(arg):
            out.files.append(arg)
            continue
        out.petsc_argv.append(arg)
        name = arg.lstrip("-")
        nxt = argv[k] if k < len(argv) else None
        if nxt is None or is_option(nxt):
            if name in kinds and kinds[name] is not bool:
                out.problems.append(f"{arg}: needs a value")
            continue
        kind = kinds.get(name)
        if kind is bool:
            takes = nxt.lower() in _BOOL_WORDS
        elif kind is not None or name in _PETSC_WITH_VALUE:
            takes = True
        else:
            takes = not looks_like_input(nxt)
        if takes:
            out.petsc_argv.append(nxt)
            k += 1
    return out


def _readable_options_files(petsc_argv: list, problems: list) -> list:
    """PETSc's argv without the options files that cannot be read, each one a problem:
    PETSc would stop its initialisation on them with an error of its own."""
    out = list(petsc_argv[:1])
    k = 1
    while k < len(petsc_argv):
        arg = petsc_argv[k]
        value = petsc_argv[k + 1] if k + 1 < len(petsc_argv) else None
        if arg.lstrip("-") in ("options_file", "options_file_yaml") and value is not None \
                and not (os.path.isfile(value) and os.access(value, os.R_OK)):
            why = ("no such file" if not os.path.exists(value) else
                   "a directory" if os.path.isdir(value) else "not readable")
            problems.append(f"{arg} {value}: {why}")
            k += 2
            continue
        out.append(arg)
        k += 1
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    _find_petsc_dir()
    line = split_argv(argv)
    petsc_argv = line.petsc_argv
    os.environ.setdefault("H5PY_ALWAYS_USE_MPI", "1")
    want_help = any(a in ("-help", "--help", "-h") for a in petsc_argv[1:])
    if want_help:
        petsc_argv = [a for a in petsc_argv if a not in ("-help", "--help", "-h")]
    petsc_argv = _readable_options_files(petsc_argv, line.problems)
    import petsc4py

    petsc4py.init(petsc_argv)
    from petsc4py import PETSc

    if not PETSc.Options().hasName("options_left"):
        # the run names the options no solver read itself, in one line: PETSc's own list at
        # exit (which PETSc 3.26 prints by default) would repeat it
        PETSc.Options()["options_left"] = "0"
    from .cli import run

    return run(line.files, want_help, problems=line.problems)


if __name__ == "__main__":
    sys.exit(main())
