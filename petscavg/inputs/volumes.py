"""3D volumes (and 2D arrays) as sources: NIfTI through nibabel (world coordinates from the
affine, RAS+ after ``as_closest_canonical``), ``.npy``/``.npz`` and HDF5 arrays (voxel units).
Volumes are label maps, or grey volumes thresholded like images (with ``keep_grey``, NIfTI: their
windowed grey values kept for the segmentation).  Not collective.
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from ..errors import UserError
from .paths import one_line, file_suffix
from .sources import (Source, check_finite, intensity_window, own_raster, raster_source,
                      reversal, select_labels, threshold_intensity)


def read_nifti(path: str, labels: Optional[np.ndarray], threshold: Optional[float],
                components: int, keep_grey: bool = False, window: Optional[tuple] = None,
                percentiles: tuple = (0.0, 100.0)) -> Source:
    """A NIfTI volume: a label map, or with ``keep_grey`` (and no label selection) a grey
    volume (CT, MR) whose values are mapped to [0, 1] by ``window`` or ``percentiles``
    (:func:`~petscavg.inputs.sources.intensity_window`), thresholded (Otsu's, or
    ``threshold``) for its mask and kept, as images keep theirs, for the segmentation."""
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
        raise UserError(f"{path}: cannot read the NIfTI file ({one_line(err)})") from None
    units = unit if unit and unit != "unknown" else "mm"
    grey = None
    if keep_grey and labels is None:
        _check_values(path, values)
        grey = intensity_window(path, values, window, percentiles)
        mask, what = threshold_intensity(path, grey, threshold, border_rule=False), \
            "thresholding"
    else:
        mask, what = _volume_mask(path, values, labels, threshold)
    source = raster_source(path, mask, img.affine[:3, :3], img.affine[:3, 3], units,
                            components, what)
    if grey is not None:
        from .images import attach_grey as attach

        attach(source, grey, mask, threshold)
    # nibabel's array is indexed (i, j, k): its C-order (z, y, x) shape is the reverse
    return own_raster(source, img.shape[::-1], img.affine)


def _check_values(path: str, values: np.ndarray) -> None:
    """UserError unless the array holds finite numbers."""
    if not (np.issubdtype(values.dtype, np.number) or values.dtype == bool):
        raise UserError(f"{path}: the array holds {values.dtype} values, not numbers")
    check_finite(path, values)


def _volume_mask(path: str, values: np.ndarray, labels: Optional[np.ndarray],
                 threshold: Optional[float]) -> tuple[np.ndarray, str]:
    _check_values(path, values)
    if threshold is not None:
        return threshold_intensity(path, values.astype(float), threshold, border_rule=False), \
            "thresholding"
    return select_labels(path, values, labels), "label selection"


def read_array(path: str, key: Optional[str], labels: Optional[np.ndarray],
                threshold: Optional[float], components: int, dim: Optional[int]) -> Source:
    shown = f"{path}:{key}" if key else path
    suffix = file_suffix(path)
    _check_magic(shown, path, suffix)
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
        if "pickle" in str(err).lower() or "object arrays" in str(err).lower():
            raise UserError(f"{shown}: holds pickled Python objects, not an array of numbers "
                            "(pickles are not loaded)") from None
        raise UserError(f"{shown}: cannot read the array ({one_line(err)})") from None
    values = np.asarray(values)
    if dim is not None and values.ndim > dim:
        squeezed = np.squeeze(values)
        if squeezed.ndim == dim:
            values = squeezed
    if values.ndim not in (2, 3):
        raise UserError(f"{shown}: an array must be 2D or 3D, this one has shape {values.shape}")
    mask, what = _volume_mask(shown, values, labels, threshold)
    source = raster_source(shown, mask, reversal(values.ndim), np.zeros(values.ndim), "voxel",
                            components, what)
    return own_raster(source, values.shape, np.eye(values.ndim + 1))


# what the files of each array format start with
_MAGIC = {".npy": (b"\x93NUMPY", "a .npy file"), ".npz": (b"PK", "a .npz archive"),
          ".h5": (b"\x89HDF\r\n\x1a\n", "an HDF5 file"),
          ".hdf5": (b"\x89HDF\r\n\x1a\n", "an HDF5 file")}


def _check_magic(shown: str, path: str, suffix: str) -> None:
    """UserError for a file that does not start as its format's files do (numpy would take
    any other .npy or .npz file for a pickle).  HDF5 files may also have a user block of
    512 bytes or more before the signature: then the check is left to h5py."""
    magic, what = _MAGIC[suffix]
    with open(path, "rb") as f:
        head = f.read(len(magic))
    if head != magic and not (suffix in (".h5", ".hdf5") and os.path.getsize(path) >= 512):
        raise UserError(f"{shown}: not {what} (it does not start as one)")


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
