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


def destroy_all(vecs: list) -> None:
    """Destroy every vector of ``vecs``.  Collective."""
    for v in vecs:
        v.destroy()
