"""The result on the inputs' own rasters: ``input_frame_<i>.h5`` and NIfTI volumes.

The fields of a run live on the nodes of Omega = [0, 1]^d, in the average's frame.  Input i's
frame (``frame_matrix_i``, ``frame_offset_i``: y = offset + matrix @ x) maps Omega to input i's
physical coordinates, undoing its rigid pre-alignment, and its raster (``input_shape_i``,
``input_affine_i``, recorded by :mod:`petscavg.inputs.readers` for images, arrays and NIfTI) maps
voxel indices to the same coordinates.  A field is resampled onto the raster by following,
for every voxel, index -> physical point -> Omega, and interpolating linearly there
(``scipy.ndimage.affine_transform``: the composite map is affine, so no coordinate arrays are
built).  Outside Omega the masks are 0 and V is 1 (the phase field's value away from edges).

This places the *average* at input i's position and orientation; it does not deform it back
onto input i (the deformations Phi_i are in ``displacement_i``).

* ``input_frame_<i>.h5`` (every run, every input with a raster): ``V``, ``average_mask``,
  ``deformed_mask_<i>`` and ``mask_<i>`` (the input's own mask, a check of the placement) in
  the raster's C order ``input_shape_i``, float32; attributes ``affine`` (index (x, y[, z]) ->
  physical), ``units``, ``source``, and ``omega_block_start``/``omega_block_stop``: the block
  of the raster Omega covers, the only part computed and stored (unwritten HDF5 chunks read
  back as the value outside Omega), so that a kidney in a 512^2 x 261 CT costs its box.
* 3D runs whose input 0 is NIfTI: ``average_mask.nii.gz`` (uint8, average_mask > 1/2),
  ``average_mask_prob.nii.gz`` (float32 average_mask in [0, 1]) and ``deformed_mask_<i>.nii.gz``
  (uint8, chi_i o Phi_i^-1 > 1/2) for every i, *all on input 0's voxel grid* with its affine:
  the deformed masks live in the average's frame, so they are shown in the same place as the
  average.  The grid is input 0's grid in nibabel's closest canonical (RAS+) orientation, the
  one the reader used: the same voxels as the file, axes possibly permuted or flipped, and
  the same world coordinates.

Not collective: called on rank 0 by :func:`petscavg.postprocess.postprocess`.
"""

from __future__ import annotations

import logging
import os
from typing import Optional

import numpy as np
from scipy import ndimage

from .result import Result
from ..inputs.paths import NIFTI_SUFFIXES
from ..inputs.placement import Frame
from ..output.atomic import atomic_path

log = logging.getLogger(__name__)


def is_nifti_source(source: str) -> bool:
    return source.lower().endswith(NIFTI_SUFFIXES)


def omega_to_raster(field: np.ndarray, h: float, frame: Frame, shape: tuple,
                    affine: np.ndarray, cval: float = 0.0,
                    start: Optional[tuple] = None) -> np.ndarray:
    """A node field on Omega (C order, spacing h) sampled on a raster; float32, C order ``shape``.

    Voxel index n (x, y[, z] order) sits at ``affine @ (n, 1)`` in the physical coordinates of
    ``frame``, i.e. at Omega point w = matrix^-1 (affine @ (n, 1) - offset).  Linear
    interpolation; ``cval`` outside Omega.  With ``start`` (C order), the block of voxels
    ``start + m`` for m in ``shape``, of a larger raster.
    """
    d = field.ndim
    reverse = np.eye(d)[::-1]  # (x, y, z) <-> C order (z, y, x)
    inverse = np.linalg.inv(frame.matrix)
    affine = np.asarray(affine, dtype=float)
    linear = inverse @ affine[:d, :d] / h
    shift = inverse @ (affine[:d, d] - frame.offset) / h
    first = np.zeros(d) if start is None else np.asarray(start, dtype=float)
    if np.count_nonzero(linear - np.diag(np.diag(linear))) == 0:
        # axis-aligned (no rotation): one 1-D interpolation per axis, a few matrix products
        return _separable(np.asarray(field, dtype=float), np.diag(linear)[::-1],
                          shift[::-1], first, tuple(int(s) for s in shape), cval)
    shift = shift + linear @ first[::-1]
    return ndimage.affine_transform(np.asarray(field, dtype=float), reverse @ linear @ reverse,
                                    reverse @ shift, output_shape=tuple(int(s) for s in shape),
                                    output=np.float32, order=1, mode="constant", cval=cval,
                                    prefilter=False)


def _separable(field: np.ndarray, scale: np.ndarray, shift: np.ndarray, first: np.ndarray,
               shape: tuple, cval: float) -> np.ndarray:
    """Linear interpolation of ``field`` (C order) at the points ``shift + scale * (first +
    m)`` of the output indices m (C order), axis by axis; ``cval`` where a point lies outside
    the field (what ``ndimage.affine_transform`` with ``mode="constant"`` does)."""
    out = field
    inside = []
    for axis, (n, m) in enumerate(zip(field.shape, shape)):
        w = shift[axis] + scale[axis] * (first[axis] + np.arange(m))
        ok = (w >= 0) & (w <= n - 1)
        lo = np.clip(np.floor(w).astype(int), 0, max(n - 2, 0))
        t = w - lo
        W = np.zeros((m, n))
        rows = np.flatnonzero(ok)
        W[rows, lo[rows]] += 1.0 - t[rows]
        W[rows, np.minimum(lo[rows] + 1, n - 1)] += t[rows]
        out = np.moveaxis(np.tensordot(W, out, axes=(1, axis)), 0, axis)
        inside.append(ok.reshape([-1 if a == axis else 1 for a in range(field.ndim)]))
    mask = np.logical_and.reduce(np.broadcast_arrays(*inside))
    return np.where(mask, out, cval).astype(np.float32)


def omega_block(frame: Frame, shape: tuple, affine: np.ndarray) -> tuple[slice, ...]:
    """The block of a raster (C order slices) that holds every voxel inside Omega, with a
    voxel to spare on each side: outside it every field is its value outside Omega."""
    d = len(shape)
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * d, indexing="ij")).reshape(d, -1)
    physical = frame.offset[:, None] + frame.matrix @ corners
    affine = np.asarray(affine, dtype=float)
    index = np.linalg.solve(affine[:d, :d], physical - affine[:d, d][:, None])[::-1]
    lo = np.maximum(np.floor(index.min(axis=1)).astype(int) - 1, 0)
    hi = np.minimum(np.ceil(index.max(axis=1)).astype(int) + 2, shape)
    return tuple(slice(int(a), int(max(a, b))) for a, b in zip(lo, hi))


def on_raster(field: np.ndarray, h: float, frame: Frame, shape: tuple, affine: np.ndarray,
              cval: float = 0.0) -> np.ndarray:
    """``field`` on the whole raster (float32), computed on Omega's block only
    (:func:`omega_block`); the rest of the raster is ``cval``."""
    block = omega_block(frame, shape, affine)
    out = np.full(tuple(int(s) for s in shape), cval, dtype=np.float32)
    out[block] = omega_to_raster(field, h, frame, tuple(b.stop - b.start for b in block),
                                 affine, cval, start=tuple(b.start for b in block))
    return out


def raster_inputs(result: Result) -> list[int]:
    """The inputs that have their own raster (each gets ``input_frame_<i>.h5``)."""
    return [i for i in range(result.n_shapes)
            if result.input_shapes[i] is not None and result.input_affines[i] is not None]


def write_input_frame(result: Result, i: int) -> list[str]:
    """``input_frame_<i>.h5``: the datasets span input i's whole raster, but only the block
    Omega covers is computed and stored (HDF5 chunks that are never written cost no space
    and read back as the fill value, the field's value outside Omega)."""
    import h5py

    shape, affine = result.input_shapes[i], result.input_affines[i]
    frame = result.frames[i]
    path = os.path.join(result.outdir, f"input_frame_{i}.h5")
    fields = {"V": 1.0, "average_mask": 0.0, f"deformed_mask_{i}": 0.0, f"mask_{i}": 0.0}
    shape = tuple(int(s) for s in shape)
    chunks = tuple(min(s, 64) for s in shape)
    block = omega_block(frame, shape, affine)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for name, cval in fields.items():
            values = omega_to_raster(result[name], result.h, frame,
                                     tuple(b.stop - b.start for b in block), affine, cval,
                                     start=tuple(b.start for b in block))
            dset = f.create_dataset(name, shape=shape, dtype=np.float32, chunks=chunks,
                                    fillvalue=cval, compression="gzip", compression_opts=1,
                                    shuffle=True)
            dset[block] = values
        f.attrs["affine"] = affine
        f.attrs["units"] = frame.units
        f.attrs["source"] = result.sources[i]
        f.attrs["dimension"] = result.dim
        f.attrs["omega_block_start"] = [b.start for b in block]
        f.attrs["omega_block_stop"] = [b.stop for b in block]
        f.attrs["description"] = (
            f"fields of {os.path.basename(result.path)} on input {i}'s own raster: voxel "
            "index (x, y[, z]) sits at affine @ (index, 1); the average is placed by frame "
            f"{i} (input {i}'s position and orientation), not deformed back; outside the "
            "block omega_block_start:omega_block_stop (C order) each field has its value "
            "outside Omega (V 1, masks 0)")
    return [path]


def write_nifti(result: Result) -> list[str]:
    """The average and the deformed masks as NIfTI on input 0's voxel grid; returns the paths."""
    import nibabel as nib

    shape, affine = result.input_shapes[0], result.input_affines[0]
    if result.dim != 3 or shape is None or affine is None:
        return []
    frame = result.frames[0]
    unit = frame.units if frame.units in ("mm", "meter", "micron") else "unknown"

    def save(values: np.ndarray, name: str, dtype) -> str:
        # nibabel's arrays are indexed (i, j, k): the transpose of our C order (k, j, i)
        img = nib.Nifti1Image(np.asarray(values, dtype=dtype).T, affine)
        img.header.set_xyzt_units(unit)
        img.set_qform(affine, code=1)
        img.set_sform(affine, code=1)
        path = os.path.join(result.outdir, name)
        with atomic_path(path) as tmp:
            nib.save(img, tmp)
        return path

    written = []
    prob = on_raster(result["average_mask"], result.h, frame, shape, affine)
    written.append(save(np.clip(prob, 0.0, 1.0), "average_mask_prob.nii.gz", np.float32))
    written.append(save(prob > 0.5, "average_mask.nii.gz", np.uint8))
    for i in range(result.n_shapes):
        deformed = on_raster(result[f"deformed_mask_{i}"], result.h, frame, shape, affine)
        written.append(save(deformed > 0.5, f"deformed_mask_{i}.nii.gz", np.uint8))
    return written


def physical_centroid(mask: np.ndarray, affine: np.ndarray) -> Optional[np.ndarray]:
    """Centroid, in physical coordinates, of a mask indexed like nibabel's arrays (i, j, k)."""
    idx = np.argwhere(np.asarray(mask) > 0.5)
    if idx.size == 0:
        return None
    mean = idx.mean(axis=0)
    affine = np.asarray(affine, dtype=float)
    d = mask.ndim
    return affine[:d, :d] @ mean + affine[:d, d]
