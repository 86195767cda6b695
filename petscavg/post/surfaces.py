"""Triangle surfaces of a 3D result: the average shape, and each input coloured by its distance.

* ``average_surface.stl``, ``.ply``, ``.vtu``: the boundary of the average object, the 1/2
  level set of ``average_mask`` by marching cubes (``skimage.measure.marching_cubes``), in the
  *physical coordinates of input 0*: Omega is mapped by input 0's frame (y = offset + matrix @ x;
  for generated inputs the frame is the identity, so the coordinates are Omega's).  The grid is
  padded by one node of empty space, so the surface is closed; the triangles are oriented with
  outward normals.
* ``input_<i>_surface.vtu``: the boundary of input i's mask ``mask_i`` (1/2 level set), in
  input i's physical coordinates (frame i), with point data ``distance``: the signed distance
  of the point's image under Phi_i to the average surface, negative inside the average object
  (the paper's figure 8.7).  It is evaluated in the average's frame, in Omega: the point x is
  mapped to Phi_i(x) = x + u_i(x) (``displacement_i`` interpolated linearly), its distance to
  the average surface is the exact distance to the nearest of the triangles whose centroids
  are nearest (a KD-tree), its sign that of 1/2 - average_mask there; the value is then scaled
  by the isotropic scale of frame i (all inputs share one scale: one common box is mapped onto
  Omega) into physical units.
* ``surfaces.json``: units, enclosed volume and area of the average surface (and two grid
  estimates of its volume), and per input the mean, RMS and largest |distance|;
* ``surfaces.png`` (with the figures): the average and the input surfaces coloured by
  distance (:func:`petscavg.post.figures.surface_figure`).

Not collective: called on rank 0 by :func:`petscavg.postprocess.postprocess`.
"""

from __future__ import annotations

import json
import logging
import os
from typing import Optional

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .result import Result
from ..inputs.placement import Frame
from ..output.atomic import atomic_path, write_text

log = logging.getLogger(__name__)

# candidate triangles (nearest centroids) per query point, and query points per batch
_CANDIDATES = 8
_BATCH = 65536


def marching_surface(field: np.ndarray, h: float, level: float = 0.5, step: int = 1
                     ) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Closed, outward-oriented level-set surface of a node field on Omega (C order (z, y, x)).

    Returns (points (m, 3) in Omega, x, y, z order; triangles (t, 3)), or None when the field
    does not cross ``level`` (the field is taken as below the level outside Omega).  ``step``
    > 1 marches over coarser cubes (fewer triangles, for pictures).
    """
    from skimage import measure

    padded = np.pad(np.asarray(field, dtype=float), 1, mode="constant", constant_values=0.0)
    if not padded.min() < level < padded.max():
        return None
    verts, faces, _, _ = measure.marching_cubes(padded, level=level, spacing=(h, h, h),
                                                step_size=step, allow_degenerate=False)
    points = verts[:, ::-1] - h  # (z, y, x) -> (x, y, z), and undo the padding
    faces = np.asarray(faces, dtype=np.int64)
    if enclosed_volume(points, faces) < 0:
        faces = faces[:, ::-1]
    return np.ascontiguousarray(points), np.ascontiguousarray(faces)


def to_physical(points: np.ndarray, faces: np.ndarray, frame: Frame
                ) -> tuple[np.ndarray, np.ndarray]:
    """Points mapped by ``frame``; triangles reversed if the frame reverses orientation."""
    if np.linalg.det(frame.matrix) < 0:
        faces = faces[:, ::-1]
    return frame.to_physical(points), faces


def enclosed_volume(points: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by a closed triangle surface (positive for outward normals)."""
    a, b, c = (points[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def surface_area(points: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (points[faces[:, k]] for k in range(3))
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(np.einsum("...i,...i", p - a, ab) / np.maximum(np.einsum("...i,...i", ab, ab),
                                                                1e-300), 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * ab, axis=-1)


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray,
                            c: np.ndarray) -> np.ndarray:
    """Distance from points p to triangles (a, b, c), broadcast over leading axes.

    The projection onto the triangle's plane is the closest point when it falls inside the
    triangle (barycentric coordinates >= 0); otherwise the closest point is on an edge.
    """
    ab, ac, ap = b - a, c - a, p - a
    d00 = np.einsum("...i,...i", ab, ab)
    d01 = np.einsum("...i,...i", ab, ac)
    d11 = np.einsum("...i,...i", ac, ac)
    d20 = np.einsum("...i,...i", ap, ab)
    d21 = np.einsum("...i,...i", ap, ac)
    denom = d00 * d11 - d01 * d01
    good = denom > 1e-30 * np.maximum(d00 * d11, 1e-300)
    safe = np.where(good, denom, 1.0)
    v = (d11 * d20 - d01 * d21) / safe
    w = (d00 * d21 - d01 * d20) / safe
    inside = good & (v >= 0) & (w >= 0) & (v + w <= 1)
    normal = np.cross(ab, ac)
    plane = np.abs(np.einsum("...i,...i", ap, normal)) / np.maximum(
        np.linalg.norm(normal, axis=-1), 1e-300)
    edges = np.minimum(np.minimum(_segment_distance(p, a, b), _segment_distance(p, b, c)),
                       _segment_distance(p, c, a))
    return np.where(inside, plane, edges)


def surface_distance(queries: np.ndarray, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned distance from query points to a triangle surface (same coordinates)."""
    centroids = points[faces].mean(axis=1)
    tree = cKDTree(centroids)
    k = min(_CANDIDATES, faces.shape[0])
    out = np.empty(queries.shape[0])
    for start in range(0, queries.shape[0], _BATCH):  # bounded memory for big surfaces
        q = queries[start:start + _BATCH]
        _, nearest = tree.query(q, k=k)
        nearest = nearest.reshape(q.shape[0], k)
        tri = points[faces[nearest]]  # (m, k, 3 corners, 3)
        dist = point_triangle_distance(q[:, None, :], tri[:, :, 0], tri[:, :, 1], tri[:, :, 2])
        out[start:start + q.shape[0]] = dist.min(axis=1)
    return out


def sample_nodes(field: np.ndarray, h: float, points: np.ndarray, cval: float) -> np.ndarray:
    """A node field (C order) interpolated linearly at Omega points (m, d), x, y, z order."""
    coords = (np.asarray(points, dtype=float) / h)[:, ::-1].T
    return ndimage.map_coordinates(np.asarray(field, dtype=float), coords, order=1,
                                   mode="constant", cval=cval, prefilter=False)


def deform(points: np.ndarray, displacement: np.ndarray, h: float) -> np.ndarray:
    """Phi(x) = x + u(x) at Omega points, u (C order, components x, y, z last) interpolated."""
    d = points.shape[1]
    coords = (points / h)[:, ::-1].T
    u = np.stack([ndimage.map_coordinates(displacement[..., k], coords, order=1, mode="nearest",
                                          prefilter=False) for k in range(d)], axis=1)
    return points + u


def signed_distance(queries: np.ndarray, points: np.ndarray, faces: np.ndarray,
                    average_mask: np.ndarray, h: float) -> np.ndarray:
    """Signed distance (Omega units) from Omega points to the average surface: < 0 inside."""
    inside = sample_nodes(average_mask, h, queries, cval=0.0) > 0.5
    dist = surface_distance(queries, points, faces)
    return np.where(inside, -dist, dist)


def _write_mesh(path: str, points: np.ndarray, faces: np.ndarray,
                point_data: Optional[dict] = None) -> str:
    import meshio

    formats = {".stl": "stl", ".ply": "ply", ".vtu": "vtu"}
    kind = formats[os.path.splitext(path)[1]]
    mesh = meshio.Mesh(points, [("triangle", np.asarray(faces, dtype=np.int32))],
                       point_data=point_data or {})
    with atomic_path(path) as tmp:
        meshio.write(tmp, mesh, file_format=kind, **({"binary": True} if kind == "stl" else {}))
    return path


def write_surfaces(result: Result, picture: bool = True) -> list[str]:
    """All surface files of a 3D result (module docstring); returns the paths written."""
    if result.dim != 3:
        return []
    h = result.h
    average_mask = result["average_mask"]
    average = marching_surface(average_mask, h)
    if average is None:
        log.warning("%s: average_mask never reaches 1/2: no average surface", result.path)
        return []
    points, faces = average
    frame0 = result.frames[0]
    phys_points, phys_faces = to_physical(points, faces, frame0)
    written = [_write_mesh(os.path.join(result.outdir, "average_surface" + ext), phys_points,
                           phys_faces) for ext in (".stl", ".ply", ".vtu")]
    summary = {
        "units": frame0.units,
        "frame": "input 0's physical coordinates",
        "average": {
            "points": int(points.shape[0]), "triangles": int(faces.shape[0]),
            "volume": enclosed_volume(phys_points, phys_faces),
            "area": surface_area(phys_points, phys_faces),
            # two grid estimates of the same volume: the integral of the (diffuse) mask, and
            # the nodes above 1/2 times the cell volume
            "average_mask_integral": float(average_mask.sum() * (h * result.scale(0)) ** 3),
            "average_mask_above_half": float((average_mask > 0.5).sum()
                                             * (h * result.scale(0)) ** 3),
        },
        "inputs": [],
    }
    for i in range(result.n_shapes):
        surface = _input_surface(result, i, points, faces, average_mask)
        if surface is None:
            log.warning("%s: mask_%d never reaches 1/2: no surface for input %d", result.path,
                        i, i)
            summary["inputs"].append(None)
            continue
        x, tri, distance = surface
        px, ptri = to_physical(x, tri, result.frames[i])
        path = os.path.join(result.outdir, f"input_{i}_surface.vtu")
        written.append(_write_mesh(path, px, ptri, {"distance": distance}))
        summary["inputs"].append({
            "source": result.sources[i], "units": result.frames[i].units,
            "points": int(x.shape[0]), "triangles": int(tri.shape[0]),
            "mean_abs_distance": float(np.mean(np.abs(distance))),
            "rms_distance": float(np.sqrt(np.mean(distance**2))),
            "max_abs_distance": float(np.max(np.abs(distance))),
        })
    path = os.path.join(result.outdir, "surfaces.json")
    write_text(path, json.dumps(summary, indent=1))
    written.append(path)
    if picture:
        written.append(_picture(result, average_mask, faces.shape[0]))
    return written


def _input_surface(result: Result, i: int, points: np.ndarray, faces: np.ndarray,
                   average_mask: np.ndarray, step: int = 1):
    """Input i's surface in Omega and the signed distance (physical units) of its image."""
    surface = marching_surface(result[f"mask_{i}"], result.h, step=step)
    if surface is None:
        return None
    x, tri = surface
    image = deform(x, result[f"displacement_{i}"], result.h)
    distance = signed_distance(image, points, faces, average_mask, result.h) * result.scale(i)
    return x, tri, distance


def _picture(result: Result, average_mask: np.ndarray, triangles: int) -> str:
    """``surfaces.png``: coarser surfaces when the full ones would be slow to draw."""
    from .figures import PICTURE_TRIANGLES, surface_figure

    step = 1
    while triangles / step**2 > PICTURE_TRIANGLES and result.n // (2 * step) >= 16:
        step *= 2
    average = marching_surface(average_mask, result.h, step=step)
    inputs = []
    for i in range(result.n_shapes):
        surface = _input_surface(result, i, *average, average_mask, step=step)
        if surface is not None:
            inputs.append((i, *surface))
    return surface_figure(result, average, inputs)
