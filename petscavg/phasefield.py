"""Input phase fields on a grid level: the smoothed mask chi_i and the edge phase field v_i.

Every rank evaluates the shapes' signed distance at its own nodes and applies the profiles of
``kernels.phasefield`` with eps = C h of the level, so the fields are rebuilt consistently on
every level of the hierarchy (section 7).  A shape with a ``phase_fields(level, eps)`` method
(a grey-value input, :class:`~petscavg.segmentation.GreyShape`) computes its own fields: the
Ambrosio-Tortorelli segmentation (4.1) of its grey image on the level.
"""

from __future__ import annotations


from .grid import Level
from .kernels.phasefield import edge_phase_field, smoothed_mask


def input_fields(level: Level, shapes: list, eps: float) -> tuple[list, list]:
    """Global vectors (v_i, chi_i) for every shape.  Collective."""
    points = level.node_coordinates()
    vs, chis = [], []
    for shape in shapes:
        if hasattr(shape, "phase_fields"):  # grey inputs segment themselves (segmentation.py)
            v, chi = shape.phase_fields(level, eps)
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
    for v in vecs:
        v.destroy()
