"""The bend angle of a generated bar under its deformation: the measure of figures 2.4, 4.1
and 8.8 (``scripts/paper``, the tests)."""

from __future__ import annotations

import numpy as np


def bend_angle(h5_path: str, spec: str = "bar:180", shape: int = 0) -> float:
    """Bend angle (degrees) of the image of a generated bar's arms under its deformation.

    Points on each arm's centre line (away from the fold and the ends) are mapped by
    Phi = x + u(x), a line is fitted to each arm, and the angle between the two arms,
    pointing away from the fold, is returned (180 = straight).
    """
    import h5py
    from scipy.interpolate import RegularGridInterpolator

    from ..inputs.shapes import GENERATORS

    kind, _, arg = spec.partition(":")
    inside = GENERATORS[kind](arg, 2)
    fold = inside.fold
    with h5py.File(h5_path, "r", driver=None) as f:
        u = f[f"displacement_{shape}"][...]
    n = u.shape[0]
    x = np.linspace(0.0, 1.0, n)
    interp = [RegularGridInterpolator((x, x), u[..., k]) for k in range(2)]  # (y, x) order
    directions = []
    for end in inside.ends:
        t = np.linspace(0.3, 0.9, 25)[:, None]
        pts = fold + t * (end - fold)
        yx = pts[:, ::-1]
        mapped = pts + np.stack([interp[k](yx) for k in range(2)], axis=1)
        centred = mapped - mapped.mean(axis=0)
        direction = np.linalg.svd(centred)[2][0]
        if direction @ (mapped[-1] - mapped[0]) < 0:
            direction = -direction
        directions.append(direction)
    cosine = np.clip(directions[0] @ directions[1], -1.0, 1.0)
    return float(np.degrees(np.arccos(cosine)))
