"""Phase fields of a shape from its signed distance (section 4).

The Ambrosio-Tortorelli length term eps |v'|^2 + (v - 1)^2 / (4 eps) is minimised across a
straight edge (v = 0 on the edge) by the profile v(s) = 1 - exp(-|s| / (2 eps)), s the distance
to the edge; its length energy is 1 per unit of edge length.  The object mask is smoothed over
the same width: chi(s) = (1 - tanh(s / eps)) / 2 (s < 0 inside).
"""

from __future__ import annotations

import numpy as np


def edge_phase_field(sdf: np.ndarray, eps: float) -> np.ndarray:
    """Edge phase field v (about 0 on the edge, 1 away from it) of width eps."""
    return -np.expm1(-np.abs(sdf) / (2.0 * eps))


def smoothed_mask(sdf: np.ndarray, eps: float) -> np.ndarray:
    """Smoothed characteristic function chi_eps of the object (1 inside)."""
    return 0.5 * (1.0 - np.tanh(sdf / eps))
