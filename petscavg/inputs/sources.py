"""What an input file holds before placement: a :class:`Source` (a cropped raster mask with its
voxel-to-physical map, or a surface mesh), and the raster helpers every reader shares (label
selection, intensity thresholds, connected components).

Not collective.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy import ndimage

from ..errors import UserError

logger = logging.getLogger(__name__)


@dataclass
class Source:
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
    # the input's own whole raster (see own_raster); None for meshes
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


def check_finite(path: str, values: np.ndarray) -> None:
    """UserError for complex values, NaN or infinities (which no threshold or label
    selection can place inside or outside)."""
    if np.iscomplexobj(values):
        raise UserError(f"{path}: the array holds complex values, not real numbers")
    if values.size == 0:
        raise UserError(f"{path}: the array is empty (shape {values.shape})")
    if np.issubdtype(values.dtype, np.floating):
        bad = values.size - int(np.count_nonzero(np.isfinite(values)))
        if bad:
            nan = int(np.count_nonzero(np.isnan(values)))
            raise UserError(f"{path}: {bad} of {values.size} values are not finite "
                            f"({nan} NaN, {bad - nan} infinite)")


def parse_labels(label: str) -> Optional[np.ndarray]:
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


def select_labels(path: str, values: np.ndarray, labels: Optional[np.ndarray]) -> np.ndarray:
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


def number_pair(name: str, text: str, within: Optional[tuple] = None) -> Optional[tuple]:
    """The option -name's "lo,hi" as two floats with lo < hi (and within ``within``), None
    for an empty text; UserError otherwise."""
    if not text:
        return None
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        raise UserError(f"-{name} {text}: expected two numbers lo,hi") from None
    if not hi > lo:
        raise UserError(f"-{name} {text}: hi must be above lo")
    if within is not None and (lo < within[0] or hi > within[1]):
        raise UserError(f"-{name} {text}: must lie in {within[0]:g}..{within[1]:g}")
    return lo, hi


def intensity_window(path: str, values: np.ndarray, window: Optional[tuple],
                     percentiles: tuple = (0.0, 100.0)) -> np.ndarray:
    """Grey values mapped to [0, 1] and clipped: from ``window`` = (lo, hi) in the values'
    own units (Hounsfield units of a CT, say), else from the ``percentiles`` (p_lo, p_hi) of
    the values (0, 100: their range)."""
    if window is None:
        lo, hi = (float(x) for x in np.percentile(values, percentiles))
        what = f"the {percentiles[0]:g}-{percentiles[1]:g} percentiles"
    else:
        lo, hi = (float(x) for x in window)
        what = "-grey_window"
    if not hi > lo:
        raise UserError(f"{path}: {what} of the grey values give an empty window "
                        f"[{lo:g}, {hi:g}]: no contrast to segment")
    return (np.clip(values.astype(float), lo, hi) - lo) / (hi - lo)


def threshold_intensity(path: str, intensity: np.ndarray, threshold: Optional[float],
                         border_rule: bool) -> np.ndarray:
    """Foreground of a grey image: normalised intensity > threshold (Otsu's if None).

    With two values the threshold lies between them.  ``border_rule``: the object is the
    darker phase when most of the image border is in the brighter one.
    """
    lo, hi = float(intensity.min()), float(intensity.max())
    if not hi > lo:
        raise UserError(f"{path}: the image is uniform (every value is {lo:g}): no object")
    norm = (intensity - lo) / (hi - lo)
    t = intensity_threshold(norm, threshold)
    bright = norm > t
    if border_rule:
        edges = [bright[0], bright[-1], bright[1:-1, 0], bright[1:-1, -1]]
        border = np.concatenate([e.ravel() for e in edges])
        if border.mean() > 0.5:
            return ~bright
    return bright


def intensity_threshold(norm: np.ndarray, threshold: Optional[float]) -> float:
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


def raster_source(path: str, mask: np.ndarray, matrix: np.ndarray, offset: np.ndarray,
                   units: str, components: int, what: str) -> Source:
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
    return Source(path=path, dim=mask.ndim, units=units, mask=mask, matrix=matrix,
                   offset=np.asarray(offset, dtype=float) + matrix @ start)


# pixel (row, column) -> (x, y) = (column, row); array index (k, j, i) -> (x, y, z) = (i, j, k)
def reversal(dim: int) -> np.ndarray:
    return np.eye(dim)[::-1].copy()


def own_raster(source: Source, shape: tuple, affine: np.ndarray) -> Source:
    """Record the whole raster the input was read from (before cropping) on ``source``.

    ``shape`` is its C-order shape, (y, x) or (z, y, x); ``affine`` the (d+1, d+1) map from
    its index in (x, y[, z]) order to physical coordinates (module docstring): the identity
    for images and arrays, the canonical-orientation affine for NIfTI.
    """
    source.raster_shape = tuple(int(n) for n in shape)
    source.raster_affine = np.array(affine, dtype=float)
    return source
