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

With ``grey=True`` (the option ``-grey 1``) an image or a NIfTI volume (its values first
mapped to [0, 1] by ``grey_window`` or ``grey_percentiles``) keeps its grey values as well: the
shape is a :class:`~petscavg.inputs.grey.GreyShape` whose mask is the thresholded image as
above and whose grey raster (scaled so that the mean grey value of the background is 0 and
that of the object 1, whichever phase is brighter in the image) is resampled in the same
way (anti-aliased, linear interpolation, border values continued); its input phase fields come
from the Ambrosio-Tortorelli segmentation of the grey values on each level.  Other inputs
(arrays, surfaces) are read as masks.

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
Every shape is moved rigidly into a common aligned space (:mod:`petscavg.inputs.placement`: none,
centroid, principal), the common bounding box plus ``margin`` is scaled isotropically onto Omega
and centred, and each shape is resampled on the ``resolution``^d nodes w = h (i, j, k),
h = 1 / (resolution - 1), so that ``MaskShape.origin = 0`` and ``spacing = h``.  Rasters are
smoothed by a Gaussian before linear interpolation and thresholding at 1/2 (sigma = max(1/2,
(f - 1)/2) source voxels for a downsampling factor f, as in skimage's anti-aliasing); meshes are
evaluated at the nodes.  ``MaskShape.frame`` maps Omega back to the input's *original* physical
coordinates, undoing its alignment.

Not collective: pure numpy, deterministic, the same result on every rank.

The formats are read by :mod:`~petscavg.inputs.images`, :mod:`~petscavg.inputs.volumes` and
:mod:`~petscavg.inputs.meshes`; this module places them.
"""


from __future__ import annotations

import logging
import os
from typing import Optional

import numpy as np
from scipy import ndimage

from ..errors import UserError
from . import placement as frames
from .grey import GreyShape
from .shapes import MaskShape
from .paths import ARRAY_SUFFIXES, GIFTI_SUFFIXES, IMAGE_SUFFIXES, NIFTI_SUFFIXES, check_file, split_dataset, file_suffix, one_line
from .sources import Source, keep_largest_components, parse_labels, reversal
from .images import read_image
from .volumes import read_array, read_nifti
from .meshes import is_meshio_suffix, mesh_moment_raster, read_mesh, voxelize_mesh

logger = logging.getLogger(__name__)


def _read_source(path: str, labels: Optional[np.ndarray], threshold: Optional[float],
                 components: int, dim: Optional[int], grey: bool = False,
                 window: Optional[tuple] = None,
                 percentiles: tuple = (0.0, 100.0)) -> Source:
    file, key = split_dataset(path)
    check_file(file)
    suffix = file_suffix(file)
    if suffix in IMAGE_SUFFIXES:
        return read_image(file, labels, threshold, components, keep_grey=grey)
    if suffix in NIFTI_SUFFIXES:
        return read_nifti(file, labels, threshold, components, keep_grey=grey, window=window,
                          percentiles=percentiles)
    if suffix in ARRAY_SUFFIXES:
        return read_array(file, key, labels, threshold, components, dim)
    if suffix in GIFTI_SUFFIXES or is_meshio_suffix(file):
        return read_mesh(file)
    raise UserError(f"{path}: unsupported file type '{suffix or '(no extension)'}' (images: "
                    f"{' '.join(IMAGE_SUFFIXES)}; volumes: {' '.join(NIFTI_SUFFIXES)} "
                    f"{' '.join(ARRAY_SUFFIXES)}; meshes: .stl .obj .ply .off .vtk .vtu ...)")


def _resampling_map(source: Source, frame_matrix: np.ndarray, frame_offset: np.ndarray,
                    resolution: int, source_offset: np.ndarray) -> tuple:
    """Affine map from the C-order node index of Omega to the source index, and the
    anti-aliasing width (source voxels) per source axis."""
    d = source.dim
    h = 1.0 / (resolution - 1)
    inv = np.linalg.inv(source.matrix)
    # source index = inv (F (h P t) + f - b) for the C-order target index t
    matrix = inv @ frame_matrix @ (h * reversal(d))
    offset = inv @ (frame_offset - source_offset)
    factor = np.linalg.norm(matrix, axis=1)  # source voxels per node step, per source axis
    return matrix, offset, np.maximum(0.5, (factor - 1.0) / 2.0)


def _resample_raster(source: Source, frame_matrix: np.ndarray, frame_offset: np.ndarray,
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


def _resample_grey(source: Source, frame_matrix: np.ndarray, frame_offset: np.ndarray,
                   resolution: int) -> np.ndarray:
    """The grey raster resampled like ``_resample_raster``, border values continued."""
    matrix, offset, sigma = _resampling_map(source, frame_matrix, frame_offset, resolution,
                                            source.grey_offset)
    field = ndimage.gaussian_filter(source.grey, sigma, mode="nearest", truncate=3.0)
    return ndimage.affine_transform(field, matrix, offset,
                                    output_shape=(resolution,) * source.dim, order=1,
                                    mode="nearest", prefilter=False)


def read_shapes(paths: list[str], *, resolution: int, margin: float = 0.1,
                align: str = "centroid", label: str = "nonzero", components: int = 0,
                threshold: Optional[float] = None, dim: Optional[int] = None,
                grey: bool = False, grey_window: Optional[tuple] = None,
                grey_percentiles: tuple = (0.0, 100.0)) -> list[MaskShape]:
    """Read all inputs, place them in one common frame and return one MaskShape per input.

    ``resolution``: nodes per direction covering Omega (at least 3); ``margin``: free space on
    each side as a fraction of the largest side of the common box; ``align``: "none",
    "centroid" or "principal" (see :mod:`petscavg.inputs.placement`); ``label``: "nonzero" or a comma
    list of label values for label maps; ``components``: keep the k largest connected
    components (0: all); ``threshold``: grey-level threshold in [0, 1] (None: Otsu);
    ``dim``: force 2 or 3 (default: that of the first input; all inputs must agree);
    ``grey``: return images and NIfTI volumes as GreyShape objects that keep their grey
    values (module docstring); a volume's values are mapped to [0, 1] by ``grey_window``
    (lo, hi in its units) or else by its ``grey_percentiles``.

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
    labels = parse_labels(label)
    if labels is not None and threshold is not None:
        raise UserError("give either a label selection or a threshold, not both")

    sources: list[Source] = []
    for path in paths:
        try:
            source = _read_source(path, labels, threshold, int(components), dim,
                                  grey=bool(grey), window=grey_window,
                                  percentiles=grey_percentiles)
        except UserError:
            raise
        except MemoryError:
            raise UserError(f"{path}: too large to read into memory") from None
        except Exception as err:  # a damaged file may fail anywhere in a library
            raise UserError(f"{path}: cannot read the file ({one_line(err)})") from None
        if grey and source.grey is None:
            logger.warning("%s: grey values are kept for images and NIfTI volumes only; "
                           "read as a mask", path)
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
            rasters.append(mesh_moment_raster(source, resolution, int(components))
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
            mask = voxelize_mesh(source, frame.matrix, frame.offset, resolution)
            mask = keep_largest_components(mask, int(components))
        else:
            mask = _resample_raster(source, frame.matrix, frame.offset, resolution)
        if not mask.any():
            raise UserError(f"{source.path}: the object vanishes on a {resolution}^{d} grid "
                            f"(smaller than a grid cell): raise the resolution")
        logger.info("%s: %dD %s, %.1f%% of Omega, %s per node", source.path, d,
                    "mesh" if source.is_mesh else "raster", 100.0 * mask.mean(),
                    f"{box.side / (resolution - 1):.4g} {source.units}")
        file, key = split_dataset(source.path)
        placed = dict(name=source.path, mask=mask, origin=np.zeros(d),
                      spacing=1.0 / (resolution - 1), frame=frame,
                      source=os.path.abspath(file) + (f":{key}" if key else ""),
                      input_shape=source.raster_shape, input_affine=source.raster_affine)
        if source.grey is not None:
            shapes.append(GreyShape(**placed, threshold=source.grey_threshold,
                                    grey=_resample_grey(source, frame.matrix, frame.offset,
                                                        resolution)))
        else:
            shapes.append(MaskShape(**placed))
    return shapes
