"""Closed triangulated surfaces as sources (meshio; GIfTI through nibabel) and their
voxelisation: ray parity along x, y and z at the nodes of the working grid with a majority
vote, which tolerates small holes and inconsistent orientation.  Not collective.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os

import numpy as np

from ..errors import UserError
from .paths import GIFTI_SUFFIXES, one_line, file_suffix
from .sources import Source, keep_largest_components, reversal

logger = logging.getLogger(__name__)


# candidate (triangle, column) pairs tested at a time by the voxeliser
_PAIR_CHUNK = 1_000_000


# nodes along the longest side of the raster on which a mesh's moments are measured: the
# working resolution, within these bounds
_MESH_MOMENT_NODES = (65, 129)


def read_mesh(path: str) -> Source:
    suffix = file_suffix(path)
    units = "mesh"
    try:
        if suffix in GIFTI_SUFFIXES:
            import nibabel as nib
            points, faces = nib.load(path).agg_data(("pointset", "triangle"))
            triangles = np.asarray(faces).reshape(-1, 3)
            units = "mm"
            cell_types = ["triangle"]
        else:
            mesh = _meshio_read(path)
            points = mesh.points
            triangles, cell_types = _triangles_of(mesh.cells)
    except UserError:
        raise
    except MemoryError:
        raise
    except Exception as err:  # meshio raises ReadError, ValueError, KeyError, ... on bad files
        raise UserError(f"{path}: cannot read the mesh ({one_line(err)})") from None
    points = np.asarray(points, dtype=float)
    if points.size == 0:
        raise UserError(f"{path}: the mesh has no points")
    if points.ndim != 2 or points.shape[1] != 3:
        raise UserError(f"{path}: the mesh points must be 3D (got shape {points.shape})")
    if triangles.size == 0:
        kinds = ", ".join(cell_types) or "none"
        raise UserError(f"{path}: the mesh has no triangles (cell types: {kinds})")
    if not np.all(np.isfinite(points)):
        raise UserError(f"{path}: the mesh has non-finite point coordinates")
    if triangles.min() < 0 or triangles.max() >= points.shape[0]:
        raise UserError(f"{path}: the mesh's triangles name points it does not have "
                        f"({points.shape[0]} points; damaged file?)")
    points, triangles = _merge_points(points, triangles)
    if triangles.shape[0] == 0:
        raise UserError(f"{path}: every triangle of the mesh is degenerate")
    open_edges, boundary, nonmanifold = _open_edges(triangles)
    if open_edges:
        logger.warning("%s: the mesh is not closed: %d open edges (not shared by exactly two "
                       "triangles: %d on a boundary, %d shared by more); inside/outside is a "
                       "vote of ray parities along x, y and z", path, open_edges, boundary,
                       nonmanifold)
    return Source(path=path, dim=3, units=units, points=points, triangles=triangles)


def _check_off(path: str) -> None:
    """meshio's OFF reader looks for the counts line forever in a file that ends before it:
    UserError for such a file."""
    with open(path, "rb") as f:
        lines = f.read().splitlines()
    for line in lines[1:]:
        line = line.strip()
        if line and not line.startswith(b"#"):
            return
    raise UserError(f"{path}: the OFF file ends before its vertex and face counts (truncated)")


def _check_binary_stl(path: str) -> None:
    """A binary STL (one not starting with ``solid``) has 84 bytes and 50 per triangle:
    UserError for a shorter one (meshio would try to read it as text)."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(84)
    if head[:5].lower() == b"solid" or len(head) < 84:
        if len(head) < 84 and head[:5].lower() != b"solid":
            raise UserError(f"{path}: too short for an STL file ({size} bytes)")
        return
    count = int.from_bytes(head[80:84], "little")
    if size < 84 + 50 * count:
        raise UserError(f"{path}: a binary STL file of {count} triangles has "
                        f"{84 + 50 * count} bytes, this one {size} (truncated or damaged)")


def _meshio_read(path: str):
    """meshio.read, with its messages captured: on a bad file it prints and calls sys.exit."""
    import meshio

    if file_suffix(path) == ".off":
        _check_off(path)
    if file_suffix(path) == ".stl":
        _check_binary_stl(path)
    said = io.StringIO()
    try:
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
            return meshio.read(path)
    except SystemExit:
        raise UserError(f"{path}: cannot read the mesh ({' '.join(said.getvalue().split())})") \
            from None


def _triangles_of(cells) -> tuple[np.ndarray, list[str]]:
    """Triangles of meshio cell blocks: triangles, quads and polygons split, tetra boundaries."""
    parts = [np.zeros((0, 3), dtype=np.int64)]
    types = []
    for block in cells:  # a handful of cell blocks
        kind, data = block.type, np.asarray(block.data, dtype=np.int64)
        types.append(kind)
        if kind.startswith("triangle"):
            parts.append(data[:, :3])
        elif kind.startswith("quad"):
            parts.append(data[:, [0, 1, 2]])
            parts.append(data[:, [0, 2, 3]])
        elif kind.startswith("polygon"):
            parts.extend(data[:, [0, j, j + 1]] for j in range(1, data.shape[1] - 1))
        elif kind.startswith("tetra"):
            faces = data[:, [[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]].reshape(-1, 3)
            _, first, counts = np.unique(np.sort(faces, axis=1), axis=0, return_index=True,
                                         return_counts=True)
            parts.append(faces[np.sort(first[counts == 1])])
    return np.concatenate(parts), types


def _merge_points(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge bit-identical points and drop triangles that become degenerate."""
    unique, inverse = np.unique(points, axis=0, return_inverse=True)
    tri = inverse.reshape(-1)[triangles]
    good = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 2] != tri[:, 0])
    return unique, tri[good]


def edge_counts(faces: np.ndarray) -> np.ndarray:
    """How many triangles use each distinct edge (2 everywhere for a closed manifold surface)."""
    edges = np.sort(np.asarray(faces)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return counts


def _open_edges(triangles: np.ndarray) -> tuple[int, int, int]:
    """Edges not shared by exactly two triangles: (total, on a boundary, non-manifold)."""
    counts = edge_counts(triangles)
    boundary = int(np.count_nonzero(counts == 1))
    nonmanifold = int(np.count_nonzero(counts > 2))
    return boundary + nonmanifold, boundary, nonmanifold


def is_meshio_suffix(path: str) -> bool:
    import meshio

    low = os.path.basename(path).lower()
    return any(low.endswith(ext) for ext in meshio.extension_to_filetypes)


def voxelize_surface(points: np.ndarray, triangles: np.ndarray,
                     shape: tuple[int, int, int]) -> np.ndarray:
    """Inside/outside of a triangulated surface at the nodes of a grid.

    ``points`` (n, 3) are in node-index units, (x, y, z) order: node ``mask[k, j, i]`` sits at
    (i, j, k); ``shape`` is the C-order (nz, ny, nx).  Along each axis the rays through the node
    columns count their crossings with the triangles (a watertight test: shared edges and
    vertices are hit exactly once); a column with an odd count (a ray through a hole) abstains.
    A node is inside when most non-abstaining directions say so (ties: the raw parities of all
    three).  Orientation is not used, so inconsistently oriented meshes are fine.

    Only the nodes inside the points' bounding box are evaluated.
    """
    points = np.asarray(points, dtype=float)
    triangles = np.asarray(triangles, dtype=np.int64)
    shape = tuple(int(n) for n in shape)
    mask = np.zeros(shape, dtype=bool)
    n_xyz = np.array(shape[::-1])
    lo = np.maximum(np.ceil(points.min(axis=0)), 0).astype(int)
    hi = np.minimum(np.floor(points.max(axis=0)), n_xyz - 1).astype(int)
    if np.any(hi < lo) or triangles.shape[0] == 0:
        return mask
    block_xyz = hi - lo + 1
    block = tuple(int(n) for n in block_xyz[::-1])
    local = points - lo
    votes = np.zeros(block, dtype=np.int8)
    valid_count = np.zeros(block, dtype=np.int8)
    raw_votes = np.zeros(block, dtype=np.int8)
    for axis in range(3):
        parity, valid = _ray_parity(local, triangles, block, axis)
        raw_votes += parity
        votes += parity & valid
        valid_count += valid
    inside = 2 * votes > valid_count
    tie = 2 * votes == valid_count
    inside = np.where(tie, raw_votes >= 2, inside)
    mask[tuple(slice(a, b + 1) for a, b in zip(lo[::-1], hi[::-1]))] = inside
    return mask


def _ray_parity(points: np.ndarray, triangles: np.ndarray, shape: tuple[int, ...],
                axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Parity of the crossings before each node along ``axis`` (0 = x, 1 = y, 2 = z).

    Returns (parity, valid) as uint8 arrays of ``shape``; ``valid`` (broadcast along the axis)
    is 1 where the column's total number of crossings is even.
    """
    u_axis, v_axis = (axis + 1) % 3, (axis + 2) % 3
    n_xyz = shape[::-1]
    nu, nv, nw = n_xyz[u_axis], n_xyz[v_axis], n_xyz[axis]
    ids = triangles.copy()
    pu = points[ids, u_axis]
    pv = points[ids, v_axis]
    area = ((pu[:, 1] - pu[:, 0]) * (pv[:, 2] - pv[:, 0])
            - (pv[:, 1] - pv[:, 0]) * (pu[:, 2] - pu[:, 0]))
    ids = ids[area != 0]  # triangles parallel to the ray are never crossed
    flip = area[area != 0] < 0  # make every projected triangle counter-clockwise
    ids[flip] = ids[flip][:, [0, 2, 1]]
    pu, pv, pw = points[ids, u_axis], points[ids, v_axis], points[ids, axis]
    u0 = np.maximum(np.ceil(pu.min(axis=1)), 0).astype(np.int64)
    u1 = np.minimum(np.floor(pu.max(axis=1)), nu - 1).astype(np.int64)
    v0 = np.maximum(np.ceil(pv.min(axis=1)), 0).astype(np.int64)
    v1 = np.minimum(np.floor(pv.max(axis=1)), nv - 1).astype(np.int64)
    cu = np.maximum(u1 - u0 + 1, 0)
    cv = np.maximum(v1 - v0 + 1, 0)
    count = cu * cv
    some = count > 0
    ids, pu, pv, pw, u0, v0, cv, count = (a[some] for a in (ids, pu, pv, pw, u0, v0, cv, count))
    ext = list(shape)
    ext[2 - axis] += 1  # one more slot: crossings beyond the last node
    hit_keys = []
    ends = np.cumsum(count)
    bounds = np.searchsorted(ends, np.arange(_PAIR_CHUNK, ends[-1] if ends.size else 0,
                                             _PAIR_CHUNK), side="right")
    for t0, t1 in zip(np.r_[0, bounds], np.r_[bounds, ids.shape[0]]):  # a few chunks
        if t1 <= t0:
            continue
        c = count[t0:t1]
        tri = np.repeat(np.arange(t0, t1), c)
        first = np.repeat(np.cumsum(c) - c, c)
        local = np.arange(tri.size) - first
        qu = u0[tri] + local // cv[tri]
        qv = v0[tri] + local % cv[tri]
        inside = np.ones(tri.size, dtype=bool)
        weights = []
        for a, b in ((1, 2), (2, 0), (0, 1)):  # edge opposite vertex 0, 1, 2
            weight, on_or_in = _edge_function(ids, pu, pv, tri, a, b, qu, qv)
            inside &= on_or_in
            weights.append(weight)
        tri, qu, qv = tri[inside], qu[inside], qv[inside]
        w = [weight[inside] for weight in weights]
        depth = (w[0] * pw[tri, 0] + w[1] * pw[tri, 1] + w[2] * pw[tri, 2]) / (w[0] + w[1] + w[2])
        slot = np.clip(np.floor(depth).astype(np.int64) + 1, 0, nw)  # first node beyond the hit
        index = [None, None, None]
        index[u_axis], index[v_axis], index[axis] = qu, qv, slot
        hit_keys.append(np.ravel_multi_index(tuple(index[::-1]), ext))
    toggles = np.zeros(int(np.prod(ext)), dtype=np.uint8)
    if hit_keys:
        keys, hits = np.unique(np.concatenate(hit_keys), return_counts=True)
        toggles[keys] = hits & 1
    toggles = toggles.reshape(ext)
    # cumulative parity; uint8 wrap-around keeps the parity (256 is even)
    parity = np.cumsum(toggles, axis=2 - axis, dtype=np.uint8) & 1
    node_slots = [slice(None)] * 3
    node_slots[2 - axis] = slice(0, nw)
    total = [slice(None)] * 3
    total[2 - axis] = slice(nw, nw + 1)
    valid = (parity[tuple(total)] == 0).astype(np.uint8)
    return parity[tuple(node_slots)], np.broadcast_to(valid, shape)


def _edge_function(ids: np.ndarray, pu: np.ndarray, pv: np.ndarray, tri: np.ndarray, a: int,
                   b: int, qu: np.ndarray, qv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge function of edge a -> b of counter-clockwise triangles at query columns.

    Evaluated from the endpoint with the smaller vertex id, so that the two triangles sharing
    an edge get exactly opposite values; a point on the edge belongs to the triangle for which
    the edge points "up" (or right, if horizontal): a top-left style tie rule.
    Returns the value and whether the point is on the inner side (or on the edge and owned).
    """
    ia, ib = ids[tri, a], ids[tri, b]
    swap = ia > ib
    first = np.where(swap, b, a)
    second = np.where(swap, a, b)
    fu, fv = pu[tri, first], pv[tri, first]
    su, sv = pu[tri, second], pv[tri, second]
    e = (su - fu) * (qv - fv) - (sv - fv) * (qu - fu)
    e = np.where(swap, -e, e)
    du = pu[tri, b] - pu[tri, a]
    dv = pv[tri, b] - pv[tri, a]
    owned = (dv > 0) | ((dv == 0) & (du > 0))
    return e, (e > 0) | ((e == 0) & owned)


def voxelize_mesh(source: Source, frame_matrix: np.ndarray, frame_offset: np.ndarray,
                   resolution: int) -> np.ndarray:
    """Inside/outside of a mesh source at the resolution^3 nodes of Omega."""
    omega = np.linalg.solve(frame_matrix, (source.points - frame_offset).T).T
    return voxelize_surface(omega * (resolution - 1), source.triangles, (resolution,) * 3)


def mesh_moment_raster(source: Source, resolution: int,
                        components: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh voxelised on a raster of its bounding box, for moments: (mask, matrix, offset)."""
    lo, hi = source.points.min(axis=0), source.points.max(axis=0)
    nodes = min(max(resolution, _MESH_MOMENT_NODES[0]), _MESH_MOMENT_NODES[1])
    step = float(np.max(hi - lo)) / (nodes - 1)
    origin = lo - step
    shape_xyz = np.ceil((hi - lo) / step).astype(int) + 3
    mask = voxelize_surface((source.points - origin) / step, source.triangles,
                            tuple(shape_xyz[::-1]))
    mask = keep_largest_components(mask, components)
    if not mask.any():
        raise UserError(f"{source.path}: the mesh encloses no volume (is it a closed surface?)")
    return mask, step * reversal(3), origin
