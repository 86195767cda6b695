"""Input shapes: binary masks placed in the unit box Omega = [0, 1]^d.

Every input, whatever it was read from (a generated test shape, an image, a volume, a surface
mesh), becomes a :class:`MaskShape`: a boolean raster with its placement in Omega and, when it
came from a file, the map back to the file's physical coordinates.  The phase-field layer only
asks a shape one question, its signed distance at given points of Omega, so new kinds of input
slot in by producing a mask.

Not collective.  The rank that read the inputs holds the rasters; the others hold a
:meth:`MaskShape.summary` (the raster left out) until :meth:`MaskShape.set_local` gives each
rank the block of the signed distance its own nodes need
(:func:`petscavg.model.phasefields.distribute_distances`), so that no rank keeps a whole
raster or distance field for the run.
"""

from __future__ import annotations

import copy
import hashlib
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
from scipy import ndimage

from ..errors import UserError
from .placement import Frame


@dataclass
class MaskShape:
    """A binary object mask on a raster placed in Omega.

    ``mask`` is in C order, (y, x) or (z, y, x); node ``mask[k, j, i]`` sits at
    ``origin + spacing * (i, j, k)`` in Omega (origin in x, y, z order).  Points outside the
    raster are outside the object.
    """

    name: str
    mask: np.ndarray
    origin: np.ndarray
    spacing: float
    frame: Frame = None  # type: ignore[assignment]
    source: str = ""
    # the input's own raster, when it had one: its shape in C order and the (d+1, d+1) affine
    # from its index (i, j[, k]) = (x, y[, z]) order to physical coordinates
    input_shape: Optional[tuple] = None
    input_affine: Optional[np.ndarray] = None
    _sdf: Optional[np.ndarray] = field(default=None, repr=False)
    # what remains without the raster: its shape, digest, and this rank's block of distances
    _raster_shape: tuple = field(default=(), repr=False)
    _digest: str = field(default="", repr=False)
    _local: Optional["DistanceBlock"] = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.mask = np.ascontiguousarray(self.mask, dtype=bool)
        self.origin = np.asarray(self.origin, dtype=float)
        self._raster_shape = tuple(self.mask.shape)
        if self.mask.ndim not in (2, 3):
            raise UserError(f"{self.name}: a mask must be 2D or 3D, got {self.mask.ndim}D")
        if self.frame is None:
            self.frame = Frame.identity(self.dim)
        count = int(self.mask.sum())
        if count == 0:
            raise UserError(f"{self.name}: the object mask is empty")
        if count == self.mask.size:
            raise UserError(f"{self.name}: the object mask fills the whole image (no boundary)")

    @property
    def dim(self) -> int:
        return len(self._raster_shape)

    @property
    def volume(self) -> float:
        """Area (2D) or volume (3D) of the object in Omega units (needs the raster)."""
        return float(self.mask.sum()) * self.spacing**self.dim

    def digest(self) -> str:
        """A hash of the mask and its placement (the inputs' part of a checkpoint's
        fingerprint), kept by :meth:`summary`."""
        if not self._digest:
            h = hashlib.sha256(np.ascontiguousarray(self.mask).tobytes())
            h.update(np.asarray(self.origin, dtype=float).tobytes())
            h.update(np.float64(self.spacing).tobytes())
            self._digest = h.hexdigest()
        return self._digest

    def summary(self) -> "MaskShape":
        """The shape without its raster (what the ranks that did not read it are sent): name,
        placement, frame, raster shape and digest."""
        self.digest()
        light = copy.copy(self)
        light.mask = None  # type: ignore[assignment]
        light._sdf = None
        return light

    def release(self) -> None:
        """Drop the raster (and the whole distance field) once every rank has its block."""
        if self.distributed:
            self.digest()
            self.mask = None  # type: ignore[assignment]
            self._sdf = None

    def distance_block(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(start, block): the part of the signed-distance raster (C order, ``start`` its
        first index) that :meth:`signed_distance` reads for points in the box [lo, hi] of
        Omega (x, y, z order).  Needs the raster."""
        shape = np.array(self._raster_shape)
        first = np.floor((np.asarray(lo, float) - self.origin) / self.spacing)[::-1] - 1
        last = np.ceil((np.asarray(hi, float) - self.origin) / self.spacing)[::-1] + 2
        start = np.clip(first, 0, shape - 1).astype(int)
        stop = np.clip(last, start + 1, shape).astype(int)
        sdf = self._signed_distance_raster()
        return start, np.ascontiguousarray(sdf[tuple(slice(a, b) for a, b in zip(start, stop))])

    @property
    def distributed(self) -> bool:
        """Whether this rank answers from its block of the distances (:meth:`set_local`)."""
        return self._local is not None

    def set_local(self, start: np.ndarray, block: np.ndarray) -> None:
        """Answer :meth:`signed_distance` from this block of the distance raster from now on
        (for points of the box it was cut for); the whole distance field is dropped."""
        self._local = DistanceBlock(np.asarray(start, dtype=int), block)
        self._sdf = None

    def _signed_distance_raster(self) -> np.ndarray:
        # Distance from each node to the nearest node of the other phase, corrected by half a
        # node so that the zero level sits between inside and outside nodes.
        if self._sdf is None:
            inside = ndimage.distance_transform_edt(self.mask)
            outside = ndimage.distance_transform_edt(~self.mask)
            sdf = np.where(self.mask, -(inside - 0.5), outside - 0.5) * self.spacing
            self._sdf = sdf.astype(np.float64)
        return self._sdf

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (negative inside) at ``points`` of shape (m, d), Omega units."""
        idx = (np.asarray(points, dtype=float) - self.origin) / self.spacing  # (m, d) x, y, z
        shape_xyz = np.array(self._raster_shape[::-1])
        clamped = np.clip(idx, 0, shape_xyz - 1)
        coords = clamped[:, ::-1].T  # map_coordinates wants (z, y, x) order
        if self._local is not None:  # the block of this rank (the same values: exact shift)
            sdf = self._local.values
            coords = coords - self._local.start[:, None]
        else:
            sdf = self._signed_distance_raster()
        values = ndimage.map_coordinates(sdf, coords, order=1, mode="nearest")
        # beyond the raster: outside, at least as far as the distance to the raster box
        beyond = np.linalg.norm((idx - clamped) * self.spacing, axis=1)
        return np.where(beyond > 0, np.maximum(values, 0) + beyond, values)


@dataclass
class DistanceBlock:
    """A block of a shape's signed-distance raster: ``values`` from index ``start`` (C order)."""

    start: np.ndarray
    values: np.ndarray


# ---------------------------------------------------------------------------------------------
# Generated shapes (test cases of the paper, figure 2.4, and a 3D counterpart)


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple:
    """Distance from points to segment [a, b] and the segment parameter t in [0, 1]."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / (ab @ ab), 0.0, 1.0)
    nearest = a + t[:, None] * ab
    return np.linalg.norm(points - nearest, axis=1), t


def folded_bar_inside(angle_deg: float, dim: int = 2, width: float = 0.1,
                      arm: float = 0.35) -> Callable[[np.ndarray], np.ndarray]:
    """Indicator of a bar of two straight arms meeting at ``angle_deg`` (180 = straight).

    2D: arms are rectangles of the given width with a round joint at the fold (figure 2.4).
    3D: arms are cylinders of diameter ``width`` with a ball at the fold, bent in the x-z plane.
    The shape's bounding box is centred in Omega.
    """
    half = np.radians(angle_deg) / 2.0
    r = width / 2.0
    d1 = np.array([-np.sin(half), -np.cos(half)])
    d2 = np.array([np.sin(half), -np.cos(half)])
    # centre the bounding box of the centre-line hull (plus radius) in the unit box
    ends = np.array([[0.0, 0.0], arm * d1, arm * d2])
    lo, hi = ends.min(0) - r, ends.max(0) + r
    fold2 = 0.5 - (lo + hi) / 2.0
    if dim == 2:
        fold = fold2
        e1, e2 = fold + arm * d1, fold + arm * d2
    else:
        # bend in the x-z plane: 2D (x, y) -> 3D (x, 0.5, y)
        fold = np.array([fold2[0], 0.5, fold2[1]])
        e1 = fold + arm * np.array([d1[0], 0.0, d1[1]])
        e2 = fold + arm * np.array([d2[0], 0.0, d2[1]])

    def inside(points: np.ndarray) -> np.ndarray:
        dist1, t1 = _segment_distance(points, fold, e1)
        dist2, t2 = _segment_distance(points, fold, e2)
        joint = np.linalg.norm(points - fold, axis=1) <= r
        # flat ends: the arm is the set of points whose projection lies inside the segment
        arm1 = (dist1 <= r) & (t1 < 1.0)
        arm2 = (dist2 <= r) & (t2 < 1.0)
        return arm1 | arm2 | joint

    inside.fold = fold  # type: ignore[attr-defined]
    inside.ends = (e1, e2)  # type: ignore[attr-defined]
    return inside


def rasterize(inside: Callable[[np.ndarray], np.ndarray], dim: int, n: int) -> np.ndarray:
    """Evaluate an indicator on the n^d nodes of Omega; returns a C-order boolean array."""
    x = np.linspace(0.0, 1.0, n)
    grids = np.meshgrid(*([x] * dim), indexing="ij")  # x, y, z order
    points = np.stack([g.ravel() for g in grids], axis=1)
    mask = inside(points).reshape((n,) * dim)
    return np.ascontiguousarray(mask.transpose())  # to (z, y, x) / (y, x)


GENERATORS = {
    "bar": lambda arg, dim: folded_bar_inside(float(arg), dim=2),
    "cylinder": lambda arg, dim: folded_bar_inside(float(arg), dim=3, width=0.16, arm=0.33),
}


def generated_shape(spec: str, resolution: int) -> MaskShape:
    """A generated shape from a spec ``kind:argument`` (``bar:118``, ``cylinder:90``).

    The mask is rasterised on ``resolution`` nodes per direction covering Omega.
    """
    kind, _, arg = spec.partition(":")
    if kind not in GENERATORS or not arg:
        raise UserError(f"unknown generated shape '{spec}' (known: bar:ANGLE, cylinder:ANGLE)")
    try:
        float(arg)
    except ValueError:
        raise UserError(f"generated shape '{spec}': the angle must be a number") from None
    dim = 2 if kind == "bar" else 3
    inside = GENERATORS[kind](arg, dim)
    mask = rasterize(inside, dim, resolution)
    return MaskShape(name=spec, mask=mask, origin=np.zeros(dim),
                     spacing=1.0 / (resolution - 1), source=f"generated:{spec}")
