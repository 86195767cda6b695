"""One common frame for all input shapes: moments, pre-alignment and placement in Omega = [0, 1]^d.

Every input arrives in its own physical coordinates x (x, y[, z] order; see
:mod:`petscavg.inputs.readers` for the conventions of each format).  A rigid *placement*

    y = R (x - c) + t,        R proper (det R = +1),

takes it into a common aligned space: the identity for ``align="none"``, a translation of the
centroid c to the common centre t for ``"centroid"``, and in addition the rotation R onto the
principal axes of the mask's second moments for ``"principal"``.  The bounding box of all
aligned shapes, enlarged by a margin, is scaled isotropically onto Omega and centred:

    y = m + s (w - 1/2),      w in Omega,

so that the map from Omega back to the input's original coordinates is the affine
``Frame``  x = c + R^T (m + s (w - 1/2) - t).

Pure numpy and deterministic: every rank computes the same frame from the same masks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import ndimage

@dataclass
class Frame:
    """Affine map from Omega to the input's physical coordinates: y = offset + matrix @ x.

    x and y are in (x, y[, z]) order.  ``units`` names the physical unit ("mm", "pixel", ...).
    """

    matrix: np.ndarray
    offset: np.ndarray
    units: str = "1"

    @classmethod
    def identity(cls, dim: int) -> "Frame":
        return cls(np.eye(dim), np.zeros(dim), "1")

    def to_physical(self, points: np.ndarray) -> np.ndarray:
        return points @ self.matrix.T + self.offset


ALIGNMENTS = ("none", "centroid", "principal", "rigid", "similarity")
# rigid and similarity are placed by centroid; the solver then registers each input to the
# running average (petscavg.solvers.alignment)

# voxels converted to coordinates at a time when summing moments (bounds the memory to ~0.5 GB)
_MOMENT_CHUNK = 4_000_000


@dataclass(frozen=True)
class Moments:
    """Volume, centroid and central second and third moments of a shape, physical units.

    ``covariance`` is E[(x - c)(x - c)^T] and ``third`` is E[(x - c)_a (x - c)_b (x - c)_c]
    over the object (uniform density), in (x, y[, z]) order.
    """

    volume: float
    centroid: np.ndarray
    covariance: np.ndarray
    third: np.ndarray


def raster_moments(mask: np.ndarray, matrix: np.ndarray, offset: np.ndarray) -> Moments:
    """Moments of a voxel mask whose index ``n`` (array axis order) sits at ``matrix @ n + offset``.

    Each voxel is a parallelepiped cell of uniform density centred on its index, so the
    covariance includes a cell's own second moment (matrix matrix^T / 12).  The sums run over
    slabs of the first axis so that huge masks do not need all their coordinates at once.
    """
    d = mask.ndim
    # sums about the middle of the array, to avoid cancellation
    centre = (np.array(mask.shape, dtype=float) - 1.0) / 2.0
    per_slice = max(1, int(np.prod(mask.shape[1:])))
    step = max(1, _MOMENT_CHUNK // per_slice)
    count = 0
    s1 = np.zeros(d)
    s2 = np.zeros((d, d))
    s3 = np.zeros((d, d, d))
    for start in range(0, mask.shape[0], step):
        idx = np.nonzero(mask[start:start + step])
        if idx[0].size == 0:
            continue
        n = np.stack(idx, axis=1).astype(float)
        n[:, 0] += start
        n -= centre
        count += n.shape[0]
        s1 += n.sum(axis=0)
        s2 += n.T @ n
        s3 += np.einsum("pi,pj,pk->ijk", n, n, n)
    if count == 0:
        raise ValueError("moments of an empty mask")
    mean = s1 / count
    e2 = s2 / count
    e3 = s3 / count
    cov = e2 - np.outer(mean, mean) + np.eye(d) / 12.0
    third = (e3 - np.einsum("i,jk->ijk", mean, e2) - np.einsum("j,ik->ijk", mean, e2)
             - np.einsum("k,ij->ijk", mean, e2) + 2.0 * np.einsum("i,j,k->ijk", mean, mean, mean))
    a = np.asarray(matrix, dtype=float)
    return Moments(
        volume=count * abs(float(np.linalg.det(a))),
        centroid=a @ (mean + centre) + np.asarray(offset, dtype=float),
        covariance=a @ cov @ a.T,
        third=np.einsum("ai,bj,ck,ijk->abc", a, a, a, third),
    )


def principal_rotation(moments: Moments) -> np.ndarray:
    """Proper rotation R whose rows are the principal axes, largest second moment first.

    The sign of each axis is fixed so that the third moment (skewness) of the shape along it
    is positive; if that gives det R = -1, the axis with the smallest |skewness| (the least
    reliable sign) is flipped instead.  For shapes symmetric about an axis the skewness is
    about 0 and that sign is arbitrary (but the same on every rank).
    """
    evals, evecs = np.linalg.eigh(moments.covariance)
    order = np.argsort(-evals, kind="stable")
    rotation = evecs[:, order].T.copy()
    skew = np.einsum("ka,kb,kc,abc->k", rotation, rotation, rotation, moments.third)
    rotation[skew < 0] *= -1.0
    skew = np.abs(skew)
    if np.linalg.det(rotation) < 0:
        rotation[int(np.argmin(skew))] *= -1.0
    return rotation


@dataclass(frozen=True)
class Placement:
    """Rigid map from an input's physical coordinates to the aligned space: y = R (x - c) + t."""

    rotation: np.ndarray
    centroid: np.ndarray
    target: np.ndarray

    @classmethod
    def identity(cls, dim: int) -> "Placement":
        return cls(np.eye(dim), np.zeros(dim), np.zeros(dim))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Aligned coordinates of physical ``points`` (m, d)."""
        return (np.asarray(points, dtype=float) - self.centroid) @ self.rotation.T + self.target


def placements(moments: Sequence[Moments | None], align: str, dim: int) -> list[Placement]:
    """Placement of each shape for ``align`` in ALIGNMENTS; the common centre is the mean centroid.

    ``moments`` may hold None entries only for ``align="none"``.
    """
    if align == "none":
        return [Placement.identity(dim) for _ in moments]
    centre = np.mean([m.centroid for m in moments], axis=0)
    out = []
    for m in moments:
        rotation = principal_rotation(m) if align == "principal" else np.eye(dim)
        out.append(Placement(rotation, m.centroid.copy(), centre))
    return out


def raster_box(mask: np.ndarray, matrix: np.ndarray, offset: np.ndarray,
               placement: Placement) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (lo, hi) in aligned space of the voxel cells of ``mask``.

    The extremes of a linear map over the voxels are attained at boundary voxels, so only
    those are mapped; each adds the half-extent of its (mapped) cell.
    """
    boundary = mask & ~ndimage.binary_erosion(mask)
    n = np.stack(np.nonzero(boundary), axis=1).astype(float)
    y = placement.apply(n @ np.asarray(matrix, dtype=float).T + offset)
    half = 0.5 * np.abs(placement.rotation @ matrix).sum(axis=1)
    return y.min(axis=0) - half, y.max(axis=0) + half


def points_box(points: np.ndarray, placement: Placement) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (lo, hi) in aligned space of physical ``points`` (a mesh's vertices)."""
    y = placement.apply(points)
    return y.min(axis=0), y.max(axis=0)


@dataclass(frozen=True)
class UnitBox:
    """The aligned-space cube mapped onto Omega: y = middle + side * (w - 1/2)."""

    middle: np.ndarray
    side: float


def unit_box(boxes: Sequence[tuple[np.ndarray, np.ndarray]], margin: float) -> UnitBox:
    """Common box of all shapes, enlarged by ``margin`` * (largest side) on each side, as a cube.

    The largest side (with its margins) spans Omega; the other directions are centred, so the
    aspect ratio is kept.
    """
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    longest = float(np.max(hi - lo))
    return UnitBox(middle=(lo + hi) / 2.0, side=longest * (1.0 + 2.0 * margin))


def omega_frame(placement: Placement, box: UnitBox, units: str) -> Frame:
    """Frame from Omega to the input's original coordinates: x = c + R^T (m + s (w - 1/2) - t)."""
    rt = placement.rotation.T
    matrix = box.side * rt
    offset = placement.centroid + rt @ (box.middle - 0.5 * box.side - placement.target)
    return Frame(matrix=matrix, offset=offset, units=units)
