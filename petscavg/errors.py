"""Errors that reach the user as one line."""


class UserError(Exception):
    """A mistake in the input or the options: reported as one line, exit status 2."""


class ConvergenceError(RuntimeError):
    """A PETSc solver did not converge: carries the solver's name, reason and iterations."""
