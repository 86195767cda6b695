"""Grey-value inputs: images whose edges are segmented on each level instead of thresholded.

A :class:`GreyShape` is a :class:`~petscavg.inputs.shapes.MaskShape` (Otsu's mask, so that the
signed distance and everything built on it still work) that also keeps the scaled grey raster
and answers for its grey values at any points of Omega.  The segmentation itself, the
Ambrosio-Tortorelli energy (4.1), is a solver: :mod:`petscavg.solvers.segmentation`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from scipy import ndimage

from ..errors import UserError
from .shapes import MaskShape


@dataclass
class GreyShape(MaskShape):
    """A grey-value input placed in Omega like a MaskShape.

    ``grey`` lies on the raster of ``mask`` (same origin and spacing), scaled so that the
    background is about 0 and the object about 1 (the reader uses the means of the two phases
    of the thresholded image); ``mask`` is the image thresholded at ``threshold`` (in the
    units of ``grey``; Otsu's by default), so ``signed_distance`` is that of the thresholded
    object.  The solver layer segments the grey image on each level instead
    (:func:`petscavg.solvers.segmentation.segmented_fields`).  Not collective.
    """

    grey: Optional[np.ndarray] = None
    threshold: float = 0.5
    _smoothed: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.grey is None:
            raise UserError(f"{self.name}: a grey shape needs its grey values")
        self.grey = np.ascontiguousarray(self.grey, dtype=np.float64)
        if self.grey.shape != self.mask.shape:
            raise UserError(f"{self.name}: grey raster {self.grey.shape} and mask "
                            f"{self.mask.shape} differ")

    def summary(self) -> "GreyShape":
        """The whole shape: every rank segments the grey image on each level."""
        self.digest()
        return self

    def grey_values(self, points: np.ndarray, spacing: float) -> np.ndarray:
        """Grey values at ``points`` (m, d) of Omega, seen at node spacing ``spacing``.

        On a grid coarser than the raster, the raster is first smoothed by a Gaussian of
        sigma = (f - 1) / 2 raster nodes for the coarsening factor f (anti-aliasing, as the
        reader does); beyond the raster the border values continue.
        """
        factor = spacing / self.spacing
        sigma = round(max(0.0, (factor - 1.0) / 2.0), 6)
        if sigma not in self._smoothed:
            self._smoothed[sigma] = (ndimage.gaussian_filter(self.grey, sigma, mode="nearest",
                                                             truncate=3.0)
                                     if sigma > 0 else self.grey)
        raster = self._smoothed[sigma]
        idx = (np.asarray(points, dtype=float) - self.origin) / self.spacing
        coords = idx[:, ::-1].T  # map_coordinates wants (z, y, x) order
        return ndimage.map_coordinates(raster, coords, order=1, mode="nearest")
