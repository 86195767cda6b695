"""Solver defaults that the command line overrides, without touching the options database.

A few defaults have no petsc4py setter (the smoothers of PCMG's levels, TAO's line-search
type before the line search exists), so they are given as options: :func:`solver_defaults`
adds those the user did not give while the solver reads its options and sets itself up, and
removes them afterwards, so that they never leak into another solver or into
``-options_left``.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

from petsc4py import PETSc


@contextlib.contextmanager
def solver_defaults(prefix: str, values: dict) -> Iterator[None]:
    """Options ``-<prefix><name> <value>`` for the names the user did not set, inside the
    block (which calls ``setFromOptions`` and ``setUp``).  Not collective."""
    opts = PETSc.Options()
    added = [name for name in values if not opts.hasName(prefix + name)]
    for name in added:
        opts.setValue(prefix + name, values[name])
    try:
        yield
    finally:
        for name in added:
            opts.delValue(prefix + name)
