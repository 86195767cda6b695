"""2D raster images (pillow) as sources: masks, thresholded grey images, grey values kept.

Colour becomes grey (ITU-R 601 luma); an alpha channel is used when the colour is uniform.  An
image with two values is a binary mask; a grey image is thresholded (Otsu or a given level).
The pixel in row r, column c has its centre at x = c, y = r (unit "pixel").  Not collective.
"""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from ..errors import UserError
from .paths import one_line
from .sources import Source, check_finite, intensity_threshold, own_raster, raster_source, reversal, select_labels, threshold_intensity

logger = logging.getLogger(__name__)


def _luma(rgb: np.ndarray) -> np.ndarray:
    return rgb[..., :3].astype(float) @ np.array([0.299, 0.587, 0.114])


def read_image(path: str, labels: Optional[np.ndarray], threshold: Optional[float],
                components: int, keep_grey: bool = False) -> Source:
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
        raise UserError(f"{path}: cannot read the image ({one_line(err)})") from None
    check_finite(path, grey)
    if alpha is not None:
        check_finite(path, alpha)
    if frames_count > 1:
        logger.warning("%s: the image has %d frames; only the first is read", path, frames_count)
    if labels is not None:
        values = raw if raw.ndim == 2 else grey  # palette indices for palette images
        mask = select_labels(path, values, labels)
        what = "label selection"
    else:
        if alpha is not None and grey.min() == grey.max() and alpha.min() < alpha.max():
            grey = alpha
        mask = threshold_intensity(path, grey, threshold, border_rule=True)
        what = "thresholding"
    source = raster_source(path, mask, reversal(2), np.zeros(2), "pixel", components, what)
    if keep_grey and labels is None:
        attach_grey(source, grey, mask, threshold)
    return own_raster(source, grey.shape, np.eye(3))


def attach_grey(source: Source, grey: np.ndarray, mask: np.ndarray,
               threshold: Optional[float]) -> None:
    """Attach the grey raster of an image to its source, scaled so that the mean of the
    background is 0 and the mean of the object 1.

    ``mask`` is the image thresholded (before cropping).  Scaling by the two classes' means
    rather than by min..max makes the edge contrast 1 whatever the noise's outliers, and
    makes the object bright also when it is the darker phase.
    """
    lo, hi = float(grey.min()), float(grey.max())
    norm = (grey - lo) / (hi - lo)  # not uniform: the thresholding has checked
    t = intensity_threshold(norm, threshold)
    inside, outside = float(norm[mask].mean()), float(norm[~mask].mean())
    source.grey = np.ascontiguousarray((norm - outside) / (inside - outside), dtype=np.float64)
    source.grey_offset = np.zeros(grey.ndim)
    source.grey_threshold = (t - outside) / (inside - outside)
