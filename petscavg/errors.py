"""Errors that reach the user as one line, and the interruption by a signal."""

import signal

_PENDING = [0]  # the signal received, 0 if none


class UserError(Exception):
    """A mistake in the input or the options: reported as one line, exit status 2."""


class ConvergenceError(RuntimeError):
    """A PETSc solver did not converge: carries the solver's name, reason and iterations."""


class Interrupted(Exception):
    """SIGINT or SIGTERM reached the run: it stops where all ranks agree, exit 128 + signal."""

    def __init__(self, signum: int):
        super().__init__(f"signal {signum}")
        self.signum = signum


def _note(signum, frame) -> None:
    _PENDING[0] = signum


def catch_signals() -> None:
    """SIGINT and SIGTERM only set a flag; the solver stops at the end of an alternation,
    once every rank has seen it (``check_interrupt``).  Not collective."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _note)


def check_interrupt(comm) -> None:
    """Raise Interrupted on every rank if a signal reached any of them.  Collective (mpi4py
    communicator)."""
    from mpi4py import MPI

    signum = comm.allreduce(_PENDING[0], op=MPI.MAX)
    if signum:
        raise Interrupted(signum)
