"""Post-processing of a finished run: pictures, surfaces, NIfTI volumes, fields on the inputs.

Everything here reads the files of a run (layout: :mod:`petscavg.output`), never the solver's
objects, so it can be redone on a finished run::

    python -m petscavg.postprocess OUTDIR [--no-figures] [--length-range 0.97,1.03]
                                          [--det-range 0.97,1.03]

What is written into OUTDIR (each module's docstring says how):

* all runs: ``inputs.png``, ``average.png``, ``deformations.png``, ``energy.png``
  (:mod:`petscavg.figures`), and ``input_frame_<i>.h5`` for every input read from a raster
  (:mod:`petscavg.nifti`);
* 3D runs: ``average_surface.stl/.ply/.vtu``, ``input_<i>_surface.vtu``, ``surfaces.json``
  and (with the figures) ``surfaces.png`` (:mod:`petscavg.surfaces`);
* 3D runs whose input 0 is a NIfTI file: ``average_mask.nii.gz``, ``average_mask_prob.nii.gz``
  and ``deformed_mask_<i>.nii.gz`` on input 0's voxel grid (:mod:`petscavg.nifti`).

Only rank 0 reads and writes (serial h5py); the outcome is broadcast, so that a failure on
rank 0 raises :class:`PostprocessError` on every rank instead of leaving the others waiting.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from typing import Callable, Optional

os.environ.setdefault("H5PY_ALWAYS_USE_MPI", "1")  # Debian's h5py: load the MPI build

import h5py  # noqa: E402
import numpy as np  # noqa: E402

from .shapes import Frame  # noqa: E402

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


def _mpi_comm(comm):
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
    comm = _mpi_comm(comm)
    value, error, failure = None, None, None
    if comm.rank == 0:
        try:
            value = work()
        except Exception as exc:  # reported on every rank below
            error = exc
            failure = f"{type(exc).__name__}: {exc}"
    failure = comm.bcast(failure, root=0)
    if failure is not None:
        if error is not None:
            raise error
        raise PostprocessError(f"post-processing failed on rank 0: {failure}")
    comm.Barrier()
    return value


# ---------------------------------------------------------------------------------------------
# The entry


def postprocess(outdir: str, comm=None, figures: bool = True,
                length_range: Optional[tuple] = None,
                det_range: Optional[tuple] = None) -> list[str]:
    """Write every post-processing product of the run in ``outdir``; returns the paths (rank 0).

    2D: the figures (if ``figures``) and the fields on each input's raster; 3D in addition
    the surfaces and, when input 0 is a NIfTI file, the NIfTI volumes.  ``length_range`` and
    ``det_range`` are the colour ranges of |D Phi|_2 and det D Phi as factors of the isometry
    value (``(0.97, 1.03)`` is the paper's figure 2.4); None picks them from the data.
    Collective: rank 0 works, then a barrier; a failure raises on every rank.
    """
    return run_on_root(comm, lambda: _postprocess(outdir, figures, length_range, det_range))


def _postprocess(outdir: str, figures: bool, length_range, det_range) -> list[str]:
    from . import nifti

    written: list[str] = []
    if figures:
        from . import figures as pictures

        written += pictures.figure_files(outdir, length_range=length_range,
                                         det_range=det_range)
    with Result(outdir) as result:
        dim = result.dim
        written += nifti.write_input_frames(result)
        if dim == 3:
            from . import surfaces

            written += surfaces.write_surfaces(result, picture=figures)
            if nifti.is_nifti_source(result.sources[0]) and result.input_shapes[0] is not None:
                written += nifti.write_nifti(result)
    for path in written:
        log.info("wrote %s", path)
    return written


def _range_arg(text: str) -> tuple:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}': expected LOW,HIGH (e.g. 0.97,1.03)") \
            from None
    if not 0 < lo < hi:
        raise argparse.ArgumentTypeError(f"'{text}': expected 0 < LOW < HIGH")
    return lo, hi


def main(argv: Optional[list] = None) -> int:
    """``python -m petscavg.postprocess OUTDIR``: redo the post-processing of a finished run."""
    parser = argparse.ArgumentParser(
        prog="python -m petscavg.postprocess",
        description="Redo the pictures, surfaces and resampled volumes of a finished run.")
    parser.add_argument("outdir", help="the run's output folder (with average.h5)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--length-range", type=_range_arg, default=None, metavar="LO,HI",
                        help="colour range of |D Phi|_2 as factors of sqrt(d) (default: data)")
    parser.add_argument("--det-range", type=_range_arg, default=None, metavar="LO,HI",
                        help="colour range of det D Phi (default: from the data)")
    args = parser.parse_args(argv)
    handler = logging.StreamHandler(sys.stdout)
    handler.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger("petscavg")
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)
    root.propagate = False
    if not os.path.exists(os.path.join(args.outdir, "average.h5")):
        sys.stderr.write(f"petscavg.postprocess: error: {args.outdir}: no average.h5 here\n")
        return 2
    postprocess(args.outdir, None, figures=not args.no_figures,
                length_range=args.length_range, det_range=args.det_range)
    return 0


if __name__ == "__main__":
    # run the package's copy of this module, so that the other modules share its objects
    from petscavg.postprocess import main as _main

    sys.exit(_main())
