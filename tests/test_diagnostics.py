"""Derived fields of a level: the push-forward chi_i o Phi_i^-1 and the cell diagnostics
(det D Phi, |D Phi|_2, |cof D Phi|_2, the weighted energy density), for affine deformations
Phi(x) = c + A (x - c) about the centre c of Omega, whose displacements are exact in Q1.

Fields are functions of the node coordinates and errors are reduced over the ranks, so the
tests marked ``mpi`` check the same numbers on any partition.
"""

from __future__ import annotations

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from test_elasticity import reference_density_stress

from petscavg.grid.level import create_hierarchy
from petscavg.model.diagnostics import cell_diagnostics, level_fields
from petscavg.model.pushforward import deformed_mask
from petscavg.options import Parameters

CENTRE = 0.5
# a stretch with shear (every preimage inside Omega) and a shrink with shear (the preimages of
# the nodes near the boundary leave Omega: those nodes are outside every object)
STRETCH = np.array([[1.08, 0.03, 0.0], [0.02, 1.05, 0.01], [0.0, -0.02, 1.06]])
SHRINK = np.array([[0.95, 0.04, 0.0], [0.0, 0.97, 0.02], [0.01, 0.0, 0.96]])
# a turn by 150 degrees (about z in 3D) with a slight shrink: |D u| > 1, where the plain
# fixed-point inversion x = y - u(x) diverges (the rigid starts of -align make such turns)
_c, _s = np.cos(np.radians(150.0)), np.sin(np.radians(150.0))
TURN = 0.97 * np.array([[_c, -_s, 0.0], [_s, _c, 0.0], [0.0, 0.0, 1.0]])


def smooth_mask(x: np.ndarray) -> np.ndarray:
    """A smooth field in [0.1, 0.9] standing for a mask (Q1 interpolation error O(h^2))."""
    out = 0.5 + 0.4 * np.sin(2 * np.pi * x[:, 0]) * np.cos(2 * np.pi * x[:, 1])
    if x.shape[1] == 3:
        out *= np.cos(np.pi * (x[:, 2] - 0.5))
    return out


def affine_displacement(lev, A: np.ndarray) -> PETSc.Vec:
    """u = Phi - x for Phi(x) = c + A (x - c)."""
    x = lev.node_coordinates()
    u = lev.dav.createGlobalVec()
    u.setArray(((x - CENTRE) @ (A - np.eye(lev.dim)).T).ravel())
    return u


def scalar_field(lev, values: np.ndarray) -> PETSc.Vec:
    vec = lev.da.createGlobalVec()
    vec.setArray(values)
    return vec


def global_max(lev, values) -> float:
    local = float(np.max(values)) if np.size(values) else 0.0
    return lev.comm.tompi4py().allreduce(local, op=MPI.MAX)


def _pushforward_errors(dim: int, level: int, A: np.ndarray) -> tuple[float, float, float]:
    """(max error where the preimage is inside Omega, max |value| where it is outside, h)."""
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, level, level)[0]
    x = lev.node_coordinates()
    u = affine_displacement(lev, A)
    chi = scalar_field(lev, smooth_mask(x))
    pushed = deformed_mask(lev, u, chi)
    values = pushed.getArray(readonly=True)
    preimage = CENTRE + (x - CENTRE) @ np.linalg.inv(A).T
    margin = 1e-6  # preimages this close to the boundary could go either way
    inside = np.all((preimage > margin) & (preimage < 1.0 - margin), axis=1)
    outside = np.any((preimage < -margin) | (preimage > 1.0 + margin), axis=1)
    error = global_max(lev, np.abs(values[inside] - smooth_mask(preimage[inside])))
    beyond = global_max(lev, np.abs(values[outside]))
    h = lev.h
    for vec in (u, chi, pushed):
        vec.destroy()
    lev.destroy()
    return error, beyond, h


@pytest.mark.mpi
@pytest.mark.parametrize("dim, levels", [(2, (5, 6)), (3, (4, 5))])
@pytest.mark.parametrize("which", ["stretch", "shrink", "turn"])
def test_pushforward_of_an_affine_deformation(dim, levels, which):
    """chi o Phi^-1 at the nodes equals the mask at Phi^-1(x) up to the Q1 interpolation error
    (below 6 h^2, and falling like h^2), and is 0 where Phi^-1(x) lies outside Omega."""
    A = {"stretch": STRETCH, "shrink": SHRINK, "turn": TURN}[which][:dim, :dim]
    results = [_pushforward_errors(dim, level, A) for level in levels]
    for error, beyond, h in results:
        print(f"\n{dim}D {which}, h = 1/{round(1 / h)}: max error {error:.2e} = "
              f"{error / h**2:.2f} h^2, max |value| outside {beyond:.1e}")
        assert error < 6.0 * h**2
        assert beyond == 0.0
    assert results[1][0] < 0.4 * results[0][0]  # second order: a factor about 4 per level


# A separable map that compresses the layer [7/16, 9/16] of every axis 20 times (det 0.05 per
# axis there) and stretches the rest: piecewise linear with kinks at nodes, so exact in Q1
LAYER, SLOPE_IN = (7 / 16, 9 / 16), 0.05
SLOPE_OUT = (1.0 - SLOPE_IN * (LAYER[1] - LAYER[0])) / (1.0 - (LAYER[1] - LAYER[0]))


def _layer_map(x: np.ndarray) -> np.ndarray:
    a, b = LAYER
    return np.where(x < a, SLOPE_OUT * x, np.where(
        x < b, SLOPE_OUT * a + SLOPE_IN * (x - a), SLOPE_OUT * a + SLOPE_IN * (b - a)
        + SLOPE_OUT * (x - b)))


def _layer_inverse(y: np.ndarray) -> np.ndarray:
    a, b = LAYER
    ya, yb = SLOPE_OUT * a, SLOPE_OUT * a + SLOPE_IN * (b - a)
    return np.where(y < ya, y / SLOPE_OUT, np.where(y < yb, a + (y - ya) / SLOPE_IN,
                                                    b + (y - yb) / SLOPE_OUT))


@pytest.mark.mpi
@pytest.mark.parametrize("dim, level", [(2, 5), (3, 4)])
def test_pushforward_of_a_compressed_layer(dim, level):
    """A map that compresses a layer 20-fold per axis: Newton's first step from a point in the
    layer lands outside Omega (and outside the rank's box).  The damped, box-bound inversion
    still finds every preimage: chi o Phi^-1 to the Q1 interpolation error everywhere, no NaN,
    and on every rank bit for bit what the whole grid's box gives."""
    from petscavg.kernels.interpolation import pullback_inverse
    from petscavg.model.pushforward import _affine_fit

    lev = create_hierarchy(PETSc.COMM_WORLD, dim, level, level)[0]
    x = lev.node_coordinates()
    u = lev.dav.createGlobalVec()
    u.setArray((_layer_map(x) - x).ravel())
    chi = scalar_field(lev, smooth_mask(x))
    pushed = deformed_mask(lev, u, chi)
    values = pushed.getArray(readonly=True).copy()
    want = smooth_mask(_layer_inverse(x))
    error = global_max(lev, np.abs(values - want))
    assert error < 6.0 * lev.h**2, error
    # the same inversion with the whole grid in the box (the fields are functions of x)
    g = np.arange(lev.n) * lev.h
    whole = np.stack(np.meshgrid(*([g] * dim), indexing="ij")[::-1], axis=-1).reshape(-1, dim)
    ubox = np.ascontiguousarray((_layer_map(whole) - whole).T)
    A_inv, b = _affine_fit(lev, u)
    reference = pullback_inverse(x, ubox, smooth_mask(whole), np.zeros(dim, np.int64),
                                 np.full(dim, lev.n, np.int64), dim, lev.h, lev.n, 50, A_inv, b)
    assert np.array_equal(values, reference)
    for vec in (u, chi, pushed):
        vec.destroy()
    lev.destroy()


def _cof(A: np.ndarray) -> np.ndarray:
    return np.linalg.det(A) * np.linalg.inv(A).T


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_cell_diagnostics_of_an_affine_deformation(dim):
    """For Phi(x) = c + A (x - c): det A, |A|_F, |cof A|_F (3D) and W(A) (times the cell's
    mean omega) in every cell, to 1e-12."""
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, 4 if dim == 2 else 3, 4 if dim == 2 else 3)[0]
    A = STRETCH[:dim, :dim] @ SHRINK[:dim, :dim].T
    material = (1.0, 0.5, 1.0, 4.0, 4.0, 2.0, 2.0)
    u = affine_displacement(lev, A)
    omega_values = 0.2 + 0.5 * smooth_mask(lev.node_coordinates())
    omega = scalar_field(lev, omega_values)
    plain = cell_diagnostics(lev, u, None, material)
    weighted = cell_diagnostics(lev, u, omega, material)
    w_ref, _ = reference_density_stress(A, material)
    errors = [np.abs(plain["det"] - np.linalg.det(A)),
              np.abs(plain["length"] - np.linalg.norm(A)),
              np.abs(plain["energy_density"] - w_ref) / w_ref]
    if dim == 3:
        errors.append(np.abs(plain["area"] - np.linalg.norm(_cof(A))))
    else:
        assert "area" not in plain
    # omega at the cell centre is the mean of its corners (omega is Q1)
    og = lev.ghosted(omega)
    errors.append(np.abs(weighted["energy_density"] - og[lev.corner].mean(axis=1) * w_ref)
                  / w_ref)
    for key in ("det", "length", "energy_density"):
        assert plain[key].shape == (lev.num_cells,)
    worst = global_max(lev, [e.max() if e.size else 0.0 for e in errors])
    assert worst < 1e-12, worst
    for vec in (u, omega):
        vec.destroy()
    lev.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_level_fields_of_affine_deformations(dim):
    """level_fields: one deformed mask per shape (its own Phi_i), their mean as the average,
    and per shape the cell diagnostics of its own A_i with omega = (1 - delta) chi_i + delta."""
    level = 4 if dim == 2 else 3
    lev = create_hierarchy(PETSc.COMM_WORLD, dim, level, level)[0]
    params = Parameters(level=level, coarse_level=level, a1=1.0, a2=0.5, a3=1.0, delta=0.1)
    x = lev.node_coordinates()
    maps = [STRETCH[:dim, :dim], SHRINK[:dim, :dim]]
    displacements = [affine_displacement(lev, A) for A in maps]
    masks = [scalar_field(lev, smooth_mask(x)), scalar_field(lev, smooth_mask(1.0 - x))]
    V = scalar_field(lev, np.ones(x.shape[0]))
    fields = level_fields(lev, V, [V, V], masks, displacements, params)
    material = (1.0, 0.5, 1.0, 4.0, 4.0, 2.0, 2.0)
    errors = []
    mean = np.zeros(x.shape[0])
    for i, (A, chi, u) in enumerate(zip(maps, masks, displacements)):
        alone = deformed_mask(lev, u, chi)
        errors.append(np.abs(fields.deformed[i].getArray() - alone.getArray()))
        mean += 0.5 * alone.getArray()
        alone.destroy()
        cells = fields.cells[i]
        w_ref, _ = reference_density_stress(A, material)
        omega = (1.0 - params.delta) * lev.ghosted(chi)[lev.corner].mean(axis=1) + params.delta
        errors += [np.abs(cells["det"] - np.linalg.det(A)),
                   np.abs(cells["length"] - np.linalg.norm(A)),
                   np.abs(cells["energy_density"] - omega * w_ref) / w_ref]
        if dim == 3:
            errors.append(np.abs(cells["area"] - np.linalg.norm(_cof(A))))
    errors.append(np.abs(fields.average.getArray() - mean))
    worst = global_max(lev, [e.max() if e.size else 0.0 for e in errors])
    assert worst < 1e-12, worst
    fields.destroy()
    for vec in displacements + masks + [V]:
        vec.destroy()
    lev.destroy()
