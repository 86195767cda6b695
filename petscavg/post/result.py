"""A finished run as the post-processing sees it: :class:`Result` reads ``OUTDIR/average.h5``
and ``summary.json`` (layout: :mod:`petscavg.output.fields`), and :func:`run_spread` runs
independent serial pieces of work spread over the ranks, with every outcome shared by all.

Everything in :mod:`petscavg.post` reads the files of a run, never the solver's objects, so it
can be redone on a finished run (:mod:`petscavg.post.postprocess`).
"""

from __future__ import annotations

import json
import logging
import os
from typing import Callable, Optional

import h5py
import numpy as np

from ..inputs.placement import Frame

log = logging.getLogger(__name__)


class PostprocessError(RuntimeError):
    """Post-processing failed on rank 0 (raised on every rank, with rank 0's message)."""


# ---------------------------------------------------------------------------------------------
# The result files


class Result:
    """The finest level of a run, ``OUTDIR/average.h5`` (and ``summary.json``), read serially.

    Fields come back as numpy arrays in the file's C order, (ny, nx) or (nz, ny, nx) (vectors
    with their x, y, z components last).  Use as a context manager.  Not collective.
    """

    def __init__(self, outdir: str, stem: str = "average"):
        self.outdir = outdir
        self.path = os.path.join(outdir, stem + ".h5")
        if not os.path.exists(self.path):
            raise FileNotFoundError(f"{self.path}: no such result file (is this a run's OUTDIR?)")
        self.file = h5py.File(self.path, "r")
        attrs = self.file.attrs
        self.dim = int(attrs["dimension"])
        self.level = int(attrs["level"])
        self.n = int(attrs["nodes"])
        self.h = float(np.asarray(attrs["spacing"]).ravel()[0])
        self.parameters = json.loads(_text(attrs.get("parameters", "{}")))
        count = attrs.get("n_shapes")
        if count is None:
            count = sum(1 for k in self.file if k.startswith("input_"))
        self.n_shapes = int(count)
        self.sources = [_text(attrs.get(f"source_{i}", f"shape {i}")) for i in range(self.n_shapes)]
        self.frames = []
        self.input_shapes: list[Optional[tuple]] = []
        self.input_affines: list[Optional[np.ndarray]] = []
        for i in range(self.n_shapes):
            if f"frame_matrix_{i}" in attrs:
                frame = Frame(np.asarray(attrs[f"frame_matrix_{i}"], dtype=float),
                              np.asarray(attrs[f"frame_offset_{i}"], dtype=float),
                              _text(attrs.get(f"frame_units_{i}", "1")))
            else:
                frame = Frame.identity(self.dim)
            self.frames.append(frame)
            shape = attrs.get(f"input_shape_{i}")
            affine = attrs.get(f"input_affine_{i}")
            self.input_shapes.append(tuple(int(s) for s in shape) if shape is not None else None)
            self.input_affines.append(np.asarray(affine, dtype=float) if affine is not None
                                      else None)

    def __enter__(self) -> "Result":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.file.close()

    def __contains__(self, name: str) -> bool:
        return name in self.file

    def __getitem__(self, name: str) -> np.ndarray:
        return self.file[name][()]

    @property
    def nodes(self) -> np.ndarray:
        """Node coordinates along one axis of Omega (all axes are alike)."""
        return np.linspace(0.0, 1.0, self.n)

    def label(self, i: int) -> str:
        """A short name for shape i: the file name, or the generator spec."""
        source = self.sources[i]
        if source.startswith("generated:"):
            return source[len("generated:"):]
        return os.path.basename(source.split(":")[0]) or source

    def scale(self, i: int = 0) -> float:
        """Isotropic scale of frame i: physical length of one unit of Omega."""
        return float(abs(np.linalg.det(self.frames[i].matrix)) ** (1.0 / self.dim))

    def summary(self) -> Optional[dict]:
        """``summary.json`` of the run, or None when it is missing or unreadable."""
        path = os.path.join(self.outdir, "summary.json")
        try:
            with open(path, encoding="utf-8") as f:
                return json.load(f)
        except (OSError, ValueError):
            return None


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


# ---------------------------------------------------------------------------------------------
# Collective wrapper


def mpi_comm(comm):
    """An mpi4py communicator from an mpi4py or petsc4py one (None: COMM_WORLD)."""
    if comm is None:
        from mpi4py import MPI

        return MPI.COMM_WORLD
    return comm.tompi4py() if hasattr(comm, "tompi4py") else comm


def run_on_root(comm, work: Callable[[], object]):
    """Run ``work()`` on rank 0 only and return its value there (None elsewhere).  Collective.

    Rank 0's success or failure is broadcast: on failure rank 0 re-raises its exception and
    every other rank raises PostprocessError with its message, so no rank waits forever.
    """
    done = run_spread(comm, [work])
    return None if done is None else done[0]


def run_spread(comm, works: list) -> list:
    """Run the independent serial ``works`` spread over the ranks: work k on rank k mod size.

    Returns, on rank 0, the list of their values in the order of ``works`` (None elsewhere).
    Collective.  Every rank learns every failure: the rank whose work failed re-raises its
    exception, the others raise PostprocessError naming the first failure, so no rank waits
    forever and no rank goes on as if the work were done.
    """
    comm = mpi_comm(comm)
    mine: dict = {}
    error, failure = None, None
    for k in range(comm.rank, len(works), comm.size):
        try:
            mine[k] = works[k]()
        except Exception as exc:  # reported on every rank below
            error = exc
            failure = f"{type(exc).__name__}: {exc}"
            break
    failures = comm.allgather(failure)
    first = next(((r, f) for r, f in enumerate(failures) if f is not None), None)
    if first is not None:
        if error is not None:
            raise error
        raise PostprocessError(f"post-processing failed on rank {first[0]}: {first[1]}")
    parts = comm.gather(mine, root=0)
    if comm.rank != 0:
        return None
    values: dict = {}
    for part in parts:
        values.update(part)
    return [values[k] for k in range(len(works))]
