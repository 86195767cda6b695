"""Input phase fields on a grid level: the smoothed mask chi_i and the edge phase field v_i.

Every rank evaluates the shapes' signed distance at its own nodes and applies the profiles of
``kernels.phasefield`` with eps = C h of the level, so the fields are rebuilt consistently on
every level of the hierarchy (section 7).  Grey-value inputs
(:class:`~petscavg.inputs.grey.GreyShape`) get their fields from ``segment(level, shape, eps)``,
which the solver layer provides (the Ambrosio-Tortorelli segmentation (4.1) of the grey image
on the level, :func:`petscavg.solvers.segmentation.segmented_fields`).
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from ..grid.level import Level
from ..inputs.grey import GreyShape
from ..kernels.phasefield import edge_phase_field, smoothed_mask


def input_fields(level: Level, shapes: list, eps: float,
                 segment: Optional[Callable] = None) -> tuple[list, list]:
    """Global vectors (v_i, chi_i) for every shape.  Collective."""
    points = level.node_coordinates()
    vs, chis = [], []
    for shape in shapes:
        if isinstance(shape, GreyShape):
            if segment is None:
                raise ValueError(f"{shape.name}: a grey input needs a segmentation")
            v, chi = segment(level, shape, eps)
        else:
            sdf = shape.signed_distance(points)
            v = level.da.createGlobalVec()
            chi = level.da.createGlobalVec()
            v.setArray(edge_phase_field(sdf, eps))
            chi.setArray(smoothed_mask(sdf, eps))
        vs.append(v)
        chis.append(chi)
    return vs, chis


def owned_box(levels: list[Level]) -> tuple[np.ndarray, np.ndarray]:
    """The box of Omega (x, y, z order) that holds this rank's owned nodes on every level."""
    lo = np.full(levels[0].dim, np.inf)
    hi = np.full(levels[0].dim, -np.inf)
    for level in levels:
        ranges = np.array(level.da.getRanges(), dtype=float)  # (d, 2): [start, end)
        lo = np.minimum(lo, ranges[:, 0] * level.h)
        hi = np.maximum(hi, (ranges[:, 1] - 1) * level.h)
    return lo, hi


def distribute_distances(shapes: list, levels: list[Level], comm) -> None:
    """Give every rank the block of each mask shape's signed distance that its own nodes
    read on every level (:func:`owned_box`), computed on rank 0 one shape at a time, then
    drop the rasters: memory per rank O(N / p) for the inputs, not O(N).  Grey shapes keep
    their rasters on every rank (their segmentation reads the grey values on each level).
    Rank 0 must hold the rasters (it read the inputs).  Collective."""
    mpi = comm.tompi4py()
    boxes = mpi.gather(owned_box(levels), root=0)
    for i, shape in enumerate(shapes):
        if isinstance(shape, GreyShape) or shape.distributed:  # (a second run: done)
            continue
        if mpi.rank == 0:
            for rank, (lo, hi) in enumerate(boxes):
                start, block = shape.distance_block(lo, hi)
                if rank == 0:
                    mine = start, block
                else:
                    mpi.send((start, block.shape), dest=rank, tag=2 * i)
                    mpi.Send(block, dest=rank, tag=2 * i + 1)
            start, block = mine
        else:
            start, size = mpi.recv(source=0, tag=2 * i)
            block = np.empty(size, dtype=np.float64)
            mpi.Recv(block, source=0, tag=2 * i + 1)
        shape.set_local(start, block)


def release_rasters(shapes: list) -> None:
    """Drop every mask shape's raster once the run no longer needs it (after the rigid
    start, which reads them on rank 0).  Not collective."""
    for shape in shapes:
        if not isinstance(shape, GreyShape):
            shape.release()


def destroy_all(vecs: list) -> None:
    """Destroy every vector of ``vecs``.  Collective."""
    for v in vecs:
        v.destroy()
