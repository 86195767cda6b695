"""Read input shapes from files and place them in one common frame in Omega = [0, 1]^d.

Formats
-------
* 2D raster images (pillow): PNG, GIF, TIFF, BMP, PGM/PPM/PBM, JPEG.  Colour becomes grey
  (ITU-R 601 luma); an alpha channel is used when the colour is uniform.  An image with two
  values is a binary mask; a grey image is thresholded at ``threshold`` (a value in [0, 1] of
  the intensity normalised to its own min..max) or at Otsu's threshold.  The object is the
  brighter phase unless most of the image border is bright; then it is the darker phase.
* 3D volumes: NIfTI ``.nii``/``.nii.gz`` (nibabel, world coordinates from the affine);
  ``.npy``/``.npz`` and HDF5 ``.h5``/``.hdf5`` voxel arrays (``file.npz:name`` or
  ``file.h5:/group/dataset`` picks an array, else the first one).  Volumes (and 2D arrays) are
  label maps: ``label="nonzero"`` keeps every value > 0, ``label="1,2"`` those values; with
  ``threshold`` a grey volume is thresholded like an image instead (brighter phase).
* Closed triangulated surfaces (meshio: STL, OBJ, PLY, OFF, VTK, VTU, Gmsh, ...; GIfTI through
  nibabel).  Quads and polygons are split into triangles, tetrahedral meshes give their
  boundary.  The surface is voxelised at the nodes of the working grid by ray parity along x,
  y and z with a majority vote, which tolerates small holes and inconsistent orientation.

``components=k > 0`` keeps the k largest connected components (26- / 8-connectivity).

With ``grey=True`` (or the option ``-grey 1``) an image keeps its grey values as well: the
shape is a :class:`~petscavg.segmentation.GreyShape` whose mask is the thresholded image as
above and whose grey raster (scaled so that the mean grey value of the background is 0 and
that of the object 1, whichever phase is brighter in the image) is resampled in the same
way (anti-aliased, linear interpolation, border values continued); its input phase fields come
from the Ambrosio-Tortorelli segmentation of the grey values on each level.  Other inputs are
read as masks.

Physical coordinates (always listed in (x, y[, z]) order)
-------------------------------------------------------
* Images and 2D arrays: the pixel in row r, column c has its centre at x = c, y = r (unit
  "pixel" for images, "voxel" for arrays).  x runs to the right along a row and y runs *down*
  the image, so a returned mask (a (y, x) array) is the image resampled, not flipped: shown
  with ``imshow(mask, origin="upper")`` it looks like the input.
* NIfTI: after ``nibabel.as_closest_canonical``, voxel (i, j, k) sits at
  ``affine @ (i, j, k, 1)``, nibabel's RAS+ world coordinates in the header's spatial unit
  ("mm" when unset).  Spacing and axis directions (even oblique ones) are honoured.
* 3D arrays (C order (z, y, x)): voxel a[k, j, i] sits at (x, y, z) = (i, j, k), unit "voxel".
* Meshes: vertex coordinates as stored (unit "mesh": the formats carry no unit; "mm" for GIfTI).

Placement
---------
Every shape is moved rigidly into a common aligned space (:mod:`petscavg.frame`: none,
centroid, principal), the common bounding box plus ``margin`` is scaled isotropically onto Omega
and centred, and each shape is resampled on the ``resolution``^d nodes w = h (i, j, k),
h = 1 / (resolution - 1), so that ``MaskShape.origin = 0`` and ``spacing = h``.  Rasters are
smoothed by a Gaussian before linear interpolation and thresholding at 1/2 (sigma = max(1/2,
(f - 1)/2) source voxels for a downsampling factor f, as in skimage's anti-aliasing); meshes are
evaluated at the nodes.  ``MaskShape.frame`` maps Omega back to the input's *original* physical
coordinates, undoing its alignment.

Not collective: pure numpy, deterministic, the same result on every rank.
"""

from __future__ import annotations

import contextlib
import glob
import io
import logging
import os
import re
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy import ndimage

from . import frame as frames
from .errors import UserError
from .shapes import MaskShape

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".gif", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".pbm", ".pnm",
                  ".jpg", ".jpeg")
NIFTI_SUFFIXES = (".nii", ".nii.gz")
ARRAY_SUFFIXES = (".npy", ".npz", ".h5", ".hdf5")
GIFTI_SUFFIXES = (".gii", ".gii.gz")

# candidate (triangle, column) pairs tested at a time by the voxeliser
_PAIR_CHUNK = 1_000_000
# nodes along the longest side of the raster on which a mesh's moments are measured: the
# working resolution, within these bounds
_MESH_MOMENT_NODES = (65, 129)


# ---------------------------------------------------------------------------------------------
# Input lists


def expand_inputs(items: list[str]) -> list[str]:
    """Expand globs (sorted) and list files (``.txt``, one path per line) into file paths.

    Lines of a list file are paths relative to the list file's folder (absolute paths and
    ``~`` are kept); blank lines and lines starting with ``#`` are skipped; lines may be globs
    or list files themselves.  Other items are returned unchanged (their existence is checked
    when they are read).  A glob that matches nothing is a UserError.
    """
    out: list[str] = []
    for item in items:
        out.extend(_expand(item, depth=0))
    return out


def _expand(item: str, depth: int) -> list[str]:
    if depth > 8:
        raise UserError(f"{item}: list files nest more than 8 deep (does a list include itself?)")
    item = os.path.expanduser(item)
    if glob.has_magic(item):
        matches = sorted(glob.glob(item))
        if not matches:
            raise UserError(f"{item}: no file matches this pattern")
        return [p for m in matches for p in _expand_file(m, depth)]
    return _expand_file(item, depth)


def _expand_file(path: str, depth: int) -> list[str]:
    if not path.lower().endswith(".txt"):
        return [path]
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        raise UserError(f"{path}: no such list file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(f"{path}: cannot read the list file ({_one_line(err)})") from None
    base = os.path.dirname(path)
    out = []
    for line in lines:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        line = os.path.expanduser(line)
        out.extend(_expand(line if os.path.isabs(line) else os.path.join(base, line), depth + 1))
    if not out:
        raise UserError(f"{path}: the list file names no input")
    return out


# ---------------------------------------------------------------------------------------------
# Sources: what a file holds, in its physical coordinates


@dataclass
class _Source:
    """One input before placement.

    A raster has a boolean ``mask`` (array axes as stored, cropped to the object) whose index
    n sits at ``matrix @ n + offset``; a mesh has merged ``points`` and ``triangles``.
    """

    path: str
    dim: int
    units: str
    mask: Optional[np.ndarray] = None
    matrix: Optional[np.ndarray] = None
    offset: Optional[np.ndarray] = None
    points: Optional[np.ndarray] = None
    triangles: Optional[np.ndarray] = None
    # the input's own whole raster (see _own_raster); None for meshes
    raster_shape: Optional[tuple] = None
    raster_affine: Optional[np.ndarray] = None
    # grey images read with grey=True: the whole grey raster (scaled: background 0, object 1;
    # not cropped, so its index 0 sits at grey_offset) and the mask's threshold in its units
    grey: Optional[np.ndarray] = None
    grey_offset: Optional[np.ndarray] = None
    grey_threshold: float = 0.5

    @property
    def is_mesh(self) -> bool:
        return self.points is not None


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _suffix(path: str) -> str:
    low = path.lower()
    for double in (".nii.gz", ".gii.gz"):
        if low.endswith(double):
            return double
    return os.path.splitext(low)[1]


_DATASET = re.compile(r"^(?P<file>.+\.(?:h5|hdf5|npz)):(?P<key>.+)$", re.IGNORECASE)


def _split_dataset(path: str) -> tuple[str, Optional[str]]:
    """``file.h5:/group/data`` -> ("file.h5", "/group/data"); other paths -> (path, None)."""
    m = _DATASET.match(path)
    if m and not os.path.exists(path):
        return m.group("file"), m.group("key")
    return path, None


def _check_file(path: str) -> None:
    if not os.path.exists(path):
        raise UserError(f"{path}: no such file")
    if os.path.isdir(path):
        raise UserError(f"{path}: is a folder, not a file")
    if not os.access(path, os.R_OK):
        raise UserError(f"{path}: permission denied")


def _parse_labels(label: str) -> Optional[np.ndarray]:
    """None for "nonzero", else the label values of a comma list."""
    if label.strip().lower() == "nonzero":
        return None
    try:
        values = [float(v) for v in label.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values:
        raise UserError(f"label '{label}': expected 'nonzero' or a comma list of label values")
    return np.array(values)


def _format_values(values: np.ndarray, limit: int = 20) -> str:
    shown = ", ".join(f"{v:g}" for v in values[:limit])
    return shown + (f", ... ({values.size} values)" if values.size > limit else "")


def _select_labels(path: str, values: np.ndarray, labels: Optional[np.ndarray]) -> np.ndarray:
    """Object mask of a label map: all values > 0, or the given labels (each must occur)."""
    if labels is None:
        return values > 0
    missing = [v for v in labels if not np.any(values == v)]
    if missing:
        present = np.unique(values)
        which = "label" if len(missing) == 1 else "labels"
        verb = "does" if len(missing) == 1 else "do"
        raise UserError(f"{path}: {which} {_format_values(np.array(missing))} {verb} not occur "
                        f"(labels present: {_format_values(present)})")
    return np.isin(values, labels)


def _threshold_intensity(path: str, intensity: np.ndarray, threshold: Optional[float],
                         border_rule: bool) -> np.ndarray:
    """Foreground of a grey image: normalised intensity > threshold (Otsu's if None).

    With two values the threshold lies between them.  ``border_rule``: the object is the
    darker phase when most of the image border is in the brighter one.
    """
    lo, hi = float(intensity.min()), float(intensity.max())
    if not hi > lo:
        raise UserError(f"{path}: the image is uniform (every value is {lo:g}): no object")
    norm = (intensity - lo) / (hi - lo)
    t = _intensity_threshold(norm, threshold)
    bright = norm > t
    if border_rule:
        edges = [bright[0], bright[-1], bright[1:-1, 0], bright[1:-1, -1]]
        border = np.concatenate([e.ravel() for e in edges])
        if border.mean() > 0.5:
            return ~bright
    return bright


def _intensity_threshold(norm: np.ndarray, threshold: Optional[float]) -> float:
    """``threshold``, or Otsu's threshold of normalised intensities (1/2 for two values)."""
    if threshold is not None:
        return threshold
    if np.count_nonzero((norm > 0) & (norm < 1)) == 0:
        return 0.5
    from skimage.filters import threshold_otsu
    return float(threshold_otsu(norm))


def _crop(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The object's bounding box of ``mask`` and the index of its first voxel."""
    start, stop = [], []
    for axis in range(mask.ndim):
        other = tuple(a for a in range(mask.ndim) if a != axis)
        nz = np.flatnonzero(np.any(mask, axis=other))
        start.append(nz[0])
        stop.append(nz[-1] + 1)
    box = tuple(slice(a, b) for a, b in zip(start, stop))
    return np.ascontiguousarray(mask[box]), np.array(start, dtype=float)


def keep_largest_components(mask: np.ndarray, count: int) -> np.ndarray:
    """Keep the ``count`` largest connected components (full connectivity); 0 keeps all.

    Ties in size are broken by the order of first appearance (C order), so the result is
    deterministic.
    """
    if count <= 0:
        return mask
    structure = ndimage.generate_binary_structure(mask.ndim, mask.ndim)
    labelled, n = ndimage.label(mask, structure=structure)
    if n <= count:
        return mask
    sizes = np.bincount(labelled.ravel())[1:]
    kept = np.argsort(-sizes, kind="stable")[:count] + 1
    logger.debug("kept %d of %d components (sizes %s)", count, n, sizes[kept - 1].tolist())
    return np.isin(labelled, kept)


def _raster_source(path: str, mask: np.ndarray, matrix: np.ndarray, offset: np.ndarray,
                   units: str, components: int, what: str) -> _Source:
    """Crop, keep components and check a selected mask; index n sits at matrix @ n + offset."""
    if not mask.any():
        raise UserError(f"{path}: the object mask is empty after {what}")
    if mask.all():
        raise UserError(f"{path}: the object fills the whole image after {what} (no background)")
    mask, start = _crop(mask)
    if components:
        mask = keep_largest_components(mask, components)
        mask, start2 = _crop(mask)
        start = start + start2
    matrix = np.asarray(matrix, dtype=float)
    return _Source(path=path, dim=mask.ndim, units=units, mask=mask, matrix=matrix,
                   offset=np.asarray(offset, dtype=float) + matrix @ start)


# pixel (row, column) -> (x, y) = (column, row); array index (k, j, i) -> (x, y, z) = (i, j, k)
def _reversal(dim: int) -> np.ndarray:
    return np.eye(dim)[::-1].copy()


def _luma(rgb: np.ndarray) -> np.ndarray:
    return rgb[..., :3].astype(float) @ np.array([0.299, 0.587, 0.114])


def _read_image(path: str, labels: Optional[np.ndarray], threshold: Optional[float],
                components: int, keep_grey: bool = False) -> _Source:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            frames_count = getattr(im, "n_frames", 1)
            im.seek(0)
            mode = im.mode
            raw = np.asarray(im)
            alpha = None
            if mode in ("RGBA", "LA", "PA", "RGBa", "La") or "transparency" in im.info:
                rgba = np.asarray(im.convert("RGBA"))
                grey, alpha = _luma(rgba), rgba[..., 3].astype(float)
            elif raw.ndim == 2 and mode != "P":
                grey = raw.astype(float)
            else:
                grey = _luma(np.asarray(im.convert("RGB")))
    except UnidentifiedImageError:
        raise UserError(f"{path}: not a readable image") from None
    except (OSError, ValueError, SyntaxError) as err:
        raise UserError(f"{path}: cannot read the image ({_one_line(err)})") from None
    if frames_count > 1:
        logger.warning("%s: the image has %d frames; only the first is read", path, frames_count)
    if labels is not None:
        values = raw if raw.ndim == 2 else grey  # palette indices for palette images
        mask = _select_labels(path, values, labels)
        what = "label selection"
    else:
        if alpha is not None and grey.min() == grey.max() and alpha.min() < alpha.max():
            grey = alpha
        mask = _threshold_intensity(path, grey, threshold, border_rule=True)
        what = "thresholding"
    source = _raster_source(path, mask, _reversal(2), np.zeros(2), "pixel", components, what)
    if keep_grey and labels is None:
        _keep_grey(source, grey, mask, threshold)
    return _own_raster(source, grey.shape, np.eye(3))


def _keep_grey(source: _Source, grey: np.ndarray, mask: np.ndarray,
               threshold: Optional[float]) -> None:
    """Attach the grey raster of an image to its source, scaled so that the mean of the
    background is 0 and the mean of the object 1.

    ``mask`` is the image thresholded (before cropping).  Scaling by the two classes' means
    rather than by min..max makes the edge contrast 1 whatever the noise's outliers, and
    makes the object bright also when it is the darker phase.
    """
    lo, hi = float(grey.min()), float(grey.max())
    norm = (grey - lo) / (hi - lo)  # not uniform: the thresholding has checked
    t = _intensity_threshold(norm, threshold)
    inside, outside = float(norm[mask].mean()), float(norm[~mask].mean())
    source.grey = np.ascontiguousarray((norm - outside) / (inside - outside), dtype=np.float64)
    source.grey_offset = np.zeros(grey.ndim)
    source.grey_threshold = (t - outside) / (inside - outside)


def _read_nifti(path: str, labels: Optional[np.ndarray], threshold: Optional[float],
                components: int) -> _Source:
    import nibabel as nib

    try:
        img = nib.squeeze_image(nib.load(path))
        if len(img.shape) != 3:
            raise UserError(f"{path}: a NIfTI volume must be 3D, this one has shape {img.shape}")
        img = nib.as_closest_canonical(img)
        values = np.asanyarray(img.dataobj)
        unit = img.header.get_xyzt_units()[0]
    except UserError:
        raise
    except MemoryError:
        raise
    except Exception as err:  # nibabel raises many types for a damaged file
        raise UserError(f"{path}: cannot read the NIfTI file ({_one_line(err)})") from None
    units = unit if unit and unit != "unknown" else "mm"
    mask, what = _volume_mask(path, values, labels, threshold)
    source = _raster_source(path, mask, img.affine[:3, :3], img.affine[:3, 3], units,
                            components, what)
    # nibabel's array is indexed (i, j, k): its C-order (z, y, x) shape is the reverse
    return _own_raster(source, img.shape[::-1], img.affine)


def _volume_mask(path: str, values: np.ndarray, labels: Optional[np.ndarray],
                 threshold: Optional[float]) -> tuple[np.ndarray, str]:
    if not (np.issubdtype(values.dtype, np.number) or values.dtype == bool):
        raise UserError(f"{path}: the array holds {values.dtype} values, not numbers")
    if threshold is not None:
        return _threshold_intensity(path, values.astype(float), threshold, border_rule=False), \
            "thresholding"
    return _select_labels(path, values, labels), "label selection"


def _read_array(path: str, key: Optional[str], labels: Optional[np.ndarray],
                threshold: Optional[float], components: int, dim: Optional[int]) -> _Source:
    shown = f"{path}:{key}" if key else path
    suffix = _suffix(path)
    try:
        if suffix == ".npy":
            values = np.load(path, allow_pickle=False)
        elif suffix == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                names = list(archive.files)
                if not names:
                    raise UserError(f"{path}: the archive holds no array")
                if key is not None and key not in names:
                    raise UserError(f"{shown}: no array '{key}' (arrays: {', '.join(names)})")
                values = archive[key if key is not None else names[0]]
        else:
            values = _read_hdf5(path, key)
    except UserError:
        raise
    except MemoryError:
        raise
    except Exception as err:
        raise UserError(f"{shown}: cannot read the array ({_one_line(err)})") from None
    values = np.asarray(values)
    if dim is not None and values.ndim > dim:
        squeezed = np.squeeze(values)
        if squeezed.ndim == dim:
            values = squeezed
    if values.ndim not in (2, 3):
        raise UserError(f"{shown}: an array must be 2D or 3D, this one has shape {values.shape}")
    mask, what = _volume_mask(shown, values, labels, threshold)
    source = _raster_source(shown, mask, _reversal(values.ndim), np.zeros(values.ndim), "voxel",
                            components, what)
    return _own_raster(source, values.shape, np.eye(values.ndim + 1))


def _read_hdf5(path: str, key: Optional[str]) -> np.ndarray:
    import h5py

    with h5py.File(path, "r") as f:
        if key is None:
            found: list[str] = []
            f.visititems(lambda name, obj: found.append(name)
                         if isinstance(obj, h5py.Dataset) and not found else None)
            if not found:
                raise UserError(f"{path}: the HDF5 file holds no dataset")
            key = found[0]
        obj = f.get(key)
        if not isinstance(obj, h5py.Dataset):
            raise UserError(f"{path}:{key}: no such dataset in the HDF5 file")
        return obj[()]


def _read_mesh(path: str) -> _Source:
    suffix = _suffix(path)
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
        raise UserError(f"{path}: cannot read the mesh ({_one_line(err)})") from None
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise UserError(f"{path}: the mesh points must be 3D (got shape {points.shape})")
    if triangles.size == 0:
        kinds = ", ".join(cell_types) or "none"
        raise UserError(f"{path}: the mesh has no triangles (cell types: {kinds})")
    if not np.all(np.isfinite(points)):
        raise UserError(f"{path}: the mesh has non-finite point coordinates")
    points, triangles = _merge_points(points, triangles)
    if triangles.shape[0] == 0:
        raise UserError(f"{path}: every triangle of the mesh is degenerate")
    open_edges, boundary, nonmanifold = _open_edges(triangles)
    if open_edges:
        logger.warning("%s: the mesh is not closed: %d open edges (not shared by exactly two "
                       "triangles: %d on a boundary, %d shared by more); inside/outside is a "
                       "vote of ray parities along x, y and z", path, open_edges, boundary,
                       nonmanifold)
    return _Source(path=path, dim=3, units=units, points=points, triangles=triangles)


def _meshio_read(path: str):
    """meshio.read, with its messages captured: on a bad file it prints and calls sys.exit."""
    import meshio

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


def _open_edges(triangles: np.ndarray) -> tuple[int, int, int]:
    """Edges not shared by exactly two triangles: (total, on a boundary, non-manifold)."""
    edges = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key = edges[:, 0] * (int(triangles.max()) + 1) + edges[:, 1]
    _, counts = np.unique(key, return_counts=True)
    boundary = int(np.count_nonzero(counts == 1))
    nonmanifold = int(np.count_nonzero(counts > 2))
    return boundary + nonmanifold, boundary, nonmanifold


def _read_source(path: str, labels: Optional[np.ndarray], threshold: Optional[float],
                 components: int, dim: Optional[int], grey: bool = False) -> _Source:
    file, key = _split_dataset(path)
    _check_file(file)
    suffix = _suffix(file)
    if suffix in IMAGE_SUFFIXES:
        return _read_image(file, labels, threshold, components, keep_grey=grey)
    if suffix in NIFTI_SUFFIXES:
        return _read_nifti(file, labels, threshold, components)
    if suffix in ARRAY_SUFFIXES:
        return _read_array(file, key, labels, threshold, components, dim)
    if suffix in GIFTI_SUFFIXES or _is_meshio_suffix(file):
        return _read_mesh(file)
    raise UserError(f"{path}: unsupported file type '{suffix or '(no extension)'}' (images: "
                    f"{' '.join(IMAGE_SUFFIXES)}; volumes: {' '.join(NIFTI_SUFFIXES)} "
                    f"{' '.join(ARRAY_SUFFIXES)}; meshes: .stl .obj .ply .off .vtk .vtu ...)")


def _is_meshio_suffix(path: str) -> bool:
    import meshio

    low = os.path.basename(path).lower()
    return any(low.endswith(ext) for ext in meshio.extension_to_filetypes)


# ---------------------------------------------------------------------------------------------
# The input's own raster, for output resampled back onto it (petscavg.nifti)


def _own_raster(source: _Source, shape: tuple, affine: np.ndarray) -> _Source:
    """Record the whole raster the input was read from (before cropping) on ``source``.

    ``shape`` is its C-order shape, (y, x) or (z, y, x); ``affine`` the (d+1, d+1) map from
    its index in (x, y[, z]) order to physical coordinates (module docstring): the identity
    for images and arrays, the canonical-orientation affine for NIfTI.
    """
    source.raster_shape = tuple(int(n) for n in shape)
    source.raster_affine = np.array(affine, dtype=float)
    return source


# ---------------------------------------------------------------------------------------------
# Surface voxelisation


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


# ---------------------------------------------------------------------------------------------
# Resampling onto the nodes of Omega


def _resampling_map(source: _Source, frame_matrix: np.ndarray, frame_offset: np.ndarray,
                    resolution: int, source_offset: np.ndarray) -> tuple:
    """Affine map from the C-order node index of Omega to the source index, and the
    anti-aliasing width (source voxels) per source axis."""
    d = source.dim
    h = 1.0 / (resolution - 1)
    inv = np.linalg.inv(source.matrix)
    # source index = inv (F (h P t) + f - b) for the C-order target index t
    matrix = inv @ frame_matrix @ (h * _reversal(d))
    offset = inv @ (frame_offset - source_offset)
    factor = np.linalg.norm(matrix, axis=1)  # source voxels per node step, per source axis
    return matrix, offset, np.maximum(0.5, (factor - 1.0) / 2.0)


def _resample_raster(source: _Source, frame_matrix: np.ndarray, frame_offset: np.ndarray,
                     resolution: int) -> np.ndarray:
    """Anti-aliased resampling of a raster source onto the resolution^d nodes of Omega."""
    matrix, offset, sigma = _resampling_map(source, frame_matrix, frame_offset, resolution,
                                            source.offset)
    pad = np.ceil(3.0 * sigma).astype(int) + 1
    field = np.pad(source.mask.astype(np.float32), [(p, p) for p in pad])
    field = ndimage.gaussian_filter(field, sigma, mode="constant", truncate=3.0)
    values = ndimage.affine_transform(field, matrix, offset + pad,
                                      output_shape=(resolution,) * source.dim, order=1,
                                      mode="constant", cval=0.0, prefilter=False)
    return values > 0.5


def _resample_grey(source: _Source, frame_matrix: np.ndarray, frame_offset: np.ndarray,
                   resolution: int) -> np.ndarray:
    """The grey raster resampled like ``_resample_raster``, border values continued."""
    matrix, offset, sigma = _resampling_map(source, frame_matrix, frame_offset, resolution,
                                            source.grey_offset)
    field = ndimage.gaussian_filter(source.grey, sigma, mode="nearest", truncate=3.0)
    return ndimage.affine_transform(field, matrix, offset,
                                    output_shape=(resolution,) * source.dim, order=1,
                                    mode="nearest", prefilter=False)


def _grey_option() -> bool:
    """The option ``-grey`` (default false): segment grey images instead of thresholding."""
    from petsc4py import PETSc

    return bool(PETSc.Options().getBool("grey", False))


def _voxelize_mesh(source: _Source, frame_matrix: np.ndarray, frame_offset: np.ndarray,
                   resolution: int) -> np.ndarray:
    """Inside/outside of a mesh source at the resolution^3 nodes of Omega."""
    omega = np.linalg.solve(frame_matrix, (source.points - frame_offset).T).T
    return voxelize_surface(omega * (resolution - 1), source.triangles, (resolution,) * 3)


def _mesh_moment_raster(source: _Source, resolution: int,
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
    return mask, step * _reversal(3), origin


# ---------------------------------------------------------------------------------------------
# The reader


def read_shapes(paths: list[str], *, resolution: int, margin: float = 0.1,
                align: str = "centroid", label: str = "nonzero", components: int = 0,
                threshold: Optional[float] = None, dim: Optional[int] = None,
                grey: Optional[bool] = None) -> list[MaskShape]:
    """Read all inputs, place them in one common frame and return one MaskShape per input.

    ``resolution``: nodes per direction covering Omega (at least 3); ``margin``: free space on
    each side as a fraction of the largest side of the common box; ``align``: "none",
    "centroid" or "principal" (see :mod:`petscavg.frame`); ``label``: "nonzero" or a comma
    list of label values for label maps; ``components``: keep the k largest connected
    components (0: all); ``threshold``: grey-level threshold in [0, 1] (None: Otsu);
    ``dim``: force 2 or 3 (default: that of the first input; all inputs must agree);
    ``grey``: return images as GreyShape objects that keep their grey values (module
    docstring; None: the option ``-grey``, default false).

    Every shape has ``origin = 0``, ``spacing = 1 / (resolution - 1)`` and a ``frame`` mapping
    Omega to the input's original physical coordinates (module docstring).  User mistakes
    raise UserError naming the file.  Not collective.
    """
    if not paths:
        raise UserError("no input files given")
    if int(resolution) != resolution or resolution < 3:
        raise UserError(f"resolution {resolution}: must be an integer of at least 3")
    resolution = int(resolution)
    if not margin >= 0:
        raise UserError(f"margin {margin}: must be >= 0")
    if align not in frames.ALIGNMENTS:
        raise UserError(f"align '{align}': must be one of {', '.join(frames.ALIGNMENTS)}")
    if int(components) != components or components < 0:
        raise UserError(f"components {components}: must be an integer >= 0")
    if dim not in (None, 2, 3):
        raise UserError(f"dim {dim}: must be 2 or 3")
    if threshold is not None and not 0.0 <= threshold <= 1.0:
        raise UserError(f"threshold {threshold}: must be in [0, 1] (normalised intensity)")
    labels = _parse_labels(label)
    if labels is not None and threshold is not None:
        raise UserError("give either a label selection or a threshold, not both")
    if grey is None:
        grey = _grey_option()

    sources: list[_Source] = []
    for path in paths:
        source = _read_source(path, labels, threshold, int(components), dim, grey=bool(grey))
        if grey and source.grey is None:
            logger.warning("%s: grey values are kept for images only; read as a mask", path)
        if dim is not None and source.dim != dim:
            raise UserError(f"{path}: the input is {source.dim}D but {dim}D was asked for")
        if sources and source.dim != sources[0].dim:
            raise UserError(f"{path}: the input is {source.dim}D but {sources[0].path} is "
                            f"{sources[0].dim}D (all inputs must have the same dimension)")
        sources.append(source)
    d = sources[0].dim

    rasters = []  # (mask, matrix, offset) for moments and boxes
    for source in sources:
        if source.is_mesh:
            needed = align != "none"
            rasters.append(_mesh_moment_raster(source, resolution, int(components))
                           if needed else None)
        else:
            rasters.append((source.mask, source.matrix, source.offset))
    moments = [frames.raster_moments(*r) if r is not None else None for r in rasters]
    places = frames.placements(moments, align, d)
    boxes = [frames.points_box(s.points, p) if s.is_mesh else
             frames.raster_box(s.mask, s.matrix, s.offset, p) for s, p in zip(sources, places)]
    box = frames.unit_box(boxes, float(margin))

    shapes = []
    for source, place in zip(sources, places):
        frame = frames.omega_frame(place, box, source.units)
        if source.is_mesh:
            mask = _voxelize_mesh(source, frame.matrix, frame.offset, resolution)
            mask = keep_largest_components(mask, int(components))
        else:
            mask = _resample_raster(source, frame.matrix, frame.offset, resolution)
        if not mask.any():
            raise UserError(f"{source.path}: the object vanishes on a {resolution}^{d} grid "
                            f"(smaller than a grid cell): raise the resolution")
        logger.info("%s: %dD %s, %.1f%% of Omega, %s per node", source.path, d,
                    "mesh" if source.is_mesh else "raster", 100.0 * mask.mean(),
                    f"{box.side / (resolution - 1):.4g} {source.units}")
        file, key = _split_dataset(source.path)
        placed = dict(name=source.path, mask=mask, origin=np.zeros(d),
                      spacing=1.0 / (resolution - 1), frame=frame,
                      source=os.path.abspath(file) + (f":{key}" if key else ""),
                      input_shape=source.raster_shape, input_affine=source.raster_affine)
        if source.grey is not None:
            from .segmentation import GreyShape

            shapes.append(GreyShape(**placed, threshold=source.grey_threshold,
                                    grey=_resample_grey(source, frame.matrix, frame.offset,
                                                        resolution)))
        else:
            shapes.append(MaskShape(**placed))
    return shapes
