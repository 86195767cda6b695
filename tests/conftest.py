"""Test set-up: PETSc initialised once, before any test imports it."""

import os
import sys

import pytest

from petscavg.__main__ import _find_petsc_dir

_find_petsc_dir()
os.environ.setdefault("H5PY_ALWAYS_USE_MPI", "1")

import petsc4py  # noqa: E402

petsc4py.init([sys.argv[0]])

from petsc4py import PETSc  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_DATA = os.path.join(os.path.dirname(REPO), "shared", "data")


@pytest.fixture(autouse=True)
def _clean_options():
    """Each test starts with an empty options database (tests set options explicitly)."""
    opts = PETSc.Options()
    before = set(opts.getAll().keys())
    yield
    for key in set(opts.getAll().keys()) - before:
        opts.delValue(key)


@pytest.fixture
def comm():
    return PETSc.COMM_WORLD
