"""PETSc log events of petscavg's phases, so that ``-log_view`` is the profiler.

Events are registered on first use (not when a module is imported), once per name::

    with event("v-step"):
        ...
"""

from __future__ import annotations

import functools

from petsc4py import PETSc


@functools.lru_cache(maxsize=None)
def event(name: str) -> PETSc.Log.Event:
    """The event ``petscavg:<name>``.  Not collective."""
    return PETSc.Log.Event(f"petscavg:{name}")
