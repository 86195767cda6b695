"""Post-processing of a finished run: pictures, surfaces, NIfTI volumes, fields on the inputs.

Everything here reads the files of a run (layout: :mod:`petscavg.output.fields`), never the
solver's objects, so it can be redone on a finished run::

    python -m petscavg.post OUTDIR [--no-figures] [--length-range 0.97,1.03]
                                   [--det-range 0.97,1.03]

What is written into OUTDIR (each module's docstring says how):

* all runs: ``inputs.png``, ``average.png``, ``deformations.png``, ``energy.png``
  (:mod:`petscavg.post.figures`), and ``input_frame_<i>.h5`` for every input read from a
  raster (:mod:`petscavg.post.nifti`);
* 3D runs: ``average_surface.stl/.ply/.vtu``, ``input_<i>_surface.vtu``, ``surfaces.json``
  and (with the figures) ``surfaces.png`` (:mod:`petscavg.post.surfaces`);
* 3D runs whose input 0 is a NIfTI file: ``average_mask.nii.gz``, ``average_mask_prob.nii.gz``
  and ``deformed_mask_<i>.nii.gz`` on input 0's voxel grid (:mod:`petscavg.post.nifti`).

The pieces (each figure, the surfaces, the fields on the inputs, the NIfTI volumes) are
independent: they are spread over the ranks, each read from the files with serial h5py, and
every outcome is shared, so that a failure on any rank raises on every rank (there as
:class:`~petscavg.post.result.PostprocessError`) instead of leaving the others waiting.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Optional

from ..logs import configure_logging
from . import figures as pictures
from . import nifti, surfaces
from .result import Result, mpi_comm, run_on_root, run_spread

log = logging.getLogger(__name__)


def postprocess(outdir: str, comm=None, figures: bool = True,
                length_range: Optional[tuple] = None,
                det_range: Optional[tuple] = None) -> list[str]:
    """Write every post-processing product of the run in ``outdir``; returns the paths (rank 0).

    2D: the figures (if ``figures``) and the fields on each input's raster; 3D in addition
    the surfaces and, when input 0 is a NIfTI file, the NIfTI volumes.  ``length_range`` and
    ``det_range`` are the colour ranges of |D Phi|_2 and det D Phi as factors of the isometry
    value (``(0.97, 1.03)`` is the paper's figure 2.4); None picks them from the data.
    Collective: the pieces are spread over the ranks; a failure raises on every rank.
    """
    comm = mpi_comm(comm)
    # what the run holds decides the pieces; read on rank 0, whose failure ends every rank
    kind = comm.bcast(run_on_root(comm, lambda: _kind(outdir)), root=0)
    done = run_spread(comm, _tasks(outdir, kind, figures, length_range, det_range))
    if done is None:
        return None
    written = [p for paths in done for p in paths]
    for path in written:
        log.info("wrote %s", path)
    return written


def _kind(outdir: str) -> tuple[int, bool, list]:
    """The run's dimension, whether its input 0 is a NIfTI volume with a raster, and the
    inputs that have a raster of their own."""
    with Result(outdir) as result:
        return result.dim, (result.dim == 3 and nifti.is_nifti_source(result.sources[0])
                            and result.input_shapes[0] is not None), \
            nifti.raster_inputs(result)


def _tasks(outdir: str, kind: tuple[int, bool, list], figures: bool, length_range,
           det_range) -> list:
    """The independent pieces of the post-processing, the costliest first."""
    dim, nifti_input, rasters = kind

    def on_result(work):
        def run() -> list[str]:
            with Result(outdir) as result:
                return list(work(result))
        return run

    tasks = []
    if dim == 3:
        tasks.append(on_result(lambda r: surfaces.write_surfaces(r, picture=figures)))
    if figures:
        tasks += pictures.figure_tasks(outdir, length_range=length_range, det_range=det_range)
    # one piece per input raster: 5 kidney CTs of 512^2 x 261 voxels are minutes otherwise
    tasks += [on_result(lambda r, i=i: nifti.write_input_frame(r, i)) for i in rasters]
    if nifti_input:
        tasks.append(on_result(nifti.write_nifti))
    return tasks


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
    """``python -m petscavg.post OUTDIR``: redo the post-processing of a finished run."""
    parser = argparse.ArgumentParser(
        prog="python -m petscavg.post",
        description="Redo the pictures, surfaces and resampled volumes of a finished run.")
    parser.add_argument("outdir", help="the run's output folder (with average.h5)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--length-range", type=_range_arg, default=None, metavar="LO,HI",
                        help="colour range of |D Phi|_2 as factors of sqrt(d) (default: data)")
    parser.add_argument("--det-range", type=_range_arg, default=None, metavar="LO,HI",
                        help="colour range of det D Phi (default: from the data)")
    args = parser.parse_args(argv)
    configure_logging(mpi_comm(None).rank)
    if not os.path.exists(os.path.join(args.outdir, "average.h5")):
        sys.stderr.write(f"petscavg.post: error: {args.outdir}: no average.h5 here\n")
        return 2
    postprocess(args.outdir, None, figures=not args.no_figures,
                length_range=args.length_range, det_range=args.det_range)
    return 0
