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

Only rank 0 reads and writes (serial h5py); the outcome is broadcast, so that a failure on
rank 0 raises :class:`~petscavg.post.result.PostprocessError` on every rank instead of
leaving the others waiting.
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
from .result import Result, mpi_comm, run_on_root

log = logging.getLogger(__name__)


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
    written: list[str] = []
    if figures:
        written += pictures.figure_files(outdir, length_range=length_range,
                                         det_range=det_range)
    with Result(outdir) as result:
        dim = result.dim
        written += nifti.write_input_frames(result)
        if dim == 3:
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
