"""The rigid (similarity) start: each input registered to the running average."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from petscavg.inputs.shapes import MaskShape
from petscavg.solvers.alignment import rigid_motions


def _l_shape(n: int = 129) -> np.ndarray:
    """An L with arms of unequal length: no rotational symmetry."""
    m = np.zeros((n, n), dtype=bool)
    m[40:90, 45:58] = True   # long vertical arm
    m[77:90, 45:80] = True   # shorter horizontal arm
    return m


def _shape(mask: np.ndarray, name: str) -> MaskShape:
    n = mask.shape[0]
    return MaskShape(name=name, mask=mask, origin=np.zeros(2), spacing=1.0 / (n - 1))


def _turned(mask: np.ndarray, degrees: float, zoom: float = 1.0) -> np.ndarray:
    """The mask turned counter-clockwise (in x, y) about its centroid, optionally scaled."""
    c = np.array(ndimage.center_of_mass(mask))  # (row, col) = (y, x)
    a = math.radians(degrees)
    # output (y, x) -> input: x_in = R^-1 (x_out - c) / zoom + c, in (x, y) components
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    Rinv_yx = np.linalg.inv(R)[::-1, ::-1]  # the same map in (y, x) components
    matrix = Rinv_yx / zoom
    offset = c - matrix @ c
    out = ndimage.affine_transform(mask.astype(float), matrix, offset=offset, order=1)
    return out > 0.5


def _angle(R: np.ndarray) -> float:
    return math.degrees(math.atan2(R[1, 0], R[0, 0]))


def _wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize("turn", [36.0, -100.0, 170.0])
def test_rigid_start_undoes_a_known_turn(turn):
    """An L and copies of it turned by a known angle: the registered motions differ by that
    angle (to 2 degrees), i.e. every copy is carried onto the same average."""
    base = _l_shape()
    shapes = [_shape(base, "a"), _shape(_turned(base, turn), "b"), _shape(base, "c")]
    motions = rigid_motions(shapes, "rigid")
    angles = [_angle(R) for _, R, _, _ in motions]
    assert all(s == 1.0 for s, _, _, _ in motions)
    # Phi_b turns b back onto the average: R_b = R_a rot(-turn)
    assert abs(_wrap(angles[1] - angles[0] + turn)) < 2.0, angles
    assert abs(_wrap(angles[2] - angles[0])) < 1.0, angles


def test_similarity_start_finds_the_scale_and_keeps_the_mean_size():
    """A copy enlarged by 1.3 and turned by 50 degrees: its scale is 1/1.3 of the others',
    and the scales have geometric mean 1."""
    base = _l_shape()
    shapes = [_shape(base, "a"), _shape(_turned(base, 50.0, zoom=1.3), "b")]
    motions = rigid_motions(shapes, "similarity")
    (sa, Ra, _, _), (sb, Rb, _, _) = motions
    assert sb / sa == pytest.approx(1.0 / 1.3, rel=0.03)
    assert sa * sb == pytest.approx(1.0, rel=1e-9)
    assert abs(_wrap(_angle(Rb) - _angle(Ra) + 50.0)) < 2.0
